//! The driver and the emulated boards over a real pseudo-terminal pair.
//!
//! The emulator thread runs on a simulated clock that only this test moves, and every clock
//! step follows a read (a barrier: its answer proves every earlier byte was executed), so the
//! positions read back are exact and compared with a reference board fed the same commands at
//! the same emulated times.

use std::io::{Read, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread;
use std::time::Duration;

use valhil_drivers::emulated::tic::{EmulatedTic, EmulatedTicConfig, TicBus, TicPtyEmulator};
use valhil_drivers::tic::protocol::{Command, Protocol, var};
use valhil_drivers::tic::{OperationState, SharedPort, TicDriver, TicDriverConfig, open_serial};

const MS: u64 = 1_000_000;

fn driver_cfg(device: Option<u8>) -> TicDriverConfig {
    TicDriverConfig {
        device_number: device,
        // Generous: the emulator thread shares 2 cores with builds; no assertion is on time.
        response_timeout_ms: 5000,
        ..TicDriverConfig::default()
    }
}

struct Running {
    clock: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    handle: thread::JoinHandle<std::io::Result<TicPtyEmulator>>,
}

fn spawn(mut emu: TicPtyEmulator) -> Running {
    let clock = Arc::new(AtomicU64::new(0));
    let stop = Arc::new(AtomicBool::new(false));
    let (c, s) = (clock.clone(), stop.clone());
    let handle = thread::spawn(move || {
        emu.run(&s, || c.load(Ordering::SeqCst))?;
        Ok(emu)
    });
    Running {
        clock,
        stop,
        handle,
    }
}

impl Running {
    fn finish(self) -> TicPtyEmulator {
        self.stop.store(true, Ordering::Release);
        self.handle
            .join()
            .expect("emulator thread panicked")
            .expect("emulator failed")
    }
}

#[test]
fn drivers_share_a_pty_line_and_track_a_reference_board() {
    let base = EmulatedTicConfig::default();
    let emu = TicPtyEmulator::new(TicBus::with_devices(4, base.clone())).expect("pty pair");
    let path = emu.slave_path().to_string_lossy().into_owned();
    let run = spawn(emu);
    let line = SharedPort::new(open_serial(&path, 115_200).expect("open slave"));
    let mut arm1 = TicDriver::new(line.clone(), driver_cfg(Some(1))).expect("config");
    let mut arm3 = TicDriver::new(line.clone(), driver_cfg(Some(3))).expect("config");
    let mut reference = EmulatedTic::new(EmulatedTicConfig {
        device_number: 1,
        ..base
    });

    // t = 0: start board 1 (0.01 m/s = 2000 steps/s, 0.05 m/s² = 10 000 steps/s²).
    arm1.energize_and_exit_safe_start().expect("sent");
    arm1.set_max_speed_m_s(0.01).expect("sent");
    arm1.set_max_accel_m_s2(0.05).expect("sent");
    arm1.set_max_decel_m_s2(0.05).expect("sent");
    arm1.set_target_arm_m(0.25).expect("sent");
    for c in [
        Command::Energize,
        Command::ExitSafeStart,
        Command::SetMaxSpeed(20_000_000),
        Command::SetMaxAcceleration(1_000_000),
        Command::SetMaxDeceleration(1_000_000),
        Command::SetTargetPosition(10_000),
    ] {
        reference.handle(&c);
    }
    assert_eq!(
        arm1.read_operation_state().expect("read"),
        OperationState::Normal
    );

    let mut t = 0;
    let mut mid_move_checked = false;
    for _ in 0..20 {
        t += 300 * MS;
        run.clock.store(t, Ordering::SeqCst);
        reference.advance_to_ns(t);
        arm1.reset_command_timeout().expect("sent");
        reference.handle(&Command::ResetCommandTimeout);
        let steps = arm1.read_position_steps().expect("read");
        assert_eq!(steps, reference.current_position(), "at {} ms", t / MS);
        mid_move_checked |= steps != 0 && steps != 10_000;
    }
    assert!(mid_move_checked, "saw the arm between its end points");
    assert!((arm1.read_arm_m().expect("read") - 0.25).abs() < 1e-12);
    // Board 3 heard nothing addressed to it: still in safe start, unmoved.
    assert_eq!(arm3.read_position_steps().expect("read"), 0);
    assert_eq!(
        arm3.read_operation_state().expect("read"),
        OperationState::SoftError
    );
    let stats = (arm1.stats(), arm3.stats());
    drop((arm1, arm3, line));

    let emu = run.finish();
    let board = emu.bus().board(1).expect("board 1");
    assert_eq!(board.current_position(), 10_000);
    assert_eq!(board.time_ns(), t);
    assert_eq!(emu.bus().stats().collisions, 0);
    for s in [stats.0, stats.1] {
        assert_eq!(
            (s.timeouts, s.short_reads, s.garbled, s.io_errors),
            (0, 0, 0, 0)
        );
    }
    assert_eq!(stats.0.responses, 22);
}

#[test]
fn compact_protocol_on_a_single_board_line() {
    let emu = TicPtyEmulator::new(TicBus::with_devices(1, EmulatedTicConfig::default()))
        .expect("pty pair");
    let path = emu.slave_path().to_string_lossy().into_owned();
    let run = spawn(emu);
    let port = open_serial(&path, 9600).expect("open slave");
    let mut arm = TicDriver::new(port, driver_cfg(None)).expect("config");
    arm.energize_and_exit_safe_start().expect("sent");
    arm.set_target_arm_m(0.2001).expect("sent"); // 20 steps at 200 steps/s, 400 steps/s²
    assert_eq!(arm.read_status().expect("read").target_position_steps, 20);
    run.clock.store(600 * MS, Ordering::SeqCst);
    assert!((arm.read_arm_m().expect("read") - 0.2001).abs() < 1e-12);
    assert!((arm.read_max_speed_m_s().expect("read") - 0.001).abs() < 1e-12);
    drop(arm);
    run.finish();
}

#[test]
fn poll_serves_the_line_deterministically_in_one_thread() {
    let mut emu = TicPtyEmulator::new(TicBus::with_devices(2, EmulatedTicConfig::default()))
        .expect("pty pair");
    let mut port = open_serial(&emu.slave_path().to_string_lossy(), 9600).expect("open slave");
    let mut wire = Vec::new();
    for c in [
        Command::ExitSafeStart,
        Command::HaltAndSetPosition(-7),
        Command::get_variable(var::CURRENT_POSITION),
    ] {
        c.encode(Protocol::Pololu(1), &mut wire).expect("encodable");
    }
    port.write_all(&wire).expect("write");
    // The bytes are in the pty already: one poll executes them and writes the answer.
    let mut received = emu.poll(0).expect("poll");
    for _ in 0..100 {
        if received == wire.len() {
            break;
        }
        // Only if the kernel delivered part of it: wait for the rest.
        received += emu.service(Duration::from_millis(50), || 0).expect("poll");
    }
    assert_eq!(received, wire.len());
    let mut answer = [0u8; 4];
    serialport::SerialPort::set_timeout(&mut port, Duration::from_secs(5)).expect("timeout");
    port.read_exact(&mut answer).expect("answer");
    assert_eq!(i32::from_le_bytes(answer), -7);
    emu.poll(1500 * MS).expect("poll");
    let board = emu.bus().board(1).expect("board 1");
    assert_eq!(board.time_ns(), 1500 * MS);
    assert!(
        board
            .error_status()
            .contains(valhil_drivers::tic::ErrorBits::COMMAND_TIMEOUT)
    );
}
