//! Independent check: Pololu's protocol as PyPI `ticlib` 0.3.0 speaks it, against our
//! emulated boards on a pty. The Python peer (`peers/ticlib_check.py`, run by the
//! interpreter named by `VALHIL_PYTHON`, default `python3`) moves two boards and reports what
//! it read; the values must agree with the emulator's own state. A missing ticlib fails the
//! test, naming the install command.

mod peers;

use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread;
use std::time::Instant;

use valhil_drivers::emulated::tic::{EmulatedTicConfig, TicBus, TicPtyEmulator};
use valhil_drivers::tic::{ErrorBits, MiscFlags};

const INSTALL: &str = "pip install ticlib==0.3.0 pyserial";

#[test]
fn ticlib_drives_the_emulated_boards() {
    let python = peers::python();
    let script = peers::script("ticlib_check.py");

    let mut emu = TicPtyEmulator::new(TicBus::with_devices(4, EmulatedTicConfig::default()))
        .expect("pty pair");
    let path = emu.slave_path().to_string_lossy().into_owned();
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    // Wall-clock time here: the boards must move while ticlib polls.
    let server = thread::spawn(move || {
        let start = Instant::now();
        emu.run(&s, || {
            u64::try_from(start.elapsed().as_nanos()).unwrap_or(u64::MAX)
        })?;
        std::io::Result::Ok(emu)
    });

    let jobs = [(1u8, 1234i32, -2500i32), (3, -777, 4321)];
    let mut cmd = Command::new(&python);
    cmd.arg(&script).arg(&path);
    for (d, a, b) in jobs {
        cmd.arg(format!("{d}:{a}:{b}"));
    }
    let output = cmd.output();
    stop.store(true, Ordering::Release);
    let emu = server
        .join()
        .expect("emulator thread panicked")
        .expect("emulator failed");

    let output = output.unwrap_or_else(|e| {
        panic!("cannot run {python:?} ({e}); set VALHIL_PYTHON to a Python with ticlib ({INSTALL})")
    });
    let stderr = String::from_utf8_lossy(&output.stderr);
    if output.status.code() == Some(3) {
        panic!("{python:?} lacks ticlib/pyserial: {INSTALL}\n{stderr}");
    }
    assert!(output.status.success(), "ticlib_check.py failed: {stderr}");
    let report: serde_json::Value =
        serde_json::from_slice(&output.stdout).expect("ticlib_check.py prints JSON");

    for (dev, first, last) in jobs {
        let r = &report[dev.to_string()];
        let board = emu.bus().board(dev).expect("board");
        let int = |k: &str| {
            r[k].as_i64()
                .unwrap_or_else(|| panic!("device {dev}: {k} missing in {r}"))
        };
        // What ticlib saw…
        assert_eq!(
            int("state_before"),
            4,
            "device {dev}: soft error (safe start) at first"
        );
        assert_eq!(int("first_position"), i64::from(first), "device {dev}: {r}");
        assert_eq!(int("final_position"), i64::from(last), "device {dev}: {r}");
        assert_eq!(int("target_position"), i64::from(last));
        assert_eq!(int("operation_state"), 10);
        assert_eq!(int("error_status"), 0);
        assert_eq!(int("misc_flags") & i64::from(MiscFlags::ENERGIZED), 1);
        assert_eq!(int("planning_mode"), 1);
        assert_eq!(int("current_velocity"), 0);
        assert_eq!(int("max_speed"), 100_000_000);
        assert_eq!(int("max_acceleration"), 10_000_000);
        assert_eq!(int("max_deceleration"), 10_000_000);
        assert_eq!(int("vin_voltage"), 12_000);
        assert_eq!(int("setting_device_number"), i64::from(dev));
        assert_eq!(int("setting_command_timeout"), 1000);
        assert!(
            int("polls_final") < 2000,
            "device {dev} never reached {last}"
        );
        // …is what the emulator holds.
        assert_eq!(board.current_position(), last);
        assert_eq!(board.target_position(), last);
        assert_eq!(board.max_speed(), 100_000_000);
        assert_eq!(board.max_accel(), 10_000_000);
        assert!(board.error_status().is_empty(), "{}", board.error_status());
        assert!(int("uptime_ms") as u64 <= board.time_ns() / 1_000_000);
        assert_eq!(emu.bus().decoder(dev).expect("decoder").stats().errors, 0);
    }
    for idle in [0u8, 2] {
        let board = emu.bus().board(idle).expect("board");
        assert_eq!(
            board.current_position(),
            0,
            "device {idle} was not addressed"
        );
        assert!(
            board
                .error_status()
                .contains(ErrorBits::SAFE_START_VIOLATION)
        );
    }
    assert_eq!(emu.bus().stats().collisions, 0);
}
