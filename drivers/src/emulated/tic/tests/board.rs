//! The emulated board: safe start, motion limits, command timeout, errors, variables.

use std::time::Duration;

use proptest::prelude::*;

use crate::emulated::tic::{EmulatedTic, EmulatedTicConfig, TICK_NS};
use crate::tic::protocol::*;

fn ms(n: u64) -> Duration {
    Duration::from_millis(n)
}

fn running(cfg: EmulatedTicConfig) -> EmulatedTic {
    let mut t = EmulatedTic::new(cfg);
    t.handle(&Command::Energize);
    t.handle(&Command::ExitSafeStart);
    assert_eq!(t.operation_state(), OperationState::Normal);
    t
}

fn read(t: &mut EmulatedTic, (offset, len): (u8, u8)) -> Vec<u8> {
    t.handle(&Command::BlockRead {
        kind: BlockKind::Variable,
        offset,
        len,
    })
    .expect("block reads answer")
}

#[test]
fn power_up_state_is_safe_start() {
    let t = EmulatedTic::new(EmulatedTicConfig::default());
    assert_eq!(t.operation_state(), OperationState::SoftError);
    assert_eq!(t.error_status(), ErrorBits(ErrorBits::SAFE_START_VIOLATION));
    assert!(!t.misc_flags().contains(MiscFlags::ENERGIZED));
    assert!(t.misc_flags().contains(MiscFlags::POSITION_UNCERTAIN));
}

#[test]
fn motion_needs_energize_and_exit_safe_start() {
    for sequence in [
        vec![],
        vec![Command::Energize],
        vec![Command::ExitSafeStart, Command::Deenergize],
    ] {
        let mut t = EmulatedTic::new(EmulatedTicConfig::default());
        for c in &sequence {
            t.handle(c);
        }
        t.handle(&Command::SetTargetPosition(50));
        t.advance(ms(500));
        assert_eq!(t.current_position(), 0, "moved after {sequence:?}");
        assert_ne!(t.operation_state(), OperationState::Normal);
    }
    // At power-up "intentionally de-energized" is clear (user's guide 5.4), so exit safe
    // start alone starts the board.
    let mut t = EmulatedTic::new(EmulatedTicConfig::default());
    t.handle(&Command::ExitSafeStart);
    assert_eq!(t.operation_state(), OperationState::Normal);
    // Exit safe start, then energize within the 200 ms window: normal.
    let mut t = EmulatedTic::new(EmulatedTicConfig::default());
    t.handle(&Command::Deenergize);
    t.handle(&Command::ExitSafeStart);
    t.advance(ms(199));
    t.handle(&Command::Energize);
    assert_eq!(t.operation_state(), OperationState::Normal);
    // …but not after it.
    let mut t = EmulatedTic::new(EmulatedTicConfig::default());
    t.handle(&Command::Deenergize);
    t.handle(&Command::ExitSafeStart);
    t.advance(ms(200));
    t.handle(&Command::Energize);
    assert_eq!(t.operation_state(), OperationState::SoftError);
}

#[test]
fn a_move_is_trapezoidal_and_ends_exactly_on_target() {
    let cfg = EmulatedTicConfig {
        max_speed: 20_000_000, // 2000 steps/s
        max_accel: 400_000,    // 4000 steps/s²
        max_decel: 800_000,    // 8000 steps/s²
        command_timeout_ms: 0,
        ..EmulatedTicConfig::default()
    };
    let mut t = running(cfg);
    t.handle(&Command::SetTargetPosition(3000));
    let h = TICK_NS as f64 * 1e-9;
    let (mut v_prev, mut peak, mut ticks) = (0.0f64, 0.0f64, 0u32);
    let mut cruise_ticks = 0;
    while t.current_position() != 3000 || t.velocity_steps_s() != 0.0 {
        t.advance(ms(1));
        ticks += 1;
        let v = t.velocity_steps_s();
        if t.current_position() == 3000 {
            assert_eq!(v, 0.0, "the counter reaches the target only on arrival");
        }
        let dv = v - v_prev;
        assert!(dv <= 4000.0 * h + 1e-9, "accel limit broken: {dv}");
        assert!(
            dv >= -8000.0 * h * 1.01,
            "decel limit broken: {dv} at {ticks}"
        );
        assert!(v <= 2000.0 + 1e-9);
        if (v - 2000.0).abs() < 1e-9 {
            cruise_ticks += 1;
        }
        peak = peak.max(v);
        v_prev = v;
        assert!(ticks < 5000, "never arrived");
    }
    assert_eq!(peak, 2000.0);
    assert!(cruise_ticks > 0, "reaches the cruise speed");
    // Ideal: 0.5 s up (500 steps), 0.25 s down (250 steps), 2250 steps at 2000/s = 1.125 s.
    assert!((1870..=1885).contains(&ticks), "{ticks} ticks");
    assert_eq!(t.current_position(), 3000);
    assert_eq!(t.planning_mode(), PlanningMode::TargetPosition);
}

