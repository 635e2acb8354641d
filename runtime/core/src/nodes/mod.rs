//! The real-time nodes of a HIL run, one process each (`valhil node <name>`):
//!
//! | node | reads | does | writes |
//! |---|---|---|---|
//! | `plant` | ESC commands on the bus, Tic commands on its pty | the simulated airframe in real time; plays the ESCs, the AHRS and the GNSS on the bus and the Tic boards on a pty | bus frames, `truth` |
//! | `sensors` | AHRS and GNSS on the bus | decodes them into a state estimate | `state` |
//! | `control` | `state`, `feedback` | mission, cascades and mixer of the configured airframe | `setpoint`, `command` |
//! | `actuators` | `command`, `operator`, `state` | arming, watchdog, failsafe; DroneCAN ESC commands and Tic commands | bus frames, serial, `feedback` |
//!
//! The streams each node reads and publishes are listed once, in [`NODES`].
//!
//! Each node is a [`Node`]: built from the config and its devices (transports behind small
//! traits: a [`CanBus`], the Tic boards), it is started, ticked with plain input values
//! (samples, the [`Tick`] with the loop's time) and returns plain output values, and is
//! stopped. It never touches iceoryx2, a clock or the stop flag: one generic runtime function,
//! [`run`], owns the fixed-rate loop, the real-time setup, the health publishing, the stop
//! flag and the events, and moves samples between the node and its streams through the
//! node's [`Ports`]. So a node's step runs as well in a test, in one thread, with no process
//! and no iceoryx2 (see `tests/lockstep.rs`): what deterministic replay builds on.
//!
//! Each loop reads the newest sample of each input at its own tick, so a slow or dead
//! producer never blocks a consumer. Every node publishes its loop health and its events.
//! On hardware the plant node is absent and nothing else changes but the config.

pub mod actuators;
pub mod control;
pub mod plant;
pub mod sensors;
pub mod tape;

use std::cell::RefCell;
use std::ops::ControlFlow;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::{Context, Result};
use valhil_drivers::can::{AcceptanceFilter, BusOptions, CanBus, open_bus};

use crate::config::{Config, Schedule};
use crate::ipc::samples::{self, Event, EventCode, EventLevel, LoopHealth, NodeId};
use crate::ipc::services::{ServiceSet, Stream};
use crate::rtloop::{FixedRateLoop, KernelRt, MissPolicy, RtConfig, Tick, TriggeredLoop, Wake};

/// Which node a process runs. The variants are in the order of [`NODES`] (a test checks it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum NodeName {
    /// The simulated plant (bench only).
    Plant,
    /// Bus to state estimate.
    Sensors,
    /// Mission, cascades and mixer.
    Control,
    /// Arming, watchdog, ESC and Tic commands.
    Actuators,
}

/// One row of the table of nodes: what a node is called, how it is identified in samples,
/// its default loop rate and the streams it reads and publishes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NodeSpec {
    /// The node.
    pub name: NodeName,
    /// Its lower-case name: `valhil node <key>`, `run.rates.<key>_hz`, `[run.realtime.<key>]`,
    /// the `health/<key>` stream.
    pub key: &'static str,
    /// Its id in samples ([`LoopHealth::node`], [`Event::node`]).
    pub id: NodeId,
    /// The default of `run.rates.<key>_hz` (Hz).
    pub default_rate_hz: f64,
    /// The streams it reads (device I/O, the bus and serial lines, is not a stream).
    pub inputs: &'static [Stream],
    /// The streams it publishes, besides its own `health/<key>` and the shared `events`,
    /// which every node publishes.
    pub outputs: &'static [Stream],
    /// Runs only with a simulated plant (`run.simulated_plant = true`).
    pub simulated_only: bool,
}

