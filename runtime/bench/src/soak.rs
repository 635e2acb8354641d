//! `valhil bench soak`: one long `valhil run` (the mission, then a hold at its last waypoint
//! for as long as the soak lasts), watched from outside: per node (and the logger) the
//! resident set size (`VmRSS` of `/proc/<pid>/status`) when the loops are flying and at the
//! end, its growth per hour (target < 1 MB/h), the run summary's deadline misses and lost
//! samples, and the size of the logger's recording (every file of it: it is in segments of
//! `run.logger_segment_s`) once a minute.
//!
//! A benchmark, not a test: it prints figures and asserts nothing about them. The first RSS
//! is read once every node's process is found and the control loop reports health (start-up
//! allocations are behind it); the last one at the final poll (once a second) before the run
//! ends.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use serde::Serialize;
use valhil_core::supervisor::RunSummary;

/// One process of the run.
#[derive(Debug, Clone, Serialize)]
pub struct SoakProcess {
    /// `plant`, `sensors`, `control`, `actuators` or `logger`.
    pub name: String,
    /// Its pid.
    pub pid: u32,
    /// RSS once flying (kB).
    pub rss_start_kb: u64,
    /// RSS at the last poll before the end (kB).
    pub rss_end_kb: u64,
    /// The largest RSS of every poll (once a second) between the two (kB): the logger's
    /// grows within each file of its recording and falls back when the file is finished
    /// (`run.logger_segment_s`), so its end reading alone depends on where in a file the run
    /// ended.
    pub rss_max_kb: u64,
    /// Time between the two readings (s).
    pub rss_span_s: f64,
    /// (end - start) per hour of that span (MB/h; target < 1).
    pub rss_growth_mb_per_h: f64,
    /// Deadline misses of its loop, from the run summary (`None` for the logger).
    pub deadline_misses: Option<u64>,
}

/// The size of the recording at one time.
#[derive(Debug, Clone, Serialize)]
pub struct RrdSize {
    /// Seconds since the loops started flying.
    pub t_s: f64,
    /// Size of every file of the recording (bytes).
    pub bytes: u64,
    /// How many files (segments) it is in.
    pub files: usize,
}

/// The soak's report.
#[derive(Debug, Clone, Serialize)]
pub struct SoakBench {
    /// The run's `--duration` (s).
    pub duration_s: f64,
    /// Wall time of the run, from its summary (s).
    pub run_duration_s: f64,
    /// `valhil run`'s exit status (0: ended as asked, no node failure, failsafe or crash).
    pub exit_code: Option<i32>,
    /// Every node and the logger.
    pub processes: Vec<SoakProcess>,
    /// Samples the supervisor's subscriptions lost.
    pub lost_samples: u64,
    /// Samples the logger lost (sequence gaps and samples it could not write).
    pub logger_lost_samples: Option<u64>,
    /// Samples the logger recorded.
    pub logger_samples: Option<u64>,
    /// The recording's size once a minute, and at the end.
    pub rrd_size_per_minute: Vec<RrdSize>,
    /// The recording's growth over the run (bytes per minute).
    pub rrd_bytes_per_min: f64,
    /// The run's summary, whole.
    pub summary: RunSummary,
}

/// `VmRSS` of a process (kB), or `None` when it is gone.
pub fn vm_rss_kb(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
}

/// The children of `parent` that are nodes or the logger, by name.
fn run_children(parent: u32) -> BTreeMap<String, u32> {
    let mut out = BTreeMap::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return out;
    };
    for e in dir.filter_map(Result::ok) {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        // pid (comm) state ppid ...: comm may hold spaces, so split after the last ')'.
        let ppid = stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().nth(1))
            .and_then(|p| p.parse::<u32>().ok());
        if ppid != Some(parent) {
            continue;
        }
        let Ok(cmdline) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmdline
            .split(|&b| b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        let exe = args.first().map(|a| {
            Path::new(a)
                .file_name()
                .map(|f| f.to_string_lossy().into_owned())
        });
        if exe.flatten().as_deref() == Some("valhil-logger") {
            out.insert("logger".to_string(), pid);
        } else if args.get(1).map(String::as_str) == Some("node")
            && let Some(name) = args.get(2)
        {
            out.insert(name.clone(), pid);
        }
    }
    out
}

/// The soak's config (TOML): `deploy/sim.toml` on its own prefix and bus, the mission, then a
/// hold of `duration_s` (the take-off and the path come first, so it outlasts the run),
/// within `mission.hold_s`'s range: past it (over an hour) the mission ends before the run.
fn soak_config(tag: &str, duration_s: f64) -> Result<String> {
    let mut cfg = valhil_core::config::Config::from_toml_str(
        valhil_core::supervisor::SIM_TOML,
        "deploy/sim.toml",
    )?;
    cfg.run.prefix = tag.to_string();
    cfg.run.bus = format!("shm:{tag}");
    let max = valhil_core::config::bounds::range_of("mission.hold_s").map_or(duration_s, |r| r.hi);
    cfg.mission.hold_s = duration_s.min(max);
    Ok(toml::to_string(&cfg)?)
}