#[test]
fn reversing_mid_move_decelerates_first() {
    let cfg = EmulatedTicConfig {
        command_timeout_ms: 0,
        ..EmulatedTicConfig::default()
    };
    let mut t = running(cfg);
    t.handle(&Command::SetTargetPosition(10_000));
    t.advance(ms(400)); // 160 steps/s after 0.4 s at 400 steps/s²
    let v = t.velocity_steps_s();
    assert!((v - 160.0).abs() < 1e-6, "{v}");
    t.handle(&Command::SetTargetPosition(-10_000));
    t.advance(ms(100));
    assert!((t.velocity_steps_s() - 120.0).abs() < 1e-6);
}

#[test]
fn command_timeout_stops_the_motor_and_needs_exit_safe_start() {
    let mut t = running(EmulatedTicConfig::default());
    t.handle(&Command::SetTargetVelocity(1_000_000)); // 100 steps/s
    for _ in 0..20 {
        t.advance(ms(900));
        t.handle(&Command::ResetCommandTimeout);
    }
    assert_eq!(t.operation_state(), OperationState::Normal);
    assert!(t.error_status().is_empty());
    let moved = t.current_position();
    assert!(moved > 1700, "{moved}");
    t.advance(ms(1001));
    assert!(t.error_status().contains(ErrorBits::COMMAND_TIMEOUT));
    assert!(t.error_status().contains(ErrorBits::SAFE_START_VIOLATION));
    assert_eq!(t.operation_state(), OperationState::SoftError);
    assert_eq!(t.stats().command_timeouts, 1);
    t.advance(ms(2000));
    assert_eq!(t.velocity_steps_s(), 0.0, "decelerated to hold");
    let stopped = t.current_position();
    t.handle(&Command::ResetCommandTimeout);
    t.advance(ms(500));
    assert_eq!(t.current_position(), stopped, "safe start still holds it");
    assert_eq!(t.error_status(), ErrorBits(ErrorBits::SAFE_START_VIOLATION));
    t.handle(&Command::ExitSafeStart);
    t.advance(ms(500));
    assert!(
        t.current_position() > stopped,
        "resumes the remembered velocity"
    );
}

#[test]
fn timeout_disabled_never_fires() {
    let mut t = running(EmulatedTicConfig {
        command_timeout_ms: 0,
        ..EmulatedTicConfig::default()
    });
    t.advance(Duration::from_secs(120));
    assert_eq!(t.operation_state(), OperationState::Normal);
}

#[test]
fn deenergize_stops_and_flags() {
    let mut t = running(EmulatedTicConfig::default());
    t.handle(&Command::SetTargetVelocity(-2_000_000));
    t.advance(ms(300));
    t.handle(&Command::Deenergize);
    assert_eq!(t.operation_state(), OperationState::Deenergized);
    assert!(!t.misc_flags().contains(MiscFlags::ENERGIZED));
    let p = t.current_position();
    t.advance(ms(300));
    assert_eq!(t.current_position(), p);
    let e = t.error_status();
    assert!(e.contains(ErrorBits::INTENTIONALLY_DEENERGIZED | ErrorBits::SAFE_START_VIOLATION));
}

