//! Controller side of the ESCs: [`EscDriver`] commands four ESCs over DroneCAN and tracks what
//! they report.
//!
//! - **Commands.** [`EscDriver::set_speeds`] takes rotor speeds in rad/s in motor order
//!   (M1..M4) and broadcasts one `uavcan.equipment.esc.RPMCommand` (rpm = ω·60/2π, rounded)
//!   or `RawCommand` (ω / `raw_max_speed_rad_s` · 8191, rounded, clamped to ±8191), the
//!   array index being the ESC index of [`EscDriverConfig::motor_esc_index`]. The driver
//!   sends at most [`EscDriverConfig::command_rate_hz`]: a setpoint given between two slots
//!   is kept and sent by the next [`EscDriver::tick`] that finds a slot due (never repeated:
//!   an ESC that stops hearing from the controller must time out). [`EscDriver::disarm`]
//!   sends zeros at once.
//! - **Status.** Every `esc.Status` from the node configured for a motor
//!   ([`EscDriverConfig::status_node_ids`]) updates that motor's [`EscTelemetry`], stamped
//!   with the `now_ns` of the [`EscDriver::tick`] that read it; `NodeStatus` of those nodes
//!   gives their health, mode and uptime. [`EscDriver::esc_health`] calls an ESC lost when
//!   its last status is older than [`EscDriverConfig::status_timeout_ms`].
//! - **Own NodeStatus** at 1 Hz (health OK, mode operational, uptime since the first tick).
//! - **Services**: the driver's node answers `uavcan.protocol.GetNodeInfo` as
//!   [`ESC_DRIVER_NODE_NAME`] (a [`NodeServices`] without parameters), so `valhil can nodes`
//!   and DroneCAN tools name it; service frames never reach the message decoder.
//! - Frames that fail to reassemble or decode are dropped and counted in
//!   [`EscDriver::rx_stats`]; nothing on the receive path panics.
//!
//! Time is the caller's: every call takes a monotonic `now_ns`, so tests are deterministic.
//!
//! ```
//! use valhil_drivers::can::loopback::LoopbackBus;
//! use valhil_drivers::emulated::escs::{EmulatedEscConfig, EmulatedEscs};
//! use valhil_drivers::esc::{EscDriver, EscDriverConfig, EscHealth};
//!
//! let hub = LoopbackBus::new("doc-esc", 256);
//! let mut plant_bus = hub.participant();
//! let mut driver = EscDriver::new(hub.participant(), EscDriverConfig::default()).unwrap();
//! let mut escs = EmulatedEscs::new(EmulatedEscConfig::default()).unwrap();
//!
//! let t = 1_000_000_000;
//! driver.set_speeds([400.0; 4], t).unwrap();             // RPMCommand, 3820 rpm
//! escs.poll(&mut plant_bus, t).unwrap();                  // the ESCs hear it...
//! let w = escs.commanded_rad_s(t);
//! assert!((w[0] - 400.0).abs() < 0.06);                   // ...within rpm rounding
//! escs.set_measured_rad_s(w);
//! escs.poll(&mut plant_bus, t + 20_000_000).unwrap();     // and report at 50 Hz
//! driver.tick(t + 20_000_000).unwrap();
//! assert_eq!(driver.esc_status(0).unwrap().rpm, 3820);
//! assert_eq!(driver.esc_health(t + 20_000_000)[0], EscHealth::Ok);
//! ```

#![warn(missing_docs)]

mod config;

pub use config::{CommandKind, EscDriverConfig};

use std::f64::consts::PI;

use crate::can::{CanBus, CanError, CanFrame};
use crate::config::{ConfigError, Schedule, ms_to_ns, node_id, period_ns};
use crate::dronecan::node_services::{NodeIdentity, NodeServices, ParamTable, ServiceEvent};
use crate::dronecan::{
    Decoder, ErrorReason, Frames, Health, KnownMessage, MAX_ESCS, Mode, NodeId, NodeStatus,
    Priority, Publisher, RawCommand, ReassemblerConfig, RpmCommand, RxStats,
};
use valhil_controllers::MOTOR_COUNT;

