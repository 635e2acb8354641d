//! The faults the bench injects, as data: what fails ([`FaultKind`] with its parameters in SI
//! units), where ([`FaultTarget`]), and when ([`Fault::at_s`], [`Fault::duration_s`] on the
//! run's clock).
//!
//! Faults act where real failures happen, never inside the control stack under test:
//!
//! | target            | kinds                                                            | acts in |
//! |-------------------|------------------------------------------------------------------|---------|
//! | `bus`             | `can_drop`, `can_delay`, `can_corrupt`, `can_bus_off`, `can_babble` | [`crate::can::faulty::FaultyBus`] around the plant's bus participants |
//! | `esc1`..`esc4`    | `esc_silent`, `esc_reboot`, `esc_telemetry_stuck`, `esc_motor_failure`, `esc_overheat`, `esc_overcurrent` | the emulated ESCs |
//! | `tic1`..`tic4`    | `tic_stall`, `tic_no_reply`, `tic_corrupt`, `tic_reset`          | the emulated Tic boards |
//! | `ahrs`, `gnss`    | `sensor_dropout`, `sensor_stuck`, `sensor_bias`, `sensor_noise`, `sensor_delay`; `gnss_loss`, `gnss_jump` (GNSS only) | the emulated sensors |
//! | `plant`           | `wind`, `payload`                                                | the simulated airframe |
//! | a node's name     | `node_kill`, `node_stall`                                        | the supervisor (signals) |
//!
//! Motors, arms and their devices are numbered 1..4 as in the paper (M1..M4).
//!
//! A fault is read from a [`FaultSpec`] (a `[[faults]]` table of a config or scenario, or the
//! arguments of `valhil inject`): one flat table whose `kind` says which of the optional
//! parameters it takes. [`FaultSpec::to_fault`] refuses an unknown kind, a target the kind cannot
//! act on, a parameter the kind does not take and a value out of range, naming the key. Whether
//! the run can apply it (a plant fault when the plant is hardware) is the runtime's check.
//!
//! ```
//! use valhil_drivers::faults::{FaultKind, FaultSpec, FaultTarget};
//! let spec: FaultSpec = toml::from_str(
//!     "kind = 'esc_motor_failure'\ntarget = 'esc2'\nat_s = 12.0\nthrust_fraction = 0.5",
//! ).unwrap();
//! let f = spec.to_fault("faults[0]").unwrap();
//! assert_eq!(f.target, FaultTarget::Esc(1)); // M2, index 1
//! assert_eq!(f.kind, FaultKind::EscMotorFailure { thrust_fraction: 0.5, telemetry_shows: false });
//! assert_eq!(f.duration_s, None); // until the end of the run
//!
//! let bad: FaultSpec = toml::from_str("kind = 'esc_silent'\ntarget = 'esc7'\nat_s = 1.0").unwrap();
//! assert!(bad.to_fault("faults[1]").unwrap_err().to_string().contains("faults[1].target"));
//! ```

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::config::ConfigError;

/// Largest number of data type IDs or source nodes a `can_drop` filter holds.
pub const MAX_FILTER: usize = 8;
/// Highest babble rate (Hz): about what a 1 Mbit/s bus carries of 8-byte extended frames.
pub const MAX_BABBLE_RATE_HZ: f64 = 8000.0;

/// Where a fault acts.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum FaultTarget {
    /// The CAN bus (as the plant's participants see it).
    Bus,
    /// The ESC of motor `i` (0 = M1).
    Esc(usize),
    /// The Tic board of arm `i` (0 = arm 1).
    Tic(usize),
    /// The emulated AHRS.
    Ahrs,
    /// The emulated GNSS receiver.
    Gnss,
    /// The simulated airframe.
    Plant,
    /// A node process of the run, by name (`control`, `sensors`, ...); the runtime checks it.
    Node(String),
}

impl fmt::Display for FaultTarget {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Bus => f.write_str("bus"),
            Self::Esc(i) => write!(f, "esc{}", i + 1),
            Self::Tic(i) => write!(f, "tic{}", i + 1),
            Self::Ahrs => f.write_str("ahrs"),
            Self::Gnss => f.write_str("gnss"),
            Self::Plant => f.write_str("plant"),
            Self::Node(n) => f.write_str(n),
        }
    }
}

/// Which targets a kind acts on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TargetClass {
    /// `bus` (the default).
    Bus,
    /// `esc1`..`esc4`.
    Esc,
    /// `tic1`..`tic4`.
    Tic,
    /// `ahrs` or `gnss`.
    Sensor,
    /// `gnss` (the default).
    Gnss,
    /// `plant` (the default).
    Plant,
    /// A node name.
    Node,
}

