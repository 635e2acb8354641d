//! `valhil replay`: re-executes a journaled node's step logic on its recorded inputs and
//! compares its outputs with the recorded ones, bit for bit. Every node is journaled: the
//! plant, the sensors, control and the actuators.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use valhil_core::config::Config;
use valhil_core::journal::replay::{
    ReplayReport, journal_config, replay_actuators, replay_control, replay_plant, replay_sensors,
    with_set,
};
use valhil_core::journal::{
    ActuatorsJournal, Journal, JournalHeader, NodeJournal, PlantJournal, SensorsJournal,
    VALHIL_VERSION,
};
use valhil_core::nodes::NodeName;

/// The options of `valhil replay`.
#[derive(Args)]
pub struct ReplayArgs {
    /// Journals (`<node>-<incarnation>.journal`), or run folders holding them.
    #[arg(required = true)]
    journals: Vec<PathBuf>,
    /// Replay only the journals of this node (repeatable); default: every journal given.
    #[arg(long = "node", value_name = "NAME")]
    nodes: Vec<NodeName>,
    /// Replay with this config key changed (TOML value; repeatable), e.g.
    /// `--set control.val.roll.kp=7`. Open loop: the inputs stay as recorded.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Replay a journal marked incomplete (its writer never closed it, or it dropped
    /// records) as far as its records go.
    #[arg(long)]
    allow_incomplete: bool,
    /// Replay a journal written by another valhil version.
    #[arg(long)]
    any_version: bool,
}

fn expand(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("reading {}", p.display()))?
                .flatten()
                .map(|e| e.path())
                .filter(|f| f.extension().is_some_and(|x| x == "journal"))
                .collect();
            anyhow::ensure!(
                !v.is_empty(),
                "{}: no *.journal in this folder (record with `valhil run --journal` or run.journal = true)",
                p.display()
            );
            v.sort();
            out.extend(v);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

fn render(r: &ReplayReport, changed: bool) -> String {
    let mut s = format!(
        "  ticks replayed: {}, identical: {}, compared with an output on both sides: {}\n",
        r.ticks, r.identical, r.compared
    );
    if let Some(d) = &r.first {
        s += &format!(
            "  first divergence: record {} (tick {}, t = {:.6} s after the first tick, wake {} ns), field {}: recorded {}, replayed {}\n",
            d.record, d.tick_index, d.t_s, d.wake_ns, d.field, d.recorded, d.replayed
        );
    }
    let at = |m: Option<(u64, u64)>| {
        m.map_or("never".to_string(), |(rec, tick)| {
            format!("at record {rec} (tick {tick})")
        })
    };
    for m in &r.marks {
        if m.recorded.is_some() || m.replayed.is_some() {
            s += &format!(
                "  {}: recorded {}, replayed {}\n",
                m.what,
                at(m.recorded),
                at(m.replayed)
            );
        }
    }
    if changed || r.first.is_some() {
        for f in &r.fields {
            s += &format!(
                "  {}: differs on {} ticks from record {}, RMS {:.6e}, max {:.6e}\n",
                f.field, f.differing_ticks, f.first_record, f.rms, f.max_abs
            );
        }
    }
    s
}

/// Opens a journal of records `R`, refusing another valhil's unless `any_version`.
fn open<R: valhil_core::journal::Record>(
    path: &std::path::Path,
    a: &ReplayArgs,
) -> Result<NodeJournal<R>> {
    let j = NodeJournal::<R>::open_with(path, a.allow_incomplete)?;
    anyhow::ensure!(
        a.any_version || j.header.valhil_version == VALHIL_VERSION,
        "{}: written by valhil {}, this is valhil {}: outputs may differ by design; --any-version replays it anyway",
        path.display(),
        j.header.valhil_version,
        VALHIL_VERSION
    );
    Ok(j)
}

/// The journal's config with the `--set` changes.
fn config_of<R>(j: &NodeJournal<R>, a: &ReplayArgs) -> Result<Config> {
    let mut cfg = journal_config(j)?;
    for kv in &a.set {
        let (k, v) = kv
            .split_once('=')
            .with_context(|| format!("--set {kv}: expected KEY=VALUE"))?;
        cfg = with_set(&cfg, k.trim(), v.trim())?;
    }
    Ok(cfg)
}

/// Replays the journal `path` of whichever node wrote it: its header and the report.
fn replay_one(path: &std::path::Path, a: &ReplayArgs) -> Result<(JournalHeader, ReplayReport)> {
    let node = JournalHeader::read(path)?.node;
    let ctx = || format!("replaying {}", path.display());
    match NodeName::from_key(&node) {
        Some(NodeName::Control) => {
            let j: Journal = open(path, a)?;
            let r = replay_control(&j, &config_of(&j, a)?).with_context(ctx)?;
            Ok((j.header, r))
        }
        Some(NodeName::Actuators) => {
            let j: ActuatorsJournal = open(path, a)?;
            let r = replay_actuators(&j, &config_of(&j, a)?).with_context(ctx)?;
            Ok((j.header, r))
        }
        Some(NodeName::Sensors) => {
            let j: SensorsJournal = open(path, a)?;
            let r = replay_sensors(&j, &config_of(&j, a)?).with_context(ctx)?;
            Ok((j.header, r))
        }
        Some(NodeName::Plant) => {
            let j: PlantJournal = open(path, a)?;
            let r = replay_plant(&j, &config_of(&j, a)?).with_context(ctx)?;
            Ok((j.header, r))
        }
        None => anyhow::bail!(
            "{}: a journal of the `{node}` node, which valhil does not know",
            path.display()
        ),
    }
}

/// `valhil replay`: replays each journal; an error when any output differs.
pub fn replay(a: ReplayArgs) -> Result<()> {
    let mut files = expand(&a.journals)?;
    if !a.nodes.is_empty() {
        files.retain(|p| {
            JournalHeader::read(p).map_or(true, |h| a.nodes.iter().any(|n| n.name() == h.node))
        });
        anyhow::ensure!(
            !files.is_empty(),
            "no journal of the {} node among {}",
            a.nodes
                .iter()
                .map(|n| n.name())
                .collect::<Vec<_>>()
                .join(", "),
            a.journals
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(" ")
        );
    }
    let mut differing = 0usize;
    for path in &files {
        let (header, r) = replay_one(path, &a)?;
        println!(
            "{} ({} node, incarnation {}, valhil {}{}):",
            path.display(),
            header.node,
            header.incarnation,
            header.valhil_version,
            if header.is_complete() {
                ""
            } else {
                ", incomplete"
            }
        );
        if !a.set.is_empty() {
            println!(
                "  open loop with {}: the inputs stay as recorded, only the outputs are compared",
                a.set.join(", ")
            );
        }
        print!("{}", render(&r, !a.set.is_empty()));
        if r.is_identical() {
            println!("  identical: every output replayed bit for bit");
        } else {
            differing += 1;
        }
    }
    anyhow::ensure!(
        differing == 0,
        "{differing} of {} journals replayed with different outputs",
        files.len()
    );
    Ok(())
}
