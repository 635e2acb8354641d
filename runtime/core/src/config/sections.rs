//! The typed sections of the configuration: one struct per table, each with its defaults
//! and the checks that need more than one key.

use serde::{Deserialize, Serialize};
use valhil_controllers::cascade::ControlConfig;
use valhil_controllers::mission::MissionConfig;
use valhil_plant::params::{Airframe, PlantParams};

/// When a flight counts as tracking the path. Read by `valhil experiment` and `valhil run`;
/// repeated in their JSON output.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Criteria {
    /// Largest RMS horizontal distance to the moving reference over the path and hold (m).
    pub max_rms_xy_m: f64,
    /// Largest horizontal distance to the reference at any instant of the path and hold (m).
    pub max_xy_m: f64,
    /// Largest altitude deviation from the flight altitude over the path and hold (m).
    pub max_alt_dev_m: f64,
}

impl Default for Criteria {
    fn default() -> Self {
        Self {
            max_rms_xy_m: 0.5,
            max_xy_m: 1.5,
            max_alt_dev_m: 1.0,
        }
    }
}

/// Simulation settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Plant integration step (s).
    pub dt_s: f64,
    /// The controller runs every this many plant steps.
    pub control_every: u32,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            dt_s: 0.001,
            control_every: 1,
        }
    }
}

/// How the sensors, control and actuators loops are scheduled (`run.schedule`). The plant,
/// which stands in for the hardware, always runs on its timer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    /// Each loop wakes on its own timer at `run.rates.<node>_hz` and reads the newest input:
    /// every hop waits up to a period.
    Timer,
    /// Each loop wakes when its input arrives: sensors on a sensor transfer on the bus (a
    /// completed AHRS solution), control on a new `state`, actuators on a new `command`
    /// (iceoryx2 events, no polling). No trigger within `run.trigger_timeout_s` of the last
    /// tick and the tick runs anyway, counted as a deadline miss, so the watchdog and the
    /// failsafe act as under the timer. `run.rates.<node>_hz` does not apply to these loops.
    /// The default: the whole path, sensor frame to ESC command, about ten times shorter
    /// than on the timers, with the same tracking (docs/scheduling.md).
    #[default]
    Triggered,
}

impl Schedule {
    /// The code in [`crate::ipc::samples::LoopHealth::schedule`].
    ///
    /// ```
    /// use valhil_core::config::Schedule;
    /// assert_eq!(Schedule::from_code(Schedule::Triggered.code()), Some(Schedule::Triggered));
    /// ```
    pub fn code(self) -> u8 {
        match self {
            Self::Timer => 0,
            Self::Triggered => 1,
        }
    }

    /// The schedule of a code, `None` for an unknown one.
    pub fn from_code(code: u8) -> Option<Self> {
        match code {
            0 => Some(Self::Timer),
            1 => Some(Self::Triggered),
            _ => None,
        }
    }

    /// The name in the config file (`timer`, `triggered`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Timer => "timer",
            Self::Triggered => "triggered",
        }
    }
}

/// What a supervisor does when a node dies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum RestartPolicy {
    /// Report it and end the run.
    #[default]
    Never,
    /// Report it and start it again (up to `run.max_restarts` times per node).
    OnFailure,
}

/// Loop rates of the nodes (Hz).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RatesConfig {
    /// Plant (physics, emulated devices).
    pub plant_hz: f64,
    /// Sensors (bus to state estimate).
    pub sensors_hz: f64,
    /// Control (cascade and mixer).
    pub control_hz: f64,
    /// Actuators (commands to ESCs and Tics, watchdog).
    pub actuators_hz: f64,
}

impl Default for RatesConfig {
    /// The default rates of the table of nodes ([`crate::nodes::NODES`]).
    fn default() -> Self {
        use crate::nodes::NodeName;
        Self {
            plant_hz: NodeName::Plant.spec().default_rate_hz,
            sensors_hz: NodeName::Sensors.spec().default_rate_hz,
            control_hz: NodeName::Control.spec().default_rate_hz,
            actuators_hz: NodeName::Actuators.spec().default_rate_hz,
        }
    }
}

impl RatesConfig {
    /// The rate of `node`: `run.rates.<node>_hz` (Hz).
    ///
    /// ```
    /// use valhil_core::config::RatesConfig;
    /// use valhil_core::nodes::NodeName;
    /// assert_eq!(RatesConfig::default().hz(NodeName::Actuators), 400.0);
    /// ```
    pub fn hz(&self, node: crate::nodes::NodeName) -> f64 {
        use crate::nodes::NodeName;
        match node {
            NodeName::Plant => self.plant_hz,
            NodeName::Sensors => self.sensors_hz,
            NodeName::Control => self.control_hz,
            NodeName::Actuators => self.actuators_hz,
        }
    }

