//! A read-only view of a running run, for `valhil top`: [`RunView`] is the model (pure: it
//! is fed samples and never reads a clock), [`Monitor`] attaches to a run's services and feeds
//! it, and [`live_runs`] finds the runs there are.
//!
//! The monitor only subscribes: it publishes nothing, so a node never waits for it. What it
//! costs the nodes is iceoryx2's delivery of each sample to one more subscriber.
//!
//! ```
//! use valhil_core::ipc::samples::{LoopHealth, NodeId, SetpointSample, StateEstimate};
//! use valhil_core::monitor::RunView;
//!
//! let mut view = RunView::new("run42");
//! view.on_health(&LoopHealth { node: NodeId::Control.code(), measured_rate_hz: 999.8, ..LoopHealth::default() });
//! view.on_setpoint(&SetpointSample { position_m: [3.0, 4.0, 2.0], ..SetpointSample::default() });
//! view.on_state(&StateEstimate { position_m: [0.0, 0.0, 2.0], ..StateEstimate::default() });
//! assert_eq!(view.node("control").unwrap().health.unwrap().measured_rate_hz, 999.8);
//! assert_eq!(view.tracking_error_m(), Some(5.0));
//! ```

use std::collections::VecDeque;

use crate::ipc::samples::{
    ActuatorCommand, ActuatorFeedback, Event, EventCode, EventLevel, LoopHealth, NodeId, NodeState,
    PlantTruth, RunStatus, STATUS_NODES, SetpointSample, StateEstimate,
};
use crate::ipc::services::{ServiceError, ServiceSet, Stream};
use crate::nodes::NODES;
use crate::stats::Summary;

/// Events the view keeps (newest first).
pub const MAX_EVENTS: usize = 200;

/// Latencies the view keeps for each median and p99 it shows (the newest ones): state to
/// command, and sensor frame to ESC command frame.
pub const LATENCY_WINDOW: usize = 1000;

/// A node whose newest health sample is older than this (ns) is shown as silent.
pub const SILENT_AFTER_NS: u64 = 1_000_000_000;

/// One row of the node table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NodeRow {
    /// The node's key (`plant`, `sensors`, `control`, `actuators`).
    pub key: &'static str,
    /// Its newest health sample.
    pub health: Option<LoopHealth>,
    /// What the supervisor says of its process (from the `status` stream).
    pub state: Option<NodeState>,
    /// Restarts so far (from the `status` stream).
    pub restarts: u32,
    /// Its process id (0: unknown).
    pub pid: u32,
}

/// One event, as the event log shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct EventLine {
    /// The event's `CLOCK_MONOTONIC` stamp (ns).
    pub timestamp_ns: u64,
    /// Its level.
    pub level: EventLevel,
    /// The node that sent it.
    pub node: NodeId,
    /// Its code (`None`: a code this build does not know).
    pub code: Option<EventCode>,
    /// Its text.
    pub text: String,
}

/// Everything `valhil top` shows, built from the samples it was fed.
#[derive(Debug, Clone)]
pub struct RunView {
    /// The run's prefix.
    pub prefix: String,
    /// One row per node of the table of nodes, in its order.
    pub nodes: [NodeRow; STATUS_NODES],
    /// The supervisor's newest status.
    pub status: Option<RunStatus>,
    /// The newest state estimate.
    pub state: Option<StateEstimate>,
    /// The newest setpoint.
    pub setpoint: Option<SetpointSample>,
    /// The newest plant truth (simulated plant only).
    pub truth: Option<PlantTruth>,
    /// The newest actuator command.
    pub command: Option<ActuatorCommand>,
    /// The newest actuator feedback.
    pub feedback: Option<ActuatorFeedback>,
    /// The newest failsafe event (its text names the reason).
    pub last_failsafe: Option<EventLine>,
    /// The event log, newest first, at most [`MAX_EVENTS`].
    pub events: VecDeque<EventLine>,
    /// Samples fed so far (all streams).
    pub samples: u64,
    state_to_command: LatencyWindow,
    sensor_to_esc: LatencyWindow,
    last_source_ns: u64,
}