/// The table of nodes, in data-path order: plant -> sensors -> control -> actuators.
pub const NODES: [NodeSpec; 4] = [
    NodeSpec {
        name: NodeName::Plant,
        key: "plant",
        id: NodeId::Plant,
        default_rate_hz: 1000.0,
        inputs: &[Stream::Faults],
        outputs: &[Stream::Truth],
        simulated_only: true,
    },
    NodeSpec {
        name: NodeName::Sensors,
        key: "sensors",
        id: NodeId::Sensors,
        default_rate_hz: 1000.0,
        inputs: &[],
        outputs: &[Stream::State],
        simulated_only: false,
    },
    NodeSpec {
        name: NodeName::Control,
        key: "control",
        id: NodeId::Control,
        default_rate_hz: 1000.0,
        inputs: &[Stream::State, Stream::Feedback, Stream::Params],
        outputs: &[Stream::Command, Stream::Setpoint],
        simulated_only: false,
    },
    NodeSpec {
        name: NodeName::Actuators,
        key: "actuators",
        id: NodeId::Actuators,
        default_rate_hz: 400.0,
        inputs: &[Stream::Command, Stream::Operator, Stream::State],
        outputs: &[Stream::Feedback],
        simulated_only: false,
    },
];

// The supervisor's `status` samples have one slot per row of the table.
const _: () = assert!(NODES.len() == crate::ipc::samples::STATUS_NODES);

impl NodeName {
    /// Every node, in the order of [`NODES`].
    pub const ALL: [NodeName; 4] = [NODES[0].name, NODES[1].name, NODES[2].name, NODES[3].name];

    /// The node's row of [`NODES`].
    ///
    /// ```
    /// use valhil_core::nodes::NodeName;
    /// assert_eq!(NodeName::Actuators.spec().default_rate_hz, 400.0);
    /// ```
    pub const fn spec(self) -> &'static NodeSpec {
        &NODES[self as usize]
    }

    /// Lower-case name (the table's `key`).
    pub fn name(self) -> &'static str {
        self.spec().key
    }

    /// The node's id in samples (the table's `id`).
    pub fn id(self) -> NodeId {
        self.spec().id
    }

    /// The node called `key`, if any.
    pub fn from_key(key: &str) -> Option<NodeName> {
        NODES.iter().find(|s| s.key == key).map(|s| s.name)
    }
}

/// The total mass a run flies: the empty vehicle plus the payload.
pub fn run_mass_kg(cfg: &Config) -> f64 {
    cfg.plant.mass_kg + cfg.run.payload_kg
}

/// The largest total mass four rotors can lift at `w_max` (eq 13: `M g = 4 k_f w_max^2`), kg:
/// 3.374 kg with the paper's parameters.
///
/// ```
/// let p = valhil_plant::params::PlantParams::default();
/// let m = valhil_core::nodes::max_liftable_mass_kg(&p);
/// assert!((m - 3.374).abs() < 1e-3);
/// ```
pub fn max_liftable_mass_kg(p: &valhil_plant::params::PlantParams) -> f64 {
    4.0 * p.thrust_coeff * p.omega_max_rad_s * p.omega_max_rad_s / p.gravity_m_s2
}

/// Why a run of `cfg`'s total mass cannot take off, with the numbers (eq 13 at `w_max`);
/// `None` when the rotors can lift it.
pub fn cannot_take_off(cfg: &Config) -> Option<String> {
    let m = run_mass_kg(cfg);
    let max = max_liftable_mass_kg(&cfg.plant);
    let p = &cfg.plant;
    (m.is_nan() || m > max).then(|| {
        format!(
            "{m:.2} kg ({:.2} kg vehicle + {:.2} kg payload) cannot take off: four rotors lift at most {max:.3} kg at w_max = {} rad/s (eq 13: 4 k_f w_max^2 / g, k_f = {} N s^2, g = {} m/s^2), so arming will be refused",
            p.mass_kg, cfg.run.payload_kg, p.omega_max_rad_s, p.thrust_coeff, p.gravity_m_s2
        )
    })
}

/// The `[run.realtime.<node>]` table of `node`.
pub fn realtime_config(cfg: &Config, node: NodeName) -> &RtConfig {
    cfg.run.realtime.of(node)
}

/// The priority of the actuators' Tic thread: one below the actuators loop's `SCHED_FIFO`
/// priority (at least 1), so serial waits never preempt the loop that commands the ESCs;
/// `None` (the thread keeps `SCHED_OTHER`) when the loop is not under `SCHED_FIFO`.
pub fn tic_thread_priority(actuators: &RtConfig) -> Option<u8> {
    actuators
        .sched_fifo_priority
        .map(|p| p.saturating_sub(1).max(1))
}

