//! The fixed-size samples the valhil processes exchange over iceoryx2 shared memory.
//!
//! Every sample is `#[repr(C)]`, holds only numbers (flags are `u8`, 0 = false, anything else =
//! true, so that every bit pattern a foreign or crashed producer leaves in shared memory is a
//! valid value) and starts with the same two fields:
//!
//! - `timestamp_ns`: the producer's `CLOCK_MONOTONIC` time ([`now_ns`]) when it produced the
//!   sample; the clock is shared by all processes of one machine, so a consumer can compute the
//!   sample's age as `now_ns() - timestamp_ns`;
//! - `sequence`: the producer's counter, +1 per sample, so that a consumer that must see every
//!   sample (the logger) detects losses as gaps.
//!
//! The [`Sample`] trait gives generic access to both and names the [`SampleKind`] that tells the
//! service layer ([`crate::ipc::services`]) which stream a type belongs on.
//!
//! | sample | stream | producer |
//! |---|---|---|
//! | [`StateEstimate`] | `state` | estimator (or the plant in simulation) |
//! | [`SetpointSample`] | `setpoint` | mission |
//! | [`ActuatorCommand`] | `command` | control |
//! | [`ActuatorFeedback`] | `feedback` | actuators |
//! | [`LoopHealth`] | `health/<node>` | every real-time loop |
//! | [`PlantTruth`] | `truth` | plant (simulation / HIL rig) |
//! | [`Event`] | `events` | every node |
//! | [`OperatorCommand`] | `operator` | `valhil arm`, `valhil top` |
//! | [`FaultCommand`] | `faults` | supervisor (`valhil inject`) |
//! | [`RunStatus`] | `status` | supervisor |
//!
//! ```
//! use valhil_core::ipc::samples::{Event, EventCode, EventLevel, NodeId, Sample, StateEstimate, now_ns};
//!
//! let mut s = StateEstimate { position_m: [0.0, 0.0, 1.5], ..StateEstimate::default() };
//! s.stamp(7, now_ns());
//! assert_eq!(s.sequence(), 7);
//!
//! let e = Event::new(EventLevel::Info, EventCode::Armed, NodeId::Control, "armed by operator");
//! assert_eq!(e.message(), "armed by operator");
//! ```

use std::fmt;

use iceoryx2::prelude::ZeroCopySend;
use valhil_controllers::mission::Phase;

/// Current `CLOCK_MONOTONIC` time in nanoseconds: the clock every sample is stamped with
/// (shared by all processes of one machine). Same clock as
/// [`valhil_drivers::can::monotonic_ns`], which it calls.
///
/// ```
/// let a = valhil_core::ipc::samples::now_ns();
/// let b = valhil_core::ipc::samples::now_ns();
/// assert!(b >= a);
/// ```
#[inline]
pub fn now_ns() -> u64 {
    valhil_drivers::can::monotonic_ns()
}

/// Which stream a sample type belongs on (see [`crate::ipc::services::Stream`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SampleKind {
    /// [`StateEstimate`].
    State,
    /// [`SetpointSample`].
    Setpoint,
    /// [`ActuatorCommand`].
    Command,
    /// [`ActuatorFeedback`].
    Feedback,
    /// [`LoopHealth`].
    Health,
    /// [`PlantTruth`].
    Truth,
    /// [`Event`].
    Event,
    /// [`OperatorCommand`].
    Operator,
    /// [`FaultCommand`].
    FaultCommand,
    /// [`RunStatus`].
    Status,
    /// [`ParamChange`].
    Param,
}

/// What every valhil sample offers: its kind, producer timestamp and sequence number.
///
/// Implemented by the sample types of this module only; the service layer is generic over it.
pub trait Sample: ZeroCopySend + Copy + fmt::Debug + Default + 'static {
    /// The stream kind this type is published on.
    const KIND: SampleKind;
    /// The producer's `CLOCK_MONOTONIC` time of the sample (ns).
    fn timestamp_ns(&self) -> u64;
    /// The producer's sequence number of the sample.
    fn sequence(&self) -> u64;
    /// Sets sequence number and timestamp.
    fn stamp(&mut self, sequence: u64, timestamp_ns: u64);
}

macro_rules! impl_sample {
    ($t:ty, $kind:ident) => {
        impl Sample for $t {
            const KIND: SampleKind = SampleKind::$kind;
            #[inline]
            fn timestamp_ns(&self) -> u64 {
                self.timestamp_ns
            }
            #[inline]
            fn sequence(&self) -> u64 {
                self.sequence
            }
            #[inline]
            fn stamp(&mut self, sequence: u64, timestamp_ns: u64) {
                self.sequence = sequence;
                self.timestamp_ns = timestamp_ns;
            }
        }
    };
}