/// The newest [`LATENCY_WINDOW`] latencies of one kind (ns).
#[derive(Debug, Clone, Default)]
struct LatencyWindow(VecDeque<u64>);

impl LatencyWindow {
    fn push(&mut self, ns: u64) {
        if self.0.len() == LATENCY_WINDOW {
            self.0.pop_front();
        }
        self.0.push_back(ns);
    }

    /// Median and p99 (µs); `None` when empty.
    fn median_p99_us(&self) -> Option<(f64, f64)> {
        let mut v: Vec<u64> = self.0.iter().copied().collect();
        let s = Summary::of(&mut v)?;
        Some((s.median as f64 / 1e3, s.p99 as f64 / 1e3))
    }
}

impl RunView {
    /// An empty view of run `prefix`.
    pub fn new(prefix: &str) -> Self {
        Self {
            prefix: prefix.to_string(),
            nodes: std::array::from_fn(|i| NodeRow {
                key: NODES[i].key,
                health: None,
                state: None,
                restarts: 0,
                pid: 0,
            }),
            status: None,
            state: None,
            setpoint: None,
            truth: None,
            command: None,
            feedback: None,
            last_failsafe: None,
            events: VecDeque::new(),
            samples: 0,
            state_to_command: LatencyWindow::default(),
            sensor_to_esc: LatencyWindow::default(),
            last_source_ns: 0,
        }
    }

    /// The row of node `key`.
    pub fn node(&self, key: &str) -> Option<&NodeRow> {
        self.nodes.iter().find(|n| n.key == key)
    }

    /// A health sample: goes to the row of the node it names (others are ignored).
    pub fn on_health(&mut self, h: &LoopHealth) {
        self.samples += 1;
        let id = NodeId::from_code(h.node);
        if let Some(i) = NODES.iter().position(|s| s.id == id) {
            self.nodes[i].health = Some(*h);
        }
    }

    /// The supervisor's status: process states, restarts, pids.
    pub fn on_status(&mut self, s: &RunStatus) {
        self.samples += 1;
        for (i, row) in self.nodes.iter_mut().enumerate() {
            row.state = s.state(i);
            row.restarts = s.node_restarts[i];
            row.pid = s.node_pid[i];
        }
        self.status = Some(*s);
    }

    /// A state estimate.
    pub fn on_state(&mut self, s: &StateEstimate) {
        self.samples += 1;
        self.state = Some(*s);
    }

    /// A setpoint.
    pub fn on_setpoint(&mut self, s: &SetpointSample) {
        self.samples += 1;
        self.setpoint = Some(*s);
    }

    /// The plant's truth.
    pub fn on_truth(&mut self, t: &PlantTruth) {
        self.samples += 1;
        self.truth = Some(*t);
    }

    /// A command: also its state-to-command latency.
    pub fn on_command(&mut self, c: &ActuatorCommand) {
        self.samples += 1;
        if c.state_timestamp_ns > 0 && c.timestamp_ns >= c.state_timestamp_ns {
            self.state_to_command
                .push(c.timestamp_ns - c.state_timestamp_ns);
        }
        self.command = Some(*c);
    }

    /// The actuators' feedback: also the end-to-end latency of the ESC command its tick
    /// sent, once per sensor frame (ticks that resent a command for the same frame count once,
    /// as in the run summary).
    pub fn on_feedback(&mut self, f: &ActuatorFeedback) {
        self.samples += 1;
        if let Some(ns) = f.end_to_end_ns()
            && f.esc_command_source_ns != self.last_source_ns
        {
            self.last_source_ns = f.esc_command_source_ns;
            self.sensor_to_esc.push(ns);
        }
        self.feedback = Some(*f);
    }