/// A node process's bus participant (as [`NodeContext::bus`] opens it).
pub type ProcessBus = Box<dyn CanBus + Send>;

/// A state sample older than this is not flown on, nor armed on (ns).
pub const STATE_STALE_NS: u64 = 100_000_000;

/// Where a node's events go: the `events` stream in a process ([`NodeContext`]), a `Vec` in a
/// test.
pub trait EventSink {
    /// Reports one event.
    fn event(&mut self, level: EventLevel, code: EventCode, message: &str);
}

/// Events collected in memory, for tests and replay: `(level, code, message)`.
impl EventSink for Vec<(EventLevel, EventCode, String)> {
    fn event(&mut self, level: EventLevel, code: EventCode, message: &str) {
        self.push((level, code, message.to_string()));
    }
}

/// A node's step logic, in the manner of copper-rs' tasks: built from the config and its
/// devices, started, ticked, stopped. A node reads no clock, opens no service and sees no stop
/// flag: time comes in the [`Tick`], samples in [`Node::Input`], and whatever it does goes out
/// as [`Node::Output`], as [`EventSink`] events or through its devices' traits (a test double
/// can stand in for each).
///
/// ```
/// use valhil_core::config::Config;
/// use valhil_core::ipc::samples::{ActuatorFeedback, StateEstimate};
/// use valhil_core::nodes::control::{ControlIdentity, ControlInput, ControlNode};
/// use valhil_core::nodes::Node;
/// use valhil_core::rtloop::Tick;
///
/// let mut node = ControlNode::new(&Config::default(), ControlIdentity::default())?;
/// let mut events = Vec::new();
/// let tick = Tick { index: 0, seq: 0, deadline_ns: 1_000_000, wake_ns: 1_000_000, skipped: 0,
///                   period_ns: 1_000_000, start_ns: 1_000_000 };
/// let state = StateEstimate { timestamp_ns: 1_000_000, ..StateEstimate::default() };
/// let out = node.tick(&tick, ControlInput { state: Some(state), feedback: None, param: None }, &mut events)?;
/// assert_eq!(out.unwrap().command.armed, 0); // no feedback yet: not armed
/// # Ok::<(), anyhow::Error>(())
/// ```
pub trait Node: Sized {
    /// Which node of [`NODES`] this is (its rate and real-time table come from there).
    const NAME: NodeName;
    /// What the node is built with besides the config: its transports and identities.
    type Devices;
    /// What one tick reads from the node's input streams.
    type Input;
    /// What one tick publishes on the node's output streams.
    type Output;

    /// Builds the node from the resolved config and its devices.
    fn new(cfg: &Config, devices: Self::Devices) -> Result<Self>;

    /// Called once, at `now_ns`, before the first tick.
    fn start(&mut self, now_ns: u64, events: &mut dyn EventSink) -> Result<()> {
        let _ = (now_ns, events);
        Ok(())
    }

    /// One step at `tick.wake_ns` on `input`. An error stops the node (after [`Node::stop`]).
    fn tick(
        &mut self,
        tick: &Tick,
        input: Self::Input,
        events: &mut dyn EventSink,
    ) -> Result<Self::Output>;

    /// Called once, at `now_ns`, after the last tick, however the loop ended.
    fn stop(&mut self, now_ns: u64, events: &mut dyn EventSink) -> Result<()> {
        let _ = (now_ns, events);
        Ok(())
    }
}

