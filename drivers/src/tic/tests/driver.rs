//! The driver over in-memory ports: conversions, exchanges, failures as typed errors.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::emulated::tic::{EmulatedTicConfig, TicBus};
use crate::tic::driver::{Device, TicDriver, TicDriverConfig, TicError};
use crate::tic::protocol::*;
use crate::tic::transport::{MemoryPort, SharedPort};

type Bus = Arc<Mutex<TicBus>>;

fn bus(n: usize) -> Bus {
    Arc::new(Mutex::new(TicBus::with_devices(
        n,
        EmulatedTicConfig::default(),
    )))
}

fn bus_port(bus: &Bus) -> MemoryPort {
    let b = bus.clone();
    MemoryPort::with_responder(move |bytes| b.lock().expect("bus lock").receive(bytes))
}

fn advance(bus: &Bus, d: Duration) {
    bus.lock().expect("bus lock").advance(d);
}

fn cfg(device: Option<u8>) -> TicDriverConfig {
    TicDriverConfig {
        device_number: device,
        ..TicDriverConfig::default()
    }
}

#[test]
fn arm_length_round_trip_through_the_emulated_board() {
    let bus = bus(1);
    let mut tic = TicDriver::new(bus_port(&bus), cfg(Some(0))).expect("valid config");
    tic.energize_and_exit_safe_start().expect("sent");
    tic.set_max_speed_m_s(0.01).expect("sent"); // 2000 steps/s
    tic.set_max_accel_m_s2(0.05).expect("sent"); // 10 000 steps/s²
    // The Tic keeps its deceleration (here 400 steps/s²) unless told otherwise.
    tic.set_max_decel_m_s2(0.05).expect("sent");
    tic.set_target_arm_m(0.25).expect("sent"); // 10 000 steps
    for _ in 0..10 {
        advance(&bus, Duration::from_millis(600));
        tic.reset_command_timeout().expect("sent");
    }
    assert_eq!(tic.read_position_steps().expect("read"), 10_000);
    assert!((tic.read_arm_m().expect("read") - 0.25).abs() < 1e-12);
    assert!((tic.read_target_arm_m().expect("read") - 0.25).abs() < 1e-12);
    assert!((tic.read_max_speed_m_s().expect("read") - 0.01).abs() < 1e-12);
    assert_eq!(
        tic.read_operation_state().expect("read"),
        OperationState::Normal
    );
    assert!(tic.read_error_status().expect("read").is_empty());
    let status = tic.read_status().expect("read");
    assert_eq!(status.planning_mode, PlanningMode::TargetPosition);
    assert_eq!(status.target_position_steps, 10_000);
    assert!(status.misc_flags.contains(MiscFlags::ENERGIZED));
    let board = bus.lock().expect("bus lock");
    let t = board.board(0).expect("board 0");
    assert_eq!(
        (t.max_speed(), t.max_accel(), t.max_decel()),
        (20_000_000, 1_000_000, 1_000_000)
    );
    assert_eq!(tic.stats().timeouts + tic.stats().short_reads, 0);
}

#[test]
fn unit_conversions_put_the_right_numbers_on_the_wire() {
    let mut tic = TicDriver::new(MemoryPort::new(), cfg(None)).expect("valid config");
    tic.set_target_arm_m(0.2).expect("sent");
    tic.set_max_speed_m_s(0.0025).expect("sent"); // 500 steps/s = 5 000 000
    tic.set_max_accel_m_s2(0.01).expect("sent"); // 2000 steps/s² = 200 000
    tic.set_max_decel_m_s2(0.0).expect("sent");
    tic.halt_and_set_arm_m(0.3).expect("sent"); // 20 000 steps
    tic.set_target_velocity_m_s(-0.001).expect("sent"); // −200 steps/s = −2 000 000
    let mut want = Vec::new();
    for c in [
        Command::SetTargetPosition(0),
        Command::SetMaxSpeed(5_000_000),
        Command::SetMaxAcceleration(200_000),
        Command::SetMaxDeceleration(0),
        Command::HaltAndSetPosition(20_000),
        Command::SetTargetVelocity(-2_000_000),
    ] {
        c.encode(Protocol::Compact, &mut want).expect("encodable");
    }
    assert_eq!(tic.port_mut().written, want);
    assert_eq!(tic.arm_m_from_steps(-40_000), 0.0);
}

#[test]
fn out_of_range_values_are_refused_before_the_wire() {
    let mut tic = TicDriver::new(MemoryPort::new(), cfg(Some(7))).expect("valid config");
    for bad in [0.19, 0.31, f64::NAN, f64::INFINITY] {
        let e = tic.set_target_arm_m(bad).expect_err("out of range");
        assert!(
            matches!(
                e,
                TicError::OutOfRange {
                    device: Device(Some(7)),
                    ..
                }
            ),
            "{e}"
        );
    }
    assert!(tic.set_max_speed_m_s(-0.1).is_err());
    assert!(tic.set_max_speed_m_s(1.0e3).is_err()); // > 50 kHz
    assert!(tic.set_target_velocity_m_s(-1.0e3).is_err());
    assert!(tic.set_max_accel_m_s2(1.0e9).is_err());
    assert!(tic.port_mut().written.is_empty());
    let msg = tic.set_target_arm_m(0.5).expect_err("range").to_string();
    assert_eq!(msg, "Tic #7: arm length (m): 0.5 outside 0.2..=0.3");
}

