//! `valhil run`'s exit status, its refusals before any node starts, and the bus lock: every
//! outcome is observed from outside (the exit status, stderr, the summary JSON, the lock
//! file). Each run has its own prefix and its own shm bus; no test asserts a time.

use std::path::{Path, PathBuf};

use serde_json::Value;
use valhil_core::ipc::samples::{ActuatorCommand, PlantTruth};
use valhil_core::ipc::services::{ServiceSet, Stream};
use valhil_tests::run::{
    Run, kill_leftovers, node_pid, pids_of, scratch, serial, signal, unique, valhil, wait_for,
    write_config,
};

/// A config file of the test's own: its prefix, the auto-armed simulated plant, `extra` TOML.
fn config(dir: &Path, prefix: &str, extra: &str) -> PathBuf {
    write_config(
        dir,
        &format!("{prefix}.toml"),
        &format!(
            "[run]\nprefix = \"{prefix}\"\nauto_arm = true\nsimulated_plant = true\n{extra}\n[run.tic]\nports = [\"emulated\"]\n"
        ),
    )
}

/// Starts `valhil run --json --no-logger --duration D --bus B --config C` in `dir`.
fn spawn_run(dir: &Path, duration_s: &str, bus: &str, cfg: &Path) -> Run {
    Run::builder(dir)
        .args(["--duration", duration_s])
        .bus(bus)
        .config(cfg)
        .spawn()
}

/// The run's exit status, summary and stderr, after it ended.
fn finish(run: Run) -> (Option<i32>, Value, String) {
    let done = run.wait();
    let doc = done.summary();
    (done.code, doc, done.stderr)
}

/// Waits until the run `prefix` is flying: commands flow and the plant is above `min_z_m`.
fn wait_flying(prefix: &str, min_z_m: f64) {
    let services = ServiceSet::builder()
        .prefix(prefix)
        .node_name("exit-observer")
        .build()
        .unwrap();
    let mut commands = services
        .subscriber::<ActuatorCommand>(Stream::Command)
        .unwrap();
    let mut truth = services.subscriber::<PlantTruth>(Stream::Truth).unwrap();
    let mut n = 0;
    let mut z = 0.0f64;
    wait_for("commands and altitude", || {
        let _ = commands.drain(|_| n += 1);
        let _ = truth.drain(|t| z = z.max(t.position_m[2]));
        n > 100 && z >= min_z_m
    });
}

