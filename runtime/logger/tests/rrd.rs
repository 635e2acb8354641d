//! The logger end to end: as its own process against samples published here, and inside a
//! short `valhil run`; the `.rrd` it writes is checked with rerun-sdk's own tools
//! (`rerun rrd verify`, `rerun rrd stats`, and a dataframe query in Python).
//!
//! Needs the rerun-sdk 0.36.3 CLI: `$VALHIL_RERUN`, or `rerun` next to `$VALHIL_PYTHON`
//! (tests/run.sh installs tests/requirements.txt into that venv).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::mpsc::Receiver;
use std::time::Duration;

use serde_json::Value;
use valhil_core::ipc::samples::{
    Event, EventCode, EventLevel, FaultCommand, NodeId, ParamChange, PlantTruth, Sample,
    StateEstimate,
};
use valhil_core::ipc::services::{ServiceSet, Stream};
use valhil_tests::run::{lines_of, scratch, serial, valhil};

const INSTALL: &str = "python3 -m venv /tmp/rr && /tmp/rr/bin/pip install rerun-sdk==0.36.3, then set VALHIL_RERUN=/tmp/rr/bin/rerun (tests/run.sh does this for its venv)";

/// The rerun CLI of rerun-sdk 0.36.3.
fn rerun_cli() -> PathBuf {
    let candidate = std::env::var_os("VALHIL_RERUN")
        .map(PathBuf::from)
        .or_else(|| {
            std::env::var_os("VALHIL_PYTHON")
                .map(|p| PathBuf::from(p).with_file_name("rerun"))
                .filter(|p| p.exists())
        });
    let Some(cli) = candidate else {
        panic!("no rerun CLI: neither VALHIL_RERUN nor a `rerun` next to VALHIL_PYTHON; {INSTALL}");
    };
    let out = Command::new(&cli)
        .arg("--version")
        .output()
        .unwrap_or_else(|e| panic!("running {} --version: {e}; {INSTALL}", cli.display()));
    let version = String::from_utf8_lossy(&out.stdout);
    assert!(
        version.contains(" 0.36.3 "),
        "{} is not rerun 0.36.3 ({version}); {INSTALL}",
        cli.display()
    );
    cli
}

/// The Python of the rerun CLI's venv (for the dataframe check).
fn rerun_python(cli: &Path) -> PathBuf {
    let p = cli.with_file_name("python");
    assert!(p.exists(), "no python next to {}; {INSTALL}", cli.display());
    p
}

fn logger_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_valhil-logger"))
}

/// Runs `valhil args` in `dir`, which must succeed and print one JSON document on stdout.
fn valhil_json(args: &[&str], dir: &Path) -> Value {
    let out = valhil(args, dir);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "valhil {args:?} failed: {stderr}");
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("one JSON document on stdout ({e}); stderr: {stderr}"))
}

