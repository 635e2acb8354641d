//! Boards sharing one line: addressing, compact broadcast, read collisions, garbage.

use std::time::Duration;

use crate::emulated::tic::EmulatedTicConfig;
use crate::emulated::tic::TicBus;
use crate::tic::protocol::*;

fn wire(cmds: &[(Command, Protocol)]) -> Vec<u8> {
    cmds.iter()
        .flat_map(|(c, p)| c.to_bytes(*p).expect("encodable"))
        .collect()
}

fn cfg() -> EmulatedTicConfig {
    EmulatedTicConfig {
        command_timeout_ms: 0,
        ..EmulatedTicConfig::default()
    }
}

#[test]
fn pololu_packets_reach_only_their_board() {
    let mut bus = TicBus::with_devices(4, cfg());
    let out = bus.receive(&wire(&[
        (Command::Energize, Protocol::Pololu(2)),
        (Command::ExitSafeStart, Protocol::Pololu(2)),
        (Command::SetTargetPosition(40), Protocol::Pololu(2)),
        (Command::SetTargetPosition(99), Protocol::Pololu(9)), // nobody
    ]));
    assert!(out.is_empty());
    bus.advance(Duration::from_secs(1));
    let positions: Vec<i32> = bus.boards().map(|t| t.current_position()).collect();
    assert_eq!(positions, [0, 0, 40, 0]);
    let op = Command::get_variable(var::OPERATION_STATE);
    let states: Vec<u8> = (0..4)
        .flat_map(|d| bus.receive(&op.to_bytes(Protocol::Pololu(d)).expect("encodable")))
        .collect();
    assert_eq!(states, [4, 4, 10, 4]);
    assert_eq!(bus.stats().collisions, 0);
}

#[test]
fn compact_commands_reach_every_board_and_reads_collide() {
    let mut bus = TicBus::with_devices(3, cfg());
    bus.receive(&wire(&[
        (Command::Energize, Protocol::Compact),
        (Command::ExitSafeStart, Protocol::Compact),
        (Command::HaltAndSetPosition(0b1100), Protocol::Pololu(0)),
        (Command::HaltAndSetPosition(0b1010), Protocol::Pololu(1)),
        (Command::HaltAndSetPosition(0b1110), Protocol::Pololu(2)),
    ]));
    assert!(
        bus.boards()
            .all(|t| t.operation_state() == OperationState::Normal)
    );
    // All three answer at once; a wired-AND line carries the AND of the answers.
    let out = bus.receive(&wire(&[(
        Command::get_variable(var::CURRENT_POSITION),
        Protocol::Compact,
    )]));
    assert_eq!(out, 0b1000i32.to_le_bytes());
    assert_eq!(bus.stats().collisions, 1);
}

#[test]
fn garbage_reaches_every_board_but_a_broken_packet_only_its_own() {
    let mut bus = TicBus::with_devices(2, cfg());
    bus.receive(&[0x11]);
    assert!(
        bus.boards()
            .all(|t| t.error_status().contains(ErrorBits::SERIAL_ERROR))
    );
    let mut bus = TicBus::with_devices(2, cfg());
    // Set target position for device 1, cut short by the next command byte.
    bus.receive(&[0xAA, 1, 0x60, 0x01, 0x02, 0x8C]);
    let serial: Vec<bool> = bus
        .boards()
        .map(|t| t.error_status().contains(ErrorBits::SERIAL_ERROR))
        .collect();
    assert_eq!(serial, [false, true]);
    let d0 = bus.decoder(0).expect("board 0").stats();
    assert_eq!((d0.foreign_packets, d0.errors, d0.frames), (1, 0, 1));
}
