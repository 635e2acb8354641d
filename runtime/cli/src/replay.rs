//! `valhil replay`: re-executes a journaled node's step logic on its recorded inputs and
//! compares its outputs with the recorded ones, bit for bit. Every node is journaled: the
//! plant, the sensors, control and the actuators. With `--rrd`, `valhil-logger replay` (which
//! links Rerun, unlike `valhil`) writes the recorded and replayed outputs side by side.

use anyhow::Result;
use valhil_core::journal::replay::{ReplayReport, replay_journal};
pub use valhil_lab::command::ReplayArgs;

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

/// Writes the overlay of the journals into `rrd` with `valhil-logger replay`.
fn write_overlay(rrd: &std::path::Path) -> Result<()> {
    crate::experiment::in_logger("--rrd")?;
    println!(
        "recorded and replayed outputs: {} (open it with `rerun {}`)",
        rrd.display(),
        rrd.display()
    );
    Ok(())
}

/// `valhil replay`: replays each journal; an error when any output differs.
pub fn replay(a: ReplayArgs) -> Result<()> {
    let files = a.files()?;
    let opts = a.options(false);
    let mut differing = 0usize;
    for path in &files {
        let o = replay_journal(path, &opts)?;
        let (header, r) = (&o.header, &o.report);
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
        print!("{}", render(r, !a.set.is_empty()));
        if r.is_identical() {
            println!("  identical: every output replayed bit for bit");
        } else {
            differing += 1;
        }
    }
    if let Some(rrd) = &a.rrd {
        write_overlay(rrd)?;
    }
    anyhow::ensure!(
        differing == 0,
        "{differing} of {} journals replayed with different outputs",
        files.len()
    );
    Ok(())
}