/// Flies the soak with `exe` (the `valhil` binary) in `dir`: a run of `duration_s`.
pub fn bench_soak(exe: &Path, dir: &Path, duration_s: f64) -> Result<SoakBench> {
    use valhil_core::ipc::samples::{LoopHealth, NodeId};
    use valhil_core::ipc::services::{ServiceSet, Stream};
    anyhow::ensure!(
        duration_s.is_finite() && duration_s >= 5.0,
        "--duration-s {duration_s}: at least 5 s"
    );
    // The logger's growth and the recording's size are half of what a soak measures: a
    // `valhil run` that cannot find it flies unrecorded, with a warning an hour-long soak
    // would only show at its end.
    let logger = exe.with_file_name("valhil-logger");
    anyhow::ensure!(
        logger.exists(),
        "{} not found next to {}: the soak would fly unrecorded (build it with `cargo build --release -p valhil-logger`)",
        logger.display(),
        exe.display()
    );
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let tag = format!("benchsoak{}", std::process::id());
    let config = dir.join("soak.toml");
    std::fs::write(&config, soak_config(&tag, duration_s)?)
        .with_context(|| format!("writing {}", config.display()))?;
    let rrd: PathBuf = dir.join("soak.rrd");
    let services = ServiceSet::builder()
        .prefix(&tag)
        .node_name("bench-soak")
        .build()
        .context("opening the run's services")?;
    let mut health = services.subscriber::<LoopHealth>(Stream::Health(NodeId::Control))?;
    let run_log = dir.join("run.log");
    let mut run = Command::new(exe)
        .arg("run")
        .arg("--config")
        .arg(&config)
        .arg("--rrd")
        .arg(&rrd)
        .args(["--json", "--duration", &duration_s.to_string()])
        .current_dir(dir)
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&run_log).context("creating run.log")?)
        .spawn()
        .context("spawning valhil run")?;
    let run_pid = run.id();
    let mut stdout = run.stdout.take().context("the run's stdout")?;
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut stdout, &mut s);
        s
    });
    let failed = |what: &str| {
        let log = std::fs::read_to_string(&run_log).unwrap_or_default();
        anyhow::anyhow!("valhil run {what}; its stderr:\n{log}")
    };

    // Flying: every node found and the control loop reporting.
    let t_wait = Instant::now();
    let mut flying = false;
    let mut procs = BTreeMap::new();
    while !(flying && procs.len() >= 4) {
        if run.try_wait()?.is_some() {
            return Err(failed("ended before it was flying"));
        }
        if t_wait.elapsed() > Duration::from_secs(60) {
            let _ = run.kill();
            let _ = run.wait();
            return Err(failed("was not flying within 60 s"));
        }
        procs = run_children(run_pid);
        procs.remove("logger");
        health.drain(|_| flying = true)?;
        std::thread::sleep(Duration::from_millis(50));
    }
    procs.extend(
        run_children(run_pid)
            .remove("logger")
            .map(|p| ("logger".into(), p)),
    );
    let t0 = Instant::now();
    // name -> (pid, start kB, last kB, time of the last reading, largest kB)
    let mut rss: BTreeMap<String, (u32, u64, u64, f64, u64)> = procs
        .iter()
        .filter_map(|(n, &pid)| vm_rss_kb(pid).map(|kb| (n.clone(), (pid, kb, kb, 0.0, kb))))
        .collect();
    let mut sizes = Vec::new();
    let size = |t_s: f64| {
        let files = valhil_core::supervisor::summary::rrd_segment_paths(&rrd);
        RrdSize {
            t_s,
            bytes: files
                .iter()
                .map(|f| std::fs::metadata(f).map_or(0, |m| m.len()))
                .sum(),
            files: files.len(),
        }
    };
    sizes.push(size(0.0));
    let mut next_minute = 60.0;
    let status = loop {
        if let Some(st) = run.try_wait()? {
            break st;
        }
        let t = t0.elapsed().as_secs_f64();
        for (pid, _, last, at, max) in rss.values_mut() {
            if let Some(kb) = vm_rss_kb(*pid) {
                *last = kb;
                *at = t;
                *max = (*max).max(kb);
            }
        }
        if t >= next_minute {
            sizes.push(size(t));
            next_minute += 60.0;
        }
        let _ = health.drain(|_| {});
        std::thread::sleep(Duration::from_secs(1));
    };
    let t_end = t0.elapsed().as_secs_f64();
    sizes.push(size(t_end));
    let out = reader.join().unwrap_or_default();
    let summary = RunSummary::from_json(&out)
        .map_err(|e| failed(&format!("printed no summary ({e}, exit {status})")))?;
    let processes = rss
        .into_iter()
        .map(|(name, (pid, start, end, span, max))| SoakProcess {
            deadline_misses: summary.loops.get(&name).map(|l| l.misses),
            rss_growth_mb_per_h: if span > 0.0 {
                (end as f64 - start as f64) / 1024.0 / (span / 3600.0)
            } else {
                0.0
            },
            name,
            pid,
            rss_start_kb: start,
            rss_end_kb: end,
            rss_max_kb: max,
            rss_span_s: span,
        })
        .collect();
    let (first, last) = (&sizes[0], &sizes[sizes.len() - 1]);
    let rrd_bytes_per_min = if last.t_s > first.t_s {
        (last.bytes as f64 - first.bytes as f64) / ((last.t_s - first.t_s) / 60.0)
    } else {
        0.0
    };
    Ok(SoakBench {
        duration_s,
        run_duration_s: summary.duration_s,
        exit_code: status.code(),
        processes,
        lost_samples: summary.lost_samples,
        logger_lost_samples: summary.logger_lost_samples,
        logger_samples: summary.logger_samples,
        rrd_size_per_minute: sizes,
        rrd_bytes_per_min,
        summary,
    })
}