/// A node's streams in a process: reads its [`Node::Input`] before each tick and publishes its
/// [`Node::Output`] after it.
pub trait Ports<N: Node> {
    /// The inputs of this tick (the newest samples of the input streams).
    fn read(&mut self) -> N::Input;
    /// Publishes a tick's outputs.
    fn write(&mut self, output: &N::Output);
    /// Called after each tick that succeeded, after [`Ports::write`], with the tick and its
    /// output: where ports journal a tick (the control node's, see [`crate::journal`]). It
    /// must not block. Default: nothing.
    fn after_tick(&mut self, tick: &Tick, output: &N::Output) {
        let _ = (tick, output);
    }
    /// Called once, right after [`Node::start`], with the time the node was given: where
    /// ports journal it. Default: nothing.
    fn started(&mut self, now_ns: u64) {
        let _ = now_ns;
    }
    /// Called once, after [`Node::stop`]: ports close what they opened (a journal) and report
    /// on `events`. Default: nothing.
    fn close(&mut self, events: &mut dyn EventSink) {
        let _ = events;
    }
    /// Under `run.schedule = "triggered"`: blocks at most `timeout` for the node's trigger
    /// (a new sample of its input stream, or, for the sensors, a sensor transfer on its bus,
    /// which is why the node is passed too). [`Wake::Fired`] carries the stamp of the input
    /// that fired it, which the next [`Ports::read`] returns; [`Wake::Nothing`] when the wait
    /// timed out or woke for something else. Default: the node cannot be triggered.
    fn wait(&mut self, node: &mut N, timeout: Duration) -> Result<Wake> {
        let _ = (node, timeout);
        anyhow::bail!(
            "the {} node cannot be triggered (config key run.schedule)",
            N::NAME.name()
        )
    }
}

/// Where incarnation `incarnation` of `node` journals: `<node>-<incarnation>.journal` in the
/// run folder `run_dir`, else `runs/<stamp>-<node>-<incarnation>.journal`.
///
/// ```
/// use valhil_core::nodes::{NodeName, journal_path};
/// let p = journal_path(Some(std::path::Path::new("runs/r")), NodeName::Actuators, 2);
/// assert_eq!(p, std::path::Path::new("runs/r/actuators-2.journal"));
/// ```
pub fn journal_path(
    run_dir: Option<&std::path::Path>,
    node: NodeName,
    incarnation: u64,
) -> std::path::PathBuf {
    let name = node.name();
    match run_dir {
        Some(d) => d.join(format!("{name}-{incarnation}.journal")),
        None => std::path::PathBuf::from("runs").join(format!(
            "{}-{name}-{incarnation}.journal",
            crate::supervisor::utc_stamp()
        )),
    }
}

/// The incarnation `valhil run` gave this node process ([`crate::journal::INCARNATION_ENV`]);
/// 0 when it was not started by `valhil run`.
pub fn incarnation_from_env() -> Result<u64> {
    match std::env::var(crate::journal::INCARNATION_ENV) {
        Ok(v) => v.parse().with_context(|| {
            format!(
                "{}={v}: not an incarnation number",
                crate::journal::INCARNATION_ENV
            )
        }),
        Err(_) => Ok(0),
    }
}

/// Closes a node's journal and reports, on `events`, its ticks and size, or why it could not
/// be closed (what [`Ports::close`] does for a journaling node).
pub fn close_journal(j: crate::journal::JournalWriter, events: &mut dyn EventSink) {
    match j.close() {
        Ok(s) => events.event(
            if s.dropped > 0 {
                EventLevel::Warn
            } else {
                EventLevel::Info
            },
            EventCode::NodeStop,
            &format!(
                "journal {}: {} ticks, {} bytes{}",
                s.path.display(),
                s.records,
                s.bytes,
                if s.dropped > 0 {
                    format!(", {} dropped on overflow: incomplete", s.dropped)
                } else {
                    String::new()
                }
            ),
        ),
        Err(e) => events.event(
            EventLevel::Error,
            EventCode::NodeStop,
            &format!("journal: {e}"),
        ),
    }
}

/// The schedule `node` runs on under `cfg`: `run.schedule` for the sensors, control and
/// actuators; always the timer for the plant, which stands in for the hardware.
pub fn schedule_of(cfg: &Config, node: NodeName) -> Schedule {
    match node {
        NodeName::Plant => Schedule::Timer,
        _ => cfg.run.schedule,
    }
}

/// What every node process needs: the config, the services and a stop flag.
pub struct NodeContext {
    /// Resolved configuration.
    pub cfg: Config,
    /// Services of this run.
    pub services: ServiceSet,
    /// Set by SIGINT/SIGTERM.
    pub stop: Arc<AtomicBool>,
    name: NodeName,
    events: crate::ipc::services::SamplePublisher<Event>,
    /// When the events publisher last connected late subscribers (ns; see [`step`]).
    events_connected_ns: u64,
    rt: Option<KernelRt>,
}

