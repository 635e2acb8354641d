//! Bad numbers on the command line and in config files, as a user gives them: a clean error
//! naming the option or key, its value and its range, never a panic or an aborted allocation;
//! and sequence numbers from a foreign publisher that never overflow the loss count.

use std::process::Command;

use valhil_core::ipc::samples::{Sample, StateEstimate};
use valhil_core::ipc::services::{ServiceSet, Stream};

fn valhil(args: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_valhil"))
        .args(args)
        .output()
        .expect("run valhil");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Exits with an error (not a signal: no abort), naming `what` and `shown`.
fn refused(args: &[&str], what: &[&str]) {
    let (code, stderr) = valhil(args);
    assert!(
        matches!(code, Some(c) if c != 0),
        "valhil {args:?}: exit {code:?} (a signal is an abort): {stderr}"
    );
    assert!(
        !stderr.contains("panicked"),
        "valhil {args:?} panicked: {stderr}"
    );
    for w in what {
        assert!(
            stderr.contains(w),
            "valhil {args:?}: `{w}` not in: {stderr}"
        );
    }
}

#[test]
fn experiment_options_out_of_range_are_refused_by_name() {
    refused(
        &["experiment", "arm-selection", "--step-duration-s", "1e300"],
        &["--step-duration-s", "1e300", "[0.1, 600] s"],
    );
    refused(
        &["experiment", "payload-sweep", "--sweep-step-kg", "1e-300"],
        &["--sweep-step-kg", "1e-300", "[0.001, 100] kg"],
    );
    refused(
        &["experiment", "payload-tracking", "--mass-kg", "NaN"],
        &["--mass-kg", "NaN"],
    );
    refused(
        &["experiment", "payload-sweep", "--threads", "0"],
        &["--threads", "[1, 1024]"],
    );
    refused(
        &[
            "experiment",
            "payload-sweep",
            "--sweep-from-kg",
            "0.01",
            "--sweep-to-kg",
            "100",
            "--sweep-step-kg",
            "0.001",
        ],
        &["--sweep-step-kg", "at most 10000"],
    );
    refused(&["tune", "--mass-kg=-1"], &["--mass-kg", "[0.01, 100] kg"]);
    refused(
        &["bench", "loop", "--duration-s", "inf"],
        &["--duration-s", "inf"],
    );
    refused(
        &["emulate", "tic", "--devices", "1000000000"],
        &["--devices", "[1, 128]"],
    );
}

/// A bench that flies a configuration of its own takes no `--config` (it would be ignored):
/// clap refuses it by name. `bench chain` and `bench sim` read theirs: a key out of range in
/// it is refused by name before anything is measured, as is a `--fifo` priority above 99.
#[test]
fn benches_refuse_a_config_they_would_ignore_and_read_the_one_they_take() {
    let dir = std::env::temp_dir().join(format!("valhil-bench-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "[run]\ntrigger_timeout_s = 5.0\n").unwrap();
    let cfg = cfg.to_str().unwrap();
    for bench in ["can", "ipc", "loop", "logger", "faults", "journal", "soak"] {
        refused(&["bench", bench, "--config", cfg], &["'--config'"]);
    }
    for bench in ["chain", "sim"] {
        refused(
            &["bench", bench, "--config", cfg],
            &["run.trigger_timeout_s", "bad.toml"],
        );
    }
    refused(
        &["bench", "chain", "--fifo", "100", "--pairs", "1"],
        &["--fifo 100", "1 to 99"],
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn step_duration_that_would_exhaust_memory_at_a_fine_step_is_refused() {
    let dir = std::env::temp_dir().join(format!("valhil-ranges-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("fine.toml");
    std::fs::write(&cfg, "[sim]\ndt_s = 1e-5\n").unwrap();
    let cfg = cfg.to_str().unwrap();
    refused(
        &[
            "experiment",
            "arm-selection",
            "--config",
            cfg,
            "--step-duration-s",
            "600",
        ],
        &["--step-duration-s", "sim.dt_s", "plant steps"],
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn config_keys_out_of_range_are_refused_before_anything_runs() {
    let dir = std::env::temp_dir().join(format!("valhil-ranges-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (text, key, range) in [
        (
            "[run]\nrestart_delay_s = 1e300\n",
            "run.restart_delay_s",
            "[0, 60] s",
        ),
        (
            "[run]\nwatchdog_timeout_s = 1e10\n",
            "run.watchdog_timeout_s",
            "[0.001, 10] s",
        ),
        (
            "[run.tic]\nresponse_timeout_ms = 9000000000000000000\n",
            "run.tic.response_timeout_ms",
            "[1, 10000] ms",
        ),
        (
            "[plant.sensors]\ndelay_s = 1e12\n",
            "plant.sensors.delay_s",
            "[0, 1] s",
        ),
    ] {
        let cfg = dir.join("bad.toml");
        std::fs::write(&cfg, text).unwrap();
        let cfg = cfg.to_str().unwrap();
        // Both the experiment and the run refuse it at load, naming the key and the range.
        refused(
            &["experiment", "hover-table", "--config", cfg],
            &[key, range],
        );
        refused(
            &[
                "run",
                "--no-logger",
                "--bus",
                "shm:ranges-never-opened",
                "--config",
                cfg,
            ],
            &[key, range],
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// A publisher whose sequence numbers wrap (`u64::MAX` then 3), step back and jump: the
/// subscriber counts the gaps modulo 2^64 and never overflows (today's code panicked on
/// `3 - u64::MAX`).
#[test]
fn sample_gaps_from_foreign_sequence_numbers_never_overflow() {
    let prefix = format!("t{}-seqgap", std::process::id());
    let set = ServiceSet::builder()
        .prefix(&prefix)
        .node_name("seqgap")
        .build()
        .unwrap();
    let mut sub = set.subscriber::<StateEstimate>(Stream::State).unwrap();
    let publisher = set.publisher::<StateEstimate>(Stream::State).unwrap();
    let seqs = [u64::MAX - 1, u64::MAX, 3, 1, 1002, 0];
    for s in seqs {
        let mut x = StateEstimate::default();
        x.stamp(s, valhil_core::ipc::samples::now_ns());
        publisher.publish(&x).unwrap();
    }
    let n = sub.drain(|_| {}).unwrap();
    assert_eq!(n, seqs.len());
    assert_eq!(sub.stats().received, seqs.len() as u64);
    assert_eq!(sub.stats().lost, 3 + 1000, "{:?}", sub.stats());
}