/// What fails, with its parameters. Each variant's doc says what the real failure looks like.
#[derive(Debug, Clone, PartialEq)]
pub enum FaultKind {
    /// Frames lost on the bus (a loose connector, a marginal termination: the CAN controller
    /// sees error frames and, past its retries, the transfer is gone). Each frame through the
    /// plant's participants, both directions, is dropped with `probability`; only frames of
    /// the listed DroneCAN data type IDs and/or source node IDs when the lists are not empty.
    CanDrop {
        /// Drop probability per frame, [0, 1].
        probability: f64,
        /// Only these data type IDs (empty: all).
        data_type_ids: Vec<u16>,
        /// Only frames from these source node IDs (empty: all).
        source_nodes: Vec<u8>,
    },
    /// Frames late (a gateway or a loaded bus): each frame is held `delay_s` plus a uniform
    /// jitter in `[0, jitter_s]`, in order.
    CanDelay {
        /// Fixed delay (s).
        delay_s: f64,
        /// Extra uniform jitter (s).
        jitter_s: f64,
    },
    /// Corrupted frames that receivers must reject (EMI): with `probability` a frame has the
    /// toggle bit of its tail byte flipped (a single-frame transfer then fails the toggle
    /// check) or, in a multi-frame transfer's body, one payload bit flipped (the transfer CRC
    /// fails). Receivers count and drop them.
    CanCorrupt {
        /// Corruption probability per frame, [0, 1].
        probability: f64,
    },
    /// Bus-off: a controller that saw too many errors leaves the bus; nothing passes through
    /// the plant's participants, either way, for the fault's duration.
    CanBusOff,
    /// A babbling node: a faulty node floods the bus with highest-priority frames (priority 0,
    /// an unregulated data type ID 20000) at `rate_hz` from node `node_id`.
    CanBabble {
        /// Frames per second, (0, [`MAX_BABBLE_RATE_HZ`]].
        rate_hz: f64,
        /// Source node ID of the babbler, 1..=127.
        node_id: u8,
    },
    /// The ESC goes silent (its CAN transceiver or supply died): no `esc.Status`, no
    /// `NodeStatus`, commands ignored; the motor stops on the ESC's own command timeout.
    EscSilent,
    /// The ESC reboots (brown-out): silent and stopped for `down_s`, then its `NodeStatus`
    /// uptime starts again from 0.
    EscReboot {
        /// Time it is down (s).
        down_s: f64,
    },
    /// The ESC's telemetry freezes: `esc.Status` repeats one value while the motor runs on.
    EscTelemetryStuck,
    /// Motor or propeller damage: thrust scaled by `thrust_fraction`; with `telemetry_shows`
    /// the ESC reports the speed it really delivers, else it reports the commanded one.
    EscMotorFailure {
        /// Fraction of the healthy thrust, [0, 1].
        thrust_fraction: f64,
        /// Whether the reported speed shows the failure.
        telemetry_shows: bool,
    },
    /// The ESC reports overheating: `temperature_k` and a WARNING health.
    EscOverheat {
        /// Reported temperature (K).
        temperature_k: f64,
    },
    /// The ESC reports over-current: `current_a` and an ERROR health.
    EscOverCurrent {
        /// Reported current (A).
        current_a: f64,
    },
    /// The arm jams: the board's position stops while its target moves, with the driver
    /// error a real Tic reports.
    TicStall,
    /// The board does not answer (dead MCU, broken line): no reply bytes.
    TicNoReply,
    /// Corrupted serial bytes: each reply byte has one bit flipped with `probability`.
    TicCorrupt {
        /// Probability per byte, [0, 1].
        probability: f64,
    },
    /// The board resets (brown-out): position lost, de-energised as at power-up. One-shot.
    TicReset,
    /// The sensor stops sending.
    SensorDropout,
    /// The sensor repeats its last value.
    SensorStuck,
    /// A constant offset: AHRS roll, pitch, yaw (rad); GNSS East, North, Up (m).
    SensorBias {
        /// The offset.
        offset: [f64; 3],
    },
    /// Extra white noise of `sigma` (rad for the AHRS attitude, m for the GNSS position).
    SensorNoise {
        /// Standard deviation.
        sigma: f64,
    },
    /// Extra transport delay: the sensor reports the truth of `delay_s` ago.
    SensorDelay {
        /// Delay (s).
        delay_s: f64,
    },
    /// The GNSS receiver loses its fix (Fix2 with no fix).
    GnssLoss,
    /// The GNSS position jumps by `jump_m` (East, North, Up).
    GnssJump {
        /// The jump (m).
        jump_m: [f64; 3],
    },
    /// Wind: a constant `wind_m_s` (world East, North, Up) plus gusts of amplitude `gust_m_s`
    /// along it (or along East when the mean is zero), a 1 - cos gust every `gust_period_s`.
    /// The airframe's drag acts on its speed relative to the air.
    Wind {
        /// Mean wind (m/s).
        wind_m_s: [f64; 3],
        /// Gust amplitude (m/s), >= 0.
        gust_m_s: f64,
        /// Gust period (s), > 0.
        gust_period_s: f64,
    },
    /// The payload changes by `mass_kg` (a drop is negative), as a step.
    Payload {
        /// Mass step (kg).
        mass_kg: f64,
    },
    /// The node's process is killed (SIGKILL) at the fault's start.
    NodeKill,
    /// The node's loop stops for the fault's duration (SIGSTOP, then SIGCONT).
    NodeStall,
}

/// One kind's name, what it acts on, and the parameters it takes.
#[derive(Debug, Clone, Copy)]
pub struct KindInfo {
    /// The name in configs, scenarios and events.
    pub name: &'static str,
    /// What it acts on.
    pub class: TargetClass,
    /// Its parameters.
    pub params: &'static [&'static str],
    /// Whether it needs a `duration_s`.
    pub needs_duration: bool,
}