/// How often a node's events publisher connects the subscribers that joined since (ns): the
/// events history reaches a late `valhil top` or logger within this, not only at the node's
/// next event (which, in a steady flight, may never come).
pub const EVENTS_CONNECT_PERIOD_NS: u64 = 250_000_000;

impl NodeContext {
    /// Opens the services of run `prefix` for `node`.
    pub fn new(cfg: Config, prefix: &str, node: NodeName, stop: Arc<AtomicBool>) -> Result<Self> {
        let services = ServiceSet::builder()
            .prefix(prefix)
            .node_name(format!("valhil-{}", node.name()))
            .build()
            .with_context(|| format!("opening the services of run `{prefix}`"))?;
        let events = services.publisher::<Event>(Stream::Events)?;
        Ok(Self {
            cfg,
            services,
            stop,
            name: node,
            events,
            events_connected_ns: 0,
            rt: None,
        })
    }

    /// The node this context was opened for.
    pub fn node(&self) -> NodeName {
        self.name
    }

    /// Publishes an event (and prints it on stderr, the whole line in one write, so that the
    /// lines of the run's nodes, which share the supervisor's stderr, never interleave).
    pub fn event(&mut self, level: EventLevel, code: EventCode, message: &str) {
        use std::io::Write;
        let id = self.name.id();
        let line = format!("[{id}] {level:?}: {message}\n");
        let _ = std::io::stderr().lock().write_all(line.as_bytes());
        let _ = self
            .events
            .publish_stamped(Event::new(level, code, id, message));
    }

    /// Opens the CAN bus of `run.bus` (a node opens one participant per use).
    pub fn bus(&self) -> Result<Box<dyn CanBus + Send>> {
        self.bus_filtered(&[])
    }

    /// Opens the CAN bus of `run.bus`, receiving only the frames that pass one of `filters`
    /// (every frame with none; see [`valhil_drivers::can::AcceptanceFilter`]).
    pub fn bus_filtered(&self, filters: &[AcceptanceFilter]) -> Result<Box<dyn CanBus + Send>> {
        let spec = &self.cfg.run.bus;
        let opts = BusOptions::default().filters(filters.iter().copied());
        open_bus(spec, &opts)
            .with_context(|| format!("opening CAN bus `{spec}` (config key run.bus)"))
    }

    /// The `params` stream subscribed, and the run's config with the live parameter changes
    /// the run made so far applied (`params.toml`, [`crate::params::RUN_PARAMS_ENV`]; the
    /// config as it is when the variable is unset), so a node restarted into a run does not
    /// undo its tuning. Subscribed before the file is read: the supervisor records a change
    /// before it forwards it, so each one is in the file, on the stream, or both (applied
    /// twice, to the same value: the second changes nothing).
    pub fn live_params(
        &mut self,
    ) -> Result<(
        crate::ipc::services::SampleSubscriber<samples::ParamChange>,
        Config,
    )> {
        let params = self
            .services
            .subscriber::<samples::ParamChange>(Stream::Params)?;
        let Some(path) = std::env::var_os(crate::params::RUN_PARAMS_ENV) else {
            return Ok((params, self.cfg.clone()));
        };
        let path = std::path::PathBuf::from(path);
        let (cfg, n) =
            crate::params::apply_changes(&self.cfg, &path).map_err(anyhow::Error::msg)?;
        if n > 0 {
            self.event(
                EventLevel::Info,
                EventCode::Param,
                &format!(
                    "{n} live parameter changes of this run applied from {}",
                    path.display()
                ),
            );
        }
        Ok((params, cfg))
    }

    /// With `run.journal`, creates this node's journal of incarnation `incarnation`
    /// ([`journal_path`], in the run folder `valhil run` names in
    /// [`crate::journal::RUN_DIR_ENV`]) with `cfg` (the config the node runs) and the
    /// actuators' `command_secret` in its header, and reports it; `None` without
    /// `run.journal`.
    pub fn open_journal(
        &mut self,
        cfg: &Config,
        incarnation: u64,
        command_secret: Option<u64>,
        ring_records: usize,
        record_bytes: usize,
    ) -> Result<Option<crate::journal::JournalWriter>> {
        self.open_journal_with(
            cfg,
            incarnation,
            |h| h.command_secret = command_secret,
            ring_records,
            record_bytes,
        )
    }

