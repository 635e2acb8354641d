//! Start failures and leftovers, seen from outside: a Tic set-up that fails is a start failure
//! of the run (the actuators node exits, no ESC is ever commanded), and a shm bus participant
//! killed with SIGKILL leaves nothing that `valhil clean` misses. Bounds are generous; no test
//! asserts a time.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;
use valhil_tests::run::{Run, iceoryx2_files, scratch, serial, signal, unique, write_config};
use valhil_tests::valhil_bin;

/// A plant stepper speed the Tic boards cannot be set to (1 m/s is 2e9 Tic speed units at
/// 200 000 microsteps/m; the Tic's limit is 5e8): the boards' set-up fails in the actuators
/// node. Today's code lost that error in a dead thread and flew on without the Tic boards;
/// now the node reports it and exits at start, the run ends with a node failure, and no ESC
/// command is ever sent (the candump log of the run has none).
#[test]
fn a_tic_setup_failure_is_a_start_failure_of_the_run() {
    let _one = serial();
    let dir = scratch("bounds-ticfail");
    let prefix = unique("ticfail");
    let cfg = write_config(
        &dir,
        "ticfail.toml",
        &format!("[run]\nprefix = \"{prefix}\"\n[plant.stepper]\nmax_speed_m_s = 1.0\n"),
    );
    let out = Run::builder(&dir)
        .args(["--duration", "20"])
        .bus(&format!("shm:{prefix}"))
        .config(&cfg)
        .output();
    let stderr = &out.stderr;
    assert!(
        stderr.contains("the Tic boards failed to start")
            && stderr.contains("plant.stepper.max_speed_m_s")
            && stderr.contains("max speed"),
        "the actuators node names the failure: {stderr}"
    );
    assert!(
        stderr.contains("the actuators node failed at start"),
        "the supervisor saw the start failure: {stderr}"
    );
    assert_eq!(
        out.code,
        Some(valhil_core::supervisor::exit_code::NODE_FAILURE),
        "a start failure is a node failure: {stderr}"
    );
    // No ESC command (uavcan.equipment.esc.RPMCommand, 1031) ever reached the bus: the run's
    // candump log (runs/<stamp>-val.candump below the directory it ran in).
    let logs: Vec<PathBuf> = std::fs::read_dir(dir.join("runs"))
        .expect("the run's folder")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "candump"))
        .collect();
    assert_eq!(logs.len(), 1, "one candump log: {logs:?}");
    let text = std::fs::read_to_string(&logs[0]).unwrap();
    let lines = valhil_drivers::can::candump::read_log(text.as_bytes()).unwrap();
    let commands = lines
        .iter()
        .filter(|l| l.frame.id() & 0x80 == 0 && (l.frame.id() >> 8) & 0xFFFF == 1031)
        .count();
    assert_eq!(
        commands, 0,
        "ESC commands on the bus of a run that failed to start"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Files of the shm bus's iceoryx2 domain (`valhil_bus_…`) in `/dev/shm` and under
/// iceoryx2's root directory.
fn bus_files() -> BTreeSet<PathBuf> {
    iceoryx2_files("valhil_bus_").into_iter().collect()
}

/// A shm bus participant (`valhil emulate esc`) killed with SIGKILL: its bus files carry
/// valhil's prefix (today's code used iceoryx2's `iox2_`, which `valhil clean` never looks
/// at), and after `valhil clean` none of the files that appeared with it is left.
#[test]
fn a_killed_bus_participant_leaves_nothing_valhil_clean_misses() {
    use valhil_drivers::can::{BusOptions, CanBus, open_bus};
    let _one = serial();
    let bus = format!("shm:{}", unique("killed"));
    let before = bus_files();
    let mut child = Command::new(valhil_bin())
        .args(["emulate", "esc", "--bus", &bus])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn valhil emulate esc");
    // Wait until it is on the bus: its NodeStatus frames arrive.
    {
        let mut me = open_bus(&bus, &BusOptions::default()).expect("open the shm bus");
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            assert!(Instant::now() < deadline, "no frame from the emulated ESCs");
            if me
                .recv_timeout(Duration::from_millis(200))
                .unwrap()
                .is_some()
            {
                break;
            }
        }
    }
    let during = bus_files();
    let new: BTreeSet<PathBuf> = during.difference(&before).cloned().collect();
    assert!(
        !new.is_empty(),
        "the bus participant's files carry the valhil_bus_ prefix (none appeared)"
    );
    signal(child.id() as i32, libc::SIGKILL);
    child.wait().unwrap();
    let out = Command::new(valhil_bin())
        .args(["clean", "--json"])
        .output()
        .expect("run valhil clean");
    let report: Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "valhil clean --json ({e}): {}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    assert!(
        report["prefixes"]
            .as_array()
            .unwrap()
            .iter()
            .any(|p| p == "bus"),
        "valhil clean looked at the bus domain: {report}"
    );
    let after = bus_files();
    let left: Vec<&PathBuf> = new.iter().filter(|p| after.contains(*p)).collect();
    assert!(
        left.is_empty(),
        "left behind after valhil clean: {left:?}\nreport: {report}"
    );
}
