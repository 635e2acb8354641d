//! # valhil-bench
//!
//! Every benchmark of valhil, so that neither the real-time core nor the logger links them.
//! Figures are reported side by side in one run (ratios), never judged by a threshold in a test;
//! the measured ones are in `docs/benchmarks.md`.
//!
//! - [`mod@sim`]: `valhil bench sim`, the lockstep simulation's speed.
//! - [`ipc`]: `valhil bench ipc`, one-way sample latency across transports.
//! - [`logger`]: `valhil bench logger`, what recording costs the loops.
//! - [`jitter`]: the loop's wake jitter against a bare `clock_nanosleep` loop.
//! - [`soak`]: `valhil bench soak`, a long run watched for memory growth and losses.
//! - [`can`]: `valhil bench can`, the shm CAN bus's latency and the DroneCAN codec's cost.
//! - [`faults`]: `valhil bench faults`, what the fault injector costs a run without faults.
//! - [`journal`]: `valhil bench journal`, what journaling costs the loops, the journals' size
//!   and their replay speed.

pub mod can;
pub mod chain;
pub mod faults;
pub mod ipc;
pub mod jitter;
pub mod journal;
pub mod logger;
pub mod sim;
pub mod soak;

/// Flies one `valhil run` with `exe` in `dir` on a shm bus of this process's own, with the
/// config `config_text` (written to `dir/<name>.toml`) and `args`, and returns its summary;
/// an error, with the run's stderr, when it failed.
pub fn fly(
    exe: &std::path::Path,
    dir: &std::path::Path,
    name: &str,
    config_text: &str,
    args: &[&str],
) -> anyhow::Result<valhil_core::supervisor::RunSummary> {
    use anyhow::Context;
    let cfg = dir.join(format!("{name}.toml"));
    std::fs::write(&cfg, config_text).with_context(|| format!("writing {}", cfg.display()))?;
    let bus = format!("shm:bench{name}{}", std::process::id()).replace(['-', '_'], "");
    let out = std::process::Command::new(exe)
        .arg("run")
        .arg("--config")
        .arg(&cfg)
        .args(["--json", "--bus", &bus])
        .args(args)
        .current_dir(dir)
        .output()
        .context("spawning valhil run")?;
    anyhow::ensure!(
        out.status.success(),
        "valhil run ({name}) failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    valhil_core::supervisor::RunSummary::from_json(&String::from_utf8_lossy(&out.stdout))
        .context("reading the run's summary")
}