    /// Like [`open_journal`](Self::open_journal), with the header completed by `header` (the
    /// plant's run start, say).
    pub fn open_journal_with(
        &mut self,
        cfg: &Config,
        incarnation: u64,
        header: impl FnOnce(&mut crate::journal::JournalHeader),
        ring_records: usize,
        record_bytes: usize,
    ) -> Result<Option<crate::journal::JournalWriter>> {
        if !self.cfg.run.journal {
            return Ok(None);
        }
        let dir = std::env::var_os(crate::journal::RUN_DIR_ENV).map(std::path::PathBuf::from);
        let path = journal_path(dir.as_deref(), self.name, incarnation);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).with_context(|| {
                format!("creating {} (config key run.journal)", parent.display())
            })?;
        }
        let mut h = crate::journal::JournalHeader::new(self.name.name(), incarnation, cfg)?;
        header(&mut h);
        let w = crate::journal::JournalWriter::create_sized(&path, h, ring_records, record_bytes)
            .context("config key run.journal")?;
        self.event(
            EventLevel::Info,
            EventCode::NodeStart,
            &format!(
                "journaling the {} node's ticks to {}",
                self.name.name(),
                path.display()
            ),
        );
        Ok(Some(w))
    }

    /// A publisher of this node's loop health.
    fn health_publisher(&self) -> Result<HealthPublisher> {
        let node = self.name.id();
        Ok(HealthPublisher {
            publisher: self
                .services
                .publisher::<LoopHealth>(Stream::Health(node))?,
            node,
            rt: self.rt.clone(),
            schedule: schedule_of(&self.cfg, self.name).code(),
        })
    }

    /// Applies `[run.realtime.<node>]` on the calling thread, the one that runs the node's
    /// loop (so the loop itself is built without a real-time request), and reads back what
    /// the kernel reports. Under `strict`, a refused step is an error naming the key.
    fn apply_realtime(&mut self) -> Result<KernelRt> {
        let node = self.name;
        let rt = realtime_config(&self.cfg, node).clone();
        rt.apply()
            .with_context(|| format!("config key `run.realtime.{}`", node.name()))?;
        let k = KernelRt::of_this_thread();
        self.rt = Some(k.clone());
        Ok(k)
    }

    fn fixed_loop(&self, rate_hz: f64) -> Result<FixedRateLoop> {
        Ok(FixedRateLoop::builder()
            .rate_hz(rate_hz)
            .miss_policy(MissPolicy::Skip)
            .health_interval(Duration::from_millis(500))
            .stop_flag(self.stop.clone())
            .build()?)
    }

    fn triggered_loop(&self) -> Result<TriggeredLoop> {
        let timeout = Duration::try_from_secs_f64(self.cfg.run.trigger_timeout_s)
            .context("config key run.trigger_timeout_s")?;
        Ok(TriggeredLoop::builder()
            .timeout(timeout)
            .health_interval(Duration::from_millis(500))
            .stop_flag(self.stop.clone())
            .build()?)
    }
}

impl EventSink for NodeContext {
    fn event(&mut self, level: EventLevel, code: EventCode, message: &str) {
        NodeContext::event(self, level, code, message);
    }
}

/// Publishes a node's [`crate::rtloop::LoopHealth`] as a [`LoopHealth`] sample.
struct HealthPublisher {
    publisher: crate::ipc::services::SamplePublisher<LoopHealth>,
    node: NodeId,
    rt: Option<KernelRt>,
    schedule: u8,
}

impl HealthPublisher {
    fn publish(&mut self, h: &crate::rtloop::LoopHealth) {
        let s = LoopHealth {
            period_ns: h.period_ns,
            measured_rate_hz: h.measured_rate_hz,
            jitter: samples::DurationStats {
                min_ns: h.jitter_min_ns,
                median_ns: h.jitter_median_ns,
                p99_ns: h.jitter_p99_ns,
                max_ns: h.jitter_max_ns,
            },
            exec: samples::DurationStats {
                min_ns: h.exec_min_ns as i64,
                median_ns: h.exec_median_ns as i64,
                p99_ns: h.exec_p99_ns as i64,
                max_ns: h.exec_max_ns as i64,
            },
            deadline_misses: h.deadline_misses,
            overruns: h.overruns,
            ticks: h.ticks,
            node: self.node.code(),
            rt_mlocked: u8::from(self.rt.as_ref().is_some_and(KernelRt::mlocked)),
            rt_policy: self.rt.as_ref().map_or(-1, |r| r.policy),
            rt_priority: self.rt.as_ref().map_or(0, |r| r.priority),
            rt_affinity_mask: self.rt.as_ref().map_or(0, KernelRt::affinity_mask),
            schedule: self.schedule,
            ..LoopHealth::default()
        };
        let _ = self.publisher.publish_stamped(s);
    }
}