/// Every kind, in the order of [`FaultKind`].
pub const KINDS: &[KindInfo] = &[
    k(
        "can_drop",
        TargetClass::Bus,
        &["probability", "data_type_ids", "source_nodes"],
    ),
    k("can_delay", TargetClass::Bus, &["delay_s", "jitter_s"]),
    k("can_corrupt", TargetClass::Bus, &["probability"]),
    k("can_bus_off", TargetClass::Bus, &[]),
    k("can_babble", TargetClass::Bus, &["rate_hz", "node_id"]),
    k("esc_silent", TargetClass::Esc, &[]),
    k("esc_reboot", TargetClass::Esc, &["down_s"]),
    k("esc_telemetry_stuck", TargetClass::Esc, &[]),
    k(
        "esc_motor_failure",
        TargetClass::Esc,
        &["thrust_fraction", "telemetry_shows"],
    ),
    k("esc_overheat", TargetClass::Esc, &["temperature_k"]),
    k("esc_overcurrent", TargetClass::Esc, &["current_a"]),
    k("tic_stall", TargetClass::Tic, &[]),
    k("tic_no_reply", TargetClass::Tic, &[]),
    k("tic_corrupt", TargetClass::Tic, &["probability"]),
    k("tic_reset", TargetClass::Tic, &[]),
    k("sensor_dropout", TargetClass::Sensor, &[]),
    k("sensor_stuck", TargetClass::Sensor, &[]),
    k("sensor_bias", TargetClass::Sensor, &["offset"]),
    k("sensor_noise", TargetClass::Sensor, &["sigma"]),
    k("sensor_delay", TargetClass::Sensor, &["delay_s"]),
    k("gnss_loss", TargetClass::Gnss, &[]),
    k("gnss_jump", TargetClass::Gnss, &["jump_m"]),
    k(
        "wind",
        TargetClass::Plant,
        &["wind_m_s", "gust_m_s", "gust_period_s"],
    ),
    k("payload", TargetClass::Plant, &["mass_kg"]),
    k("node_kill", TargetClass::Node, &[]),
    KindInfo {
        name: "node_stall",
        class: TargetClass::Node,
        params: &[],
        needs_duration: true,
    },
];

const fn k(name: &'static str, class: TargetClass, params: &'static [&'static str]) -> KindInfo {
    KindInfo {
        name,
        class,
        params,
        needs_duration: false,
    }
}

/// The [`KindInfo`] of a kind name.
pub fn kind_info(name: &str) -> Option<&'static KindInfo> {
    KINDS.iter().find(|k| k.name == name)
}

impl FaultKind {
    /// The kind's name (`esc_silent`, ...).
    pub fn name(&self) -> &'static str {
        KINDS[self.index()].name
    }

    /// The kind's position in [`KINDS`] (also its wire code).
    pub fn index(&self) -> usize {
        match self {
            Self::CanDrop { .. } => 0,
            Self::CanDelay { .. } => 1,
            Self::CanCorrupt { .. } => 2,
            Self::CanBusOff => 3,
            Self::CanBabble { .. } => 4,
            Self::EscSilent => 5,
            Self::EscReboot { .. } => 6,
            Self::EscTelemetryStuck => 7,
            Self::EscMotorFailure { .. } => 8,
            Self::EscOverheat { .. } => 9,
            Self::EscOverCurrent { .. } => 10,
            Self::TicStall => 11,
            Self::TicNoReply => 12,
            Self::TicCorrupt { .. } => 13,
            Self::TicReset => 14,
            Self::SensorDropout => 15,
            Self::SensorStuck => 16,
            Self::SensorBias { .. } => 17,
            Self::SensorNoise { .. } => 18,
            Self::SensorDelay { .. } => 19,
            Self::GnssLoss => 20,
            Self::GnssJump { .. } => 21,
            Self::Wind { .. } => 22,
            Self::Payload { .. } => 23,
            Self::NodeKill => 24,
            Self::NodeStall => 25,
        }
    }

    /// What it acts on.
    pub fn class(&self) -> TargetClass {
        KINDS[self.index()].class
    }

    /// The parameters as `key=value` text (for events and the summary).
    pub fn params_text(&self) -> String {
        let v3 = |v: &[f64; 3]| format!("[{}, {}, {}]", v[0], v[1], v[2]);
        match self {
            Self::CanDrop {
                probability,
                data_type_ids,
                source_nodes,
            } => {
                let mut s = format!("probability={probability}");
                if !data_type_ids.is_empty() {
                    s += &format!(" data_type_ids={data_type_ids:?}");
                }
                if !source_nodes.is_empty() {
                    s += &format!(" source_nodes={source_nodes:?}");
                }
                s
            }
            Self::CanDelay { delay_s, jitter_s } => {
                format!("delay_s={delay_s} jitter_s={jitter_s}")
            }
            Self::CanCorrupt { probability } | Self::TicCorrupt { probability } => {
                format!("probability={probability}")
            }
            Self::CanBabble { rate_hz, node_id } => format!("rate_hz={rate_hz} node_id={node_id}"),
            Self::EscReboot { down_s } => format!("down_s={down_s}"),
            Self::EscMotorFailure {
                thrust_fraction,
                telemetry_shows,
            } => format!("thrust_fraction={thrust_fraction} telemetry_shows={telemetry_shows}"),
            Self::EscOverheat { temperature_k } => format!("temperature_k={temperature_k}"),
            Self::EscOverCurrent { current_a } => format!("current_a={current_a}"),
            Self::SensorBias { offset } => format!("offset={}", v3(offset)),
            Self::SensorNoise { sigma } => format!("sigma={sigma}"),
            Self::SensorDelay { delay_s } => format!("delay_s={delay_s}"),
            Self::GnssJump { jump_m } => format!("jump_m={}", v3(jump_m)),
            Self::Wind {
                wind_m_s,
                gust_m_s,
                gust_period_s,
            } => format!(
                "wind_m_s={} gust_m_s={gust_m_s} gust_period_s={gust_period_s}",
                v3(wind_m_s)
            ),
            Self::Payload { mass_kg } => format!("mass_kg={mass_kg}"),
            Self::CanBusOff
            | Self::EscSilent
            | Self::EscTelemetryStuck
            | Self::TicStall
            | Self::TicNoReply
            | Self::TicReset
            | Self::SensorDropout
            | Self::SensorStuck
            | Self::GnssLoss
            | Self::NodeKill
            | Self::NodeStall => String::new(),
        }
    }
}

