//! `valhil bench faults`: what the fault injector costs a run that injects nothing. Paired
//! `valhil run`s of the same hover, one with the injector present (`run.fault_injection =
//! true`, the default: the plant's bus participants pass through [`FaultyBus`], the schedule
//! is ticked) and one without (`false`: straight to the bus), in ABBA order; per pair the
//! ratio of the plant's and the control loop's wake jitter p99, and the median of the ratios.
//!
//! [`FaultyBus`]: valhil_drivers::can::faulty::FaultyBus

use std::path::Path;

use anyhow::{Context, Result};
use serde::Serialize;
use valhil_core::stats::median_of_finite;

/// One run's figures.
#[derive(Debug, Clone, Serialize)]
pub struct FaultsRun {
    /// The injector was present.
    pub injector: bool,
    /// Plant-loop wake jitter p99 (µs): the loop the injector runs in.
    pub plant_jitter_p99_us: f64,
    /// Control-loop wake jitter p99 (µs).
    pub control_jitter_p99_us: f64,
    /// Deadline misses, all loops.
    pub misses: u64,
}

/// The injector's own cost per frame, measured in-process side by side: a frame sent and
/// received through [`FaultyBus`] with no fault active against [`FaultyBus::bypass`], on a
/// loopback bus, rounds alternated.
#[derive(Debug, Clone, Serialize)]
pub struct PassThrough {
    /// Frames per round and variant.
    pub frames_per_round: usize,
    /// Rounds per variant.
    pub rounds: usize,
    /// Median over rounds, injector present (ns per frame, send + receive).
    pub present_ns_per_frame: f64,
    /// Median over rounds, injector absent.
    pub absent_ns_per_frame: f64,
    /// present / absent.
    pub ratio: f64,
}

/// Measures [`PassThrough`].
pub fn pass_through(frames_per_round: usize, rounds: usize) -> Result<PassThrough> {
    use valhil_drivers::can::faulty::FaultyBus;
    use valhil_drivers::can::loopback::LoopbackBus;
    use valhil_drivers::can::{CanBus, CanFrame};
    let frame = CanFrame::new(0x1004_0A01, &[1, 2, 3, 4, 5, 6, 7, 0xC0])?;
    let hub_a = LoopbackBus::new("bench-faults-a", frames_per_round + 16);
    let hub_b = LoopbackBus::new("bench-faults-b", frames_per_round + 16);
    let mut present = (FaultyBus::new(hub_a.participant(), 1), hub_a.participant());
    let mut absent = (FaultyBus::bypass(hub_b.participant()), hub_b.participant());
    let round = |tx: &mut dyn CanBus, rx: &mut dyn CanBus| -> Result<f64> {
        let t0 = std::time::Instant::now();
        for _ in 0..frames_per_round {
            tx.send(&frame)?;
        }
        let mut n = 0;
        while rx.try_recv()?.is_some() {
            n += 1;
        }
        anyhow::ensure!(
            n == frames_per_round,
            "{n} of {frames_per_round} frames came through"
        );
        Ok(t0.elapsed().as_nanos() as f64 / frames_per_round as f64)
    };
    let (mut p, mut a) = (Vec::new(), Vec::new());
    for r in 0..rounds {
        // Both directions through the wrapper: send through it, then receive through it.
        let mut one = |present_first: bool| -> Result<()> {
            for present_now in [present_first, !present_first] {
                let (w, other) = if present_now {
                    (
                        &mut present.0 as &mut dyn CanBus,
                        &mut present.1 as &mut dyn CanBus,
                    )
                } else {
                    (
                        &mut absent.0 as &mut dyn CanBus,
                        &mut absent.1 as &mut dyn CanBus,
                    )
                };
                let tx = round(w, other)?;
                let rx = round(other, w)?;
                if present_now {
                    p.push(tx + rx)
                } else {
                    a.push(tx + rx)
                }
            }
            Ok(())
        };
        one(r % 2 == 0)?;
    }
    let med = |v: &[f64]| median_of_finite(v);
    let (pm, am) = (med(&p), med(&a));
    Ok(PassThrough {
        frames_per_round,
        rounds,
        present_ns_per_frame: pm,
        absent_ns_per_frame: am,
        ratio: pm / am,
    })
}

/// The bench's result.
#[derive(Debug, Clone, Serialize)]
pub struct FaultsBench {
    /// The injector's own cost per frame, side by side in-process.
    pub pass_through: PassThrough,
    /// Length of each run (s).
    pub duration_s: f64,
    /// Every run, in the order flown.
    pub runs: Vec<FaultsRun>,
    /// Per pair: plant jitter p99 with the injector / without.
    pub plant_ratios: Vec<f64>,
    /// Per pair: control jitter p99 with the injector / without.
    pub control_ratios: Vec<f64>,
    /// Median of the plant ratios (target <= 1.05).
    pub plant_median_ratio: f64,
    /// Median of the control ratios (target <= 1.05).
    pub control_median_ratio: f64,
}