/// Runs node `N` in this process until the stop flag is set or a tick fails: applies
/// `[run.realtime.<node>]` on this thread and reports it, builds the node and its ports with
/// `open`, starts it, ticks it at `run.rates.<node>_hz` on a [`FixedRateLoop`]
/// ([`MissPolicy::Skip`]) moving samples through its [`Ports`], publishes its loop health
/// every 500 ms, stops it, and reports the start, the stop or the failure as events.
pub fn run<N, P>(
    ctx: &mut NodeContext,
    open: impl FnOnce(&mut NodeContext) -> Result<(N, P)>,
) -> Result<()>
where
    N: Node,
    P: Ports<N>,
{
    anyhow::ensure!(
        ctx.name == N::NAME,
        "the context of the {} node cannot run the {} node",
        ctx.name.name(),
        N::NAME.name()
    );
    let name = N::NAME.name();
    let r = ctx.apply_realtime().and_then(|rt| {
        ctx.event(
            EventLevel::Info,
            EventCode::NodeStart,
            &format!("{name} node started; {}", rt.describe()),
        );
        let (mut node, mut ports) = open(ctx)?;
        drive(ctx, &mut node, &mut ports)
    });
    match &r {
        Ok(()) => ctx.event(
            EventLevel::Info,
            EventCode::NodeStop,
            &format!("{name} node stopped"),
        ),
        Err(e) => ctx.event(
            EventLevel::Error,
            EventCode::NodeStop,
            &format!("{name} node failed: {e:#}"),
        ),
    }
    r
}

/// The loop of [`run`], once the node is built: on the node's timer, or triggered by its
/// input ([`schedule_of`]).
fn drive<N: Node, P: Ports<N>>(ctx: &mut NodeContext, node: &mut N, ports: &mut P) -> Result<()> {
    match schedule_of(&ctx.cfg, N::NAME) {
        Schedule::Timer => drive_timer(ctx, node, ports),
        Schedule::Triggered => drive_triggered(ctx, node, ports),
    }
}

fn drive_timer<N: Node, P: Ports<N>>(
    ctx: &mut NodeContext,
    node: &mut N,
    ports: &mut P,
) -> Result<()> {
    let mut lp = ctx.fixed_loop(ctx.cfg.run.rates.hz(N::NAME))?;
    let mut hp = ctx.health_publisher()?;
    let t0 = samples::now_ns();
    node.start(t0, ctx)?;
    ports.started(t0);
    let mut error: Option<anyhow::Error> = None;
    let looped = lp.run_with_health(
        |tick| step(ctx, node, ports, tick, &mut error),
        |h| hp.publish(h),
    );
    let stopped = node.stop(samples::now_ns(), ctx);
    ports.close(ctx);
    if let Some(e) = error {
        return Err(e);
    }
    looped?;
    stopped
}

/// One tick of either schedule: reads the inputs, ticks the node, publishes its outputs; a
/// failed tick keeps its error in `error` and ends the loop.
fn step<N: Node, P: Ports<N>>(
    ctx: &mut NodeContext,
    node: &mut N,
    ports: &mut P,
    tick: &Tick,
    error: &mut Option<anyhow::Error>,
) -> ControlFlow<()> {
    if tick.wake_ns.saturating_sub(ctx.events_connected_ns) >= EVENTS_CONNECT_PERIOD_NS {
        ctx.events_connected_ns = tick.wake_ns;
        let _ = ctx.events.update_connections();
    }
    let input = ports.read();
    match node.tick(tick, input, ctx) {
        Ok(out) => {
            ports.write(&out);
            ports.after_tick(tick, &out);
            ControlFlow::Continue(())
        }
        Err(e) => {
            *error = Some(e);
            ControlFlow::Break(())
        }
    }
}