/// A scheduled fault: what, where, when.
#[derive(Debug, Clone, PartialEq)]
pub struct Fault {
    /// What fails.
    pub kind: FaultKind,
    /// Where.
    pub target: FaultTarget,
    /// Start on the run's clock (s since the run started).
    pub at_s: f64,
    /// How long (s); `None` until the end of the run.
    pub duration_s: Option<f64>,
    /// Seed of the fault's random draws (drop, corrupt, jitter, noise).
    pub seed: u64,
}

impl Fault {
    /// The end on the run's clock (s), if any.
    pub fn end_s(&self) -> Option<f64> {
        self.duration_s.map(|d| self.at_s + d)
    }

    /// Whether two faults overlap in time.
    pub fn overlaps(&self, other: &Fault) -> bool {
        let a_end = self.end_s().unwrap_or(f64::INFINITY);
        let b_end = other.end_s().unwrap_or(f64::INFINITY);
        self.at_s < b_end && other.at_s < a_end
    }

    /// `kind target params` (for events and logs).
    pub fn describe(&self) -> String {
        let p = self.kind.params_text();
        if p.is_empty() {
            format!("{} {}", self.kind.name(), self.target)
        } else {
            format!("{} {} {p}", self.kind.name(), self.target)
        }
    }

    /// The fault as written: the spec that [`FaultSpec::to_fault`] reads back into this very
    /// fault, its seed explicit (so the fault no longer depends on its position in a list).
    /// The supervisor keeps a run's faults in the run folder this way, for a restarted plant.
    ///
    /// ```
    /// use valhil_drivers::faults::FaultSpec;
    /// let spec = FaultSpec { kind: "can_delay".into(), delay_s: Some(0.01), at_s: 2.0, ..Default::default() };
    /// let f = spec.to_fault("faults[0]").unwrap();
    /// let back = f.to_spec();
    /// assert_eq!(back.seed, Some(f.seed));
    /// assert_eq!(back.to_fault("elsewhere").unwrap(), f);
    /// ```
    pub fn to_spec(&self) -> FaultSpec {
        let mut s = FaultSpec {
            kind: self.kind.name().to_string(),
            target: Some(self.target.to_string()),
            at_s: self.at_s,
            duration_s: self.duration_s,
            seed: Some(self.seed),
            ..FaultSpec::default()
        };
        match &self.kind {
            FaultKind::CanDrop {
                probability,
                data_type_ids,
                source_nodes,
            } => {
                s.probability = Some(*probability);
                s.data_type_ids = Some(data_type_ids.clone());
                s.source_nodes = Some(source_nodes.clone());
            }
            FaultKind::CanDelay { delay_s, jitter_s } => {
                s.delay_s = Some(*delay_s);
                s.jitter_s = Some(*jitter_s);
            }
            FaultKind::CanCorrupt { probability } | FaultKind::TicCorrupt { probability } => {
                s.probability = Some(*probability);
            }
            FaultKind::CanBabble { rate_hz, node_id } => {
                s.rate_hz = Some(*rate_hz);
                s.node_id = Some(*node_id);
            }
            FaultKind::EscReboot { down_s } => s.down_s = Some(*down_s),
            FaultKind::EscMotorFailure {
                thrust_fraction,
                telemetry_shows,
            } => {
                s.thrust_fraction = Some(*thrust_fraction);
                s.telemetry_shows = Some(*telemetry_shows);
            }
            FaultKind::EscOverheat { temperature_k } => s.temperature_k = Some(*temperature_k),
            FaultKind::EscOverCurrent { current_a } => s.current_a = Some(*current_a),
            FaultKind::SensorBias { offset } => s.offset = Some(*offset),
            FaultKind::SensorNoise { sigma } => s.sigma = Some(*sigma),
            FaultKind::SensorDelay { delay_s } => s.delay_s = Some(*delay_s),
            FaultKind::GnssJump { jump_m } => s.jump_m = Some(*jump_m),
            FaultKind::Wind {
                wind_m_s,
                gust_m_s,
                gust_period_s,
            } => {
                s.wind_m_s = Some(*wind_m_s);
                s.gust_m_s = Some(*gust_m_s);
                s.gust_period_s = Some(*gust_period_s);
            }
            FaultKind::Payload { mass_kg } => s.mass_kg = Some(*mass_kg),
            FaultKind::CanBusOff
            | FaultKind::EscSilent
            | FaultKind::EscTelemetryStuck
            | FaultKind::TicStall
            | FaultKind::TicNoReply
            | FaultKind::TicReset
            | FaultKind::SensorDropout
            | FaultKind::SensorStuck
            | FaultKind::GnssLoss
            | FaultKind::NodeKill
            | FaultKind::NodeStall => {}
        }
        s
    }
}