/// The hover both runs fly, with or without the injector, on the timer schedule (wake jitter
/// against a timer is what the bench compares, as when its figures were first taken).
pub fn config(injector: bool) -> String {
    format!(
        "[run]\npayload_kg = 0.5\nauto_arm = true\nschedule = \"timer\"\nfault_injection = {injector}\n\
         [mission]\naltitude_m = 2.0\nwaypoints_m = [[0.0, 0.0]]\nhold_s = 600.0\n"
    )
}

fn one_run(exe: &Path, dir: &Path, injector: bool, duration_s: f64) -> Result<FaultsRun> {
    let s = crate::fly(
        exe,
        dir,
        &format!("injector-{injector}"),
        &config(injector),
        &["--no-logger", "--duration", &duration_s.to_string()],
    )?;
    let jitter = |n: &str| s.loops.get(n).map_or(f64::NAN, |l| l.jitter_p99_us);
    Ok(FaultsRun {
        injector,
        plant_jitter_p99_us: jitter("plant"),
        control_jitter_p99_us: jitter("control"),
        misses: s.loops.values().map(|l| l.misses).sum(),
    })
}

/// Flies `pairs` pairs of `duration_s` runs with `exe` (the `valhil` binary) in `dir`.
pub fn bench_faults(exe: &Path, dir: &Path, pairs: usize, duration_s: f64) -> Result<FaultsBench> {
    anyhow::ensure!(pairs >= 1, "--pairs {pairs}: at least one pair");
    anyhow::ensure!(
        duration_s.is_finite() && duration_s >= 2.0,
        "--duration-s {duration_s}: at least 2 s"
    );
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let pass_through = pass_through(10_000, 21)?;
    let (mut runs, mut plant_ratios, mut control_ratios) = (Vec::new(), Vec::new(), Vec::new());
    for p in 0..pairs {
        let order = if p % 2 == 0 {
            [false, true]
        } else {
            [true, false]
        };
        let mut pair = Vec::new();
        for injector in order {
            let r = one_run(exe, dir, injector, duration_s)?;
            eprintln!(
                "bench faults: run {} (injector {}): plant jitter p99 {:.1} us, control {:.1} us",
                runs.len() + 1,
                if injector { "present" } else { "absent" },
                r.plant_jitter_p99_us,
                r.control_jitter_p99_us
            );
            pair.push(r.clone());
            runs.push(r);
        }
        let with = pair.iter().find(|r| r.injector);
        let without = pair.iter().find(|r| !r.injector);
        if let (Some(a), Some(b)) = (with, without) {
            plant_ratios.push(a.plant_jitter_p99_us / b.plant_jitter_p99_us);
            control_ratios.push(a.control_jitter_p99_us / b.control_jitter_p99_us);
        }
    }
    Ok(FaultsBench {
        pass_through,
        duration_s,
        plant_median_ratio: median_of_finite(&plant_ratios),
        control_median_ratio: median_of_finite(&control_ratios),
        runs,
        plant_ratios,
        control_ratios,
    })
}

impl FaultsBench {
    /// A readable report.
    pub fn render(&self) -> String {
        let mut s = format!(
            "valhil bench faults: {} pairs of {:.0} s hovers, injector present vs absent (ABBA)\n",
            self.runs.len() / 2,
            self.duration_s
        );
        for (i, r) in self.runs.iter().enumerate() {
            s += &format!(
                "  run {:2} injector {:7}  plant jitter p99 {:8.1} us  control {:8.1} us  misses {}\n",
                i + 1,
                if r.injector { "present" } else { "absent" },
                r.plant_jitter_p99_us,
                r.control_jitter_p99_us,
                r.misses
            );
        }
        s += &format!(
            "  median ratio present/absent: plant {:.3}, control {:.3} (target <= 1.05)\n",
            self.plant_median_ratio, self.control_median_ratio
        );
        let p = &self.pass_through;
        s += &format!(
            "  pass-through, in-process ({} rounds of {} frames, send + receive, alternated): present {:.1} ns/frame, absent {:.1} ns/frame, ratio {:.3}\n",
            p.rounds, p.frames_per_round, p.present_ns_per_frame, p.absent_ns_per_frame, p.ratio
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_two_configs_differ_only_in_the_injector() {
        use valhil_core::config::Config;
        let a = Config::from_toml_str(&config(true), "a").unwrap();
        let mut b = Config::from_toml_str(&config(false), "b").unwrap();
        assert!(a.run.fault_injection && !b.run.fault_injection);
        b.run.fault_injection = true;
        assert_eq!(a, b);
    }
}
