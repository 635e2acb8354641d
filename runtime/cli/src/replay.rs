//! `valhil replay`: re-executes a journaled node's step logic on its recorded inputs and
//! compares its outputs with the recorded ones, bit for bit. Every node is journaled: the
//! plant, the sensors, control and the actuators. With `--rrd`, `valhil-logger replay` (which
//! links Rerun, unlike `valhil`) writes the recorded and replayed outputs side by side.

use anyhow::Result;
use valhil_core::journal::closed::{ClosedLoopReport, refly};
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

fn yes(b: bool) -> &'static str {
    if b { "yes" } else { "no" }
}

fn render_closed(r: &ClosedLoopReport) -> String {
    let mut s = String::new();
    for n in &r.nodes {
        s += &format!(
            "  {}: ticks {}, outputs identical to the recording: {}{}\n",
            n.node.name(),
            n.ticks,
            n.identical,
            n.first_difference.map_or(String::new(), |(rec, t)| format!(
                ", first difference at record {rec} (t = {t:.6} s){}",
                n.first_field
                    .as_ref()
                    .map_or(String::new(), |f| format!(", {f}"))
            ))
        );
    }
    let t = &r.truth;
    s += &format!(
        "  truth against the recording: position differs by at most {:.3e} m (at t = {:.3} s), {:.3e} m at the end; attitude by at most {:.3e} rad\n",
        t.max_position_m, t.max_position_at_s, t.final_position_m, t.max_attitude_rad
    );
    let i = &r.inputs;
    s += &format!(
        "  given: {} samples, {} frames and {} Tic targets re-flown; as recorded: {} frames from the wire (sent by no node's tick), {} between the plant's own participants in a tick, {} Tic targets; missing where the re-flown producer sent none: {} samples, {} frames\n",
        i.samples,
        i.frames,
        i.tic_targets,
        i.frames_from_wire,
        i.frames_own,
        i.tic_targets_as_recorded,
        i.samples_missing,
        i.frames_missing
    );
    let (a, b) = (&r.recorded, &r.reflown);
    s += "                        recorded    re-flown\n";
    let row = |name: &str, x: String, y: String| format!("  {name:<22}{x:<12}{y}\n");
    s += &row(
        "reached altitude",
        yes(a.reached_altitude).into(),
        yes(b.reached_altitude).into(),
    );
    s += &row("crashed", yes(a.crashed).into(), yes(b.crashed).into());
    s += &row(
        "failsafes",
        a.failsafes.to_string(),
        b.failsafes.to_string(),
    );
    s += &row(
        "max altitude (m)",
        format!("{:.4}", a.max_altitude_m),
        format!("{:.4}", b.max_altitude_m),
    );
    s += &row(
        "rms xy (m)",
        format!("{:.4}", a.rms_xy_m),
        format!("{:.4}", b.rms_xy_m),
    );
    s += &row(
        "max xy (m)",
        format!("{:.4}", a.max_xy_m),
        format!("{:.4}", b.max_xy_m),
    );
    s += &row(
        "max alt dev (m)",
        format!("{:.4}", a.max_alt_dev_m),
        format!("{:.4}", b.max_alt_dev_m),
    );
    s += &row("tracks", yes(a.tracks).into(), yes(b.tracks).into());
    s
}

/// `valhil replay --closed-loop`: re-flies the run; without `--set`, an error when any output
/// differs from the recorded one.
fn closed_loop(a: &ReplayArgs) -> Result<()> {
    let r = refly(&a.journals, &a.options(false))?;
    println!(
        "closed loop: re-flew the run of {} ({}), every node on its recorded ticks, fed by the others as re-flown{}",
        r.nodes[0]
            .path
            .parent()
            .map_or_else(|| ".".into(), |p| p.display().to_string()),
        r.airframe,
        if r.changes.is_empty() {
            String::new()
        } else {
            format!(", with {}", r.changes.join(", "))
        }
    );
    print!("{}", render_closed(&r));
    if !r.changes.is_empty() {
        return Ok(());
    }
    anyhow::ensure!(
        r.is_identical(),
        "the re-fly did not reproduce the recorded run: an output differs (see above; the truth strayed up to {} m)",
        r.truth.max_position_m
    );
    println!("  reproduced: every output of every node, the truth included, re-flown bit for bit");
    Ok(())
}

/// `valhil replay`: replays each journal; an error when any output differs.
pub fn replay(a: ReplayArgs) -> Result<()> {
    if a.closed_loop {
        return closed_loop(&a);
    }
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