/// A fault as written: one flat table whose `kind` says which parameters it takes (see the
/// module docs). Absent parameters take the defaults documented on [`FaultKind`]'s fields:
/// `telemetry_shows = false`, `jitter_s = 0`, `node_id = 100`, `gust_m_s = 0`,
/// `gust_period_s = 5`, empty filters; the others are required.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultSpec {
    /// The kind's name.
    pub kind: String,
    /// Where (`bus`, `esc1`..`esc4`, `tic1`..`tic4`, `ahrs`, `gnss`, `plant`, a node name);
    /// `bus`, `gnss` and `plant` are the defaults of the kinds that act only there.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<String>,
    /// Start (s on the run's clock), >= 0.
    #[serde(default)]
    pub at_s: f64,
    /// Duration (s), > 0; absent: until the end.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// Seed of the fault's random draws, at most `i64::MAX` (a TOML integer); absent: derived
    /// from its position.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub probability: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub data_type_ids: Option<Vec<u16>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub source_nodes: Option<Vec<u8>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub delay_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub jitter_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub rate_hz: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub node_id: Option<u8>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub down_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub thrust_fraction: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub telemetry_shows: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub temperature_k: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub current_a: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub offset: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub sigma: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub jump_m: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub wind_m_s: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub gust_m_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub gust_period_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[allow(missing_docs)]
    pub mass_kg: Option<f64>,
}