/// Priority of ESC commands.
pub const COMMAND_PRIORITY: Priority = Priority::HIGH;
/// The name the driver's node answers to `GetNodeInfo`.
pub const ESC_DRIVER_NODE_NAME: &str = "org.valhil.actuators";

/// Priority of `NodeStatus`.
pub const NODE_STATUS_PRIORITY: Priority = Priority::LOWEST;
/// Period of the driver's own `NodeStatus` (ns).
pub const NODE_STATUS_PERIOD_NS: u64 = 1_000_000_000;
/// Most frames one [`EscDriver::tick`] reads, so a flooded bus cannot stall the caller.
pub const MAX_FRAMES_PER_TICK: usize = 1024;
/// Largest RPM an `RPMCommand` carries (`int18`).
pub const RPM_MAX: i32 = 131_071;

/// Rotor speed (rad/s) in RPM, rounded to the nearest integer and clamped to `int18`.
///
/// ```
/// use valhil_drivers::esc::{rad_s_to_rpm, rpm_to_rad_s};
/// assert_eq!(rad_s_to_rpm(2.0 * std::f64::consts::PI), 60);
/// assert!((rpm_to_rad_s(60) - 2.0 * std::f64::consts::PI).abs() < 1e-12);
/// ```
pub fn rad_s_to_rpm(speed_rad_s: f64) -> i32 {
    let rpm = (speed_rad_s * 60.0 / (2.0 * PI)).round();
    if rpm.is_nan() {
        0
    } else {
        rpm.clamp(-f64::from(RPM_MAX) - 1.0, f64::from(RPM_MAX)) as i32
    }
}

/// RPM in rad/s.
pub fn rpm_to_rad_s(rpm: i32) -> f64 {
    f64::from(rpm) * 2.0 * PI / 60.0
}

/// Rotor speed (rad/s) as a raw setpoint: `ω / max_speed_rad_s · 8191`, rounded, clamped to
/// `[-8191, 8191]`.
///
/// ```
/// use valhil_drivers::esc::{rad_s_to_raw, raw_to_rad_s};
/// assert_eq!(rad_s_to_raw(250.0, 500.0), 4096);
/// assert_eq!(rad_s_to_raw(900.0, 500.0), 8191);
/// assert!((raw_to_rad_s(8191, 500.0) - 500.0).abs() < 1e-12);
/// ```
pub fn rad_s_to_raw(speed_rad_s: f64, max_speed_rad_s: f64) -> i16 {
    let v = (speed_rad_s / max_speed_rad_s * f64::from(RawCommand::CMD_MAX)).round();
    if v.is_nan() {
        0
    } else {
        v.clamp(
            -f64::from(RawCommand::CMD_MAX),
            f64::from(RawCommand::CMD_MAX),
        ) as i16
    }
}

/// A raw setpoint as rotor speed (rad/s), `-8192` saturating to `-max_speed_rad_s`.
pub fn raw_to_rad_s(cmd: i16, max_speed_rad_s: f64) -> f64 {
    let c = cmd.max(-RawCommand::CMD_MAX);
    f64::from(c) / f64::from(RawCommand::CMD_MAX) * max_speed_rad_s
}

/// Why the driver failed.
#[derive(Debug, thiserror::Error)]
pub enum EscError {
    /// The configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The bus failed.
    #[error(transparent)]
    Can(#[from] CanError),
    /// A rotor speed is not finite; nothing was sent.
    #[error("rotor speed of motor M{} is {value} rad/s, not a finite number", motor + 1)]
    InvalidSpeed {
        /// Motor index (0 = M1).
        motor: usize,
        /// The value given.
        value: f64,
    },
}

/// What one ESC last reported (`uavcan.equipment.esc.Status`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EscTelemetry {
    /// ESC index the status carried.
    pub esc_index: u8,
    /// Node that sent it.
    pub node_id: u8,
    /// Speed in RPM.
    pub rpm: i32,
    /// Supply voltage (V).
    pub voltage_v: f32,
    /// Current (A).
    pub current_a: f32,
    /// Temperature (K).
    pub temperature_k: f32,
    /// Error count.
    pub error_count: u32,
    /// Instant demand, percent of maximum power.
    pub power_rating_pct: u8,
    /// `now_ns` of the tick that received it.
    pub received_ns: u64,
}

