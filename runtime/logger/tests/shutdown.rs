//! The logger stops promptly on SIGTERM, with its report: run alone, and with `--connect` to a
//! viewer that is not there (a closed port on 127.0.0.1). The deadline is generous (30 s);
//! each test prints the time it measured (`--nocapture` shows it).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

use serde_json::Value;
use valhil_core::ipc::samples::{PlantTruth, StateEstimate};
use valhil_core::ipc::services::{ServiceSet, Stream};
use valhil_tests::run::{lines_of, scratch, serial};

/// The logger must be gone, report printed, within this of SIGTERM (the bug: over 90 s).
const EXIT_DEADLINE: Duration = Duration::from_secs(30);

fn logger_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_valhil-logger"))
}

struct Logger {
    child: Child,
    stdout: Receiver<String>,
    stderr: Receiver<String>,
}

fn spawn_logger(prefix: &str, rrd: &Path, extra: &[&str]) -> Logger {
    let mut child = Command::new(logger_bin())
        .args(["--prefix", prefix, "--ready", "--json", "--rrd"])
        .arg(rrd)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn valhil-logger");
    let stdout = lines_of(child.stdout.take().expect("stdout"), false);
    let stderr = lines_of(child.stderr.take().expect("stderr"), false);
    let first = stdout.recv_timeout(Duration::from_secs(60));
    assert_eq!(first.as_deref(), Ok("ready"), "the logger reports ready");
    Logger {
        child,
        stdout,
        stderr,
    }
}

/// Publishes a few seconds of state and truth at 200 Hz (the load that filled the viewer
/// client's queue), paced by the clock; nothing waits on it.
fn publish_for(prefix: &str, seconds: f64) -> u64 {
    let services = ServiceSet::builder()
        .prefix(prefix)
        .node_name("logstop-test")
        .build()
        .expect("services");
    let mut state = services
        .publisher::<StateEstimate>(Stream::State)
        .expect("state publisher");
    let mut truth = services
        .publisher::<PlantTruth>(Stream::Truth)
        .expect("truth publisher");
    let n = (seconds * 200.0) as u64;
    let t0 = Instant::now();
    for i in 0..n {
        let x = i as f64 * 0.01;
        state
            .publish_stamped(StateEstimate {
                position_m: [x, 0.0, 1.0],
                ..Default::default()
            })
            .expect("state");
        truth
            .publish_stamped(PlantTruth {
                position_m: [x, 0.0, 1.0],
                arm_m: [0.25; 4],
                ..Default::default()
            })
            .expect("truth");
        let due = t0 + Duration::from_millis(5 * (i + 1));
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
    }
    n
}

/// SIGTERM; the logger must exit cleanly with its JSON report before [`EXIT_DEADLINE`].
/// Returns the report, the stderr lines and the measured time.
fn stop(mut l: Logger) -> (Value, Vec<String>, Duration) {
    let pid = i32::try_from(l.child.id()).expect("pid");
    let t0 = Instant::now();
    // SAFETY: kill(2) on our own child.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0);
    let status = loop {
        if let Some(s) = l.child.try_wait().expect("try_wait") {
            break s;
        }
        if t0.elapsed() > EXIT_DEADLINE {
            let _ = l.child.kill();
            let _ = l.child.wait();
            let err: Vec<String> = l.stderr.try_iter().collect();
            panic!(
                "the logger ignored SIGTERM for {} s; stderr: {}",
                EXIT_DEADLINE.as_secs(),
                err.join("\n")
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let took = t0.elapsed();
    let err: Vec<String> = l.stderr.iter().collect();
    assert!(status.success(), "exit {status}: {}", err.join("\n"));
    let line = l
        .stdout
        .recv_timeout(Duration::from_secs(10))
        .unwrap_or_else(|_| panic!("no report on stdout; stderr: {}", err.join("\n")));
    let report = serde_json::from_str(&line).unwrap_or_else(|e| panic!("report {line:?}: {e}"));
    (report, err, took)
}

#[test]
fn alone_it_stops_on_sigterm_with_its_report() {
    let _one = serial();
    let dir = scratch("logstop-alone");
    let prefix = format!("logalone{}", std::process::id());
    let rrd = dir.join("alone.rrd");
    let logger = spawn_logger(&prefix, &rrd, &[]);
    let sent = publish_for(&prefix, 8.0);
    let (report, _, took) = stop(logger);
    eprintln!(
        "valhil-logger alone: exited {:.2} s after SIGTERM",
        took.as_secs_f64()
    );
    assert!(report["samples"].as_u64().unwrap() >= 2 * sent, "{report}");
    assert!(rrd.exists());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_unreachable_viewer_costs_a_warning_not_the_shutdown() {
    let _one = serial();
    let dir = scratch("logstop-noviewer");
    let prefix = format!("lognoview{}", std::process::id());
    let rrd = dir.join("noviewer.rrd");
    // A port on 127.0.0.1 that nothing listens on: bound, then closed.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let url = format!("rerun+http://127.0.0.1:{port}/proxy");
    let logger = spawn_logger(&prefix, &rrd, &["--connect", &url]);
    let sent = publish_for(&prefix, 8.0);
    let (report, err, took) = stop(logger);
    eprintln!(
        "valhil-logger --connect (closed port): exited {:.2} s after SIGTERM",
        took.as_secs_f64()
    );
    // Every sample is still in the file's count; the viewer cost a warning.
    assert!(report["samples"].as_u64().unwrap() >= 2 * sent, "{report}");
    assert!(
        err.iter()
            .any(|l| l.contains("warning") && l.contains(&url) && l.contains("not reachable")),
        "a warning names the viewer: {}",
        err.join("\n")
    );
    assert!(rrd.exists());
    std::fs::remove_dir_all(&dir).ok();
}