impl FaultSpec {
    /// The names of the parameters given.
    fn given(&self) -> Vec<&'static str> {
        let mut v = Vec::new();
        macro_rules! g {
            ($($f:ident),*) => { $( if self.$f.is_some() { v.push(stringify!($f)); } )* };
        }
        g!(
            probability,
            data_type_ids,
            source_nodes,
            delay_s,
            jitter_s,
            rate_hz,
            node_id,
            down_s,
            thrust_fraction,
            telemetry_shows,
            temperature_k,
            current_a,
            offset,
            sigma,
            jump_m,
            wind_m_s,
            gust_m_s,
            gust_period_s,
            mass_kg
        );
        v
    }

    /// The typed fault; errors name `prefix.<key>` (e.g. `faults[2].probability`). The seed
    /// defaults to a hash of `prefix`.
    pub fn to_fault(&self, prefix: &str) -> Result<Fault, ConfigError> {
        let key = |n: &str| format!("{prefix}.{n}");
        let err = |n: &str, why: String| Err(ConfigError::new(key(n), why));
        let Some(info) = kind_info(&self.kind) else {
            let names: Vec<_> = KINDS.iter().map(|k| k.name).collect();
            return err(
                "kind",
                format!(
                    "unknown fault kind `{}` (known: {})",
                    self.kind,
                    names.join(", ")
                ),
            );
        };
        for p in self.given() {
            if !info.params.contains(&p) {
                return err(
                    p,
                    format!(
                        "not a parameter of {} (its parameters: {})",
                        info.name,
                        if info.params.is_empty() {
                            "none".to_string()
                        } else {
                            info.params.join(", ")
                        }
                    ),
                );
            }
        }
        if !(self.at_s.is_finite() && self.at_s >= 0.0) {
            return err(
                "at_s",
                format!("must be finite and >= 0 s, got {}", self.at_s),
            );
        }
        if let Some(d) = self.duration_s
            && !(d.is_finite() && d > 0.0)
        {
            return err("duration_s", format!("must be finite and > 0 s, got {d}"));
        }
        if info.needs_duration && self.duration_s.is_none() {
            return err(
                "duration_s",
                format!("{} needs a duration (how long the loop stops)", info.name),
            );
        }
        let target = parse_target(info, self.target.as_deref())
            .map_err(|why| ConfigError::new(key("target"), why))?;
        let need = |n: &str, v: Option<f64>| -> Result<f64, ConfigError> {
            v.ok_or_else(|| ConfigError::new(key(n), format!("{} needs `{n}`", info.name)))
        };
        let range = |n: &str, v: f64, lo: f64, hi: f64, unit: &str| -> Result<f64, ConfigError> {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(v)
            } else {
                Err(ConfigError::new(
                    key(n),
                    format!("must be in [{lo}, {hi}]{unit}, got {v}"),
                ))
            }
        };
        let finite3 = |n: &str, v: [f64; 3], limit: f64| -> Result<[f64; 3], ConfigError> {
            if v.iter().all(|x| x.is_finite() && x.abs() <= limit) {
                Ok(v)
            } else {
                Err(ConfigError::new(
                    key(n),
                    format!("each component must be finite and within ±{limit}, got {v:?}"),
                ))
            }
        };
        let kind = match info.name {
            "can_drop" => {
                let ids = self.data_type_ids.clone().unwrap_or_default();
                let nodes = self.source_nodes.clone().unwrap_or_default();
                if ids.len() > MAX_FILTER {
                    return err("data_type_ids", format!("at most {MAX_FILTER} IDs"));
                }
                if nodes.len() > MAX_FILTER {
                    return err("source_nodes", format!("at most {MAX_FILTER} nodes"));
                }
                if let Some(&n) = nodes.iter().find(|&&n| n == 0 || n > 127) {
                    return err("source_nodes", format!("node ID {n} is not in 1..=127"));
                }
                FaultKind::CanDrop {
                    probability: range(
                        "probability",
                        need("probability", self.probability)?,
                        0.0,
                        1.0,
                        "",
                    )?,
                    data_type_ids: ids,
                    source_nodes: nodes,
                }
            }
            "can_delay" => FaultKind::CanDelay {
                delay_s: range("delay_s", need("delay_s", self.delay_s)?, 0.0, 1.0, " s")?,
                jitter_s: range("jitter_s", self.jitter_s.unwrap_or(0.0), 0.0, 1.0, " s")?,
            },
            "can_corrupt" => FaultKind::CanCorrupt {
                probability: range(
                    "probability",
                    need("probability", self.probability)?,
                    0.0,
                    1.0,
                    "",
                )?,
            },
            "can_bus_off" => FaultKind::CanBusOff,
            "can_babble" => {
                let rate_hz = need("rate_hz", self.rate_hz)?;
                if !(rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= MAX_BABBLE_RATE_HZ) {
                    return err(
                        "rate_hz",
                        format!("must be in (0, {MAX_BABBLE_RATE_HZ}] Hz, got {rate_hz}"),
                    );
                }
                let node_id = self.node_id.unwrap_or(100);
                if node_id == 0 || node_id > 127 {
                    return err("node_id", format!("must be in 1..=127, got {node_id}"));
                }
                FaultKind::CanBabble { rate_hz, node_id }
            }
            "esc_silent" => FaultKind::EscSilent,
            "esc_reboot" => FaultKind::EscReboot {
                down_s: range("down_s", need("down_s", self.down_s)?, 0.0, 60.0, " s")?,
            },
            "esc_telemetry_stuck" => FaultKind::EscTelemetryStuck,
            "esc_motor_failure" => FaultKind::EscMotorFailure {
                thrust_fraction: range(
                    "thrust_fraction",
                    need("thrust_fraction", self.thrust_fraction)?,
                    0.0,
                    1.0,
                    "",
                )?,
                telemetry_shows: self.telemetry_shows.unwrap_or(false),
            },
            "esc_overheat" => FaultKind::EscOverheat {
                temperature_k: range(
                    "temperature_k",
                    need("temperature_k", self.temperature_k)?,
                    200.0,
                    500.0,
                    " K",
                )?,
            },
            "esc_overcurrent" => FaultKind::EscOverCurrent {
                current_a: range(
                    "current_a",
                    need("current_a", self.current_a)?,
                    0.0,
                    500.0,
                    " A",
                )?,
            },
            "tic_stall" => FaultKind::TicStall,
            "tic_no_reply" => FaultKind::TicNoReply,
            "tic_corrupt" => FaultKind::TicCorrupt {
                probability: range(
                    "probability",
                    need("probability", self.probability)?,
                    0.0,
                    1.0,
                    "",
                )?,
            },
            "tic_reset" => FaultKind::TicReset,
            "sensor_dropout" => FaultKind::SensorDropout,
            "sensor_stuck" => FaultKind::SensorStuck,
            "sensor_bias" => FaultKind::SensorBias {
                offset: finite3(
                    "offset",
                    self.offset.ok_or_else(|| {
                        ConfigError::new(key("offset"), "sensor_bias needs `offset`")
                    })?,
                    1000.0,
                )?,
            },
            "sensor_noise" => FaultKind::SensorNoise {
                sigma: range("sigma", need("sigma", self.sigma)?, 0.0, 100.0, "")?,
            },
            "sensor_delay" => FaultKind::SensorDelay {
                delay_s: range("delay_s", need("delay_s", self.delay_s)?, 0.0, 1.0, " s")?,
            },
            "gnss_loss" => FaultKind::GnssLoss,
            "gnss_jump" => FaultKind::GnssJump {
                jump_m: finite3(
                    "jump_m",
                    self.jump_m.ok_or_else(|| {
                        ConfigError::new(key("jump_m"), "gnss_jump needs `jump_m`")
                    })?,
                    1000.0,
                )?,
            },
            "wind" => {
                let gust_period_s = self.gust_period_s.unwrap_or(5.0);
                if !(gust_period_s.is_finite() && gust_period_s > 0.0) {
                    return err(
                        "gust_period_s",
                        format!("must be finite and > 0 s, got {gust_period_s}"),
                    );
                }
                FaultKind::Wind {
                    wind_m_s: finite3(
                        "wind_m_s",
                        self.wind_m_s.ok_or_else(|| {
                            ConfigError::new(key("wind_m_s"), "wind needs `wind_m_s`")
                        })?,
                        50.0,
                    )?,
                    gust_m_s: range("gust_m_s", self.gust_m_s.unwrap_or(0.0), 0.0, 50.0, " m/s")?,
                    gust_period_s,
                }
            }
            "payload" => FaultKind::Payload {
                mass_kg: range(
                    "mass_kg",
                    need("mass_kg", self.mass_kg)?,
                    -50.0,
                    50.0,
                    " kg",
                )?,
            },
            "node_kill" => FaultKind::NodeKill,
            "node_stall" => FaultKind::NodeStall,
            other => return err("kind", format!("internal: kind `{other}` has no parser")),
        };
        if let Some(seed) = self.seed
            && i64::try_from(seed).is_err()
        {
            return err(
                "seed",
                format!("must be at most {} (a TOML integer), got {seed}", i64::MAX),
            );
        }
        Ok(Fault {
            kind,
            target,
            at_s: self.at_s,
            duration_s: self.duration_s,
            seed: self.seed.unwrap_or_else(|| seed_of(prefix)),
        })
    }
}

