//! Controller side: one [`TicDriver`] per Tic board, in SI units (arm length in metres).

use std::fmt;
use std::io;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::protocol::{
    Command, EncodeError, ErrorBits, HomeDirection, MAX_ACCELERATION_LIMIT, MAX_SPEED_LIMIT,
    MiscFlags, OperationState, PlanningMode, Protocol, var,
};
use super::transport::BytePort;

/// Configuration of one board's driver.
///
/// Arm length converts to Tic position as `steps = zero_offset_steps + arm_m * steps_per_m`
/// (rounded to the nearest microstep); a negative `steps_per_m` flips the direction.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TicDriverConfig {
    /// Pololu-protocol device number (0..=127), or `None` for the compact protocol (one
    /// board per port).
    pub device_number: Option<u8>,
    /// Microsteps per metre of arm travel.
    pub steps_per_m: f64,
    /// Tic position (microsteps) corresponding to an arm length of 0 m.
    pub zero_offset_steps: i32,
    /// Shortest arm length the driver will command, m.
    pub arm_min_m: f64,
    /// Longest arm length the driver will command, m.
    pub arm_max_m: f64,
    /// How long to wait for a response, ms.
    pub response_timeout_ms: u64,
}

impl Default for TicDriverConfig {
    /// Compact protocol; 200 000 microsteps/m (8 mm lead screw, 200 steps/rev, 1/8 step);
    /// position 0 at the 0.20 m inner end; arms 0.20..=0.30 m; 50 ms response timeout.
    fn default() -> Self {
        Self {
            device_number: None,
            steps_per_m: 200_000.0,
            zero_offset_steps: -40_000,
            arm_min_m: 0.20,
            arm_max_m: 0.30,
            response_timeout_ms: 50,
        }
    }
}

impl TicDriverConfig {
    /// Checks the configuration; the error says which field is wrong.
    pub fn validate(&self) -> Result<(), String> {
        if let Some(d) = self.device_number
            && d > 127
        {
            return Err(format!("device_number {d} exceeds 127"));
        }
        if !self.steps_per_m.is_finite() || self.steps_per_m == 0.0 {
            return Err(format!(
                "steps_per_m {} must be finite and non-zero",
                self.steps_per_m
            ));
        }
        if !(self.arm_min_m.is_finite() && self.arm_max_m.is_finite())
            || self.arm_min_m >= self.arm_max_m
        {
            return Err(format!(
                "arm range {}..={} m must be finite and increasing",
                self.arm_min_m, self.arm_max_m
            ));
        }
        for arm in [self.arm_min_m, self.arm_max_m] {
            let steps = f64::from(self.zero_offset_steps) + arm * self.steps_per_m;
            if steps.round() < f64::from(i32::MIN) || steps.round() > f64::from(i32::MAX) {
                return Err(format!(
                    "arm length {arm} m maps outside the i32 step range"
                ));
            }
        }
        if self.response_timeout_ms == 0 {
            return Err("response_timeout_ms must be positive".into());
        }
        Ok(())
    }

    /// The protocol the driver speaks.
    pub fn protocol(&self) -> Protocol {
        match self.device_number {
            Some(d) => Protocol::Pololu(d),
            None => Protocol::Compact,
        }
    }
}

/// Names a board in error messages: `#5` (Pololu protocol) or `compact`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Device(pub Option<u8>);

impl fmt::Display for Device {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.0 {
            Some(d) => write!(f, "#{d}"),
            None => f.write_str("compact"),
        }
    }
}