#[test]
fn bad_duration_and_loopback_bus_are_refused_before_any_node_starts() {
    let dir = scratch("exit-refuse");
    for (args, needle) in [
        (vec!["--duration", "NaN"], "--duration NaN"),
        (vec!["--duration", "0"], "--duration 0"),
        (vec!["--duration=-3"], "--duration -3"),
        (vec!["--duration", "inf"], "--duration inf"),
        (vec!["--bus", "loopback:x"], "loopback"),
    ] {
        let mut a = vec!["run", "--no-logger"];
        a.extend(&args);
        if !args.iter().any(|a| a.starts_with("--bus")) {
            a.extend(["--bus", "shm:exit-refuse-never-opened"]);
        }
        let out = valhil(&a, &dir);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains(needle), "{args:?}: {stderr}");
        assert!(
            !stderr.contains("Tic") && !stderr.contains("node exited"),
            "refused before any node: {stderr}"
        );
    }
    // A malformed option is clap's refusal: 2 as well.
    let out = valhil(&["run", "--duration", "soon"], &dir);
    assert_eq!(out.status.code(), Some(2));
    // The exit codes are documented in --help.
    let help = String::from_utf8_lossy(&valhil(&["run", "--help"], &dir).stdout).into_owned();
    for code in [
        "0 the run ended as asked",
        "2 the run was",
        "3 a node died",
        "4 the actuators entered failsafe",
        "5 the plant crashed",
    ] {
        assert!(help.contains(code), "`{code}` in: {help}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// Two runs on one shm bus started back to back: the second is refused with the first's
/// prefix and pid (exit 2); once the first is killed with SIGKILL (nodes too), the lock is
/// gone with it and a new run takes the bus and ends with 0.
#[test]
fn a_second_run_on_a_bus_is_refused_with_the_owner_and_the_bus_is_free_after_kill_9() {
    let _one = serial();
    let dir = scratch("exit-lock");
    let bus = format!("shm:exitlock{}", std::process::id());
    let lock = valhil_core::supervisor::buslock::lock_path(&bus).unwrap();
    let first_prefix = unique("lockA");
    let cfg_a = config(&dir, &first_prefix, "");
    let first = spawn_run(&dir, "120", &bus, &cfg_a);
    let owner = format!("{first_prefix} {}", first.pid());
    wait_for("the first run's lock", || {
        std::fs::read_to_string(&lock).is_ok_and(|s| s.trim() == owner)
    });
    // Back to back: the first has not even started its nodes, maybe.
    let second_prefix = unique("lockB");
    let cfg_b = config(&dir, &second_prefix, "");
    let out = valhil(
        &[
            "run",
            "--no-logger",
            "--duration",
            "5",
            "--bus",
            &bus,
            "--config",
            cfg_b.to_str().unwrap(),
        ],
        &dir,
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains(&owner) && stderr.contains(&bus),
        "names the owner `{owner}`: {stderr}"
    );
    assert!(pids_of(&format!("--prefix {second_prefix}")).is_empty());

    // kill -9 of the first supervisor (and of its nodes, which are not this test's point).
    wait_flying(&first_prefix, 0.0);
    first.kill9();
    kill_leftovers(&first_prefix);
    wait_for("the first run's nodes to be gone", || {
        pids_of(&format!("--prefix {first_prefix}")).is_empty()
    });
    let third_prefix = unique("lockC");
    let cfg_c = config(&dir, &third_prefix, "");
    let out = valhil(
        &[
            "run",
            "--no-logger",
            "--json",
            "--duration",
            "3",
            "--bus",
            &bus,
            "--config",
            cfg_c.to_str().unwrap(),
        ],
        &dir,
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(0),
        "the bus is free again: {stderr}"
    );
    let doc: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(doc["prefix"], third_prefix.as_str());
    assert_eq!(doc["node_failures"], 0);
    std::fs::remove_dir_all(&dir).ok();
}

/// The actuators node killed (restart never): the run ends at once, a node failure without a
/// failsafe report or a crash: exit 3.
#[test]
fn a_node_that_dies_exits_3() {
    let _one = serial();
    let dir = scratch("exit-nodefail");
    let prefix = unique("exitnf");
    let cfg = config(&dir, &prefix, "restart = \"never\"");
    let bus = format!("shm:{prefix}");
    let run = spawn_run(&dir, "60", &bus, &cfg);
    wait_flying(&prefix, 0.0);
    signal(node_pid("actuators", &prefix), libc::SIGKILL);
    let (code, doc, stderr) = finish(run);
    assert_eq!(doc["node_failures"], 1, "{doc}");
    assert_eq!(doc["failsafes"], 0, "{doc}");
    assert_eq!(doc["crashed"], false, "{doc}");
    assert_eq!(code, Some(3), "{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The control node killed (restarted later): the actuators fail safe, the vehicle drops
/// from a low hover without crashing (crash limits raised): exit 4.
#[test]
fn a_failsafe_exits_4() {
    let _one = serial();
    let dir = scratch("exit-failsafe");
    let prefix = unique("exitfs");
    let cfg = config(
        &dir,
        &prefix,
        "restart = \"on_failure\"\nrestart_delay_s = 1.0\n[mission]\naltitude_m = 1.0\n[plant.ground]\ncrash_speed_m_s = 10.0\ncrash_tilt_rad = 1.5",
    );
    let bus = format!("shm:{prefix}");
    let run = spawn_run(&dir, "8", &bus, &cfg);
    wait_flying(&prefix, 0.0);
    signal(node_pid("control", &prefix), libc::SIGKILL);
    let (code, doc, stderr) = finish(run);
    assert!(doc["failsafes"].as_u64() >= Some(1), "{doc}");
    assert_eq!(doc["crashed"], false, "{doc}");
    assert_eq!(code, Some(4), "{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The actuators node killed at altitude (its restart comes too late): the ESCs stop, the
/// vehicle falls and crashes: exit 5.
#[test]
fn a_crash_exits_5() {
    let _one = serial();
    let dir = scratch("exit-crash");
    let prefix = unique("exitcr");
    let cfg = config(
        &dir,
        &prefix,
        "restart = \"on_failure\"\nrestart_delay_s = 20.0",
    );
    let bus = format!("shm:{prefix}");
    let run = spawn_run(&dir, "60", &bus, &cfg);
    wait_flying(&prefix, 3.0);
    signal(node_pid("actuators", &prefix), libc::SIGKILL);
    let (code, doc, stderr) = finish(run);
    assert_eq!(doc["crashed"], true, "{doc}");
    assert_eq!(code, Some(5), "{stderr}");
    kill_leftovers(&prefix);
    std::fs::remove_dir_all(&dir).ok();
}