    /// Each node of [`crate::nodes::NODES`] with its key below `run` (`rates.<node>_hz`) and
    /// its rate (Hz).
    pub fn per_node(&self) -> impl Iterator<Item = (String, f64)> + '_ {
        crate::nodes::NODES
            .iter()
            .map(|n| (format!("rates.{}_hz", n.key), self.hz(n.name)))
    }
}

/// The Tic stepper boards of the four arms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TicConfig {
    /// Serial ports: `["emulated"]` for the simulated plant's pty (all four boards on one
    /// line), one path shared by all boards (`["/dev/ttyACM0"]`), or four paths, one per arm
    /// (`["/dev/tic0", "/dev/tic1", "/dev/tic2", "/dev/tic3"]`).
    pub ports: Vec<String>,
    /// Pololu-protocol device numbers of arms 1..4 (ignored with one port per arm and
    /// `compact = true`).
    pub device_numbers: [u8; 4],
    /// Use the compact protocol (only with one port per arm).
    pub compact: bool,
    /// Baud rate.
    pub baud: u32,
    /// Microsteps per metre of arm travel.
    pub steps_per_m: f64,
    /// Tic position (microsteps) at an arm length of 0 m.
    pub zero_offset_steps: i32,
    /// How long to wait for a response (ms).
    pub response_timeout_ms: u64,
}

impl Default for TicConfig {
    fn default() -> Self {
        Self {
            ports: vec!["emulated".into()],
            device_numbers: [0, 1, 2, 3],
            compact: false,
            baud: 115_200,
            steps_per_m: 200_000.0,
            zero_offset_steps: -40_000,
            response_timeout_ms: 50,
        }
    }
}

/// Optional real-time setup per node (SCHED_FIFO priority, CPU affinity, timer slack,
/// mlockall); each off by default. Without the privilege a node warns and runs on, unless
/// `strict = true`, when it refuses to start.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeConfig {
    /// The plant node.
    pub plant: crate::rtloop::RtConfig,
    /// The sensors node.
    pub sensors: crate::rtloop::RtConfig,
    /// The control node.
    pub control: crate::rtloop::RtConfig,
    /// The actuators node.
    pub actuators: crate::rtloop::RtConfig,
}

impl RealtimeConfig {
    /// The `[run.realtime.<node>]` table of `node`.
    pub fn of(&self, node: crate::nodes::NodeName) -> &crate::rtloop::RtConfig {
        use crate::nodes::NodeName;
        match node {
            NodeName::Plant => &self.plant,
            NodeName::Sensors => &self.sensors,
            NodeName::Control => &self.control,
            NodeName::Actuators => &self.actuators,
        }
    }

    /// Each node of [`crate::nodes::NODES`] with its key (`plant`, ...) and its table.
    pub fn per_node(&self) -> impl Iterator<Item = (&'static str, &crate::rtloop::RtConfig)> {
        crate::nodes::NODES.iter().map(|n| (n.key, self.of(n.name)))
    }
}

