//! `valhil replay`: re-executes a journaled node's step logic on its recorded inputs and
//! compares its outputs with the recorded ones, bit for bit. Only the control node is
//! journaled so far.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use valhil_core::journal::replay::{ReplayReport, journal_config, replay_control, with_set};
use valhil_core::journal::{Journal, VALHIL_VERSION};

/// The options of `valhil replay`.
#[derive(Args)]
pub struct ReplayArgs {
    /// Journals (`control-<incarnation>.journal`), or run folders holding them.
    #[arg(required = true)]
    journals: Vec<PathBuf>,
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

/// `valhil replay`: replays each journal; an error when any output differs.
pub fn replay(a: ReplayArgs) -> Result<()> {
    let files = expand(&a.journals)?;
    let mut differing = 0usize;
    for path in &files {
        let j = Journal::open_with(path, a.allow_incomplete)?;
        anyhow::ensure!(
            a.any_version || j.header.valhil_version == VALHIL_VERSION,
            "{}: written by valhil {}, this is valhil {}: outputs may differ by design; --any-version replays it anyway",
            path.display(),
            j.header.valhil_version,
            VALHIL_VERSION
        );
        let mut cfg = journal_config(&j)?;
        for kv in &a.set {
            let (k, v) = kv
                .split_once('=')
                .with_context(|| format!("--set {kv}: expected KEY=VALUE"))?;
            cfg = with_set(&cfg, k.trim(), v.trim())?;
        }
        let r =
            replay_control(&j, &cfg).with_context(|| format!("replaying {}", path.display()))?;
        println!(
            "{} ({} node, incarnation {}, valhil {}{}):",
            path.display(),
            j.header.node,
            j.header.incarnation,
            j.header.valhil_version,
            if j.header.is_complete() {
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
