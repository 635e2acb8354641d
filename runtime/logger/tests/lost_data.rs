//! Lost data is shown as lost: a `valhil run` whose disk fills (a small tmpfs this test
//! mounts; it needs root, as the suite has here) reports the `.rrd` as partial with the
//! samples the logger could not write counted as lost, and a candump log of whole lines only
//! whose line count is the summary's; a logger killed mid-run leaves a file the summary names
//! as partial, not as absent; a logger that cannot open its file leaves the run unrecorded
//! and the file named as missing.

use std::path::{Path, PathBuf};
use std::process::Command;

use valhil_tests::run::{
    Run, node_pids, pids_of, scratch, serial, signal, unique, wait_for, write_config,
};

fn config(dir: &Path, prefix: &str) -> PathBuf {
    write_config(
        dir,
        "run.toml",
        &format!(
            "[run]\nprefix = \"{prefix}\"\nauto_arm = true\nsimulated_plant = true\nbus = \"shm:{prefix}\"\n[run.tic]\nports = [\"emulated\"]\n"
        ),
    )
}

/// A tmpfs of `size` mounted at `dir`, unmounted on drop.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, size: &str) -> Self {
        std::fs::create_dir_all(dir).unwrap();
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .output()
            .expect("running mount");
        assert!(
            out.status.success(),
            "this test mounts a small tmpfs to fill it, which needs root: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Self(dir.to_path_buf())
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_is_counted_as_lost_and_leaves_whole_candump_lines() {
    use valhil_drivers::can::candump::read_log;
    let _one = serial();
    let dir = scratch("lost-full");
    let prefix = unique("lostfull");
    let cfg = config(&dir, &prefix);
    let disk = dir.join("disk");
    let tmpfs = Tmpfs::mount(&disk, "192k");
    let rrd = disk.join("run.rrd");
    let candump = disk.join("run.candump");
    let out = Run::builder(&dir)
        .with_logger()
        .args(["--duration", "8"])
        .config(&cfg)
        .arg("--rrd")
        .arg(&rrd)
        .arg("--candump")
        .arg(&candump)
        .output();
    let doc = out.summary();
    let stderr = &out.stderr;
    // Lost data does not fail the run: it flew and ended with a flight's status (0, or a
    // failsafe's 4 when this busy machine starves a loop), never the supervisor's 1 or 2.
    let code = out.code;
    assert!(
        code.is_some_and(|c| c == 0 || c >= 3),
        "exit {code:?}: {stderr}"
    );

    // The candump log: whole lines only, exactly as many as the summary counts, and the
    // frames it could not write counted as lost.
    let bytes = std::fs::read(&candump).expect("the candump log");
    assert!(
        bytes.is_empty() || bytes.ends_with(b"\n"),
        "a torn last line"
    );
    let lines = read_log(bytes.as_slice()).expect("every line readable");
    assert_eq!(
        lines.len() as u64,
        doc["candump_lines"].as_u64().unwrap(),
        "{doc}"
    );
    let lost_lines = doc["candump_lost_lines"].as_u64().unwrap();
    assert!(lost_lines > 0, "the disk filled: {doc}");
    assert_eq!(
        doc["candump_lines"].as_u64().unwrap() + lost_lines,
        doc["can_frames"].as_u64().unwrap(),
        "every frame seen is either in the log or counted lost: {doc}"
    );

    // The recording: partial, its unwritten samples counted in the logger's lost.
    assert_eq!(doc["rrd"], rrd.to_str().unwrap(), "{doc}");
    assert_eq!(doc["rrd_status"], "partial", "{doc}");
    let unwritten = doc["logger_unwritten_samples"].as_u64().unwrap();
    assert!(unwritten > 0, "{doc}");
    assert!(
        doc["logger_lost_samples"].as_u64().unwrap() >= unwritten,
        "{doc}"
    );
    assert!(
        doc["logger_samples"].as_u64().unwrap() >= unwritten,
        "{doc}"
    );
    drop(tmpfs);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_logger_killed_mid_run_leaves_a_partial_recording_named_in_the_summary() {
    let _one = serial();
    let dir = scratch("lost-kill");
    let prefix = unique("lostkill");
    let cfg = config(&dir, &prefix);
    let rrd = dir.join("run.rrd");
    let run = Run::builder(&dir)
        .with_logger()
        .args(["--duration", "10"])
        .config(&cfg)
        .arg("--rrd")
        .arg(&rrd)
        .spawn();
    // The logger is up, the supervisor has its `ready` (it starts the nodes only after that:
    // a logger killed before it would be one that never started, another case, below) and
    // the file holds more than the header and the blueprint the logger writes before `ready`.
    let mut logger_pid = None;
    wait_for("a ready logger with a file", || {
        logger_pid = pids_of(&format!("valhil-logger --prefix {prefix}"))
            .first()
            .copied()
            .filter(|_| !node_pids("plant", &prefix).is_empty())
            .filter(|_| std::fs::metadata(&rrd).is_ok_and(|m| m.len() > 4096));
        logger_pid.is_some()
    });
    signal(logger_pid.unwrap(), libc::SIGKILL);
    let out = run.wait();
    let doc = out.summary();
    let stderr = &out.stderr;
    assert_eq!(doc["rrd"], rrd.to_str().unwrap(), "named, not null: {doc}");
    assert_eq!(doc["rrd_status"], "partial", "{doc}");
    assert!(
        doc["logger_samples"].is_null(),
        "no report from a killed logger: {doc}"
    );
    assert!(stderr.contains("valhil-logger exited"), "{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_logger_that_cannot_open_its_file_leaves_the_recording_named_as_missing() {
    let _one = serial();
    let dir = scratch("lost-open");
    let prefix = unique("lostopen");
    let cfg = config(&dir, &prefix);
    // The recording's directory cannot be made: a plain file is in the way.
    std::fs::write(dir.join("in-the-way"), b"").unwrap();
    let rrd = dir.join("in-the-way").join("run.rrd");
    let out = Run::builder(&dir)
        .with_logger()
        .args(["--duration", "2"])
        .config(&cfg)
        .arg("--rrd")
        .arg(&rrd)
        .output();
    let doc = out.summary();
    let stderr = &out.stderr;
    // The run flies unrecorded, and says so: the file it was asked for is named as missing.
    assert!(
        stderr.contains("valhil-logger did not report ready"),
        "{stderr}"
    );
    assert!(
        stderr.contains("in-the-way"),
        "the logger's own error: {stderr}"
    );
    assert_eq!(doc["rrd"], rrd.to_str().unwrap(), "named, not null: {doc}");
    assert_eq!(doc["rrd_status"], "missing", "{doc}");
    assert!(doc["logger_samples"].is_null(), "{doc}");
    assert!(!rrd.exists());
    std::fs::remove_dir_all(&dir).ok();
}
