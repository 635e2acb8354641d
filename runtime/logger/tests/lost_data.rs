//! Lost data is shown as lost: a `valhil run` whose disk fills (a small tmpfs this test
//! mounts; it needs root, as the suite has here) reports the `.rrd` as partial with the
//! samples the logger could not write counted as lost, and a candump log of whole lines only
//! whose line count is the summary's; a logger killed mid-run leaves a file the summary names
//! as partial, not as absent.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

fn logger_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_valhil-logger"))
}

fn valhil_bin() -> PathBuf {
    if let Some(p) = std::env::var_os("VALHIL_BIN") {
        return PathBuf::from(p);
    }
    let bin = logger_bin().with_file_name("valhil");
    assert!(
        bin.exists(),
        "{} not found: build it with `cargo build --bin valhil` (cargo test --workspace does) or set VALHIL_BIN",
        bin.display()
    );
    bin
}

/// One HIL run at a time.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("valhil-lost-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

fn config(dir: &Path, prefix: &str) -> PathBuf {
    let p = dir.join("run.toml");
    std::fs::write(
        &p,
        format!(
            "[run]\nprefix = \"{prefix}\"\nauto_arm = true\nsimulated_plant = true\nbus = \"shm:{prefix}\"\n[run.tic]\nports = [\"emulated\"]\n"
        ),
    )
    .unwrap();
    p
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
    let dir = scratch("full");
    let prefix = format!("lostfull{}", std::process::id());
    let cfg = config(&dir, &prefix);
    let disk = dir.join("disk");
    let tmpfs = Tmpfs::mount(&disk, "192k");
    let rrd = disk.join("run.rrd");
    let candump = disk.join("run.candump");
    let out = Command::new(valhil_bin())
        .args(["run", "--json", "--duration", "8", "--config"])
        .arg(&cfg)
        .arg("--rrd")
        .arg(&rrd)
        .arg("--candump")
        .arg(&candump)
        .current_dir(&dir)
        .output()
        .expect("spawn valhil run");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let doc: Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("summary JSON ({e}); stderr: {stderr}"));
    // Lost data does not fail the run: it flew and ended with a flight's status (0, or a
    // failsafe's 4 when this busy machine starves a loop), never the supervisor's 1 or 2.
    let code = out.status.code();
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
    let dir = scratch("kill");
    let prefix = format!("lostkill{}", std::process::id());
    let cfg = config(&dir, &prefix);
    let rrd = dir.join("run.rrd");
    let run = Command::new(valhil_bin())
        .args(["run", "--json", "--duration", "10", "--config"])
        .arg(&cfg)
        .arg("--rrd")
        .arg(&rrd)
        .current_dir(&dir)
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(dir.join("run.stderr")).unwrap())
        .spawn()
        .expect("spawn valhil run");
    // The logger is up and has put something in the file (its header and a first flush).
    let deadline = Instant::now() + Duration::from_secs(90);
    let logger_pid = loop {
        assert!(Instant::now() < deadline, "no logger with a file");
        let out = Command::new("pgrep")
            .args(["-f", &format!("valhil-logger --prefix {prefix}")])
            .output()
            .unwrap();
        let pid = String::from_utf8_lossy(&out.stdout)
            .lines()
            .find_map(|l| l.trim().parse::<i32>().ok());
        if let Some(pid) = pid
            && std::fs::metadata(&rrd).is_ok_and(|m| m.len() > 4096)
        {
            break pid;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    // SAFETY: kill(2) on the logger of this test's run.
    unsafe {
        libc::kill(logger_pid, libc::SIGKILL);
    }
    let out = run.wait_with_output().unwrap();
    let stderr = std::fs::read_to_string(dir.join("run.stderr")).unwrap_or_default();
    let doc: Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("summary JSON ({e}); stderr: {stderr}"));
    assert_eq!(doc["rrd"], rrd.to_str().unwrap(), "named, not null: {doc}");
    assert_eq!(doc["rrd_status"], "partial", "{doc}");
    assert!(
        doc["logger_samples"].is_null(),
        "no report from a killed logger: {doc}"
    );
    assert!(stderr.contains("valhil-logger exited"), "{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}
