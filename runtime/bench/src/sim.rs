//! `valhil bench sim`: closed-loop steps per second on one thread, and the wall time of the
//! default payload sweep. It reports figures only; no test asserts a time.

use std::time::Instant;

use serde::Serialize;
use valhil_plant::params::Airframe;

use valhil_core::config::Config;
use valhil_lab::experiment::{SweepRange, payload_sweep};
use valhil_lab::sim::{ClosedLoop, SimError};

/// What `valhil bench sim` measured.
#[derive(Debug, Clone, Serialize)]
pub struct SimBench {
    /// Closed-loop steps (plant + controllers, one thread) per second, per airframe.
    pub steps_per_s: Vec<(Airframe, f64)>,
    /// Steps timed per airframe.
    pub steps: u64,
    /// Wall time of the default payload sweep (s).
    pub sweep_wall_s: f64,
    /// Worker threads the sweep used.
    pub sweep_threads: usize,
    /// Flights in the sweep.
    pub sweep_flights: usize,
}

/// Times `steps` closed-loop steps of each airframe, then the default sweep.
pub fn bench_sim(cfg: &Config, steps: u64, threads: usize) -> Result<SimBench, SimError> {
    let mut steps_per_s = Vec::new();
    for airframe in Airframe::ALL {
        let mut sim = ClosedLoop::new(cfg, airframe)?;
        // Warm up (and leave the ground) before timing.
        for _ in 0..10_000 {
            sim.step();
        }
        let t0 = Instant::now();
        for _ in 0..steps {
            sim.step();
        }
        let dt = t0.elapsed().as_secs_f64();
        std::hint::black_box(sim.plant().state());
        steps_per_s.push((airframe, steps as f64 / dt));
    }
    let t0 = Instant::now();
    let sweep = payload_sweep(cfg, SweepRange::default(), threads, &|_, _| {})?;
    let sweep_wall_s = t0.elapsed().as_secs_f64();
    Ok(SimBench {
        steps_per_s,
        steps,
        sweep_wall_s,
        sweep_threads: threads,
        sweep_flights: sweep.rows.len(),
    })
}