/// Identifies a valhil process (node) in [`LoopHealth::node`], [`Event::node`] and the
/// `health/<node>` stream names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum NodeId {
    /// Sensor acquisition loop.
    Sensors,
    /// State estimator.
    Estimator,
    /// Mission / setpoint generator.
    Mission,
    /// Flight controller.
    Control,
    /// Actuator loop (ESCs over CAN, Tics over serial).
    Actuators,
    /// Simulated or emulated plant.
    Plant,
    /// Logger.
    Logger,
    /// Supervisor / launcher.
    Supervisor,
    /// Any other node, by code (codes 1..=8 decode as the named variants).
    Other(u8),
}

impl NodeId {
    /// The code carried in samples (0 is "unknown" and decodes as `Other(0)`).
    ///
    /// ```
    /// use valhil_core::ipc::samples::NodeId;
    /// for id in [NodeId::Control, NodeId::Other(42)] {
    ///     assert_eq!(NodeId::from_code(id.code()), id);
    /// }
    /// ```
    pub fn code(self) -> u8 {
        match self {
            Self::Sensors => 1,
            Self::Estimator => 2,
            Self::Mission => 3,
            Self::Control => 4,
            Self::Actuators => 5,
            Self::Plant => 6,
            Self::Logger => 7,
            Self::Supervisor => 8,
            Self::Other(c) => c,
        }
    }

    /// The node of a code (see [`NodeId::code`]).
    pub fn from_code(code: u8) -> Self {
        match code {
            1 => Self::Sensors,
            2 => Self::Estimator,
            3 => Self::Mission,
            4 => Self::Control,
            5 => Self::Actuators,
            6 => Self::Plant,
            7 => Self::Logger,
            8 => Self::Supervisor,
            c => Self::Other(c),
        }
    }

    /// Lower-case name, as used in the `health/<node>` stream name (`node<code>` for `Other`).
    pub fn name(self) -> String {
        match self {
            Self::Sensors => "sensors".into(),
            Self::Estimator => "estimator".into(),
            Self::Mission => "mission".into(),
            Self::Control => "control".into(),
            Self::Actuators => "actuators".into(),
            Self::Plant => "plant".into(),
            Self::Logger => "logger".into(),
            Self::Supervisor => "supervisor".into(),
            Self::Other(c) => format!("node{c}"),
        }
    }
}

impl fmt::Display for NodeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

/// The estimated vehicle state, earth frame Z up (`state` stream).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::StateEstimate")]
pub struct StateEstimate {
    /// Producer `CLOCK_MONOTONIC` time (ns).
    pub timestamp_ns: u64,
    /// Producer sequence number.
    pub sequence: u64,
    /// Position (m).
    pub position_m: [f64; 3],
    /// Velocity (m/s).
    pub velocity_m_s: [f64; 3],
    /// Roll, pitch, yaw (rad).
    pub attitude_rad: [f64; 3],
    /// Roll, pitch, yaw rates (rad/s), as the plant's Euler-angle rates.
    pub rates_rad_s: [f64; 3],
    /// `timestamp_ns` of the measurement the estimate is based on (equals `timestamp_ns` when
    /// the estimate is the measurement, as with the simulated plant).
    pub source_timestamp_ns: u64,
    /// `sequence` of the measurement the estimate is based on.
    pub source_sequence: u64,
}
impl_sample!(StateEstimate, State);