impl SoakBench {
    /// A readable report.
    pub fn render(&self) -> String {
        let mut s = format!(
            "valhil bench soak: one run of {:.0} s (the mission, then a hold), exit status {}\n{:<10} {:>8} {:>12} {:>12} {:>12} {:>14} {:>8}\n",
            self.duration_s,
            self.exit_code
                .map_or_else(|| "none (killed)".to_string(), |c| c.to_string()),
            "process",
            "pid",
            "RSS start kB",
            "RSS end kB",
            "RSS max kB",
            "growth MB/h",
            "misses"
        );
        for p in &self.processes {
            let _ = writeln!(
                s,
                "{:<10} {:>8} {:>12} {:>12} {:>12} {:>14.3} {:>8}",
                p.name,
                p.pid,
                p.rss_start_kb,
                p.rss_end_kb,
                p.rss_max_kb,
                p.rss_growth_mb_per_h,
                p.deadline_misses
                    .map_or_else(|| "-".to_string(), |m| m.to_string())
            );
        }
        let _ = writeln!(
            s,
            "lost samples: supervisor {}, logger {} (of {} recorded)",
            self.lost_samples,
            self.logger_lost_samples
                .map_or_else(|| "?".to_string(), |n| n.to_string()),
            self.logger_samples
                .map_or_else(|| "?".to_string(), |n| n.to_string())
        );
        let _ = writeln!(
            s,
            "recording: {:.0} bytes/min; size per minute: {}",
            self.rrd_bytes_per_min,
            self.rrd_size_per_minute
                .iter()
                .map(|r| format!("{:.0} s {} B in {} files", r.t_s, r.bytes, r.files))
                .collect::<Vec<_>>()
                .join(", ")
        );
        s += "target: RSS growth < 1 MB/h per process (a short soak's figure is noise: measure an hour)\n";
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The default hour's config loads (its hold was 3660 s once, outside `mission.hold_s`'s
    /// range, and `valhil run` refused it), and the hold covers the run up to the range.
    #[test]
    fn the_soak_config_loads_for_an_hour_and_longer() {
        for (d, hold) in [(5.0, 5.0), (3600.0, 3600.0), (7200.0, 3600.0)] {
            let text = soak_config("soaktest", d).unwrap();
            let cfg = valhil_core::config::Config::from_toml_str(&text, "soak.toml").unwrap();
            assert_eq!(cfg.mission.hold_s, hold);
            assert_eq!(cfg.run.bus, "shm:soaktest");
        }
    }

    /// Without `valhil-logger` next to the `valhil` it runs, the soak refuses to start (once,
    /// an hour flew unrecorded because of it).
    #[test]
    fn the_soak_refuses_to_fly_without_the_logger() {
        let dir = std::env::temp_dir().join(format!("valhil-soak-nolog-{}", std::process::id()));
        let err = bench_soak(&dir.join("valhil"), &dir, 5.0).unwrap_err();
        assert!(
            format!("{err:#}").contains("valhil-logger not found next to"),
            "{err:#}"
        );
        assert!(!dir.exists(), "nothing written: {}", dir.display());
    }

    #[test]
    fn rss_of_this_process_is_read_and_children_found() {
        let me = std::process::id();
        assert!(vm_rss_kb(me).is_some_and(|kb| kb > 0));
        assert!(vm_rss_kb(u32::MAX).is_none());
        assert!(run_children(me).is_empty());
    }
}