/// FNV-1a of the text, top bit cleared: a stable default seed per position that a TOML
/// integer (an `i64`) can hold, so that [`Fault::to_spec`] can write it.
fn seed_of(s: &str) -> u64 {
    let h = s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
    });
    h & (i64::MAX as u64)
}

fn parse_index(t: &str, what: &str) -> Result<usize, String> {
    match t.strip_prefix(what).and_then(|n| n.parse::<usize>().ok()) {
        Some(n @ 1..=4) => Ok(n - 1),
        _ => Err(format!("`{t}` is not one of {what}1..{what}4")),
    }
}

fn parse_target(info: &KindInfo, target: Option<&str>) -> Result<FaultTarget, String> {
    let need = || format!("{} needs a target", info.name);
    match info.class {
        TargetClass::Bus => match target.unwrap_or("bus") {
            "bus" => Ok(FaultTarget::Bus),
            t => Err(format!("{} acts on the bus, not `{t}`", info.name)),
        },
        TargetClass::Plant => match target.unwrap_or("plant") {
            "plant" => Ok(FaultTarget::Plant),
            t => Err(format!("{} acts on the plant, not `{t}`", info.name)),
        },
        TargetClass::Gnss => match target.unwrap_or("gnss") {
            "gnss" => Ok(FaultTarget::Gnss),
            t => Err(format!("{} acts on the GNSS only, not `{t}`", info.name)),
        },
        TargetClass::Sensor => match target.ok_or_else(need)? {
            "ahrs" => Ok(FaultTarget::Ahrs),
            "gnss" => Ok(FaultTarget::Gnss),
            t => Err(format!("{} acts on `ahrs` or `gnss`, not `{t}`", info.name)),
        },
        TargetClass::Esc => parse_index(target.ok_or_else(need)?, "esc").map(FaultTarget::Esc),
        TargetClass::Tic => parse_index(target.ok_or_else(need)?, "tic").map(FaultTarget::Tic),
        TargetClass::Node => {
            let t = target.ok_or_else(need)?;
            if t.is_empty() || !t.chars().all(|c| c.is_ascii_lowercase()) {
                return Err(format!("`{t}` is not a node name"));
            }
            Ok(FaultTarget::Node(t.to_string()))
        }
    }
}

/// Reads a list of specs (`faults[i]` in errors) and refuses two faults on one target that
/// overlap in time: one device has one fault at a time.
pub fn faults_from_specs(specs: &[FaultSpec], key: &str) -> Result<Vec<Fault>, ConfigError> {
    let mut out: Vec<Fault> = Vec::with_capacity(specs.len());
    for (i, s) in specs.iter().enumerate() {
        let prefix = format!("{key}[{i}]");
        let f = s.to_fault(&prefix)?;
        if let Some((j, g)) = out
            .iter()
            .enumerate()
            .find(|(_, g)| g.target == f.target && slot(&g.kind) == slot(&f.kind) && g.overlaps(&f))
        {
            return Err(ConfigError::new(
                prefix,
                format!(
                    "overlaps {key}[{j}] ({}) on {}: one fault per target at a time",
                    g.kind.name(),
                    f.target
                ),
            ));
        }
        out.push(f);
    }
    Ok(out)
}