/// Settings of `valhil run` and the nodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// iceoryx2 service prefix (`valhil/<prefix>/<stream>`); empty: `run<pid>` of the
    /// supervisor, so two runs on one machine never collide.
    pub prefix: String,
    /// `val` or `standard`.
    pub airframe: Airframe,
    /// Payload carried on the empty vehicle of `plant.mass_kg` (kg). The default makes the
    /// paper's headline 3.37 kg.
    pub payload_kg: f64,
    /// The CAN bus: `shm:<name>` (userspace, no kernel CAN needed), `vcan0`, `can0`, ...
    pub bus: String,
    /// Run the simulated plant (the bench). Off on hardware.
    pub simulated_plant: bool,
    /// Arm without `valhil arm`, as soon as the pre-arm checks pass. Refused unless the plant
    /// is simulated and `bus` is virtual (`shm:<name>`, `loopback`, `vcan*`).
    pub auto_arm: bool,
    /// Actuator watchdog: failsafe when no fresh command arrives within this (s).
    pub watchdog_timeout_s: f64,
    /// What to do when a node dies.
    pub restart: RestartPolicy,
    /// Restarts allowed per node with `restart = "on_failure"`.
    pub max_restarts: u32,
    /// Wait this long before restarting a dead node (s), so a crashing node cannot storm.
    pub restart_delay_s: f64,
    /// End the run when the simulated plant crashes. When false the run goes on to its end,
    /// the crashed vehicle staying on the ground with its rotors stopped.
    pub stop_on_crash: bool,
    /// Record the run with `valhil-logger` (a Rerun `.rrd` file next to the run folder).
    pub logger: bool,
    /// The logger starts a new `.rrd` file (a segment: `<stem>.2.rrd`, `<stem>.3.rrd`, …) this
    /// often (s), so that the index each file keeps in memory until it is finished stays
    /// bounded; 0: one file for the whole run, whatever its length.
    pub logger_segment_s: f64,
    /// Log the run's CAN traffic in candump format (a `.candump` file next to the run folder).
    pub candump: bool,
    /// Journal every node's ticks (tick times, inputs, what their devices gave them, outputs)
    /// for `valhil replay`: one `<node>-<incarnation>.journal` per node incarnation in the run
    /// folder.
    pub journal: bool,
    /// The fault injector ([`crate::faults`]): the plant's bus participants pass through it,
    /// `[[faults]]` and `valhil inject` act. `false`: the plant's frames go straight to the
    /// bus, and faults are refused.
    pub fault_injection: bool,
    /// How the sensors, control and actuators loops are scheduled: `timer` or `triggered`
    /// (see [`Schedule`]).
    pub schedule: Schedule,
    /// A triggered loop (`schedule = "triggered"`) runs at the latest this long after its last
    /// tick, trigger or not, and counts the tick a deadline miss (s).
    pub trigger_timeout_s: f64,
    /// Loop rates.
    pub rates: RatesConfig,
    /// Tic boards.
    pub tic: TicConfig,
    /// The DroneCAN ESC driver of the actuator node (node id, command type and rate, motor to
    /// ESC mapping, status node ids, status timeout).
    pub esc: valhil_drivers::esc::EscDriverConfig,
    /// Real-time setup of each node's loop thread.
    pub realtime: RealtimeConfig,
    /// The plant's emulated ESC nodes (layout, node ids, command timeout, status rate,
    /// battery and current model).
    pub emulated_esc: valhil_drivers::emulated::escs::EmulatedEscConfig,
    /// The plant's emulated AHRS and GNSS (node ids, rates, home point, reported accuracy).
    pub emulated_sensors: valhil_drivers::emulated::sensors::EmulatedSensorConfig,
    /// The sensors node's reader (home point, source node ids, freshness timeouts).
    pub sensor_reader: valhil_drivers::sensors::SensorReaderConfig,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            prefix: String::new(),
            airframe: Airframe::Val,
            payload_kg: 1.37,
            bus: "shm:valhil".into(),
            simulated_plant: true,
            auto_arm: false,
            watchdog_timeout_s: 0.05,
            restart: RestartPolicy::Never,
            max_restarts: 3,
            restart_delay_s: 0.5,
            stop_on_crash: true,
            logger: true,
            logger_segment_s: 300.0,
            candump: true,
            journal: false,
            fault_injection: true,
            schedule: Schedule::Triggered,
            trigger_timeout_s: 0.02,
            rates: RatesConfig::default(),
            tic: TicConfig::default(),
            esc: valhil_drivers::esc::EscDriverConfig::default(),
            realtime: RealtimeConfig::default(),
            emulated_esc: valhil_drivers::emulated::escs::EmulatedEscConfig::default(),
            emulated_sensors: valhil_drivers::emulated::sensors::EmulatedSensorConfig::default(),
            sensor_reader: valhil_drivers::sensors::SensorReaderConfig::default(),
        }
    }
}

impl RunConfig {
    /// The driver configuration of each Tic board (arms 1..4), from `run.tic` and the VAL arm
    /// range of `plant`.
    pub fn tic_driver_configs(
        &self,
        plant: &PlantParams,
    ) -> Vec<valhil_drivers::tic::TicDriverConfig> {
        let tic = &self.tic;
        (0..4)
            .map(|i| valhil_drivers::tic::TicDriverConfig {
                device_number: if tic.compact {
                    None
                } else {
                    Some(tic.device_numbers[i])
                },
                steps_per_m: tic.steps_per_m,
                zero_offset_steps: tic.zero_offset_steps,
                arm_min_m: plant.arms.l_min_m(),
                arm_max_m: plant.arms.l_max_m(),
                response_timeout_ms: tic.response_timeout_ms,
            })
            .collect()
    }