#[test]
fn enter_safe_start_and_serial_errors_stop_the_motor() {
    let mut t = running(EmulatedTicConfig::default());
    t.handle(&Command::EnterSafeStart);
    assert_eq!(t.operation_state(), OperationState::SoftError);
    let mut t = running(EmulatedTicConfig::default());
    t.advance(ms(300)); // past the exit-safe-start window
    t.serial_format_error(&crate::tic::FormatError::StrayDataByte(0));
    assert_eq!(t.operation_state(), OperationState::SoftError);
    assert!(t.error_status().contains(ErrorBits::SERIAL_ERROR));
    assert!(t.errors_occurred().contains(ErrorBits::SERIAL_FORMAT));
    // Set target position clears the serial error; safe start still needs an exit.
    t.handle(&Command::SetTargetPosition(5));
    assert_eq!(t.error_status(), ErrorBits(ErrorBits::SAFE_START_VIOLATION));
    t.handle(&Command::ExitSafeStart);
    assert_eq!(t.operation_state(), OperationState::Normal);
    // disable_safe_start: a serial error clears with the next target.
    let mut t = running(EmulatedTicConfig {
        disable_safe_start: true,
        ..EmulatedTicConfig::default()
    });
    t.serial_format_error(&crate::tic::FormatError::StrayDataByte(0));
    t.handle(&Command::SetTargetPosition(5));
    assert_eq!(t.operation_state(), OperationState::Normal);
}

#[test]
fn variables_sit_at_the_real_offsets() {
    let mut t = running(EmulatedTicConfig::default());
    t.handle(&Command::SetMaxSpeed(3_000_000));
    t.handle(&Command::SetMaxAcceleration(50)); // below 100 → 100
    t.handle(&Command::SetMaxDeceleration(0)); // 0 → same as accel
    t.handle(&Command::HaltAndSetPosition(-1234));
    t.handle(&Command::SetTargetPosition(-1000));
    t.advance(ms(10));
    assert_eq!(read(&mut t, var::OPERATION_STATE), [10]);
    assert_eq!(read(&mut t, var::MISC_FLAGS), [MiscFlags::ENERGIZED]);
    assert_eq!(read(&mut t, var::ERROR_STATUS), [0, 0]);
    assert_eq!(read(&mut t, var::PLANNING_MODE), [1]);
    assert_eq!(read(&mut t, var::TARGET_POSITION), (-1000i32).to_le_bytes());
    assert_eq!(read(&mut t, var::MAX_SPEED), 3_000_000u32.to_le_bytes());
    assert_eq!(read(&mut t, var::MAX_ACCELERATION), 100u32.to_le_bytes());
    assert_eq!(read(&mut t, var::MAX_DECELERATION), 100u32.to_le_bytes());
    assert_eq!(
        read(&mut t, var::CURRENT_POSITION),
        t.current_position().to_le_bytes()
    );
    assert_eq!(read(&mut t, var::UPTIME), 10u32.to_le_bytes());
    assert_eq!(read(&mut t, var::VIN_VOLTAGE), 12_000u16.to_le_bytes());
    assert_eq!(
        read(&mut t, var::INPUT_STATE),
        [InputState::Position.to_u8()]
    );
    // A 15-byte block from 0 matches the individual reads.
    let block = read(&mut t, (0x00, 15));
    assert_eq!(&block[0x0A..0x0E], &(-1000i32).to_le_bytes());
    // Beyond the modelled block the answer is zeros, never a panic.
    assert_eq!(read(&mut t, (0xFA, 15)), vec![0; 15]);
    let settings = t
        .handle(&Command::BlockRead {
            kind: BlockKind::Setting,
            offset: setting::COMMAND_TIMEOUT.0,
            len: 2,
        })
        .expect("answer");
    assert_eq!(settings, 1000u16.to_le_bytes());
}