/// Faults on one target that can coexist live in different slots (wind and payload both act
/// on the plant).
pub fn slot(kind: &FaultKind) -> u8 {
    match kind {
        FaultKind::Payload { .. } => 1,
        _ => 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(text: &str) -> FaultSpec {
        toml::from_str(text).unwrap()
    }

    #[test]
    fn every_kind_has_a_parser_and_a_name_round_trip() {
        for (n, info) in KINDS.iter().enumerate() {
            let mut s = FaultSpec {
                kind: info.name.to_string(),
                duration_s: Some(1.0),
                ..Default::default()
            };
            s.target = Some(
                match info.class {
                    TargetClass::Bus => "bus",
                    TargetClass::Esc => "esc1",
                    TargetClass::Tic => "tic4",
                    TargetClass::Sensor => "ahrs",
                    TargetClass::Gnss => "gnss",
                    TargetClass::Plant => "plant",
                    TargetClass::Node => "control",
                }
                .to_string(),
            );
            s.probability = Some(0.5);
            s.delay_s = Some(0.01);
            s.rate_hz = Some(1000.0);
            s.down_s = Some(0.5);
            s.thrust_fraction = Some(0.0);
            s.temperature_k = Some(380.0);
            s.current_a = Some(60.0);
            s.offset = Some([0.1, 0.0, 0.0]);
            s.sigma = Some(0.1);
            s.jump_m = Some([5.0, 0.0, 0.0]);
            s.wind_m_s = Some([3.0, 0.0, 0.0]);
            s.mass_kg = Some(0.5);
            // Keep only the kind's own parameters.
            let all = s.clone();
            for p in all.given() {
                if !info.params.contains(&p) {
                    clear(&mut s, p);
                }
            }
            // Each at its own position, so that the derived seeds differ (about half of the
            // raw hashes would not fit a TOML integer).
            let f = s
                .to_fault(&format!("faults[{n}]"))
                .unwrap_or_else(|e| panic!("{}: {e}", info.name));
            assert_eq!(f.kind.name(), info.name);
            assert_eq!(KINDS[f.kind.index()].name, info.name);
            // Written back and read again, through TOML text as the run folder keeps it, with
            // a start and a duration that have no short decimal form: the same fault, its
            // seed included, whatever prefix reads it.
            let mut f = f;
            f.at_s = 1.0 / 3.0;
            f.duration_s = Some(0.1 + 0.2);
            let text = toml::to_string(&f.to_spec()).unwrap();
            let back = spec(&text)
                .to_fault("elsewhere")
                .unwrap_or_else(|e| panic!("{}: {e}\n{text}", info.name));
            assert_eq!(back, f, "{text}");
        }
    }

    fn clear(s: &mut FaultSpec, p: &str) {
        match p {
            "probability" => s.probability = None,
            "delay_s" => s.delay_s = None,
            "rate_hz" => s.rate_hz = None,
            "down_s" => s.down_s = None,
            "thrust_fraction" => s.thrust_fraction = None,
            "temperature_k" => s.temperature_k = None,
            "current_a" => s.current_a = None,
            "offset" => s.offset = None,
            "sigma" => s.sigma = None,
            "jump_m" => s.jump_m = None,
            "wind_m_s" => s.wind_m_s = None,
            "mass_kg" => s.mass_kg = None,
            _ => {}
        }
    }

    #[test]
    fn errors_name_the_key() {
        let e = |t: &str| spec(t).to_fault("faults[3]").unwrap_err().to_string();
        assert!(e("kind = 'esc_melt'").contains("faults[3].kind"));
        assert!(e("kind = 'esc_melt'").contains("unknown fault kind `esc_melt`"));
        assert!(e("kind = 'esc_silent'\ntarget = 'esc7'").contains("faults[3].target"));
        assert!(e("kind = 'esc_silent'").contains("needs a target"));
        assert!(e("kind = 'esc_silent'\ntarget = 'tic1'").contains("not one of esc1..esc4"));
        assert!(e("kind = 'can_drop'\nprobability = 1.5").contains("faults[3].probability"));
        assert!(e("kind = 'can_drop'").contains("needs `probability`"));
        assert!(e("kind = 'esc_silent'\ntarget = 'esc1'\nsigma = 1.0").contains("faults[3].sigma"));
        assert!(e("kind = 'gnss_loss'\ntarget = 'ahrs'").contains("GNSS only"));
        assert!(e("kind = 'node_stall'\ntarget = 'control'").contains("faults[3].duration_s"));
        assert!(e("kind = 'wind'\nwind_m_s = [1, 2, 1e9]").contains("faults[3].wind_m_s"));
        assert!(e("kind = 'can_bus_off'\nat_s = -1.0").contains("faults[3].at_s"));
        assert!(e("kind = 'can_babble'\nrate_hz = 1e6").contains("faults[3].rate_hz"));
        assert!(
            e("kind = 'can_drop'\nprobability = 0.1\nsource_nodes = [0]")
                .contains("faults[3].source_nodes")
        );
        // Unknown keys are refused by serde, naming them.
        let bad: Result<FaultSpec, _> = toml::from_str("kind = 'can_bus_off'\nprobabilty = 1.0");
        assert!(bad.unwrap_err().to_string().contains("probabilty"));
    }

    #[test]
    fn overlapping_faults_on_one_target_are_refused_others_pass() {
        let a = spec("kind = 'esc_silent'\ntarget = 'esc2'\nat_s = 1.0\nduration_s = 2.0");
        let b = spec("kind = 'esc_reboot'\ntarget = 'esc2'\nat_s = 2.5\ndown_s = 0.1");
        let c = spec("kind = 'esc_reboot'\ntarget = 'esc3'\nat_s = 2.5\ndown_s = 0.1");
        let d = spec("kind = 'esc_reboot'\ntarget = 'esc2'\nat_s = 3.0\ndown_s = 0.1");
        let e = faults_from_specs(&[a.clone(), b], "faults").unwrap_err();
        assert_eq!(e.key, "faults[1]");
        assert!(e.reason.contains("overlaps faults[0] (esc_silent) on esc2"));
        assert_eq!(faults_from_specs(&[a, c, d], "faults").unwrap().len(), 3);
        // Wind and payload share the plant.
        let w = spec("kind = 'wind'\nwind_m_s = [3, 0, 0]");
        let p = spec("kind = 'payload'\nmass_kg = 0.5\nat_s = 4.0");
        assert_eq!(faults_from_specs(&[w, p], "faults").unwrap().len(), 2);
    }

    #[test]
    fn describe_carries_the_parameters() {
        let f = spec("kind = 'can_drop'\nprobability = 0.05\ndata_type_ids = [1030]")
            .to_fault("f")
            .unwrap();
        assert_eq!(
            f.describe(),
            "can_drop bus probability=0.05 data_type_ids=[1030]"
        );
        let g = spec("kind = 'esc_silent'\ntarget = 'esc4'")
            .to_fault("f")
            .unwrap();
        assert_eq!(g.describe(), "esc_silent esc4");
        // Seeds: explicit, or stable per position.
        assert_eq!(
            spec("kind = 'esc_silent'\ntarget = 'esc4'")
                .to_fault("f")
                .unwrap()
                .seed,
            g.seed
        );
        assert_ne!(
            spec("kind = 'esc_silent'\ntarget = 'esc4'")
                .to_fault("g")
                .unwrap()
                .seed,
            g.seed
        );
    }
}
