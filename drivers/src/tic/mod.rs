//! Pololu Tic stepper controllers (T825 / T834 / 36v4) over TTL serial: the arm actuators
//! of the VAL quadrotor.
//!
//! - [`protocol`]: pure codec (compact and Pololu protocols, 7-bit data encoding, variable
//!   offsets, error bits);
//! - [`decoder`]: streaming device-side decoder, robust to garbage and split reads;
//! - [`transport`]: the [`BytePort`] trait (serial ports, shared ports, in-memory double);
//! - [`driver`]: [`TicDriver`], one per board, in SI units.
//!
//! The emulated boards (the board state machine, several boards sharing a line, the pty
//! server) are emulated devices and live in [`crate::emulated::tic`].

pub mod decoder;
pub mod driver;
pub mod protocol;
pub mod transport;

pub use decoder::{DecodeEvent, Decoder, DecoderStats, FormatError, Frame};
pub use driver::{Device, DriverStats, TicDriver, TicDriverConfig, TicError, TicStatus};
pub use protocol::{
    Command, ErrorBits, HomeDirection, MiscFlags, OperationState, PlanningMode, Protocol,
};
pub use transport::{BytePort, ExchangeOutcome, MemoryPort, SharedPort, open_serial};

#[cfg(test)]
pub(crate) mod tests;