impl EscTelemetry {
    /// Speed in rad/s.
    pub fn speed_rad_s(&self) -> f64 {
        rpm_to_rad_s(self.rpm)
    }
}

/// What an ESC node last said in its `NodeStatus`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NodeInfo {
    /// The node.
    pub node_id: u8,
    /// Its status.
    pub status: NodeStatus,
    /// `now_ns` of the tick that received it.
    pub received_ns: u64,
}

/// Link state of one ESC, from the age of its last status.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EscHealth {
    /// No status received yet.
    NoStatus,
    /// Fresh status, and its node reports health OK (or has sent no `NodeStatus`).
    Ok,
    /// Fresh status, but its node reports a warning, error or critical health.
    Degraded(Health),
    /// The last status is older than the timeout.
    Lost {
        /// Age of the last status (ns).
        age_ns: u64,
    },
}

impl EscHealth {
    /// True for [`EscHealth::Ok`] and [`EscHealth::Degraded`]: the ESC is talking.
    pub fn is_alive(&self) -> bool {
        matches!(self, Self::Ok | Self::Degraded(_))
    }
}

/// The last command sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SentCommand {
    /// Its type.
    pub kind: CommandKind,
    /// The setpoint of each motor (RPM or raw units), motor order.
    pub motor_values: [i32; MOTOR_COUNT],
    /// When it was sent (`now_ns`).
    pub sent_ns: u64,
}

/// Event counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct EscDriverCounters {
    /// Commands sent (including disarms).
    pub commands_sent: u64,
    /// `set_speeds` calls that found no slot due and left their setpoint pending.
    pub commands_deferred: u64,
    /// Pending setpoints replaced by a newer one before they could be sent.
    pub commands_superseded: u64,
    /// `esc.Status` messages accepted.
    pub status_received: u64,
    /// `esc.Status` messages ignored: unmapped ESC index or not from the configured node.
    pub status_ignored: u64,
    /// `NodeStatus` messages accepted from the configured ESC nodes.
    pub node_status_received: u64,
    /// Own `NodeStatus` messages sent.
    pub node_status_sent: u64,
}

/// What one [`EscDriver::tick`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TickReport {
    /// Frames read from the bus.
    pub frames_received: usize,
    /// A pending command was sent.
    pub command_sent: bool,
    /// The own `NodeStatus` was sent.
    pub node_status_sent: bool,
}

/// The ESC driver on one bus; see the [module docs](self).
pub struct EscDriver<B: CanBus> {
    bus: B,
    config: EscDriverConfig,
    status_timeout_ns: u64,
    publisher: Publisher,
    decoder: Decoder,
    command_schedule: Schedule,
    command_early_ns: u64,
    pending: Option<[f64; MOTOR_COUNT]>,
    last_command: Option<SentCommand>,
    node_status_schedule: Schedule,
    started_ns: Option<u64>,
    escs: [Option<EscTelemetry>; MOTOR_COUNT],
    nodes: [Option<NodeInfo>; MOTOR_COUNT],
    counters: EscDriverCounters,
    services: NodeServices,
}

impl<B: CanBus> std::fmt::Debug for EscDriver<B> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EscDriver")
            .field("bus", &self.bus.name())
            .field("config", &self.config)
            .field("escs", &self.escs)
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