/// A driver failure, naming the board and the operation.
#[derive(Debug, thiserror::Error)]
pub enum TicError {
    /// The configuration is invalid.
    #[error("Tic {device}: invalid configuration: {reason}")]
    Config {
        /// The board.
        device: Device,
        /// What is wrong.
        reason: String,
    },
    /// The port failed.
    #[error("Tic {device}: {what}: I/O error: {source}")]
    Io {
        /// The board.
        device: Device,
        /// The operation.
        what: &'static str,
        /// The port error.
        source: io::Error,
    },
    /// Nothing came back in time.
    #[error("Tic {device}: {what}: no response within {timeout_ms} ms")]
    Timeout {
        /// The board.
        device: Device,
        /// The operation.
        what: &'static str,
        /// The timeout.
        timeout_ms: u64,
    },
    /// Part of the response came back in time.
    #[error("Tic {device}: {what}: short response, {got} of {expected} bytes")]
    ShortResponse {
        /// The board.
        device: Device,
        /// The operation.
        what: &'static str,
        /// Bytes received.
        got: usize,
        /// Bytes expected.
        expected: usize,
    },
    /// More bytes than the response came back, so which ones are the answer is unknown.
    #[error("Tic {device}: {what}: {extra} unexpected bytes after the response")]
    Garbled {
        /// The board.
        device: Device,
        /// The operation.
        what: &'static str,
        /// Extra bytes seen (and discarded).
        extra: usize,
    },
    /// A value in SI units is outside what the configuration or the Tic allows.
    #[error("Tic {device}: {what}: {value} outside {min}..={max}")]
    OutOfRange {
        /// The board.
        device: Device,
        /// The quantity.
        what: &'static str,
        /// The rejected value.
        value: f64,
        /// Lowest allowed.
        min: f64,
        /// Highest allowed.
        max: f64,
    },
    /// The command could not be encoded.
    #[error("Tic {device}: {what}: {source}")]
    Encode {
        /// The board.
        device: Device,
        /// The operation.
        what: &'static str,
        /// Why.
        source: EncodeError,
    },
}

/// Transport counts of one driver.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DriverStats {
    /// Commands written (reads included).
    pub commands: u64,
    /// Complete responses received.
    pub responses: u64,
    /// Reads with no byte back in time.
    pub timeouts: u64,
    /// Reads with part of the response back.
    pub short_reads: u64,
    /// Reads followed by unexpected extra bytes.
    pub garbled: u64,
    /// Stale bytes found waiting before a request (discarded).
    pub stale_bytes: u64,
    /// Port I/O errors.
    pub io_errors: u64,
}

/// A snapshot of the general-status and step-planning variables (one block read).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TicStatus {
    /// Operation state.
    pub operation_state: OperationState,
    /// Misc flags.
    pub misc_flags: MiscFlags,
    /// Errors currently stopping the motor.
    pub error_status: ErrorBits,
    /// Errors seen since last cleared.
    pub errors_occurred: ErrorBits,
    /// Planning mode.
    pub planning_mode: PlanningMode,
    /// Target position (microsteps; meaningful in target-position planning).
    pub target_position_steps: i32,
}

/// Driver of one Tic board over a [`BytePort`].
///
/// ```
/// use std::sync::{Arc, Mutex};
/// use std::time::Duration;
/// use valhil_drivers::emulated::tic::{EmulatedTicConfig, TicBus};
/// use valhil_drivers::tic::{MemoryPort, TicDriver, TicDriverConfig};
/// // An emulated board answering synchronously through an in-memory port.
/// let bus = Arc::new(Mutex::new(TicBus::with_devices(1, EmulatedTicConfig::default())));
/// let b = bus.clone();
/// let port = MemoryPort::with_responder(move |bytes| b.lock().unwrap().receive(bytes));
/// let cfg = TicDriverConfig { device_number: Some(0), ..TicDriverConfig::default() };
/// let mut tic = TicDriver::new(port, cfg).unwrap();
/// tic.energize_and_exit_safe_start().unwrap();
/// tic.set_target_arm_m(0.2001).unwrap(); // 20 microsteps from the 0.20 m end
/// bus.lock().unwrap().advance(Duration::from_millis(500));
/// assert!((tic.read_arm_m().unwrap() - 0.2001).abs() < 1e-9);
/// ```
#[derive(Debug)]
pub struct TicDriver<P> {
    port: P,
    cfg: TicDriverConfig,
    stats: DriverStats,
}