/// Defines an enum of wire codes: `#[repr(<int>)]` with the width of the sample field that
/// carries it, `code()`, `from_code()` (`None` for a code no variant has: a foreign or newer
/// producer, counted by the reader, never trusted) and `ALL`. The sample fields stay plain
/// integers: a `#[repr(C)]` sample in shared memory may hold any bit pattern, which an enum
/// field must not.
macro_rules! wire_codes {
    ($(#[$m:meta])* pub enum $name:ident: $t:ident { $($(#[$vm:meta])* $v:ident = $c:expr,)* }) => {
        $(#[$m])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        #[repr($t)]
        pub enum $name {
            $($(#[$vm])* $v = $c,)*
        }

        impl $name {
            /// Every variant, in declaration order.
            pub const ALL: &'static [Self] = &[$(Self::$v,)*];

            /// The code on the wire.
            pub const fn code(self) -> $t {
                self as $t
            }

            /// The variant of a wire code; `None` for a code no variant has.
            pub fn from_code(code: $t) -> Option<Self> {
                Self::ALL.iter().copied().find(|v| v.code() == code)
            }
        }
    };
}
pub(crate) use wire_codes;

wire_codes! {
    /// [`SetpointSample::phase`]: the mission phase on the wire.
    pub enum PhaseCode: u8 {
        /// Climbing to the flight altitude.
        TakeOff = 0,
        /// Following the path.
        Path = 1,
        /// Holding at the last waypoint.
        Hold = 2,
        /// Hold time is over.
        Done = 3,
    }
}

/// The reference the controller tracks (`setpoint` stream).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::SetpointSample")]
pub struct SetpointSample {
    /// Producer `CLOCK_MONOTONIC` time (ns).
    pub timestamp_ns: u64,
    /// Producer sequence number.
    pub sequence: u64,
    /// Position (m).
    pub position_m: [f64; 3],
    /// Feed-forward velocity (m/s).
    pub velocity_m_s: [f64; 3],
    /// Yaw (rad).
    pub yaw_rad: f64,
    /// Mission phase ([`PhaseCode`]).
    pub phase: u8,
    /// 1 once the mission saw the flight altitude reached during take-off.
    pub reached_altitude: u8,
}
impl_sample!(SetpointSample, Setpoint);

impl SetpointSample {
    /// The code of a mission phase.
    ///
    /// ```
    /// use valhil_controllers::mission::Phase;
    /// use valhil_core::ipc::samples::SetpointSample;
    /// let s = SetpointSample { phase: SetpointSample::phase_code(Phase::Hold), ..Default::default() };
    /// assert_eq!(s.mission_phase(), Some(Phase::Hold));
    /// ```
    pub fn phase_code(phase: Phase) -> u8 {
        match phase {
            Phase::TakeOff => PhaseCode::TakeOff,
            Phase::Path => PhaseCode::Path,
            Phase::Hold => PhaseCode::Hold,
            Phase::Done => PhaseCode::Done,
        }
        .code()
    }

    /// The mission phase of [`SetpointSample::phase`]; `None` for an unknown code.
    pub fn mission_phase(&self) -> Option<Phase> {
        PhaseCode::from_code(self.phase).map(|c| match c {
            PhaseCode::TakeOff => Phase::TakeOff,
            PhaseCode::Path => Phase::Path,
            PhaseCode::Hold => Phase::Hold,
            PhaseCode::Done => Phase::Done,
        })
    }
}

/// What the controller asks of the actuators (`command` stream).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::ActuatorCommand")]
pub struct ActuatorCommand {
    /// Producer `CLOCK_MONOTONIC` time (ns).
    pub timestamp_ns: u64,
    /// Producer sequence number.
    pub sequence: u64,
    /// Rotor speed demands (rad/s).
    pub rotor_speed_rad_s: [f64; 4],
    /// Arm length demands (m).
    pub arm_m: [f64; 4],
    /// The [`StateEstimate::sequence`] this command was computed from.
    pub state_sequence: u64,
    /// The [`StateEstimate::timestamp_ns`] this command was computed from (end-to-end latency
    /// is `actuation time - state_timestamp_ns`).
    pub state_timestamp_ns: u64,
    /// Non-zero when the motors may spin.
    pub armed: u8,
    /// Per motor: non-zero when the speed demand was clipped.
    pub motor_saturated: [u8; 4],
    /// Per arm: non-zero when the length demand was clipped.
    pub arm_saturated: [u8; 4],
    /// Non-zero when the total thrust demand was clipped.
    pub thrust_saturated: u8,
    /// Roll, pitch, yaw: non-zero when the torque demand was clipped.
    pub torque_saturated: [u8; 3],
    /// The control node's incarnation as `valhil run` numbered it (0: not started by it).
    pub incarnation: u64,
    /// The token of `incarnation` (see [`crate::supervision`]); the actuators of a supervised
    /// run refuse a command whose token does not match.
    pub incarnation_token: u64,
    /// The [`StateEstimate::source_timestamp_ns`] of the state this command was computed
    /// from: the bus stamp of the sensor frame at the start of the chain (0: unknown).
    pub source_timestamp_ns: u64,
}
impl_sample!(ActuatorCommand, Command);

/// Health of one ESC as its telemetry reports it.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::EscHealth")]
pub struct EscHealth {
    /// Reported speed (rpm, electrical to mechanical conversion done by the driver).
    pub rpm: f64,
    /// Supply voltage (V).
    pub voltage_v: f64,
    /// Current (A).
    pub current_a: f64,
    /// Temperature (K).
    pub temperature_k: f64,
    /// Errors the ESC reported so far.
    pub error_count: u32,
    /// Non-zero when no status arrived within the timeout.
    pub lost: u8,
}

/// Health of one Pololu Tic (arm actuator).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::TicHealth")]
pub struct TicHealth {
    /// The Tic's operation state byte.
    pub operation_state: u8,
    /// Non-zero when no status arrived within the timeout.
    pub lost: u8,
    /// The Tic's "errors currently stopping the motor" bits.
    pub error_bits: u32,
}

wire_codes! {
    /// [`ActuatorFeedback::failsafe_reason`]: each cause is one bit of the field (several may be
    /// set; 0 is no failsafe). Test a bit with [`FailsafeBit::is_set`].
    pub enum FailsafeBit: u32 {
        /// No fresh [`ActuatorCommand`] within the timeout.
        CommandStale = 1 << 0,
        /// An ESC stopped reporting.
        EscLost = 1 << 1,
        /// A Tic stopped reporting.
        TicLost = 1 << 2,
        /// An ESC or Tic reported an error.
        DeviceError = 1 << 3,
        /// Operator request.
        Operator = 1 << 4,
        /// Anything else.
        Other = 1 << 31,
    }
}

impl FailsafeBit {
    /// Whether this cause's bit is set in a [`ActuatorFeedback::failsafe_reason`] field.
    ///
    /// ```
    /// use valhil_core::ipc::samples::FailsafeBit;
    /// let field = FailsafeBit::EscLost.code() | FailsafeBit::TicLost.code();
    /// assert!(FailsafeBit::EscLost.is_set(field) && !FailsafeBit::CommandStale.is_set(field));
    /// ```
    pub const fn is_set(self, field: u32) -> bool {
        field & self.code() != 0
    }
}

/// What the actuators measured (`feedback` stream).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::ActuatorFeedback")]
pub struct ActuatorFeedback {
    /// Producer `CLOCK_MONOTONIC` time (ns).
    pub timestamp_ns: u64,
    /// Producer sequence number.
    pub sequence: u64,
    /// Measured rotor speeds (rad/s).
    pub rotor_speed_rad_s: [f64; 4],
    /// Measured arm lengths (m).
    pub arm_m: [f64; 4],
    /// Per motor ESC health.
    pub esc: [EscHealth; 4],
    /// Per arm Tic health.
    pub tic: [TicHealth; 4],
    /// Non-zero while the actuators are in failsafe.
    pub failsafe: u8,
    /// Why ([`FailsafeBit`] bits; 0 is no failsafe).
    pub failsafe_reason: u32,
    /// 1 while armed (commands pass through to the actuators).
    pub armed: u8,
    /// Failsafes entered since the node started.
    pub failsafe_count: u32,
    /// Commands refused since the node started: not from the control node `valhil run` started.
    pub foreign_commands: u64,
    /// When this tick's ESC command frame left the actuators' bus participant
    /// ([`valhil_drivers::can::CanBus::last_send_ns`], `CLOCK_MONOTONIC` ns); 0 when the tick
    /// sent none (the driver's rate limit deferred it) or the bus cannot tell.
    pub esc_command_sent_ns: u64,
    /// The [`ActuatorCommand::source_timestamp_ns`] of the command that frame carried: the
    /// sensor frame it goes back to. 0 when no command passed (disarmed, failsafe) or its
    /// source is unknown. `esc_command_sent_ns - esc_command_source_ns` is the end-to-end
    /// latency, sensor frame sent to ESC command frame sent.
    pub esc_command_source_ns: u64,
    /// The [`ActuatorCommand::sequence`] of that command (0: none).
    pub esc_command_sequence: u64,
}
impl_sample!(ActuatorFeedback, Feedback);

impl ActuatorFeedback {
    /// The end-to-end latency of this tick's ESC command: sensor frame sent to ESC command
    /// frame sent (ns), when the tick sent one that goes back to a known sensor frame.
    ///
    /// ```
    /// use valhil_core::ipc::samples::ActuatorFeedback;
    /// let f = ActuatorFeedback { esc_command_sent_ns: 5_000, esc_command_source_ns: 1_000,
    ///                            ..ActuatorFeedback::default() };
    /// assert_eq!(f.end_to_end_ns(), Some(4_000));
    /// assert_eq!(ActuatorFeedback::default().end_to_end_ns(), None);
    /// ```
    pub fn end_to_end_ns(&self) -> Option<u64> {
        (self.esc_command_sent_ns != 0
            && self.esc_command_source_ns != 0
            && self.esc_command_sent_ns >= self.esc_command_source_ns)
            .then(|| self.esc_command_sent_ns - self.esc_command_source_ns)
    }
}

/// Order statistics of a duration over one health window (ns). Signed so that jitter can show
/// a loop waking early.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::DurationStats")]
pub struct DurationStats {
    /// Smallest.
    pub min_ns: i64,
    /// Median.
    pub median_ns: i64,
    /// 99th percentile.
    pub p99_ns: i64,
    /// Largest.
    pub max_ns: i64,
}

/// Timing health of one real-time loop over its last window (`health/<node>` stream).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::LoopHealth")]
pub struct LoopHealth {
    /// Producer `CLOCK_MONOTONIC` time (ns).
    pub timestamp_ns: u64,
    /// Producer sequence number.
    pub sequence: u64,
    /// Nominal period (ns); for a triggered loop, its trigger timeout.
    pub period_ns: u64,
    /// Ticks per second actually achieved.
    pub measured_rate_hz: f64,
    /// Wake-up lateness against the schedule; for a triggered loop, trigger-to-start latency
    /// (the tick's start minus the stamp of the input that triggered it).
    pub jitter: DurationStats,
    /// Execution time of one tick.
    pub exec: DurationStats,
    /// Ticks that finished after their deadline.
    pub deadline_misses: u64,
    /// Ticks skipped because the previous one ran over a whole period.
    pub overruns: u64,
    /// Ticks since start.
    pub ticks: u64,
    /// The loop's node ([`NodeId::code`]).
    pub node: u8,
    /// 1 when the process's memory is locked (`VmLck` in `/proc/self/status` non-zero, as
    /// after `mlockall`).
    pub rt_mlocked: u8,
    /// Scheduling policy of the loop thread as the kernel reports it (`sched_getscheduler`:
    /// 0 `SCHED_OTHER`, 1 `SCHED_FIFO`, 2 `SCHED_RR`, ...; -1 unknown).
    pub rt_policy: i32,
    /// Its priority (`sched_getparam`).
    pub rt_priority: i32,
    /// The CPUs it may run on (`sched_getaffinity`): bit i set for CPU i, CPUs 0..=63.
    pub rt_affinity_mask: u64,
    /// How the loop is scheduled ([`crate::config::Schedule::code`]: 0 timer, 1 triggered).
    pub schedule: u8,
}
impl_sample!(LoopHealth, Health);

/// The simulated plant's true state, for logging (`truth` stream).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::PlantTruth")]
pub struct PlantTruth {
    /// Producer `CLOCK_MONOTONIC` time (ns).
    pub timestamp_ns: u64,
    /// Producer sequence number.
    pub sequence: u64,
    /// Simulated time (s).
    pub sim_time_s: f64,
    /// Position (m), earth frame Z up.
    pub position_m: [f64; 3],
    /// Velocity (m/s).
    pub velocity_m_s: [f64; 3],
    /// Roll, pitch, yaw (rad).
    pub attitude_rad: [f64; 3],
    /// Roll, pitch, yaw rates (rad/s).
    pub rates_rad_s: [f64; 3],
    /// Rotor speeds (rad/s).
    pub rotor_speed_rad_s: [f64; 4],
    /// Arm lengths (m).
    pub arm_m: [f64; 4],
    /// u1 thrust (N), u2..u4 roll, pitch, yaw torques (N m).
    pub inputs: [f64; 4],
    /// Non-zero when resting on the ground.
    pub on_ground: u8,
    /// Non-zero once the vehicle has left the ground.
    pub airborne_once: u8,
    /// Non-zero after a crash landing.
    pub crashed: u8,
}
impl_sample!(PlantTruth, Truth);

/// [`Event::level`] values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
#[repr(u8)]
pub enum EventLevel {
    /// Diagnostics.
    Debug = 0,
    /// Normal operation (arming, start, stop).
    Info = 1,
    /// Degraded but flying.
    Warn = 2,
    /// A fault.
    Error = 3,
}

impl EventLevel {
    /// The level of a code; unknown codes are `Error`.
    pub fn from_code(code: u8) -> Self {
        match code {
            0 => Self::Debug,
            1 => Self::Info,
            2 => Self::Warn,
            _ => Self::Error,
        }
    }
}

wire_codes! {
    /// [`Event::code`]: what an event reports.
    pub enum EventCode: u32 {
        /// A node started.
        NodeStart = 1,
        /// A node stopped cleanly.
        NodeStop = 2,
        /// Stale resources of dead nodes were removed at start.
        StaleCleanup = 3,
        /// The vehicle was armed.
        Armed = 10,
        /// The vehicle was disarmed.
        Disarmed = 11,
        /// An arming request was refused by the pre-arm check (the text says why).
        ArmRefused = 12,
        /// Failsafe entered.
        Failsafe = 20,
        /// Failsafe cleared.
        FailsafeCleared = 21,
        /// A device or software fault.
        Fault = 30,
        /// A loop missed deadlines.
        Deadline = 31,
        /// Samples were lost.
        SamplesLost = 32,
        /// The simulated plant crashed (the text gives the touchdown speed and tilt).
        Crash = 33,
        /// An injected fault started (the text: kind, target, parameters).
        FaultStart = 34,
        /// An injected fault ended (the text as its start's).
        FaultEnd = 35,
        /// A node stopped ticking (the supervisor saw no loop progress), or ticks again.
        NodeStalled = 40,
        /// The actuators refused commands from a control node the supervisor did not start.
        ForeignCommand = 41,
        /// A live parameter changed (`valhil param set`): the key, the old and the new value;
        /// or a change was refused.
        Param = 42,
    }
}

impl EventCode {
    /// The code's snake_case name (`fault_start`, `arm_refused`), as in summaries and
    /// scenario expectations.
    ///
    /// ```
    /// use valhil_core::ipc::samples::EventCode;
    /// assert_eq!(EventCode::ArmRefused.name(), "arm_refused");
    /// assert_eq!(EventCode::from_name("fault_start"), Some(EventCode::FaultStart));
    /// ```
    pub fn name(self) -> String {
        let mut out = String::new();
        for (i, c) in format!("{self:?}").chars().enumerate() {
            if c.is_ascii_uppercase() {
                if i > 0 {
                    out.push('_');
                }
                out.push(c.to_ascii_lowercase());
            } else {
                out.push(c);
            }
        }
        out
    }

    /// The code of a snake_case name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|c| c.name() == name)
    }
}

/// Capacity of [`Event::text`] in bytes.
pub const EVENT_TEXT_LEN: usize = 96;

/// A small fixed-size text event for the log (`events` stream): arming, failsafe, node start and
/// stop, faults.
#[derive(Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::Event")]
pub struct Event {
    /// Producer `CLOCK_MONOTONIC` time (ns).
    pub timestamp_ns: u64,
    /// Producer sequence number.
    pub sequence: u64,
    /// What happened ([`EventCode`]).
    pub code: u32,
    /// [`EventLevel`] code.
    pub level: u8,
    /// The producing node ([`NodeId::code`]).
    pub node: u8,
    /// UTF-8 text, NUL-padded; use [`Event::message`] and [`Event::set_message`].
    pub text: [u8; EVENT_TEXT_LEN],
}
impl_sample!(Event, Event);

impl Default for Event {
    fn default() -> Self {
        Self {
            timestamp_ns: 0,
            sequence: 0,
            code: 0,
            level: EventLevel::Info as u8,
            node: 0,
            text: [0; EVENT_TEXT_LEN],
        }
    }
}

impl fmt::Debug for Event {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Event")
            .field("timestamp_ns", &self.timestamp_ns)
            .field("sequence", &self.sequence)
            .field("code", &self.code)
            .field("level", &EventLevel::from_code(self.level))
            .field("node", &NodeId::from_code(self.node))
            .field("message", &self.message())
            .finish()
    }
}

impl Event {
    /// An unstamped event (sequence and timestamp 0; the publisher's
    /// [`publish_stamped`](crate::ipc::services::SamplePublisher::publish_stamped) sets them).
    /// `message` is truncated as in [`Event::set_message`].
    pub fn new(level: EventLevel, code: EventCode, node: NodeId, message: &str) -> Self {
        let mut e = Self {
            level: level as u8,
            code: code.code(),
            node: node.code(),
            ..Self::default()
        };
        e.set_message(message);
        e
    }

    /// What the event reports; `None` for a code no [`EventCode`] has (a foreign producer).
    pub fn kind(&self) -> Option<EventCode> {
        EventCode::from_code(self.code)
    }

    /// Stores `message`, truncated to at most [`EVENT_TEXT_LEN`] bytes at a UTF-8 character
    /// boundary; returns the number of bytes stored.
    ///
    /// ```
    /// use valhil_core::ipc::samples::{EVENT_TEXT_LEN, Event};
    /// let mut e = Event::default();
    /// let long = "é".repeat(60); // 120 bytes, 2 per character
    /// assert_eq!(e.set_message(&long), EVENT_TEXT_LEN);
    /// assert_eq!(e.message(), "é".repeat(48));
    /// ```
    pub fn set_message(&mut self, message: &str) -> usize {
        let mut end = message.len().min(EVENT_TEXT_LEN);
        while !message.is_char_boundary(end) {
            end -= 1;
        }
        self.text = [0; EVENT_TEXT_LEN];
        self.text[..end].copy_from_slice(&message.as_bytes()[..end]);
        end
    }

    /// The text up to the first NUL; bytes that are not valid UTF-8 (a foreign producer) end
    /// the text early.
    pub fn message(&self) -> &str {
        let len = self
            .text
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(EVENT_TEXT_LEN);
        let bytes = &self.text[..len];
        match std::str::from_utf8(bytes) {
            Ok(s) => s,
            // `valid_up_to` is a character boundary, so this second conversion cannot fail.
            Err(e) => std::str::from_utf8(&bytes[..e.valid_up_to()]).unwrap_or_default(),
        }
    }

    /// The [`EventLevel`] of [`Event::level`].
    pub fn event_level(&self) -> EventLevel {
        EventLevel::from_code(self.level)
    }

    /// The [`NodeId`] of [`Event::node`].
    pub fn node_id(&self) -> NodeId {
        NodeId::from_code(self.node)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn message_truncates_at_char_boundary() {
        let mut e = Event::default();
        let s = format!("{}€", "a".repeat(94)); // 94 + 3 bytes
        assert_eq!(e.set_message(&s), 94);
        assert_eq!(e.message(), "a".repeat(94));
        assert_eq!(e.set_message("short"), 5);
        assert_eq!(e.message(), "short");
        assert_eq!(e.set_message(""), 0);
        assert_eq!(e.message(), "");
        let exact = "b".repeat(EVENT_TEXT_LEN);
        assert_eq!(e.set_message(&exact), EVENT_TEXT_LEN);
        assert_eq!(e.message(), exact);
    }

    #[test]
    fn invalid_utf8_ends_message() {
        let mut e = Event::default();
        e.text[..4].copy_from_slice(&[b'o', b'k', 0xFF, b'x']);
        assert_eq!(e.message(), "ok");
        assert!(format!("{e:?}").contains("\"ok\""));
    }

    #[test]
    fn node_codes_round_trip() {
        for c in 0..=255u8 {
            assert_eq!(NodeId::from_code(c).code(), c);
        }
        assert_eq!(NodeId::Other(200).name(), "node200");
        assert_eq!(NodeId::Actuators.to_string(), "actuators");
    }

    #[test]
    fn wire_codes_round_trip_and_refuse_unknown_codes() {
        fn check<T: Copy + PartialEq + std::fmt::Debug, C: Copy + PartialEq + std::fmt::Debug>(
            all: &[T],
            code: impl Fn(T) -> C,
            from: impl Fn(C) -> Option<T>,
            unknown: C,
        ) {
            for (i, &v) in all.iter().enumerate() {
                assert_eq!(from(code(v)), Some(v));
                for &w in &all[i + 1..] {
                    assert_ne!(code(v), code(w), "{v:?} and {w:?} share a code");
                }
            }
            assert_eq!(from(unknown), None);
        }
        check(EventCode::ALL, EventCode::code, EventCode::from_code, 0);
        check(EventCode::ALL, EventCode::code, EventCode::from_code, 9999);
        check(PhaseCode::ALL, PhaseCode::code, PhaseCode::from_code, 99);
        check(
            OperatorCode::ALL,
            OperatorCode::code,
            OperatorCode::from_code,
            0,
        );
        check(
            FailsafeBit::ALL,
            FailsafeBit::code,
            FailsafeBit::from_code,
            0,
        );
        for b in FailsafeBit::ALL {
            assert_eq!(b.code().count_ones(), 1, "{b:?} is not one bit");
        }
        // The published wire values, which recordings and other tools read.
        assert_eq!(EventCode::Armed.code(), 10);
        assert_eq!(EventCode::ForeignCommand.code(), 41);
        assert_eq!(FailsafeBit::Operator.code(), 1 << 4);
        let e = Event::new(EventLevel::Warn, EventCode::Crash, NodeId::Plant, "x");
        assert_eq!((e.code, e.kind()), (33, Some(EventCode::Crash)));
        let foreign = Event {
            code: 7,
            ..Event::default()
        };
        assert_eq!(foreign.kind(), None);
    }

    #[test]
    fn phase_codes_round_trip() {
        for p in [Phase::TakeOff, Phase::Path, Phase::Hold, Phase::Done] {
            let s = SetpointSample {
                phase: SetpointSample::phase_code(p),
                ..Default::default()
            };
            assert_eq!(s.mission_phase(), Some(p));
        }
        let s = SetpointSample {
            phase: 99,
            ..Default::default()
        };
        assert_eq!(s.mission_phase(), None);
    }

    #[test]
    fn stamp_sets_header() {
        let mut s = ActuatorFeedback::default();
        s.stamp(3, 44);
        assert_eq!((s.sequence(), s.timestamp_ns()), (3, 44));
        assert_eq!(ActuatorFeedback::KIND, SampleKind::Feedback);
    }
}

wire_codes! {
    /// [`OperatorCommand::command`]: operator requests to the actuator node (`valhil arm`,
    /// `valhil disarm`).
    pub enum OperatorCode: u8 {
        /// Arm (also leaves failsafe).
        Arm = 1,
        /// Disarm.
        Disarm = 2,
    }
}

/// An operator request, published by `valhil arm` / `valhil disarm`.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::OperatorCommand")]
pub struct OperatorCommand {
    /// Producer's monotonic time (ns).
    pub timestamp_ns: u64,
    /// Producer's sequence number.
    pub sequence: u64,
    /// One of [`OperatorCode`].
    pub command: u8,
}
impl_sample!(OperatorCommand, Operator);

impl OperatorCommand {
    /// The request; `None` for a code no [`OperatorCode`] has.
    pub fn kind(&self) -> Option<OperatorCode> {
        OperatorCode::from_code(self.command)
    }
}

wire_codes! {
    /// [`FaultCommand::action`] (and the `inject` service's requests).
    pub enum FaultAction: u8 {
        /// Start the fault in the text.
        Start = 1,
        /// End every fault.
        Clear = 2,
    }
}

/// A live fault the supervisor forwards to the plant (`faults` stream): a `[[faults]]` table
/// as TOML text whose `at_s` is on the run's clock, or a clear. See [`crate::ipc::inject`].
#[derive(Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::FaultCommand")]
pub struct FaultCommand {
    /// Producer `CLOCK_MONOTONIC` time (ns).
    pub timestamp_ns: u64,
    /// Producer sequence number.
    pub sequence: u64,
    /// [`FaultAction`] code.
    pub action: u8,
    /// Bytes of `text` used.
    pub len: u16,
    /// The fault (UTF-8 TOML); see [`FaultCommand::text`].
    pub text: [u8; crate::ipc::inject::INJECT_TEXT_LEN],
}
impl_sample!(FaultCommand, FaultCommand);

impl Default for FaultCommand {
    fn default() -> Self {
        Self {
            timestamp_ns: 0,
            sequence: 0,
            action: 0,
            len: 0,
            text: [0; crate::ipc::inject::INJECT_TEXT_LEN],
        }
    }
}

impl fmt::Debug for FaultCommand {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("FaultCommand")
            .field("timestamp_ns", &self.timestamp_ns)
            .field("sequence", &self.sequence)
            .field("action", &FaultAction::from_code(self.action))
            .field("text", &self.text())
            .finish()
    }
}

/// A live parameter change the supervisor forwards to the node that applies it (`params`
/// stream, `valhil param set`): the key and its new value, already checked against the run's
/// config ([`crate::params::set`]). See [`crate::ipc::param`].
#[derive(Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::ParamChange")]
pub struct ParamChange {
    /// Producer `CLOCK_MONOTONIC` time (ns).
    pub timestamp_ns: u64,
    /// Producer sequence number.
    pub sequence: u64,
    /// The new value.
    pub value: f64,
    /// Bytes of `key` used.
    pub len: u8,
    /// The dotted config key (UTF-8); see [`ParamChange::key`].
    pub key: [u8; crate::params::PARAM_KEY_LEN],
}
impl_sample!(ParamChange, Param);

impl Default for ParamChange {
    fn default() -> Self {
        Self {
            timestamp_ns: 0,
            sequence: 0,
            value: 0.0,
            len: 0,
            key: [0; crate::params::PARAM_KEY_LEN],
        }
    }
}

impl fmt::Debug for ParamChange {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ParamChange")
            .field("timestamp_ns", &self.timestamp_ns)
            .field("sequence", &self.sequence)
            .field("key", &self.key())
            .field("value", &self.value)
            .finish()
    }
}

/// Node slots in [`RunStatus`]: one per row of the table of nodes
/// ([`crate::nodes::NODES`], in its order; a test checks they agree).
pub const STATUS_NODES: usize = 4;

wire_codes! {
    /// [`RunStatus::node_state`]: what the supervisor knows of one node's process.
    pub enum NodeState: u8 {
        /// Not part of this run (the plant when the plant is hardware).
        Absent = 0,
        /// Started; its loop has not reported a tick yet.
        Starting = 1,
        /// Its loop ticks.
        Running = 2,
        /// The process is there but its loop stopped ticking (`NodeStalled` event).
        Stalled = 3,
        /// Dead, waiting for its restart (`run.restart = "on_failure"`).
        Restarting = 4,
        /// Dead, with no restart left, or the run is ending.
        Exited = 5,
    }
}

/// The supervisor's view of a run, published a few times a second (`status` stream): what
/// no node's own samples carry (process states, restarts, the bus as the supervisor's CAN
/// watcher sees it). `valhil top` shows it.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::RunStatus")]
pub struct RunStatus {
    /// Producer `CLOCK_MONOTONIC` time (ns).
    pub timestamp_ns: u64,
    /// Producer sequence number.
    pub sequence: u64,
    /// Time since the nodes were started (s).
    pub elapsed_s: f64,
    /// Bus load over the last status period, % of the bitrate the run's config names.
    pub bus_load_pct: f64,
    /// Frames the supervisor's CAN watcher received so far.
    pub bus_frames: u64,
    /// Frames the watcher's receive buffer lost so far (overruns).
    pub bus_overruns: u64,
    /// RMS horizontal tracking error so far (m); 0 before the path.
    pub rms_xy_m: f64,
    /// Per node ([`STATUS_NODES`], in the order of the table of nodes): its process id (0 when
    /// none).
    pub node_pid: [u32; STATUS_NODES],
    /// Per node: restarts so far.
    pub node_restarts: [u32; STATUS_NODES],
    /// Per node: a [`NodeState`] code.
    pub node_state: [u8; STATUS_NODES],
    /// The run is ending (the last status the supervisor publishes).
    pub ending: u8,
}
impl_sample!(RunStatus, Status);

impl RunStatus {
    /// The state of node slot `i`; `None` for a slot out of range or an unknown code.
    ///
    /// ```
    /// use valhil_core::ipc::samples::{NodeState, RunStatus};
    /// let mut s = RunStatus::default();
    /// s.node_state[2] = NodeState::Stalled.code();
    /// assert_eq!(s.state(2), Some(NodeState::Stalled));
    /// assert_eq!(s.state(9), None);
    /// ```
    pub fn state(&self, i: usize) -> Option<NodeState> {
        self.node_state
            .get(i)
            .copied()
            .and_then(NodeState::from_code)
    }
}

impl NodeState {
    /// Lower-case name (`running`, `stalled`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Self::Absent => "absent",
            Self::Starting => "starting",
            Self::Running => "running",
            Self::Stalled => "stalled",
            Self::Restarting => "restarting",
            Self::Exited => "exited",
        }
    }
}