#[test]
fn config_is_validated_and_strict() {
    for bad in [
        TicDriverConfig {
            device_number: Some(128),
            ..cfg(None)
        },
        TicDriverConfig {
            steps_per_m: 0.0,
            ..cfg(None)
        },
        TicDriverConfig {
            arm_min_m: 0.3,
            arm_max_m: 0.2,
            ..cfg(None)
        },
        TicDriverConfig {
            steps_per_m: 1e12,
            ..cfg(None)
        },
    ] {
        let e = TicDriver::new(MemoryPort::new(), bad).expect_err("invalid");
        assert!(matches!(e, TicError::Config { .. }), "{e}");
    }
    let json = r#"{"device_number":3,"steps_per_m":1000.0,"zero_offset_steps":5,
        "arm_min_m":0.2,"arm_max_m":0.3,"response_timeout_ms":20}"#;
    let c: TicDriverConfig = serde_json::from_str(json).expect("parses");
    assert_eq!((c.device_number, c.zero_offset_steps), (Some(3), 5));
    let typo = json.replace("steps_per_m", "steps_per_metre");
    assert!(serde_json::from_str::<TicDriverConfig>(&typo).is_err());
}

#[test]
fn silence_short_answers_and_extra_bytes_are_typed_errors() {
    // Nothing answers.
    let mut tic = TicDriver::new(MemoryPort::new(), cfg(Some(2))).expect("valid config");
    let e = tic.read_arm_m().expect_err("timeout");
    assert!(matches!(
        e,
        TicError::Timeout {
            device: Device(Some(2)),
            what: "read current position",
            ..
        }
    ));
    assert_eq!(
        e.to_string(),
        "Tic #2: read current position: no response within 50 ms"
    );
    assert_eq!(tic.stats().timeouts, 1);

    // Half an answer.
    let port = MemoryPort::with_responder(|_| vec![1, 2]);
    let mut tic = TicDriver::new(port, cfg(Some(2))).expect("valid config");
    let e = tic.read_position_steps().expect_err("short");
    assert!(
        matches!(
            e,
            TicError::ShortResponse {
                got: 2,
                expected: 4,
                ..
            }
        ),
        "{e}"
    );
    assert_eq!(tic.stats().short_reads, 1);

    // An answer with garbage after it.
    let port = MemoryPort::with_responder(|_| vec![1, 2, 3, 4, 0xEE, 0xEE]);
    let mut tic = TicDriver::new(port, cfg(Some(2))).expect("valid config");
    let e = tic.read_position_steps().expect_err("garbled");
    assert!(matches!(e, TicError::Garbled { extra: 2, .. }), "{e}");
    assert_eq!(tic.stats().garbled, 1);
}

#[test]
fn stale_input_is_discarded_and_split_reads_reassembled() {
    let bus = bus(1);
    let mut port = bus_port(&bus);
    port.queue(&[0x55, 0xAA, 0x01]); // left over from an earlier, abandoned exchange
    port.max_chunk = Some(1); // every read returns one byte
    let mut tic = TicDriver::new(port, cfg(Some(0))).expect("valid config");
    tic.halt_and_set_position_steps(-123_456).expect("sent");
    assert_eq!(tic.read_position_steps().expect("read"), -123_456);
    assert_eq!(tic.stats().stale_bytes, 3);
    assert_eq!(tic.stats().responses, 1);
}

#[test]
fn several_drivers_share_one_port_by_device_number() {
    let bus = bus(4);
    let shared = SharedPort::new(bus_port(&bus));
    let mut drivers: Vec<_> = (0..4u8)
        .map(|d| TicDriver::new(shared.clone(), cfg(Some(d))).expect("valid config"))
        .collect();
    for (i, tic) in drivers.iter_mut().enumerate() {
        tic.energize_and_exit_safe_start().expect("sent");
        tic.set_max_speed_m_s(0.01).expect("sent");
        tic.set_target_arm_m(0.2 + 0.0001 * (i as f64 + 1.0))
            .expect("sent");
    }
    advance(&bus, Duration::from_millis(900));
    for (i, tic) in drivers.iter_mut().enumerate() {
        let steps = tic.read_position_steps().expect("read");
        assert_eq!(steps, 20 * (i as i32 + 1), "board {i}");
    }
    // Go home on a board without limit switches runs until stopped, flagged as homing.
    drivers[0].go_home(HomeDirection::Reverse).expect("sent");
    assert!(
        drivers[0]
            .read_misc_flags()
            .expect("read")
            .contains(MiscFlags::HOMING_ACTIVE)
    );
    assert!(
        !drivers[1]
            .read_misc_flags()
            .expect("read")
            .contains(MiscFlags::HOMING_ACTIVE)
    );
    drivers[1].deenergize().expect("sent");
    assert_eq!(
        drivers[1].read_operation_state().expect("read"),
        OperationState::Deenergized
    );
    drivers[2].enter_safe_start().expect("sent");
    let e = drivers[2].read_error_status().expect("read");
    assert!(e.contains(ErrorBits::SAFE_START_VIOLATION));
    let occurred = drivers[3].read_and_clear_errors_occurred().expect("read");
    assert!(
        occurred.contains(ErrorBits::SAFE_START_VIOLATION),
        "since power-up: {occurred}"
    );
    assert!(
        drivers[3]
            .read_and_clear_errors_occurred()
            .expect("read")
            .is_empty()
    );
}