#[test]
fn errors_occurred_is_cleared_by_a2() {
    let mut t = EmulatedTic::new(EmulatedTicConfig::default());
    t.advance(ms(1500)); // timeout
    let clear = Command::BlockRead {
        kind: BlockKind::VariableAndClearErrors,
        offset: var::ERRORS_OCCURRED.0,
        len: 4,
    };
    let first = t.handle(&clear).expect("answer");
    let bits = ErrorBits(u32::from_le_bytes(first.try_into().expect("4 bytes")));
    assert!(bits.contains(ErrorBits::COMMAND_TIMEOUT | ErrorBits::SAFE_START_VIOLATION));
    t.handle(&Command::Energize);
    t.handle(&Command::ExitSafeStart);
    t.handle(&clear);
    assert_eq!(t.handle(&clear).expect("answer"), [0, 0, 0, 0]);
}

#[test]
fn halt_and_set_position_and_homing_redefine_the_counter() {
    let cfg = EmulatedTicConfig {
        reverse_limit_steps: Some(-300),
        command_timeout_ms: 0,
        homing_speed_towards: 5_000_000,
        homing_speed_away: 1_000_000,
        ..EmulatedTicConfig::default()
    };
    let mut t = running(cfg);
    t.handle(&Command::HaltAndSetPosition(1000));
    assert!(!t.misc_flags().contains(MiscFlags::POSITION_UNCERTAIN));
    assert_eq!((t.current_position(), t.physical_position()), (1000, 0.0));
    t.handle(&Command::GoHome(HomeDirection::Reverse));
    assert!(
        t.misc_flags()
            .contains(MiscFlags::HOMING_ACTIVE | MiscFlags::POSITION_UNCERTAIN)
    );
    let mut ticks = 0;
    while t.misc_flags().contains(MiscFlags::HOMING_ACTIVE) {
        t.advance(ms(1));
        ticks += 1;
        assert!(ticks < 10_000, "homing never ended");
    }
    assert_eq!(t.current_position(), 0);
    assert!(!t.misc_flags().contains(MiscFlags::POSITION_UNCERTAIN));
    // Home is just past the switch: physical −300 plus the last step away.
    assert!(
        (t.physical_position() + 300.0).abs() < 1.0,
        "{}",
        t.physical_position()
    );
    assert_eq!(t.planning_mode(), PlanningMode::Off);
    // The reverse limit blocks motion into it.
    t.handle(&Command::SetTargetPosition(-50));
    t.advance(ms(2000));
    assert!(t.current_position() >= -1, "{}", t.current_position());
    assert!(t.misc_flags().contains(MiscFlags::REVERSE_LIMIT_ACTIVE));
}

proptest! {
    #[test]
    fn trajectory_does_not_depend_on_how_time_is_sliced(
        chunks in proptest::collection::vec(0u64..40_000_000, 1..60),
        target in -5000i32..5000,
    ) {
        let cfg = EmulatedTicConfig { command_timeout_ms: 0, ..EmulatedTicConfig::default() };
        let mut a = running(cfg.clone());
        let mut b = running(cfg);
        a.handle(&Command::SetTargetPosition(target));
        b.handle(&Command::SetTargetPosition(target));
        let total: u64 = chunks.iter().sum();
        for c in &chunks {
            a.advance_ns(*c);
        }
        b.advance_ns(total);
        prop_assert_eq!(a.current_position(), b.current_position());
        prop_assert_eq!(a.velocity_steps_s(), b.velocity_steps_s());
        prop_assert_eq!(a.time_ns(), b.time_ns());
    }

    #[test]
    fn any_command_sequence_keeps_the_board_sane(
        cmds in proptest::collection::vec((crate::tic::tests::any_command(), 0u64..50_000_000), 0..40),
    ) {
        let mut t = EmulatedTic::new(EmulatedTicConfig::default());
        for (c, dt) in &cmds {
            let resp = t.handle(c);
            prop_assert_eq!(resp.map(|r| r.len()).unwrap_or(0), c.response_len());
            t.advance_ns(*dt);
            prop_assert!(t.velocity_steps_s().abs() <= 50_000.0 + 1e-6);
            prop_assert!(t.max_accel() >= MIN_ACCELERATION);
            let normal = t.operation_state() == OperationState::Normal;
            prop_assert_eq!(normal, t.error_status().is_empty());
        }
    }
}
