//! Unit tests of the Tic module.

mod codec;
mod decoder;
mod driver;

use proptest::prelude::*;

use super::protocol::{BlockKind, Command, HomeDirection, Protocol};

/// Any encodable command.
pub(crate) fn any_command() -> impl Strategy<Value = Command> {
    let block = (
        prop_oneof![
            Just(BlockKind::Variable),
            Just(BlockKind::VariableAndClearErrors),
            Just(BlockKind::Setting)
        ],
        any::<u8>(),
        1u8..=15,
    )
        .prop_map(|(kind, offset, len)| Command::BlockRead { kind, offset, len });
    prop_oneof![
        any::<i32>().prop_map(Command::SetTargetPosition),
        any::<i32>().prop_map(Command::SetTargetVelocity),
        any::<i32>().prop_map(Command::HaltAndSetPosition),
        Just(Command::HaltAndHold),
        Just(Command::GoHome(HomeDirection::Reverse)),
        Just(Command::GoHome(HomeDirection::Forward)),
        Just(Command::ResetCommandTimeout),
        Just(Command::Deenergize),
        Just(Command::Energize),
        Just(Command::ExitSafeStart),
        Just(Command::EnterSafeStart),
        Just(Command::Reset),
        Just(Command::ClearDriverError),
        any::<u32>().prop_map(Command::SetMaxSpeed),
        any::<u32>().prop_map(Command::SetStartingSpeed),
        any::<u32>().prop_map(Command::SetMaxAcceleration),
        any::<u32>().prop_map(Command::SetMaxDeceleration),
        (0u8..=127).prop_map(Command::SetStepMode),
        (0u8..=127).prop_map(Command::SetCurrentLimit),
        (0u8..=127).prop_map(Command::SetDecayMode),
        (0u8..=127).prop_map(Command::SetAgcOption),
        block,
    ]
}

/// Compact or Pololu with any 7-bit device number.
pub(crate) fn any_protocol() -> impl Strategy<Value = Protocol> {
    prop_oneof![
        Just(Protocol::Compact),
        (0u8..=127).prop_map(Protocol::Pololu)
    ]
}