    /// An event: into the log (newest first); a failsafe is also kept as the last one.
    pub fn on_event(&mut self, e: &Event) {
        self.samples += 1;
        let line = EventLine {
            timestamp_ns: e.timestamp_ns,
            level: EventLevel::from_code(e.level),
            node: e.node_id(),
            code: e.kind(),
            text: e.message().to_string(),
        };
        if line.code == Some(EventCode::Failsafe)
            && self
                .last_failsafe
                .as_ref()
                .is_none_or(|f| f.timestamp_ns <= line.timestamp_ns)
        {
            self.last_failsafe = Some(line.clone());
        }
        // Newest first by stamp, not by arrival: each node's events come in order, but a late
        // subscriber gets each publisher's history whenever that publisher connects it.
        let at = self
            .events
            .iter()
            .position(|x| x.timestamp_ns <= line.timestamp_ns)
            .unwrap_or(self.events.len());
        self.events.insert(at, line);
        self.events.truncate(MAX_EVENTS);
    }

    /// Horizontal distance from the position (the plant's truth if there is one, else the
    /// estimate) to the setpoint (m); `None` before both are known.
    pub fn tracking_error_m(&self) -> Option<f64> {
        let p = self.position_m()?;
        let sp = self.setpoint?.position_m;
        Some((p[0] - sp[0]).hypot(p[1] - sp[1]))
    }

    /// The vehicle's position (m): the plant's truth if there is one, else the estimate.
    pub fn position_m(&self) -> Option<[f64; 3]> {
        self.truth
            .map(|t| t.position_m)
            .or(self.state.map(|s| s.position_m))
    }

    /// Median and p99 of the newest state-to-command latencies (µs).
    pub fn state_to_command_us(&self) -> Option<(f64, f64)> {
        self.state_to_command.median_p99_us()
    }

    /// Median and p99 of the newest sensor-frame-to-ESC-command latencies (µs).
    pub fn sensor_to_esc_us(&self) -> Option<(f64, f64)> {
        self.sensor_to_esc.median_p99_us()
    }

    /// Whether node row `i` has had no health sample for [`SILENT_AFTER_NS`] at `now_ns`
    /// (or never had one).
    pub fn silent(&self, i: usize, now_ns: u64) -> bool {
        self.nodes
            .get(i)
            .and_then(|n| n.health)
            .is_none_or(|h| now_ns.saturating_sub(h.timestamp_ns) > SILENT_AFTER_NS)
    }

    /// The run is over: the supervisor said so, or nothing came from it for
    /// [`SILENT_AFTER_NS`] after it had been heard.
    pub fn ended(&self, now_ns: u64) -> bool {
        self.status.is_some_and(|s| {
            s.ending != 0 || now_ns.saturating_sub(s.timestamp_ns) > SILENT_AFTER_NS
        })
    }
}

/// The subscriptions of one run: [`Monitor::poll`] drains them into a [`RunView`].
pub struct Monitor {
    prefix: String,
    health: Vec<crate::ipc::services::SampleSubscriber<LoopHealth>>,
    status: crate::ipc::services::SampleSubscriber<RunStatus>,
    state: crate::ipc::services::SampleSubscriber<StateEstimate>,
    setpoint: crate::ipc::services::SampleSubscriber<SetpointSample>,
    truth: crate::ipc::services::SampleSubscriber<PlantTruth>,
    command: crate::ipc::services::SampleSubscriber<ActuatorCommand>,
    feedback: crate::ipc::services::SampleSubscriber<ActuatorFeedback>,
    events: crate::ipc::services::SampleSubscriber<Event>,
    // Last: the subscribers above belong to its node.
    _services: ServiceSet,
}

