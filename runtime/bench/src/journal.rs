//! `valhil bench journal`: what journaling costs the loops, how big the journals grow and how
//! fast they replay. Paired `valhil run`s of the same hover on the timer schedule, one with
//! `run.journal = true` and one without, in ABBA order; per pair the ratio of the plant,
//! sensors, control and actuators loops' wake jitter p99 (journal on / off), and the median of
//! the ratios (issue 12's target: <= 1.05 for the control loop). For each run that journaled: each
//! node's journal size per minute (from the summary's `journal_figures`), and each journal
//! replayed in this process, timed: the replay's speed as a multiple of the time the journal
//! covers (target >= 100 for the control node: the 94 s default mission in under 1 s).

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use serde::Serialize;
use valhil_core::journal::replay::{
    journal_config, replay_actuators, replay_control, replay_plant, replay_sensors,
};
use valhil_core::journal::{ActuatorsJournal, Journal, PlantJournal, SensorsJournal};
use valhil_core::stats::median_of_finite;
use valhil_core::supervisor::RunSummary;

/// The nodes that journal, in the order the figures list them.
pub const NODES: [&str; 4] = ["plant", "sensors", "control", "actuators"];

/// One run's figures.
#[derive(Debug, Clone, Serialize)]
pub struct JournalRun {
    /// The run journaled.
    pub journal: bool,
    /// Wake jitter p99 of the plant, sensors, control and actuators loops (µs), in [`NODES`]
    /// order.
    pub jitter_p99_us: [f64; 4],
    /// Deadline misses, all loops.
    pub misses: u64,
    /// Journal size per minute of each node (MB), in [`NODES`] order; NaN without a journal.
    pub mb_per_min: [f64; 4],
    /// Each node's journal replayed in this process: journal span / replay wall time, in
    /// [`NODES`] order; NaN without a journal.
    pub replay_speed_x: [f64; 4],
    /// Each replay was identical to the recording.
    pub replays_identical: bool,
}

/// The bench's result.
#[derive(Debug, Clone, Serialize)]
pub struct JournalBench {
    /// Length of each run (s).
    pub duration_s: f64,
    /// Every run, in the order flown.
    pub runs: Vec<JournalRun>,
    /// Per node ([`NODES`] order), per pair: jitter p99 journal on / off.
    pub ratios: [Vec<f64>; 4],
    /// Per node: the median of its ratios (target for the control loop <= 1.05).
    pub median_ratio: [f64; 4],
    /// Per node: the median journal size per minute (MB).
    pub median_mb_per_min: [f64; 4],
    /// Per node: the median replay speed (multiple of real time; target for control >= 100).
    pub median_replay_speed_x: [f64; 4],
}

/// The hover every run flies, journaled or not, on the timer schedule.
pub fn config(journal: bool) -> String {
    format!(
        "[run]\npayload_kg = 0.5\nauto_arm = true\nschedule = \"timer\"\njournal = {journal}\n\
         [mission]\naltitude_m = 2.0\nwaypoints_m = [[0.0, 0.0]]\nhold_s = 600.0\n"
    )
}

/// Replays the journal `path` of `node` and times it: (span / wall time, identical).
fn timed_replay(node: &str, path: &Path) -> Result<(f64, bool)> {
    let t0 = Instant::now();
    let (report, span_s) = match node {
        "control" => {
            let j = Journal::open(path)?;
            (replay_control(&j, &journal_config(&j)?)?, j.header.span_s())
        }
        "actuators" => {
            let j = ActuatorsJournal::open(path)?;
            (
                replay_actuators(&j, &journal_config(&j)?)?,
                j.header.span_s(),
            )
        }
        "plant" => {
            let j = PlantJournal::open(path)?;
            (replay_plant(&j, &journal_config(&j)?)?, j.header.span_s())
        }
        _ => {
            let j = SensorsJournal::open(path)?;
            (replay_sensors(&j, &journal_config(&j)?)?, j.header.span_s())
        }
    };
    let wall_s = t0.elapsed().as_secs_f64();
    Ok((span_s / wall_s.max(1e-9), report.is_identical()))
}