fn rerun(cli: &Path, args: &[&str], rrd: &Path) -> Output {
    let out = Command::new(cli)
        .args(args)
        .arg(rrd)
        .env("RERUN_ANALYTICS", "0")
        .output()
        .unwrap_or_else(|e| panic!("running {} {args:?}: {e}", cli.display()));
    assert!(
        out.status.success(),
        "rerun {args:?} {} failed: {}{}",
        rrd.display(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Rows per entity in the file, and the rows a dataframe query on the `time` timeline
/// returns for `entities` (with their value range).
fn dataframe(cli: &Path, rrd: &Path, entities: &[&str]) -> Value {
    dataframe_on(cli, rrd, "time", entities)
}

fn dataframe_on(cli: &Path, rrd: &Path, index: &str, entities: &[&str]) -> Value {
    check_rrd(cli, rrd, &["--index", index], entities)
}

/// The `TextLog` texts of `entity`, in time order (check_rrd.py's `--texts`).
fn texts_of(cli: &Path, rrd: &Path, entity: &str) -> Vec<String> {
    let doc = check_rrd(cli, rrd, &["--texts", entity], &[]);
    doc["texts"][entity]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|t| t.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default()
}

/// Runs `check_rrd.py OPTIONS RRD ENTITIES` and returns its JSON document.
fn check_rrd(cli: &Path, rrd: &Path, options: &[&str], entities: &[&str]) -> Value {
    // The directory cargo runs the test for (a binary reused from a shared target dir that
    // another clone built must read this clone's script), else the one it was built in.
    let script = std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
        .join("tests/check_rrd.py");
    let out = Command::new(rerun_python(cli))
        .arg(script)
        .args(options)
        .arg(rrd)
        .args(entities)
        .output()
        .expect("running check_rrd.py");
    assert!(
        out.status.success(),
        "check_rrd.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("check_rrd.py prints JSON")
}

/// The run's services as the test publishes them.
fn test_services(prefix: &str) -> ServiceSet {
    ServiceSet::builder()
        .prefix(prefix)
        .node_name("logger-test")
        .build()
        .expect("services")
}

/// A logger process with its stdout lines.
struct LoggerProc {
    child: Child,
    lines: Receiver<String>,
}

impl Drop for LoggerProc {
    /// A test that fails leaves no logger behind (after `stop` the child is reaped already).
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn spawn_logger(prefix: &str, rrd: &Path, extra: &[&str]) -> LoggerProc {
    let mut child = Command::new(logger_bin())
        .args(["--prefix", prefix, "--ready", "--json", "--rrd"])
        .arg(rrd)
        .args(extra)
        .stdout(Stdio::piped())
        .spawn()
        .expect("spawn valhil-logger");
    let rx = lines_of(child.stdout.take().expect("stdout"), false);
    let first = rx.recv_timeout(Duration::from_secs(60));
    assert_eq!(first.as_deref(), Ok("ready"), "the logger reports ready");
    LoggerProc { child, lines: rx }
}

fn signal(child: &Child, sig: i32) {
    let pid = i32::try_from(child.id()).expect("pid");
    // SAFETY: kill(2) on our own child.
    assert_eq!(unsafe { libc::kill(pid, sig) }, 0, "kill {pid} {sig}");
}

/// SIGTERM and the logger's JSON report.
fn stop(mut l: LoggerProc) -> Value {
    signal(&l.child, libc::SIGTERM);
    let status = l.child.wait().expect("wait for the logger");
    assert!(
        status.success(),
        "the logger exits cleanly on SIGTERM: {status}"
    );
    let line = l
        .lines
        .recv_timeout(Duration::from_secs(10))
        .expect("a report line");
    serde_json::from_str(&line).unwrap_or_else(|e| panic!("report {line:?}: {e}"))
}

fn stream_count(report: &Value, stream: &str) -> (u64, u64) {
    let s = report["streams"]
        .as_array()
        .and_then(|v| v.iter().find(|s| s["stream"] == stream))
        .unwrap_or_else(|| panic!("{stream} in {report}"));
    (
        s["received"].as_u64().unwrap_or(u64::MAX),
        s["lost"].as_u64().unwrap_or(u64::MAX),
    )
}

/// Every published sample is logged, gaps are counted as lost, SIGTERM drains what is
/// queued before exit, and the file reads back with the exact row counts; a live parameter
/// change is a step from the config's start value under `params/<key>`.
#[test]
fn logs_every_sample_counts_gaps_and_drains_on_sigterm() {
    let _one = serial();
    let cli = rerun_cli();
    let dir = scratch("logger-exact");
    let prefix = format!("logexact{}", std::process::id());
    let rrd = dir.join("exact.rrd");
    let logger = spawn_logger(&prefix, &rrd, &[]);

    let services = test_services(&prefix);
    let mut state = services
        .publisher::<StateEstimate>(Stream::State)
        .expect("state publisher");
    let mut truth = services
        .publisher::<PlantTruth>(Stream::Truth)
        .expect("truth publisher");
    let mut events = services
        .publisher::<Event>(Stream::Events)
        .expect("events publisher");
    events
        .publish_stamped(Event::new(
            EventLevel::Warn,
            EventCode::Fault,
            NodeId::Control,
            "test warning",
        ))
        .expect("event");
    // A live parameter change, as the supervisor forwards an accepted `valhil param set` (the
    // publisher kept, as the supervisor keeps it: a sample of a dropped publisher is gone).
    let mut params = services
        .publisher::<ParamChange>(Stream::Params)
        .expect("params publisher");
    params
        .publish_stamped(ParamChange::new("control.val.roll.kp", 9.0).expect("a key"))
        .expect("param");
    // A live fault and a clear, as the supervisor forwards `valhil inject` to the plant.
    let mut faults = services
        .publisher::<FaultCommand>(Stream::Faults)
        .expect("faults publisher");
    faults
        .publish_stamped(FaultCommand::start(
            "kind = \"esc_silent\"\ntarget = \"esc2\"\nat_s = 1.5",
        ))
        .expect("fault");
    faults
        .publish_stamped(FaultCommand::clear())
        .expect("fault clear");
    // 400 samples fit in the logger's 512-sample buffers: none may be lost, however late it
    // drains.
    for i in 0..400 {
        state
            .publish_stamped(StateEstimate {
                position_m: [f64::from(i), 0.0, 1.0],
                ..Default::default()
            })
            .expect("state");
        truth
            .publish_stamped(PlantTruth {
                position_m: [f64::from(i) * 0.01, 0.0, 1.0],
                arm_m: [0.2; 4],
                ..Default::default()
            })
            .expect("truth");
    }
    // Then a gap of 100 sequence numbers: counted as lost.
    let mut late = StateEstimate::default();
    late.stamp(500, valhil_core::ipc::samples::now_ns());
    state.publish(&late).expect("state after the gap");

    let report = stop(logger);
    assert_eq!(stream_count(&report, "state"), (401, 100), "{report}");
    assert_eq!(stream_count(&report, "truth"), (400, 0), "{report}");
    assert_eq!(stream_count(&report, "events"), (1, 0), "{report}");
    assert_eq!(stream_count(&report, "params"), (1, 0), "{report}");
    assert_eq!(stream_count(&report, "faults"), (2, 0), "{report}");
    assert_eq!(report["lost"], 100, "{report}");

    rerun(&cli, &["rrd", "verify"], &rrd);
    let doc = dataframe(
        &cli,
        &rrd,
        &[
            "vehicle/state/position_m/x",
            "vehicle/truth/position_m/x",
            "vehicle/truth/arm_m/4",
            "params/control/val/roll/kp",
            "params/run/watchdog_timeout_s",
        ],
    );
    assert_eq!(doc["queried"]["vehicle/state/position_m/x"], 401, "{doc}");
    // The start value of the built-in config (deploy/sim.toml: 6), then the change to 9; a
    // key that did not change has its start value only.
    let roll = "params/control/val/roll/kp";
    assert_eq!(doc["queried"][roll], 2, "{doc}");
    assert_eq!(
        (
            doc["range"][roll][0].as_f64(),
            doc["range"][roll][1].as_f64()
        ),
        (Some(6.0), Some(9.0)),
        "{doc}"
    );
    assert_eq!(doc["queried"]["params/run/watchdog_timeout_s"], 1, "{doc}");
    assert_eq!(doc["queried"]["vehicle/truth/position_m/x"], 400, "{doc}");
    // A constant: only the ends of each batch's run of equal values are stored.
    let constant = doc["queried"]["vehicle/truth/arm_m/4"]
        .as_u64()
        .unwrap_or(0);
    assert!((2..400).contains(&constant), "{doc}");
    assert_eq!(doc["rows"]["world/vehicle"], 400, "{doc}");
    // The event, and the fault and its clear.
    assert_eq!(doc["rows"]["events"], 3, "{doc}");
    let texts = texts_of(&cli, &rrd, "events");
    assert!(
        texts
            .iter()
            .any(|t| t == "[faults] start kind = \"esc_silent\"; target = \"esc2\"; at_s = 1.5")
            && texts.iter().any(|t| t == "[faults] clear"),
        "the live faults' texts in the recording: {texts:?}"
    );
    assert!(
        doc["rows"]["world/vehicle/arms"].as_u64() >= Some(1),
        "{doc}"
    );
    assert!(
        doc["static"]
            .as_array()
            .is_some_and(|s| s.iter().any(|e| e == "world")),
        "{doc}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Waits for a `flushed N` line with N at least `n` (the logger's `--progress`).
fn wait_flushed(l: &LoggerProc, n: u64) {
    loop {
        let line = l
            .lines
            .recv_timeout(Duration::from_secs(60))
            .expect("the logger reports its flushes (--progress)");
        let got: u64 = line
            .strip_prefix("flushed ")
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("a progress line, not {line:?}"));
        if got >= n {
            return;
        }
    }
}

/// `run.logger_segment_s`: a recording longer than the period is written in segments
/// (`seg.rrd`, `seg.2.rrd`, …), each one a complete file that rerun verifies, with the
/// blueprint, the static scene and the live parameters' current values of its own, and
/// together every sample once. With 0 the same recording is one file. Both loggers run side
/// by side on the same samples.
#[test]
fn a_long_recording_is_written_in_segments_each_complete() {
    let _one = serial();
    let cli = rerun_cli();
    let dir = scratch("logger-segments");
    let mut loggers = Vec::new();
    let mut publishers = Vec::new();
    for (tag, period) in [("seg", "1.0"), ("one", "0")] {
        let cfg = dir.join(format!("{tag}.toml"));
        std::fs::write(&cfg, format!("[run]\nlogger_segment_s = {period}\n")).expect("config");
        let prefix = format!("log{tag}{}", std::process::id());
        let rrd = dir.join(format!("{tag}.rrd"));
        // A stale later segment of an earlier recording of the same name: removed at the start.
        std::fs::write(dir.join(format!("{tag}.9.rrd")), b"stale").expect("stale file");
        let cfg_arg = cfg.to_str().expect("a UTF-8 path");
        loggers.push((
            tag,
            rrd.clone(),
            spawn_logger(&prefix, &rrd, &["--config", cfg_arg, "--progress"]),
        ));
        let services = test_services(&prefix);
        let state = services
            .publisher::<StateEstimate>(Stream::State)
            .expect("state publisher");
        let params = services
            .publisher::<ParamChange>(Stream::Params)
            .expect("params publisher");
        publishers.push((services, state, params));
    }
    // Five rounds, each waiting for both loggers' next flush (at least a second apart): the
    // recording spans over four seconds.
    const ROUNDS: u64 = 5;
    const PER_ROUND: u64 = 100;
    let mut x = 0.0;
    for round in 0..ROUNDS {
        for (_, state, params) in &mut publishers {
            for i in 0..PER_ROUND {
                state
                    .publish_stamped(StateEstimate {
                        position_m: [x + i as f64, 0.0, 1.0],
                        ..Default::default()
                    })
                    .expect("state");
            }
            if round == 1 {
                params
                    .publish_stamped(ParamChange::new("control.val.roll.kp", 9.0).expect("a key"))
                    .expect("param");
            }
        }
        x += PER_ROUND as f64;
        for (_, _, l) in &loggers {
            // The samples of this round, and the param change.
            wait_flushed(l, (round + 1) * PER_ROUND + u64::from(round >= 1));
        }
    }
    let mut files = Vec::new();
    for (tag, rrd, l) in loggers {
        let report = stop(l);
        let segments: Vec<PathBuf> = report["segments"]
            .as_array()
            .unwrap_or_else(|| panic!("segments in {report}"))
            .iter()
            .map(|p| PathBuf::from(p.as_str().unwrap_or_default()))
            .collect();
        assert_eq!(segments.first(), Some(&rrd), "{report}");
        assert!(
            !dir.join(format!("{tag}.9.rrd")).exists(),
            "stale segment kept"
        );
        files.push((tag, segments));
    }
    let (_, seg) = &files[0];
    let (_, one) = &files[1];
    assert!(seg.len() >= 3, "a segment a second over 4 s: {seg:?}");
    assert_eq!(one.len(), 1, "logger_segment_s = 0: {one:?}");
    for (tag, segments) in &files {
        let mut rows = 0;
        for (i, f) in segments.iter().enumerate() {
            assert_eq!(
                f,
                &valhil_core::supervisor::summary::rrd_segment_path(
                    &dir.join(format!("{tag}.rrd")),
                    i as u32 + 1
                )
            );
            // Complete: its footer written.
            rerun(&cli, &["rrd", "verify"], f);
            let stats = rerun(&cli, &["rrd", "stats"], f);
            let stats = String::from_utf8_lossy(&stats.stdout).to_string();
            assert!(
                stats.contains("/container/"),
                "the blueprint in {}: {stats}",
                f.display()
            );
            let doc = dataframe(
                &cli,
                f,
                &["vehicle/state/position_m/x", "params/control/val/roll/kp"],
            );
            assert!(
                doc["static"]
                    .as_array()
                    .is_some_and(|s| s.iter().any(|e| e == "world")),
                "the static scene in {}: {doc}",
                f.display()
            );
            rows += doc["queried"]["vehicle/state/position_m/x"]
                .as_u64()
                .unwrap_or(0);
            // The parameter's value is in every file, the change in every file after it.
            assert!(
                doc["queried"]["params/control/val/roll/kp"].as_u64() >= Some(1),
                "{}: {doc}",
                f.display()
            );
            if i >= 2 {
                assert_eq!(
                    doc["range"]["params/control/val/roll/kp"][2].as_f64(),
                    Some(9.0),
                    "{}: {doc}",
                    f.display()
                );
            }
        }
        assert_eq!(rows, ROUNDS * PER_ROUND, "{tag}: every sample once");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// The file is written as the run goes: a logger killed with SIGKILL leaves a file that
/// rerun reads, with what was flushed before the kill, and that `rerun rrd optimize` completes.
#[test]
fn killed_logger_leaves_a_readable_rrd() {
    let _one = serial();
    let cli = rerun_cli();
    let dir = scratch("logger-kill");
    let prefix = format!("logkill{}", std::process::id());
    let rrd = dir.join("killed.rrd");
    let logger = spawn_logger(&prefix, &rrd, &["--progress"]);
    let services = test_services(&prefix);
    let mut state = services
        .publisher::<StateEstimate>(Stream::State)
        .expect("state publisher");
    const SENT: u64 = 200;
    for _ in 0..SENT {
        state
            .publish_stamped(StateEstimate::default())
            .expect("state");
    }
    // The logger says when a flush has put the samples in the file: `flushed N` once N of
    // them were sent to the recording before a flush that completed.
    loop {
        let line = logger
            .lines
            .recv_timeout(Duration::from_secs(60))
            .expect("the logger reports its flushes (--progress)");
        let n: u64 = line
            .strip_prefix("flushed ")
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("a progress line, not {line:?}"));
        if n >= SENT {
            break;
        }
    }
    let mut logger = logger;
    signal(&logger.child, libc::SIGKILL);
    let _ = logger.child.wait();

    // Without the footer (written at a clean exit) `rerun rrd verify` refuses the file, but
    // rerun reads it, and `rerun rrd optimize` turns it into a complete one.
    rerun(&cli, &["rrd", "stats"], &rrd);
    let doc = dataframe(&cli, &rrd, &["vehicle/state/position_m/x"]);
    assert!(
        doc["queried"]["vehicle/state/position_m/x"].as_u64() > Some(0),
        "{doc}"
    );
    let fixed = dir.join("fixed.rrd");
    let out = rerun(&cli, &["rrd", "optimize"], &rrd);
    std::fs::write(&fixed, &out.stdout).expect("writing the optimized file");
    rerun(&cli, &["rrd", "verify"], &fixed);
    std::fs::remove_dir_all(&dir).ok();
}

/// `valhil run` starts the logger, stops it last, and names the recording in its summary;
/// the recording holds every stream.
#[test]
fn valhil_run_records_every_stream() {
    let _one = serial();
    let cli = rerun_cli();
    let dir = scratch("logger-run");
    let rrd = dir.join("run.rrd");
    let bus = format!("shm:logrun{}", std::process::id());
    let rrd_arg = rrd.to_str().expect("a UTF-8 scratch path");
    let summary = valhil_json(
        &[
            "run",
            "--bus",
            &bus,
            "--duration",
            "8",
            "--payload-kg",
            "0",
            "--json",
            "--rrd",
            rrd_arg,
        ],
        &dir,
    );
    assert_eq!(
        summary["rrd"].as_str().map(PathBuf::from),
        Some(rrd.clone()),
        "{summary}"
    );
    // Shorter than `run.logger_segment_s` (300 s): one file.
    assert_eq!(
        summary["rrd_segments"],
        serde_json::json!([rrd_arg]),
        "{summary}"
    );
    // Every plant tick publishes a truth sample, and the logger was ready before the plant
    // started, so it holds at least that many samples however fast this machine ran the
    // loops (the summary's tick count comes from the plant's last health sample, which never
    // runs ahead of what it published). A bound on the count itself would measure the
    // machine: on a loaded 2-core runner the loops ran at 170 Hz, not 200.
    let plant_ticks = summary["loops"]["plant"]["ticks"].as_u64().unwrap_or(0);
    assert!(plant_ticks > 0, "{summary}");
    assert!(
        summary["logger_samples"].as_u64() >= Some(plant_ticks),
        "{summary}"
    );
    assert_eq!(summary["logger_lost_samples"], 0, "{summary}");

    rerun(&cli, &["rrd", "verify"], &rrd);
    let stats = rerun(&cli, &["rrd", "stats"], &rrd);
    let stats = String::from_utf8_lossy(&stats.stdout).to_string()
        + &String::from_utf8_lossy(&stats.stderr);
    println!("rerun rrd stats:\n{stats}");
    assert!(stats.to_lowercase().contains("chunk"), "{stats}");

    let entities = [
        "vehicle/state/position_m/x",
        "vehicle/setpoint/position_m/x",
        "vehicle/command/rotor_speed_rad_s/m1",
        "vehicle/command/arm_m/1",
        "vehicle/feedback/esc/1/rpm",
        "vehicle/feedback/sensor_to_esc_us",
        "vehicle/truth/position_m/z",
        "health/control/jitter_p99_us",
        "health/plant/rate_hz",
    ];
    let doc = dataframe(&cli, &rrd, &entities);
    println!("rows: {doc}");
    for e in entities {
        assert!(doc["queried"][e].as_u64() > Some(0), "{e}: {doc}");
    }
    // One vehicle pose per truth sample: one per plant tick.
    assert!(
        doc["rows"]["world/vehicle"].as_u64() >= Some(plant_ticks),
        "{doc}"
    );
    // The values are the flight's: it climbed from the ground, and the rotors spun up.
    let range = |e: &str, i: usize| doc["range"][e][i].as_f64().unwrap_or(f64::NAN);
    assert!(range("vehicle/truth/position_m/z", 0) < 0.1, "{doc}");
    assert!(range("vehicle/truth/position_m/z", 1) > 1.0, "{doc}");
    assert!(
        range("vehicle/command/rotor_speed_rad_s/m1", 1) > 100.0,
        "{doc}"
    );
    assert!(
        (0.19..=0.31).contains(&range("vehicle/command/arm_m/1", 2)),
        "{doc}"
    );
    for e in [
        "events",
        "world/vehicle",
        "world/vehicle/arms",
        "world/vehicle/rotors",
        "world/trajectory",
    ] {
        assert!(doc["rows"][e].as_u64() > Some(0), "{e}: {doc}");
    }
    for e in ["world", "world/path", "world/path/waypoints"] {
        assert!(
            doc["static"]
                .as_array()
                .is_some_and(|s| s.iter().any(|x| x == e)),
            "static {e}: {doc}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `valhil experiment payload-tracking --rrd` (run by valhil-logger): both airframes' flights
/// under their own entity paths on the `sim_time` timeline, VAL climbing to the flight
/// altitude and following the path, with the experiment's tables still on stdout.
#[test]
fn experiment_recording_holds_both_airframes() {
    let _one = serial();
    let cli = rerun_cli();
    let dir = scratch("logger-experiment");
    let rrd = dir.join("tracking.rrd");
    let rrd_arg = rrd.to_str().expect("a UTF-8 scratch path");
    let doc = valhil_json(
        &[
            "experiment",
            "payload-tracking",
            "--mass-kg",
            "3.37",
            "--json",
            "--rrd-rate-hz",
            "20",
            "--rrd",
            rrd_arg,
        ],
        &dir,
    );
    let runs = doc["payload_tracking"]["runs"]
        .as_array()
        .unwrap_or_else(|| panic!("{doc}"));
    assert_eq!(runs.len(), 2, "{doc}");

    rerun(&cli, &["rrd", "verify"], &rrd);
    let val = "experiment/payload_tracking/val/3.37kg";
    let std = "experiment/payload_tracking/standard/3.37kg";
    let entities: Vec<String> = [val, std]
        .iter()
        .flat_map(|r| {
            ["position_m/z", "position_m/x", "attitude_rad/pitch"]
                .iter()
                .map(move |l| format!("{r}/{l}"))
        })
        .collect();
    let names: Vec<&str> = entities.iter().map(String::as_str).collect();
    let rr = dataframe_on(&cli, &rrd, "sim_time", &names);
    println!("{rr}");
    for (root, run) in [(val, &runs[0]), (std, &runs[1])] {
        // 20 samples per simulated second of the flight (the interior of runs of equal
        // values aside: x stays 0 in the climb, but the altitude moves from start to end).
        let duration_s = run["duration_s"].as_f64().unwrap();
        let rows = rr["queried"][format!("{root}/position_m/z")]
            .as_u64()
            .unwrap_or(0) as f64;
        assert!(
            (rows - 20.0 * duration_s).abs() <= 2.0,
            "{root}: {rows} rows for {duration_s} s: {rr}"
        );
    }
    // VAL reached the 10 m flight altitude and tracks; the recording shows the climb.
    assert_eq!(runs[0]["airframe"], "val");
    assert_eq!(runs[0]["tracks"], true, "{doc}");
    let max_z = rr["range"][format!("{val}/position_m/z")][1]
        .as_f64()
        .unwrap_or(0.0);
    assert!((9.0..11.0).contains(&max_z), "VAL max z {max_z}: {rr}");
    // The 3D scene: the path, and each flight's trajectory and pose.
    for e in [
        "world/path",
        "world/payload_tracking/val/3.37kg/trajectory",
        "world/payload_tracking/standard/3.37kg/trajectory",
    ] {
        assert!(
            rr["static"]
                .as_array()
                .is_some_and(|s| s.iter().any(|x| x == e)),
            "static {e}: {rr}"
        );
    }
    assert!(
        rr["rows"]["world/payload_tracking/val/3.37kg/vehicle"].as_u64() > Some(10),
        "{rr}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `valhil replay --rrd` writes each output field of a journal recorded and replayed side by
/// side on the `replay_time` timeline: with a changed roll gain the two lines of an arm command
/// hold a row per tick each and part (their values differ), while the replay still reports
/// the difference (exit status 1); without a change the two lines are the same.
#[test]
fn replay_overlay_holds_recorded_and_replayed_commands() {
    let _one = serial();
    let cli = rerun_cli();
    let dir = scratch("logger-replay");
    let prefix = format!("lrp{}", std::process::id());
    let cfg = dir.join("run.toml");
    std::fs::write(
        &cfg,
        format!(
            "[run]\nprefix = \"{prefix}\"\nauto_arm = true\npayload_kg = 0.0\njournal = true\n"
        ),
    )
    .unwrap();
    let bus = format!("shm:{prefix}");
    let summary = valhil_json(
        &[
            "run",
            "--config",
            cfg.to_str().unwrap(),
            "--bus",
            &bus,
            "--duration",
            "3",
            "--no-logger",
            "--json",
        ],
        &dir,
    );
    let journal = PathBuf::from(summary["run_dir"].as_str().unwrap()).join("control-1.journal");
    let journal = journal.to_str().unwrap();
    let entity = |side: &str| format!("replay/control-1/command/arm_m/1/{side}");
    for (set, differs) in [(Some("control.val.roll.kp=7.5"), true), (None, false)] {
        let rrd = dir.join(format!("overlay-{differs}.rrd"));
        let mut args = vec!["replay", journal, "--rrd", rrd.to_str().unwrap()];
        if let Some(kv) = set {
            args.extend(["--set", kv]);
        }
        let o = valhil(&args, &dir);
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert_eq!(
            o.status.success(),
            !differs,
            "{stdout}{}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(
            stdout.contains("recorded and replayed outputs: "),
            "{stdout}"
        );
        rerun(&cli, &["rrd", "verify"], &rrd);
        let (rec, rep) = (entity("recorded"), entity("replayed"));
        let rr = dataframe_on(&cli, &rrd, "replay_time", &[&rec, &rep]);
        println!("{rr}");
        let rows = |e: &str| rr["queried"][e].as_u64().unwrap_or(0);
        assert!(rows(&rec) > 100 && rows(&rep) > 100, "{rr}");
        let range = |e: &str| rr["range"][e].clone();
        assert_eq!(range(&rec) != range(&rep), differs, "{rr}");
        // The rotor commands are there too.
        assert!(
            rr["rows"]["replay/control-1/command/rotor_speed_rad_s/0/recorded"].as_u64() > Some(0),
            "{rr}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `valhil bench logger --same-run` flies one run and starts and stops the logger between
/// its phases: off then on, each phase with its control-loop windows, the logger's samples
/// counted and none lost. (The figures themselves are the bench's to report, not asserted.)
#[test]
fn bench_logger_same_run_alternates_the_logger_in_one_run() {
    let _one = serial();
    let dir = scratch("logger-bench");
    let r = valhil_json(
        &[
            "bench",
            "logger",
            "--same-run",
            "--phases",
            "2",
            "--phase-s",
            "3",
            "--json",
        ],
        &dir,
    );
    let phases = r["phases"].as_array().expect("phases");
    assert_eq!(phases.len(), 2, "{r}");
    assert_eq!(phases[0]["logger"], false, "{r}");
    assert_eq!(phases[1]["logger"], true, "{r}");
    for p in phases {
        // A 3 s phase holds whole 1 s windows of the 1 kHz control loop (two, unless the
        // machine delays the loop's health samples).
        assert!(p["windows"].as_u64() >= Some(1), "{r}");
        assert!(p["control_jitter_p99_us"].as_f64().is_some(), "{r}");
    }
    assert_eq!(r["pair_ratios"].as_array().map(Vec::len), Some(1), "{r}");
    // How many samples a 3 s phase holds is the machine's speed (4399 on a loaded CI
    // runner), so only that the logger recorded and lost none.
    assert!(r["logger_samples"].as_u64() > Some(0), "{r}");
    assert_eq!(r["logger_lost_samples"].as_u64(), Some(0), "{r}");
    std::fs::remove_dir_all(&dir).ok();
}