impl<B: CanBus> EscDriver<B> {
    /// A driver on `bus`; fails when the configuration is invalid.
    pub fn new(bus: B, config: EscDriverConfig) -> Result<Self, EscError> {
        config.validate("esc")?;
        let own: NodeId = node_id("esc.node_id".into(), config.node_id)?;
        let period = period_ns(config.command_rate_hz);
        Ok(Self {
            bus,
            status_timeout_ns: ms_to_ns(config.status_timeout_ms),
            publisher: Publisher::new(own),
            decoder: Decoder::new(ReassemblerConfig::default()),
            command_schedule: Schedule::new(period),
            // A quarter period of slack absorbs caller jitter; the long-run rate stays capped.
            command_early_ns: period / 4,
            pending: None,
            last_command: None,
            node_status_schedule: Schedule::new(NODE_STATUS_PERIOD_NS),
            started_ns: None,
            escs: [None; MOTOR_COUNT],
            nodes: [None; MOTOR_COUNT],
            counters: EscDriverCounters::default(),
            services: NodeServices::new(
                own,
                NodeIdentity::new(ESC_DRIVER_NODE_NAME).with_unique_id({
                    let mut id = *b"valhil-actuator\0";
                    id[15] = own.get();
                    id
                }),
                ParamTable::default(),
            ),
            config,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &EscDriverConfig {
        &self.config
    }

    /// The bus.
    pub fn bus(&self) -> &B {
        &self.bus
    }

    /// The bus, mutably (e.g. to send other traffic through the same participant).
    pub fn bus_mut(&mut self) -> &mut B {
        &mut self.bus
    }

    /// Gives the bus back.
    pub fn into_bus(self) -> B {
        self.bus
    }

    /// Sets the rotor speeds (rad/s, motor order M1..M4) and sends them if a command slot is
    /// due; otherwise they stay pending for the next [`tick`](Self::tick). Returns whether a
    /// command went out. A non-finite speed is refused and nothing changes.
    pub fn set_speeds(
        &mut self,
        speeds_rad_s: [f64; MOTOR_COUNT],
        now_ns: u64,
    ) -> Result<bool, EscError> {
        if let Some((motor, &value)) = speeds_rad_s
            .iter()
            .enumerate()
            .find(|(_, v)| !v.is_finite())
        {
            return Err(EscError::InvalidSpeed { motor, value });
        }
        self.started_ns.get_or_insert(now_ns);
        if self.pending.replace(speeds_rad_s).is_some() {
            self.counters.commands_superseded += 1;
        }
        let sent = self.send_pending_if_due(now_ns)?;
        if !sent {
            self.counters.commands_deferred += 1;
        }
        Ok(sent)
    }

    /// Drops the pending setpoint, if any (counted in
    /// [`EscDriverCounters::commands_superseded`]); true when there was one.
    ///
    /// For a caller that gives a fresh setpoint at every tick: a setpoint the rate limit
    /// deferred is stale by the next tick, and if [`tick`](Self::tick) sent it at the start
    /// of that tick, the tick's own fresh setpoint would find its slot taken and be deferred
    /// in turn, and so on: every command one tick late. Dropping the stale one before
    /// [`tick`](Self::tick) lets the fresh one take the slot.
    pub fn discard_pending(&mut self) -> bool {
        let had = self.pending.take().is_some();
        if had {
            self.counters.commands_superseded += 1;
        }
        had
    }

    /// Sends zero to every ESC at once (outside the rate limit) and drops any pending
    /// setpoint.
    pub fn disarm(&mut self, now_ns: u64) -> Result<(), EscError> {
        self.started_ns.get_or_insert(now_ns);
        self.pending = None;
        self.command_schedule.reset();
        self.command_schedule.due(now_ns, 0);
        self.send_command([0.0; MOTOR_COUNT], now_ns)
    }

    /// Reads every frame waiting on the bus (at most [`MAX_FRAMES_PER_TICK`]), sends the
    /// pending setpoint if its slot is due and the own `NodeStatus` once a second.
    pub fn tick(&mut self, now_ns: u64) -> Result<TickReport, EscError> {
        self.tick_with(now_ns, |_| {})
    }

    /// Like [`tick`](Self::tick), and hands every frame read to `on_frame` as well (to share
    /// one bus participant with, say, a [`crate::sensors::SensorReader`]).
    pub fn tick_with(
        &mut self,
        now_ns: u64,
        mut on_frame: impl FnMut(&CanFrame),
    ) -> Result<TickReport, EscError> {
        self.started_ns.get_or_insert(now_ns);
        let mut report = TickReport::default();
        while report.frames_received < MAX_FRAMES_PER_TICK {
            let Some(frame) = self.bus.try_recv()? else {
                break;
            };
            report.frames_received += 1;
            on_frame(&frame);
            self.handle_frame(&frame, now_ns);
        }
        self.decoder.expire(now_ns);
        self.services.expire(now_ns);
        self.services.flush(&mut self.bus)?;
        report.command_sent = self.send_pending_if_due(now_ns)?;
        if self.node_status_schedule.due(now_ns, 0) {
            let uptime_s = now_ns.saturating_sub(self.started_ns.unwrap_or(now_ns)) / 1_000_000_000;
            let status = NodeStatus {
                uptime_sec: u32::try_from(uptime_s).unwrap_or(u32::MAX),
                health: Health::Ok,
                mode: Mode::Operational,
                ..NodeStatus::default()
            };
            let frames = self.publisher.publish(&status, NODE_STATUS_PRIORITY);
            self.send_frames(&frames)?;
            self.counters.node_status_sent += 1;
            report.node_status_sent = true;
        }
        Ok(report)
    }

    /// Takes one frame received at `now_ns` (what [`tick`](Self::tick) does with each frame
    /// it reads; public for callers that read the bus themselves). Never panics.
    pub fn handle_frame(&mut self, frame: &CanFrame, now_ns: u64) {
        let uptime_s = now_ns.saturating_sub(self.started_ns.unwrap_or(now_ns)) / 1_000_000_000;
        let own = NodeStatus {
            uptime_sec: u32::try_from(uptime_s).unwrap_or(u32::MAX),
            health: Health::Ok,
            mode: Mode::Operational,
            ..NodeStatus::default()
        };
        if self.services.handle_frame(frame, now_ns, &own) != ServiceEvent::NotService {
            return;
        }
        let Ok(Some(received)) = self.decoder.push(frame, now_ns) else {
            return;
        };
        let source = received.id.source().map(NodeId::get);
        match received.message {
            KnownMessage::EscStatus(s) => {
                let motor = self
                    .config
                    .motor_esc_index
                    .iter()
                    .position(|&i| i == s.esc_index);
                let accepted = motor
                    .filter(|&m| source.is_some() && source == self.config.status_node_of_motor(m));
                match (accepted, source) {
                    (Some(m), Some(node)) => {
                        if let Some(slot) = self.escs.get_mut(m) {
                            *slot = Some(EscTelemetry {
                                esc_index: s.esc_index,
                                node_id: node,
                                rpm: s.rpm,
                                voltage_v: s.voltage_v,
                                current_a: s.current_a,
                                temperature_k: s.temperature_k,
                                error_count: s.error_count,
                                power_rating_pct: s.power_rating_pct,
                                received_ns: now_ns,
                            });
                        }
                        self.counters.status_received += 1;
                    }
                    _ => self.counters.status_ignored += 1,
                }
            }
            KnownMessage::NodeStatus(status) => {
                let Some(node) = source else { return };
                if let Some(i) = self.config.status_node_ids.iter().position(|&n| n == node)
                    && let Some(slot) = self.nodes.get_mut(i)
                {
                    *slot = Some(NodeInfo {
                        node_id: node,
                        status,
                        received_ns: now_ns,
                    });
                    self.counters.node_status_received += 1;
                }
            }
            _ => {}
        }
    }

    /// The last status of motor `motor` (0 = M1), if any.
    pub fn esc_status(&self, motor: usize) -> Option<&EscTelemetry> {
        self.escs.get(motor).and_then(Option::as_ref)
    }

    /// The last status of every motor.
    pub fn esc_statuses(&self) -> [Option<EscTelemetry>; MOTOR_COUNT] {
        self.escs
    }

    /// The last `NodeStatus` of a configured ESC node.
    pub fn node_status(&self, node_id: u8) -> Option<&NodeInfo> {
        self.nodes.iter().flatten().find(|n| n.node_id == node_id)
    }

    /// Link state of every motor's ESC at `now_ns`: lost when the last status is older than
    /// the status timeout; degraded when its node's fresh `NodeStatus` (within the DroneCAN
    /// offline timeout of 3 s) reports a health other than OK.
    pub fn esc_health(&self, now_ns: u64) -> [EscHealth; MOTOR_COUNT] {
        std::array::from_fn(|m| {
            let Some(t) = self.escs[m] else {
                return EscHealth::NoStatus;
            };
            let age_ns = now_ns.saturating_sub(t.received_ns);
            if age_ns > self.status_timeout_ns {
                return EscHealth::Lost { age_ns };
            }
            let offline_ns = u64::from(NodeStatus::OFFLINE_TIMEOUT_MS) * 1_000_000;
            match self.node_status(t.node_id) {
                Some(n)
                    if n.status.health != Health::Ok
                        && now_ns.saturating_sub(n.received_ns) <= offline_ns =>
                {
                    EscHealth::Degraded(n.status.health)
                }
                _ => EscHealth::Ok,
            }
        })
    }

    /// True when every ESC is [alive](EscHealth::is_alive) at `now_ns`.
    pub fn all_alive(&self, now_ns: u64) -> bool {
        self.esc_health(now_ns).iter().all(EscHealth::is_alive)
    }

    /// The last command sent.
    pub fn last_command(&self) -> Option<&SentCommand> {
        self.last_command.as_ref()
    }

    /// The setpoint waiting for its slot, if any.
    pub fn pending_speeds_rad_s(&self) -> Option<[f64; MOTOR_COUNT]> {
        self.pending
    }

    /// Event counters.
    pub fn counters(&self) -> &EscDriverCounters {
        &self.counters
    }

    /// Receive counters of the DroneCAN decoder (frames, transfers, each error reason).
    pub fn rx_stats(&self) -> &RxStats {
        self.decoder.stats()
    }

    /// Frames dropped as malformed: every decoder error except unknown data types (traffic
    /// of other nodes this driver does not decode).
    pub fn malformed_frames(&self) -> u64 {
        let s = self.decoder.stats();
        s.total_errors() - s.count(ErrorReason::UnknownDataType)
    }

    fn send_pending_if_due(&mut self, now_ns: u64) -> Result<bool, EscError> {
        let Some(speeds) = self.pending else {
            return Ok(false);
        };
        if !self.command_schedule.due(now_ns, self.command_early_ns) {
            return Ok(false);
        }
        self.pending = None;
        self.send_command(speeds, now_ns)?;
        Ok(true)
    }

    fn send_command(
        &mut self,
        speeds_rad_s: [f64; MOTOR_COUNT],
        now_ns: u64,
    ) -> Result<(), EscError> {
        let len = self.config.command_len();
        let mut motor_values = [0i32; MOTOR_COUNT];
        let frames = match self.config.command {
            CommandKind::Rpm => {
                let mut rpm = [0i32; MAX_ESCS];
                for (m, &w) in speeds_rad_s.iter().enumerate() {
                    motor_values[m] = rad_s_to_rpm(w);
                    if let Some(slot) = rpm.get_mut(usize::from(self.config.motor_esc_index[m])) {
                        *slot = motor_values[m];
                    }
                }
                let cmd = RpmCommand::from_slice(&rpm[..len]).unwrap_or_default();
                self.publisher.publish(&cmd, COMMAND_PRIORITY)
            }
            CommandKind::Raw => {
                let mut raw = [0i16; MAX_ESCS];
                for (m, &w) in speeds_rad_s.iter().enumerate() {
                    let v = rad_s_to_raw(w, self.config.raw_max_speed_rad_s);
                    motor_values[m] = i32::from(v);
                    if let Some(slot) = raw.get_mut(usize::from(self.config.motor_esc_index[m])) {
                        *slot = v;
                    }
                }
                let cmd = RawCommand::from_slice(&raw[..len]).unwrap_or_default();
                self.publisher.publish(&cmd, COMMAND_PRIORITY)
            }
        };
        self.send_frames(&frames)?;
        self.counters.commands_sent += 1;
        self.last_command = Some(SentCommand {
            kind: self.config.command,
            motor_values,
            sent_ns: now_ns,
        });
        Ok(())
    }

    fn send_frames(&mut self, frames: &Frames) -> Result<(), EscError> {
        for f in frames {
            self.bus.send(f)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