impl Monitor {
    /// Subscribes to every stream of run `prefix`. Touches nothing of the run's (no clean-up
    /// of stale files: that is the run's, or `valhil clean`'s).
    pub fn attach(prefix: &str) -> Result<Self, ServiceError> {
        let services = ServiceSet::builder()
            .prefix(prefix)
            .node_name("valhil-top")
            .subscriber_buffer(256)
            .clean_on_start(false)
            .build()?;
        let mut health = Vec::new();
        for spec in &NODES {
            health.push(services.subscriber::<LoopHealth>(Stream::Health(spec.id))?);
        }
        Ok(Self {
            prefix: prefix.to_string(),
            health,
            status: services.subscriber(Stream::Status)?,
            state: services.subscriber(Stream::State)?,
            setpoint: services.subscriber(Stream::Setpoint)?,
            truth: services.subscriber(Stream::Truth)?,
            command: services.subscriber(Stream::Command)?,
            feedback: services.subscriber(Stream::Feedback)?,
            events: services.subscriber(Stream::Events)?,
            _services: services,
        })
    }

    /// The run's prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// Feeds every sample received since the last poll into `view`; returns how many.
    pub fn poll(&mut self, view: &mut RunView) -> Result<usize, ServiceError> {
        let mut n = 0;
        for h in &mut self.health {
            n += h.drain(|s| view.on_health(s))?;
        }
        n += self.status.drain(|s| view.on_status(s))?;
        n += self.state.drain(|s| view.on_state(s))?;
        n += self.setpoint.drain(|s| view.on_setpoint(s))?;
        n += self.truth.drain(|s| view.on_truth(s))?;
        n += self.command.drain(|s| view.on_command(s))?;
        n += self.feedback.drain(|s| view.on_feedback(s))?;
        n += self.events.drain(|s| view.on_event(s))?;
        Ok(n)
    }
}