impl<P: BytePort> TicDriver<P> {
    /// A driver on `port`; fails on an invalid configuration.
    pub fn new(port: P, cfg: TicDriverConfig) -> Result<Self, TicError> {
        cfg.validate().map_err(|reason| TicError::Config {
            device: Device(cfg.device_number),
            reason,
        })?;
        Ok(Self {
            port,
            cfg,
            stats: DriverStats::default(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &TicDriverConfig {
        &self.cfg
    }

    /// The board, for messages.
    pub fn device(&self) -> Device {
        Device(self.cfg.device_number)
    }

    /// Transport counts so far.
    pub fn stats(&self) -> DriverStats {
        self.stats
    }

    /// The port.
    pub fn port_mut(&mut self) -> &mut P {
        &mut self.port
    }

    /// Gives the port back.
    pub fn into_port(self) -> P {
        self.port
    }

    /// Tic position (microsteps) for an arm length, checked against the configured range.
    pub fn steps_from_arm_m(&self, arm_m: f64) -> Result<i32, TicError> {
        self.check_range(
            "arm length (m)",
            arm_m,
            self.cfg.arm_min_m,
            self.cfg.arm_max_m,
        )?;
        let steps = f64::from(self.cfg.zero_offset_steps) + arm_m * self.cfg.steps_per_m;
        // In range by `validate` (the range end points map inside i32).
        Ok(steps.round() as i32)
    }

    /// Arm length (m) for a Tic position.
    pub fn arm_m_from_steps(&self, steps: i32) -> f64 {
        (f64::from(steps) - f64::from(self.cfg.zero_offset_steps)) / self.cfg.steps_per_m
    }

    fn check_range(&self, what: &'static str, v: f64, min: f64, max: f64) -> Result<(), TicError> {
        if v.is_finite() && v >= min && v <= max {
            Ok(())
        } else {
            Err(TicError::OutOfRange {
                device: self.device(),
                what,
                value: v,
                min,
                max,
            })
        }
    }

    /// Sends one command that has no response.
    pub fn send(&mut self, what: &'static str, command: Command) -> Result<(), TicError> {
        let bytes = command
            .to_bytes(self.cfg.protocol())
            .map_err(|source| TicError::Encode {
                device: self.device(),
                what,
                source,
            })?;
        self.stats.commands += 1;
        self.port.write_all(&bytes).map_err(|source| {
            self.stats.io_errors += 1;
            TicError::Io {
                device: Device(self.cfg.device_number),
                what,
                source,
            }
        })
    }

    /// Reads `N` (1..=15) bytes of variables starting at `offset`.
    pub fn read_block<const N: usize>(
        &mut self,
        what: &'static str,
        offset: u8,
    ) -> Result<[u8; N], TicError> {
        self.read_block_kind(what, super::protocol::BlockKind::Variable, offset)
    }

    fn read_block_kind<const N: usize>(
        &mut self,
        what: &'static str,
        kind: super::protocol::BlockKind,
        offset: u8,
    ) -> Result<[u8; N], TicError> {
        let device = self.device();
        let len = u8::try_from(N).unwrap_or(u8::MAX);
        let request = Command::BlockRead { kind, offset, len }
            .to_bytes(self.cfg.protocol())
            .map_err(|source| TicError::Encode {
                device,
                what,
                source,
            })?;
        let mut resp = [0u8; N];
        let timeout_ms = self.cfg.response_timeout_ms;
        self.stats.commands += 1;
        let outcome = self
            .port
            .exchange(&request, &mut resp, Duration::from_millis(timeout_ms))
            .map_err(|source| {
                self.stats.io_errors += 1;
                TicError::Io {
                    device,
                    what,
                    source,
                }
            })?;
        self.stats.stale_bytes += outcome.stale as u64;
        if outcome.got == 0 {
            self.stats.timeouts += 1;
            return Err(TicError::Timeout {
                device,
                what,
                timeout_ms,
            });
        }
        if outcome.got < N {
            self.stats.short_reads += 1;
            return Err(TicError::ShortResponse {
                device,
                what,
                got: outcome.got,
                expected: N,
            });
        }
        if outcome.trailing > 0 {
            self.stats.garbled += 1;
            return Err(TicError::Garbled {
                device,
                what,
                extra: outcome.trailing,
            });
        }
        self.stats.responses += 1;
        Ok(resp)
    }

    /// Energize, then exit safe start: the sequence that lets the motor move.
    pub fn energize_and_exit_safe_start(&mut self) -> Result<(), TicError> {
        self.send("energize", Command::Energize)?;
        self.send("exit safe start", Command::ExitSafeStart)
    }

    /// Clears the "intentionally de-energized" error.
    pub fn energize(&mut self) -> Result<(), TicError> {
        self.send("energize", Command::Energize)
    }

    /// Turns the motor current off.
    pub fn deenergize(&mut self) -> Result<(), TicError> {
        self.send("de-energize", Command::Deenergize)
    }

    /// Clears the safe-start violation (for 200 ms, time to reach the normal state).
    pub fn exit_safe_start(&mut self) -> Result<(), TicError> {
        self.send("exit safe start", Command::ExitSafeStart)
    }

    /// Stops the motor and requires a new exit-safe-start.
    pub fn enter_safe_start(&mut self) -> Result<(), TicError> {
        self.send("enter safe start", Command::EnterSafeStart)
    }

    /// Commands the arm length (m).
    pub fn set_target_arm_m(&mut self, arm_m: f64) -> Result<(), TicError> {
        let steps = self.steps_from_arm_m(arm_m)?;
        self.send("set target position", Command::SetTargetPosition(steps))
    }

    /// Commands a target position in microsteps (no range check).
    pub fn set_target_position_steps(&mut self, steps: i32) -> Result<(), TicError> {
        self.send("set target position", Command::SetTargetPosition(steps))
    }

    /// Commands a constant arm velocity (m/s, signed), sent in microsteps per 10 000 s; the
    /// Tic ramps to it at its acceleration limits and stops at nothing but limit switches.
    pub fn set_target_velocity_m_s(&mut self, velocity_m_s: f64) -> Result<(), TicError> {
        let scale = self.cfg.steps_per_m * 10_000.0;
        let max = f64::from(MAX_SPEED_LIMIT) / scale.abs();
        self.check_range("target velocity (m/s)", velocity_m_s, -max, max)?;
        let units = (velocity_m_s * scale).round() as i32;
        self.send("set target velocity", Command::SetTargetVelocity(units))
    }

    /// Sets the max arm speed (m/s), sent in microsteps per 10 000 s.
    pub fn set_max_speed_m_s(&mut self, max_speed_m_s: f64) -> Result<(), TicError> {
        let scale = self.cfg.steps_per_m.abs() * 10_000.0;
        let max = f64::from(MAX_SPEED_LIMIT) / scale;
        self.check_range("max speed (m/s)", max_speed_m_s, 0.0, max)?;
        let units = (max_speed_m_s * scale).round() as u32;
        self.send("set max speed", Command::SetMaxSpeed(units))
    }

    /// Sets the max arm acceleration (m/s²), sent in microsteps per 100 s² (the Tic treats
    /// values under 100 as 100). As on the Tic, this leaves the deceleration unchanged: see
    /// [`set_max_decel_m_s2`](Self::set_max_decel_m_s2).
    pub fn set_max_accel_m_s2(&mut self, max_accel_m_s2: f64) -> Result<(), TicError> {
        let units = self.accel_units("max acceleration (m/s²)", max_accel_m_s2)?;
        self.send("set max acceleration", Command::SetMaxAcceleration(units))
    }

    /// Sets the max arm deceleration (m/s²); 0 means "same as the acceleration".
    pub fn set_max_decel_m_s2(&mut self, max_decel_m_s2: f64) -> Result<(), TicError> {
        let units = self.accel_units("max deceleration (m/s²)", max_decel_m_s2)?;
        self.send("set max deceleration", Command::SetMaxDeceleration(units))
    }

    fn accel_units(&self, what: &'static str, a: f64) -> Result<u32, TicError> {
        let scale = self.cfg.steps_per_m.abs() * 100.0;
        self.check_range(what, a, 0.0, f64::from(MAX_ACCELERATION_LIMIT) / scale)?;
        Ok((a * scale).round() as u32)
    }

    /// Stops abruptly and declares the current arm length (m), clearing "position uncertain".
    pub fn halt_and_set_arm_m(&mut self, arm_m: f64) -> Result<(), TicError> {
        let steps = self.steps_from_arm_m(arm_m)?;
        self.send("halt and set position", Command::HaltAndSetPosition(steps))
    }

    /// Stops abruptly and declares the current position in microsteps.
    pub fn halt_and_set_position_steps(&mut self, steps: i32) -> Result<(), TicError> {
        self.send("halt and set position", Command::HaltAndSetPosition(steps))
    }

    /// Starts the homing procedure (ends with the position set to 0 microsteps, i.e. an arm
    /// length of `-zero_offset_steps / steps_per_m`).
    pub fn go_home(&mut self, direction: HomeDirection) -> Result<(), TicError> {
        self.send("go home", Command::GoHome(direction))
    }

    /// Keeps the command timeout from firing; send it more often than the Tic's timeout
    /// (1 s by default).
    pub fn reset_command_timeout(&mut self) -> Result<(), TicError> {
        self.send("reset command timeout", Command::ResetCommandTimeout)
    }

    /// Reads the current position in microsteps.
    pub fn read_position_steps(&mut self) -> Result<i32, TicError> {
        let b = self.read_block::<4>("read current position", var::CURRENT_POSITION.0)?;
        Ok(i32::from_le_bytes(b))
    }

    /// Reads the current arm length (m).
    pub fn read_arm_m(&mut self) -> Result<f64, TicError> {
        let steps = self.read_position_steps()?;
        Ok(self.arm_m_from_steps(steps))
    }

    /// Reads the target arm length (m) (meaningful in target-position planning).
    pub fn read_target_arm_m(&mut self) -> Result<f64, TicError> {
        let b = self.read_block::<4>("read target position", var::TARGET_POSITION.0)?;
        Ok(self.arm_m_from_steps(i32::from_le_bytes(b)))
    }

    /// Reads the operation state.
    pub fn read_operation_state(&mut self) -> Result<OperationState, TicError> {
        let [b] = self.read_block::<1>("read operation state", var::OPERATION_STATE.0)?;
        Ok(OperationState::from_u8(b))
    }

    /// Reads the error status (errors currently stopping the motor).
    pub fn read_error_status(&mut self) -> Result<ErrorBits, TicError> {
        let b = self.read_block::<2>("read error status", var::ERROR_STATUS.0)?;
        Ok(ErrorBits(u32::from(u16::from_le_bytes(b))))
    }

    /// Reads and clears "errors occurred".
    pub fn read_and_clear_errors_occurred(&mut self) -> Result<ErrorBits, TicError> {
        let b = self.read_block_kind::<4>(
            "read and clear errors occurred",
            super::protocol::BlockKind::VariableAndClearErrors,
            var::ERRORS_OCCURRED.0,
        )?;
        Ok(ErrorBits(u32::from_le_bytes(b)))
    }

    /// Reads the misc flags.
    pub fn read_misc_flags(&mut self) -> Result<MiscFlags, TicError> {
        let [b] = self.read_block::<1>("read misc flags", var::MISC_FLAGS.0)?;
        Ok(MiscFlags(b))
    }

    /// Reads the live max speed, converted to m/s.
    pub fn read_max_speed_m_s(&mut self) -> Result<f64, TicError> {
        let b = self.read_block::<4>("read max speed", var::MAX_SPEED.0)?;
        Ok(f64::from(u32::from_le_bytes(b)) / 10_000.0 / self.cfg.steps_per_m.abs())
    }

    /// Reads the status block (offsets 0x00..=0x0D) in one exchange.
    pub fn read_status(&mut self) -> Result<TicStatus, TicError> {
        let b = self.read_block::<14>("read status", 0x00)?;
        Ok(TicStatus {
            operation_state: OperationState::from_u8(b[0]),
            misc_flags: MiscFlags(b[1]),
            error_status: ErrorBits(u32::from(u16::from_le_bytes([b[2], b[3]]))),
            errors_occurred: ErrorBits(u32::from_le_bytes([b[4], b[5], b[6], b[7]])),
            planning_mode: PlanningMode::from_u8(b[9]),
            target_position_steps: i32::from_le_bytes([b[10], b[11], b[12], b[13]]),
        })
    }
}
