//! `valhil replay` from outside: a journal written through `valhil_core::journal` replays
//! with exit status 0 and says so; `--set` reports the difference, says it is open loop and
//! exits non-zero; a corrupted journal is an error naming the file.

use std::path::{Path, PathBuf};
use std::process::Command;

use valhil_core::config::Config;
use valhil_core::ipc::samples::{ActuatorFeedback, StateEstimate};
use valhil_core::journal::{ControlRecord, JournalHeader, JournalWriter};
use valhil_core::nodes::Node;
use valhil_core::nodes::control::{ControlIdentity, ControlInput, ControlNode};
use valhil_core::rtloop::Tick;

fn write_journal(path: &Path) {
    let mut cfg = Config::default();
    cfg.run.payload_kg = 0.0;
    let header = JournalHeader::new("control", 1, &cfg).unwrap();
    let w = JournalWriter::create(path, header, 1024).unwrap();
    let identity = ControlIdentity {
        incarnation: 1,
        token: 5,
    };
    let mut node = ControlNode::new(&cfg, identity).unwrap();
    let mut events = Vec::new();
    for i in 0..500u64 {
        let now = 1_000_000_000 + i * 1_000_000;
        let tick = Tick {
            index: i,
            seq: i,
            deadline_ns: now,
            wake_ns: now + 3_000,
            skipped: 0,
            period_ns: 1_000_000,
            start_ns: 1_000_000_000,
        };
        let input = ControlInput {
            state: Some(StateEstimate {
                timestamp_ns: now,
                sequence: i,
                position_m: [0.0, 0.0, 0.001 * i as f64],
                attitude_rad: [0.002 * (i as f64 * 0.01).sin(), 0.0, 0.0],
                ..StateEstimate::default()
            }),
            feedback: i.is_multiple_of(5).then_some(ActuatorFeedback {
                armed: u8::from(i >= 20),
                ..ActuatorFeedback::default()
            }),
            param: None,
        };
        let output = node.tick(&tick, input, &mut events).unwrap();
        w.push(ControlRecord {
            tick,
            input,
            output,
        });
    }
    w.close().unwrap();
}

fn journal(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("valhil-cli-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    write_journal(&p);
    p
}

fn valhil(args: &[&str]) -> (i32, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_valhil"))
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn replay_of_an_untouched_journal_is_identical() {
    let p = journal("same.journal");
    let (code, out, err) = valhil(&["replay", p.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("ticks replayed: 500, identical: 500"), "{out}");
    assert!(
        out.contains("identical: every output replayed bit for bit"),
        "{out}"
    );
}

#[test]
fn replay_with_a_changed_gain_reports_it_open_loop_and_fails() {
    let p = journal("set.journal");
    let (code, out, err) = valhil(&[
        "replay",
        p.to_str().unwrap(),
        "--set",
        "control.val.roll.kp=7.5",
    ]);
    assert_ne!(code, 0, "{out}{err}");
    assert!(out.contains("open loop"), "{out}");
    assert!(out.contains("first divergence: record"), "{out}");
    assert!(out.contains("RMS"), "{out}");
    assert!(
        err.contains("1 of 1 journals replayed with different outputs"),
        "{err}"
    );
    let (code, _, err) = valhil(&["replay", p.to_str().unwrap(), "--set", "nope=1"]);
    assert_ne!(code, 0);
    assert!(err.contains("no config key `nope`"), "{err}");
}

#[test]
fn replay_of_a_corrupted_journal_names_the_file_and_offset() {
    let p = journal("bad.journal");
    let mut b = std::fs::read(&p).unwrap();
    let n = b.len();
    b[n - 30] ^= 0xff;
    std::fs::write(&p, &b).unwrap();
    let (code, out, err) = valhil(&["replay", p.to_str().unwrap()]);
    assert_ne!(code, 0, "{out}");
    assert!(err.contains(&p.display().to_string()), "{err}");
    assert!(
        err.contains("record 499 at byte offset") && err.contains("CRC mismatch"),
        "{err}"
    );
}