/// The prefixes of the runs on this machine that have a live supervisor (`valhil run`'s
/// iceoryx2 node `valhil-run` is alive), sorted.
///
/// ```
/// // Whatever runs here, every name listed is a valid prefix.
/// for p in valhil_core::monitor::live_runs() {
///     assert!(valhil_core::ipc::services::validate_prefix(&p).is_ok());
/// }
/// ```
pub fn live_runs() -> Vec<String> {
    crate::ipc::clean::alive_nodes()
        .into_iter()
        .filter(|n| n.name == "valhil-run")
        .map(|n| n.prefix)
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::samples::Sample;

    /// Histories handed over one publisher after another still list newest first.
    #[test]
    fn events_arriving_out_of_order_are_listed_by_their_stamps() {
        let mut v = RunView::new("t");
        for (t, node) in [
            (60, NodeId::Control),
            (2, NodeId::Control),
            (61, NodeId::Actuators),
            (9, NodeId::Actuators),
            (30, NodeId::Plant),
        ] {
            let mut e = Event::new(
                EventLevel::Info,
                EventCode::NodeStart,
                node,
                &format!("{t}"),
            );
            e.stamp(t, t);
            v.on_event(&e);
        }
        let order: Vec<&str> = v.events.iter().map(|e| e.text.as_str()).collect();
        assert_eq!(order, ["61", "60", "30", "9", "2"]);
    }

    #[test]
    fn events_are_kept_newest_first_and_bounded() {
        let mut v = RunView::new("t");
        for i in 0..(MAX_EVENTS + 5) {
            let mut e = Event::new(
                EventLevel::Info,
                EventCode::NodeStart,
                NodeId::Control,
                &format!("e{i}"),
            );
            e.stamp(i as u64, i as u64);
            v.on_event(&e);
        }
        assert_eq!(v.events.len(), MAX_EVENTS);
        assert_eq!(v.events[0].text, format!("e{}", MAX_EVENTS + 4));
        assert_eq!(v.events.back().unwrap().text, "e5");
        assert!(v.last_failsafe.is_none());
        v.on_event(&Event::new(
            EventLevel::Error,
            EventCode::Failsafe,
            NodeId::Actuators,
            "failsafe (esc_lost): ESC 2",
        ));
        assert_eq!(
            v.last_failsafe.as_ref().map(|e| e.text.as_str()),
            Some("failsafe (esc_lost): ESC 2")
        );
    }

    #[test]
    fn latency_is_over_the_newest_window() {
        let mut v = RunView::new("t");
        assert_eq!(v.state_to_command_us(), None);
        // An old burst of slow commands, then a window's worth of 100 µs ones.
        for i in 0..(2 * LATENCY_WINDOW as u64) {
            let lat = if i < LATENCY_WINDOW as u64 {
                900_000
            } else {
                100_000
            };
            v.on_command(&ActuatorCommand {
                timestamp_ns: 10_000_000 + i * 1000 + lat,
                state_timestamp_ns: 10_000_000 + i * 1000,
                ..ActuatorCommand::default()
            });
        }
        assert_eq!(v.state_to_command_us(), Some((100.0, 100.0)));
        // A command without a state stamp (none fresh) adds nothing.
        v.on_command(&ActuatorCommand::default());
        assert_eq!(v.state_to_command_us(), Some((100.0, 100.0)));
    }

    #[test]
    fn sensor_to_esc_counts_each_sensor_frame_once_over_the_newest_window() {
        let mut v = RunView::new("t");
        assert_eq!(v.sensor_to_esc_us(), None);
        let fb = |source_ns: u64, sent_ns: u64| ActuatorFeedback {
            esc_command_source_ns: source_ns,
            esc_command_sent_ns: sent_ns,
            ..ActuatorFeedback::default()
        };
        // A slow window, then a window of 300 µs frames each resent by a second tick 2.5 ms
        // later (400 Hz actuators, 200 Hz AHRS): the resend is the same frame, not counted.
        for i in 0..LATENCY_WINDOW as u64 {
            v.on_feedback(&fb(
                1_000_000 + i * 10_000,
                1_000_000 + i * 10_000 + 9_000_000,
            ));
        }
        for i in 0..LATENCY_WINDOW as u64 {
            let source = 100_000_000 + i * 5_000_000;
            v.on_feedback(&fb(source, source + 300_000));
            v.on_feedback(&fb(source, source + 2_800_000));
        }
        assert_eq!(v.sensor_to_esc_us(), Some((300.0, 300.0)));
        // A tick that sent no command (no sent stamp) adds nothing.
        v.on_feedback(&fb(900_000_000, 0));
        assert_eq!(v.sensor_to_esc_us(), Some((300.0, 300.0)));
    }

    #[test]
    fn status_fills_the_node_rows_and_ends_the_run() {
        let mut v = RunView::new("t");
        let mut s = RunStatus {
            timestamp_ns: 5_000_000_000,
            ..RunStatus::default()
        };
        s.node_state = [
            NodeState::Running.code(),
            NodeState::Running.code(),
            NodeState::Restarting.code(),
            NodeState::Stalled.code(),
        ];
        s.node_restarts[2] = 2;
        s.node_pid[3] = 4242;
        v.on_status(&s);
        let c = v.node("control").unwrap();
        assert_eq!((c.state, c.restarts), (Some(NodeState::Restarting), 2));
        assert_eq!(v.node("actuators").unwrap().pid, 4242);
        assert!(!v.ended(5_500_000_000));
        assert!(v.ended(6_500_000_000), "silent supervisor");
        s.ending = 1;
        v.on_status(&s);
        assert!(v.ended(5_000_000_001));
    }

    #[test]
    fn a_node_without_fresh_health_is_silent() {
        let mut v = RunView::new("t");
        assert!(v.silent(2, 0));
        v.on_health(&LoopHealth {
            node: NodeId::Control.code(),
            timestamp_ns: 1_000_000_000,
            ..LoopHealth::default()
        });
        assert!(!v.silent(2, 1_500_000_000));
        assert!(v.silent(2, 2_500_000_000));
        // Health of a node that is not in the table is ignored.
        v.on_health(&LoopHealth {
            node: NodeId::Logger.code(),
            ..LoopHealth::default()
        });
        assert!(v.nodes.iter().all(|n| n.key != "logger"));
    }
}