fn one_run(exe: &Path, dir: &Path, journal: bool, duration_s: f64) -> Result<JournalRun> {
    let s: RunSummary = crate::fly(
        exe,
        dir,
        &format!("journal-{journal}"),
        &config(journal),
        &["--no-logger", "--duration", &duration_s.to_string()],
    )?;
    let jitter = |n: &str| s.loops.get(n).map_or(f64::NAN, |l| l.jitter_p99_us);
    let mut run = JournalRun {
        journal,
        jitter_p99_us: NODES.map(jitter),
        misses: s.loops.values().map(|l| l.misses).sum(),
        mb_per_min: [f64::NAN; 4],
        replay_speed_x: [f64::NAN; 4],
        replays_identical: true,
    };
    for f in &s.journal_figures {
        let Some(k) = NODES.iter().position(|n| *n == f.node) else {
            continue;
        };
        run.mb_per_min[k] = f.mb_per_min;
        let (speed, identical) = timed_replay(&f.node, &f.path)
            .with_context(|| format!("replaying {}", f.path.display()))?;
        run.replay_speed_x[k] = speed;
        run.replays_identical &= identical;
    }
    // The journals are measured: leave no 30 MB per run behind.
    let _ = std::fs::remove_dir_all(&s.run_dir);
    Ok(run)
}

/// Flies `pairs` pairs of `duration_s` runs with `exe` (the `valhil` binary) in `dir`.
pub fn bench_journal(
    exe: &Path,
    dir: &Path,
    pairs: usize,
    duration_s: f64,
) -> Result<JournalBench> {
    anyhow::ensure!(pairs >= 1, "--pairs {pairs}: at least one pair");
    anyhow::ensure!(
        duration_s.is_finite() && duration_s >= 2.0,
        "--duration-s {duration_s}: at least 2 s"
    );
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut runs = Vec::new();
    let mut ratios: [Vec<f64>; 4] = Default::default();
    for p in 0..pairs {
        let order = if p % 2 == 0 {
            [false, true]
        } else {
            [true, false]
        };
        let mut pair = Vec::new();
        for journal in order {
            let r = one_run(exe, dir, journal, duration_s)?;
            eprintln!(
                "bench journal: run {} (journal {}): jitter p99 plant {:.1} us, sensors {:.1} us, control {:.1} us, actuators {:.1} us",
                runs.len() + 1,
                if journal { "on" } else { "off" },
                r.jitter_p99_us[0],
                r.jitter_p99_us[1],
                r.jitter_p99_us[2],
                r.jitter_p99_us[3]
            );
            pair.push(r.clone());
            runs.push(r);
        }
        if let (Some(on), Some(off)) = (
            pair.iter().find(|r| r.journal),
            pair.iter().find(|r| !r.journal),
        ) {
            for (k, v) in ratios.iter_mut().enumerate() {
                v.push(on.jitter_p99_us[k] / off.jitter_p99_us[k]);
            }
        }
    }
    let over_on = |f: &dyn Fn(&JournalRun) -> f64| {
        let v: Vec<f64> = runs.iter().filter(|r| r.journal).map(f).collect();
        median_of_finite(&v)
    };
    let median_mb_per_min = std::array::from_fn(|k| over_on(&|r: &JournalRun| r.mb_per_min[k]));
    let median_replay_speed_x =
        std::array::from_fn(|k| over_on(&|r: &JournalRun| r.replay_speed_x[k]));
    Ok(JournalBench {
        duration_s,
        median_ratio: std::array::from_fn(|k| median_of_finite(&ratios[k])),
        median_mb_per_min,
        median_replay_speed_x,
        runs,
        ratios,
    })
}

impl JournalBench {
    /// A readable report.
    pub fn render(&self) -> String {
        let mut s = format!(
            "valhil bench journal: {} pairs of {:.0} s hovers on the timer schedule, journal on vs off (ABBA)\n",
            self.runs.len() / 2,
            self.duration_s
        );
        for (i, r) in self.runs.iter().enumerate() {
            s += &format!(
                "  run {:2} journal {:3}  jitter p99 plant {:7.1} us  sensors {:7.1} us  control {:7.1} us  actuators {:7.1} us  misses {}{}\n",
                i + 1,
                if r.journal { "on" } else { "off" },
                r.jitter_p99_us[0],
                r.jitter_p99_us[1],
                r.jitter_p99_us[2],
                r.jitter_p99_us[3],
                r.misses,
                if r.journal && !r.replays_identical {
                    "  (a replay differed)"
                } else {
                    ""
                }
            );
        }
        let [p, se, c, a] = self.median_ratio;
        s += &format!(
            "  median ratio on/off: plant {p:.3}, sensors {se:.3}, control {c:.3} (target <= 1.05), actuators {a:.3}\n"
        );
        let [p, se, c, a] = self.median_mb_per_min;
        s += &format!(
            "  journal size per minute (median): plant {p:.1} MB, sensors {se:.1} MB, control {c:.1} MB, actuators {a:.1} MB\n"
        );
        let [p, se, c, a] = self.median_replay_speed_x;
        s += &format!(
            "  replay speed, in this process (median, x real time): plant {p:.0}, sensors {se:.0}, control {c:.0} (target >= 100), actuators {a:.0}\n"
        );
        s
    }
}
