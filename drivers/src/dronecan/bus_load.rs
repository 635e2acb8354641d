//! Bus load estimates: frames per second and bits per second of periodic DroneCAN traffic,
//! from the frames the codec really produces and [`CanFrame::wire_bits`] (extended frames,
//! worst-case bit stuffing, interframe space included).
//!
//! [`crate::emulated::sensors::bus_load`] and [`esc_bus_load`] give the traffic of the
//! emulated sensors and of the ESC loop at their configured rates. This module sits with the
//! DroneCAN codec because it counts the frames that codec produces; [`esc_bus_load`] reads the
//! ESC driver's and the emulated ESCs' configurations (their rates and node IDs) for that.
//!
//! ```
//! use valhil_drivers::dronecan::bus_load::esc_bus_load;
//! use valhil_drivers::emulated::escs::EmulatedEscConfig;
//! use valhil_drivers::esc::EscDriverConfig;
//! let load = esc_bus_load(&EscDriverConfig::default(), &EmulatedEscConfig::default());
//! println!("{load}");
//! assert!(load.frames_per_s() > 1000.0);
//! ```

#![warn(missing_docs)]

use std::fmt;

use crate::can::CanFrame;
use crate::dronecan::{
    EscStatus, Message, NodeId, NodeStatus, Priority, RawCommand, RpmCommand, TransferId,
    encode_message,
};
use crate::emulated::escs::EmulatedEscConfig;
use crate::esc::{CommandKind, EscDriverConfig};
use valhil_controllers::MOTOR_COUNT;

/// Bit rate the percentages refer to: 1 Mbit/s.
pub const ONE_MBIT_PER_S: f64 = 1_000_000.0;

/// One periodic message.
#[derive(Debug, Clone, PartialEq)]
pub struct TrafficItem {
    /// What it is.
    pub name: String,
    /// Sending node.
    pub source_node: u8,
    /// Transfers per second.
    pub rate_hz: f64,
    /// Frames per transfer.
    pub frames_per_transfer: usize,
    /// Wire bits per transfer (sum over its frames).
    pub bits_per_transfer: u32,
}

impl TrafficItem {
    /// The traffic of `msg` sent by `source_node` at `rate_hz`.
    pub fn of<M: Message>(name: &str, source_node: u8, rate_hz: f64, msg: &M) -> Self {
        let frames = match NodeId::new(source_node.clamp(1, NodeId::MAX)) {
            Ok(node) => encode_message(msg, node, Priority::MEDIUM, TransferId::default()),
            Err(_) => Default::default(),
        };
        Self::from_frames(name, source_node, rate_hz, &frames)
    }

    /// The traffic of one transfer made of `frames`, at `rate_hz`.
    pub fn from_frames(name: &str, source_node: u8, rate_hz: f64, frames: &[CanFrame]) -> Self {
        Self {
            name: name.to_string(),
            source_node,
            rate_hz,
            frames_per_transfer: frames.len(),
            bits_per_transfer: frames.iter().map(CanFrame::wire_bits).sum(),
        }
    }

    /// Frames per second.
    pub fn frames_per_s(&self) -> f64 {
        self.rate_hz * self.frames_per_transfer as f64
    }

    /// Bits per second.
    pub fn bits_per_s(&self) -> f64 {
        self.rate_hz * f64::from(self.bits_per_transfer)
    }
}

/// A set of periodic messages sharing one bus.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct BusLoad {
    /// The messages.
    pub items: Vec<TrafficItem>,
}

impl BusLoad {
    /// Adds a message.
    pub fn push(&mut self, item: TrafficItem) {
        self.items.push(item);
    }

    /// Adds every message of `other`.
    pub fn extend(&mut self, other: BusLoad) {
        self.items.extend(other.items);
    }

    /// Frames per second.
    pub fn frames_per_s(&self) -> f64 {
        self.items.iter().map(TrafficItem::frames_per_s).sum()
    }

    /// Bits per second.
    pub fn bits_per_s(&self) -> f64 {
        self.items.iter().map(TrafficItem::bits_per_s).sum()
    }

    /// Load in percent of `bitrate_bit_s`.
    pub fn percent_of(&self, bitrate_bit_s: f64) -> f64 {
        100.0 * self.bits_per_s() / bitrate_bit_s
    }