fn drive_triggered<N: Node, P: Ports<N>>(
    ctx: &mut NodeContext,
    node: &mut N,
    ports: &mut P,
) -> Result<()> {
    let mut lp = ctx.triggered_loop()?;
    let mut hp = ctx.health_publisher()?;
    let t0 = samples::now_ns();
    node.start(t0, ctx)?;
    ports.started(t0);
    // The wait and the tick both reach the node and its ports, one after the other.
    let shared = RefCell::new((node, ports, None::<anyhow::Error>));
    let looped = lp.run_with_health(
        |timeout| {
            let mut g = shared.borrow_mut();
            let (node, ports, error) = &mut *g;
            if error.is_some() {
                return Wake::Fired(0);
            }
            match ports.wait(node, timeout) {
                Ok(w) => w,
                Err(e) => {
                    *error = Some(e);
                    Wake::Fired(0)
                }
            }
        },
        |tick| {
            let mut g = shared.borrow_mut();
            let (node, ports, error) = &mut *g;
            if error.is_some() {
                return ControlFlow::Break(());
            }
            step(ctx, &mut **node, &mut **ports, tick, error)
        },
        |h| hp.publish(h),
    );
    let (node, ports, error) = shared.into_inner();
    let stopped = node.stop(samples::now_ns(), ctx);
    ports.close(ctx);
    if let Some(e) = error {
        return Err(e);
    }
    looped?;
    stopped
}

/// Runs `node` until its stop flag is set. `tic_port` overrides the Tic port (the plant's
/// pty, passed by `valhil run`).
pub fn run_node(ctx: &mut NodeContext, node: NodeName, tic_port: Option<String>) -> Result<()> {
    anyhow::ensure!(
        ctx.name == node,
        "the context of the {} node cannot run the {} node",
        ctx.name.name(),
        node.name()
    );
    match node {
        NodeName::Plant => run(ctx, plant::open),
        NodeName::Sensors => run(ctx, sensors::open),
        NodeName::Control => run(ctx, control::open),
        NodeName::Actuators => run(ctx, |ctx| actuators::open(ctx, tic_port)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::ValueEnum;

    /// The table and the enum agree: each variant indexes its own row, the keys are the names
    /// clap parses for `valhil node <name>`, the ids are distinct and name the `health/<key>`
    /// stream.
    #[test]
    fn the_table_of_nodes_matches_the_node_names() {
        for (i, spec) in NODES.iter().enumerate() {
            assert_eq!(spec.name as usize, i, "{spec:?}");
            assert_eq!(NodeName::ALL[i], spec.name);
            assert_eq!(spec.name.spec(), spec);
            assert_eq!(NodeName::from_key(spec.key), Some(spec.name));
            let clap_name = spec.name.to_possible_value().unwrap();
            assert_eq!(clap_name.get_name(), spec.key);
            assert_eq!(
                Stream::Health(spec.id).name(),
                format!("health/{}", spec.key)
            );
            assert_eq!(spec.id.name(), spec.key);
        }
        assert_eq!(NodeName::value_variants().len(), NODES.len());
        assert_eq!(NodeName::from_key("logger"), None);
    }

    /// Every stream a node reads is published by exactly one node of the table, except the
    /// operator's commands, which come from `valhil arm`/`disarm`, and the live faults and
    /// parameter changes, which the supervisor forwards from `valhil inject` and `valhil param`.
    #[test]
    fn every_input_stream_has_one_producer() {
        for spec in &NODES {
            for input in spec.inputs {
                let producers = NODES.iter().filter(|p| p.outputs.contains(input)).count();
                let expected = usize::from(!matches!(
                    input,
                    Stream::Operator | Stream::Faults | Stream::Params
                ));
                assert_eq!(producers, expected, "{} reads {input}", spec.key);
            }
        }
    }

    /// The default rates of the config are the table's.
    #[test]
    fn default_rates_come_from_the_table() {
        let rates = crate::config::RatesConfig::default();
        for spec in &NODES {
            assert_eq!(rates.hz(spec.name), spec.default_rate_hz, "{}", spec.key);
        }
    }
}