    pub(super) fn validate(&self) -> Result<(), String> {
        let bad = |k: &str, why: String| Err(format!("config key `run.{k}`: {why}"));
        // The services' own rule (empty: the supervisor picks `run<pid>`).
        if !self.prefix.is_empty()
            && let Err(e) = crate::ipc::services::validate_prefix(&self.prefix)
        {
            return bad("prefix", e.to_string());
        }
        if !(self.payload_kg.is_finite() && self.payload_kg >= 0.0) {
            return bad(
                "payload_kg",
                format!("must be finite and >= 0, got {}", self.payload_kg),
            );
        }
        if self.bus.trim().is_empty() {
            return bad(
                "bus",
                "must name a bus (`shm:<name>`, `vcan0`, `can0`)".into(),
            );
        }
        if self.auto_arm && !self.simulated_plant {
            return bad(
                "auto_arm",
                "is refused unless the plant is simulated (run.simulated_plant = true)".into(),
            );
        }
        if self.auto_arm && !is_virtual_bus(&self.bus) {
            return bad(
                "auto_arm",
                format!(
                    "auto-arm is refused on run.bus = `{}`: it is allowed only on virtual buses (shm:<name>, loopback, vcan*), where no real ESC can listen; set run.auto_arm = false and arm with `valhil arm --prefix <prefix>`",
                    self.bus
                ),
            );
        }
        if !(self.restart_delay_s.is_finite() && self.restart_delay_s >= 0.0) {
            return bad(
                "restart_delay_s",
                format!("must be finite and >= 0, got {}", self.restart_delay_s),
            );
        }
        if !(self.watchdog_timeout_s.is_finite() && self.watchdog_timeout_s > 0.0) {
            return bad(
                "watchdog_timeout_s",
                format!("must be finite and > 0, got {}", self.watchdog_timeout_s),
            );
        }
        if !(self.trigger_timeout_s.is_finite()
            && self.trigger_timeout_s >= 1e-4
            && self.trigger_timeout_s <= 1.0)
        {
            return bad(
                "trigger_timeout_s",
                format!(
                    "must be within 0.0001..=1 s (a triggered loop ticks at least this often), got {}",
                    self.trigger_timeout_s
                ),
            );
        }
        for (k, v) in self.rates.per_node() {
            if !(v.is_finite() && (1.0..=10_000.0).contains(&v)) {
                return bad(&k, format!("must be within 1..=10000 Hz, got {v}"));
            }
        }
        self.esc.validate("run.esc").map_err(|e| e.to_string())?;
        self.emulated_esc
            .validate("run.emulated_esc")
            .map_err(|e| e.to_string())?;
        self.emulated_sensors
            .validate("run.emulated_sensors")
            .map_err(|e| e.to_string())?;
        self.sensor_reader
            .validate("run.sensor_reader")
            .map_err(|e| e.to_string())?;
        for (k, rt) in self.realtime.per_node() {
            rt.validate()
                .map_err(|e| format!("config key `run.realtime.{k}`: {e}"))?;
        }
        let t = &self.tic;
        if !matches!(t.ports.len(), 1 | 4) {
            return bad(
                "tic.ports",
                format!(
                    "give one port (shared line) or four (one per arm), got {}",
                    t.ports.len()
                ),
            );
        }
        if t.ports.iter().any(|p| p == "emulated") && !self.simulated_plant {
            return bad("tic.ports", "`emulated` needs the simulated plant".into());
        }
        if t.compact && t.ports.len() != 4 {
            return bad(
                "tic.compact",
                "the compact protocol needs one port per arm".into(),
            );
        }
        if let Some(d) = t.device_numbers.iter().find(|&&d| d > 127) {
            return bad("tic.device_numbers", format!("{d} exceeds 127"));
        }
        if !(t.steps_per_m.is_finite() && t.steps_per_m != 0.0) {
            return bad("tic.steps_per_m", "must be finite and non-zero".into());
        }
        if t.baud == 0 {
            return bad("tic.baud", "must be > 0".into());
        }
        Ok(())
    }
}

/// Whether `bus` names a virtual bus, where no real ESC can listen: the shared-memory bus
/// (`shm:<name>`), the in-process loopback (`loopback`, `loopback:<name>`), or a SocketCAN
/// `vcan*` interface. `run.auto_arm` is allowed only on these.
///
/// ```
/// use valhil_core::config::is_virtual_bus;
/// assert!(is_virtual_bus("shm:valhil") && is_virtual_bus("vcan0") && is_virtual_bus("loopback"));
/// assert!(!is_virtual_bus("can0") && !is_virtual_bus("slcan0"));
/// ```
pub fn is_virtual_bus(bus: &str) -> bool {
    let b = bus.trim();
    b.starts_with("shm:") || b == "loopback" || b.starts_with("loopback:") || b.starts_with("vcan")
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Plant parameters (the paper's by default). `plant.mass_kg` is the total mass.
    pub plant: PlantParams,
    /// Controller gains and limits.
    pub control: ControlConfig,
    /// Take-off, path and hold.
    pub mission: MissionConfig,
    /// Tracking criteria.
    pub criteria: Criteria,
    /// Simulation step.
    pub sim: SimConfig,
    /// `valhil run` and its nodes.
    pub run: RunConfig,
    /// Faults injected during a `valhil run` (`[[faults]]` tables, see
    /// [`valhil_drivers::faults`]); none by default.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub faults: Vec<valhil_drivers::faults::FaultSpec>,
}