    /// Load in percent of 1 Mbit/s.
    pub fn percent_of_1mbit(&self) -> f64 {
        self.percent_of(ONE_MBIT_PER_S)
    }
}

impl fmt::Display for BusLoad {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{:<24} {:>4} {:>8} {:>7} {:>9} {:>10} {:>7}",
            "message", "node", "rate Hz", "frames", "frames/s", "bit/s", "% 1M"
        )?;
        for i in &self.items {
            writeln!(
                f,
                "{:<24} {:>4} {:>8.1} {:>7} {:>9.0} {:>10.0} {:>6.2}%",
                i.name,
                i.source_node,
                i.rate_hz,
                i.frames_per_transfer,
                i.frames_per_s(),
                i.bits_per_s(),
                100.0 * i.bits_per_s() / ONE_MBIT_PER_S
            )?;
        }
        write!(
            f,
            "{:<24} {:>4} {:>8} {:>7} {:>9.0} {:>10.0} {:>6.2}%",
            "total",
            "",
            "",
            "",
            self.frames_per_s(),
            self.bits_per_s(),
            self.percent_of_1mbit()
        )
    }
}

/// The ESC loop's traffic: the driver's commands at `command_rate_hz` and its `NodeStatus`,
/// and the emulated (or real, configured alike) ESCs' `esc.Status` per ESC at
/// `status_rate_hz` and their nodes' `NodeStatus`.
pub fn esc_bus_load(driver: &EscDriverConfig, escs: &EmulatedEscConfig) -> BusLoad {
    let mut load = BusLoad::default();
    let len = driver.command_len();
    let cmd = match driver.command {
        CommandKind::Rpm => TrafficItem::of(
            "esc.RPMCommand",
            driver.node_id,
            driver.command_rate_hz,
            &RpmCommand::from_slice(&vec![0; len]).unwrap_or_default(),
        ),
        CommandKind::Raw => TrafficItem::of(
            "esc.RawCommand",
            driver.node_id,
            driver.command_rate_hz,
            &RawCommand::from_slice(&vec![0; len]).unwrap_or_default(),
        ),
    };
    load.push(cmd);
    load.push(TrafficItem::of(
        "NodeStatus (driver)",
        driver.node_id,
        1.0,
        &NodeStatus::default(),
    ));
    for m in 0..MOTOR_COUNT {
        load.push(TrafficItem::of(
            &format!("esc.Status (M{})", m + 1),
            escs.node_of_motor(m),
            escs.status_rate_hz,
            &EscStatus::default(),
        ));
    }
    for n in 0..escs.node_count() {
        load.push(TrafficItem::of(
            "NodeStatus (ESC)",
            escs.node_of_motor(n),
            1.0,
            &NodeStatus::default(),
        ));
    }
    load
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn item_arithmetic() {
        // A NodeStatus is one frame of 7 + 1 bytes: 67 + 64 + stuffing (54 + 64 - 1) / 4 = 160.
        let i = TrafficItem::of("n", 1, 2.0, &NodeStatus::default());
        assert_eq!((i.frames_per_transfer, i.bits_per_transfer), (1, 160));
        assert_eq!(i.bits_per_s(), 320.0);
        let mut l = BusLoad::default();
        l.push(i.clone());
        l.push(i);
        assert_eq!(l.frames_per_s(), 4.0);
        assert!((l.percent_of_1mbit() - 0.064).abs() < 1e-12);
        assert!(l.to_string().contains("total"));
    }

    #[test]
    fn esc_traffic_frame_counts() {
        let load = esc_bus_load(&EscDriverConfig::default(), &EmulatedEscConfig::default());
        // RPMCommand of 4: 72 bits = 9 bytes + CRC = 2 frames; esc.Status 14 bytes + CRC = 3.
        assert_eq!(load.items[0].frames_per_transfer, 2);
        assert_eq!(load.items[2].frames_per_transfer, 3);
        let raw = EscDriverConfig {
            command: CommandKind::Raw,
            ..Default::default()
        };
        let load = esc_bus_load(&raw, &EmulatedEscConfig::default());
        assert_eq!(load.items[0].frames_per_transfer, 1); // 56 bits: one frame
    }
}
