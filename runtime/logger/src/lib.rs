//! # valhil-logger
//!
//! Records every stream of a valhil HIL run into Rerun: an `.rrd` file written as the run goes
//! (flushed every second, so a killed logger leaves a readable file) and, optionally, a live
//! viewer over gRPC.
//!
//! The logger is *not* real time and never blocks a loop: it only reads the run's iceoryx2
//! services (`valhil/<prefix>/<stream>`), draining every subscriber each tick (50 Hz by
//! default) and sending what it gathered in columns ([`rerun::RecordingStream::send_columns`])
//! every batch (1 s by default), one chunk per scalar per batch, so 1 kHz streams stay
//! cheap. Samples a full subscriber buffer overwrote are counted ([`LoggerReport::lost`]).
//!
//! What is logged (see [`schema`] for every scalar path):
//!
//! | entity | from | what |
//! |---|---|---|
//! | `vehicle/state/…` | `state` | estimate: `position_m/x`, `velocity_m_s/…`, `attitude_rad/roll`, … |
//! | `vehicle/setpoint/…` | `setpoint` | reference: `position_m/x`, `yaw_rad`, `phase`, … |
//! | `vehicle/command/…` | `command` | `rotor_speed_rad_s/m1`, `arm_m/1`, saturation flags, … |
//! | `vehicle/feedback/…` | `feedback` | `rotor_speed_rad_s/m1`, `esc/1/rpm`, `tic/1/…`, failsafe, … |
//! | `vehicle/truth/…` | `truth` | the simulated plant's state and inputs |
//! | `health/<node>/…` | `health/<node>` | `rate_hz`, `jitter_p99_us`, `exec_p99_us`, … |
//! | `run/status/…` | `status` | the supervisor's view: `bus_load_pct`, `node/<node>/state`, `restarts`, … |
//! | `events` | `events`, `operator`, `faults` | `TextLog` with the event's level; an operator's request as `[operator] arm`, a live fault the supervisor forwarded to the plant (`valhil inject`) as `[faults] start <its TOML>` or `[faults] clear` |
//! | `params/<key>` | config, `params` | each live parameter (`valhil param`), the key's dots as `/` (`params/control/val/roll/kp`): its value at the start, then every accepted change at its stamp |
//! | `world/vehicle` | `truth` | `Transform3D`: position and ZYX Euler attitude |
//! | `world/vehicle/arms` | `truth` | `LineStrips3D`: the four arms at their current lengths |
//! | `world/vehicle/rotors` | `truth` | `Points3D`: the rotors at the arms' ends |
//! | `world/path` | config | `LineStrips3D` and `Points3D` of the mission's waypoints (static) |
//! | `world/trajectory` | `truth` | `LineStrips3D`: the path flown so far (at most [`MAX_TRAJECTORY_POINTS`]) |
//!
//! Timelines: `time`, the samples' own `CLOCK_MONOTONIC` stamps as a duration since the first
//! sample the logger saw, and `sequence`, the producer's sequence number of each sample.

pub mod blueprint;
pub mod experiment;
pub mod geometry;
pub mod replay;
pub mod schema;
mod segments;

pub use blueprint::blueprint;
pub use geometry::{arm_strips, quaternion_zyx};

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use rerun::external::re_uri::RedapUri;
use rerun::log::{ChunkBatcherConfig, LogMsg};
use rerun::sink::{FileSink, GrpcSink, GrpcSinkConnectionState, LogSink, SinkFlushError};
use rerun::{RecordingStream, RecordingStreamBuilder, TimeColumn};
use valhil_core::ipc::samples::{
    ActuatorCommand, ActuatorFeedback, Event, EventLevel, FaultAction, FaultCommand, LoopHealth,
    OperatorCode, OperatorCommand, ParamChange, PlantTruth, RunStatus, Sample, SetpointSample,
    StateEstimate,
};
use valhil_core::ipc::services::{SampleSubscriber, ServiceError, ServiceSet, Stream};

use crate::schema::Channels;
use crate::segments::Segments;

/// The application id of valhil recordings in Rerun.
pub const APP_ID: &str = "valhil";

/// Why the logger failed.
#[derive(Debug, thiserror::Error)]
pub enum LoggerError {
    /// Opening or reading the run's services failed.
    #[error(transparent)]
    Service(#[from] ServiceError),
    /// Creating the recording, its file or its connection failed.
    #[error("rerun recording: {0}")]
    Recording(String),
    /// A `--connect` URL that is not a Rerun proxy URL.
    #[error("--connect {url:?}: {why} (expected e.g. rerun+http://127.0.0.1:9876/proxy)")]
    BadUrl {
        /// The URL given.
        url: String,
        /// What is wrong with it.
        why: String,
    },
}

impl LoggerError {
    fn rec(e: impl std::fmt::Display) -> Self {
        Self::Recording(e.to_string())
    }
}

/// What the logger records and where.
#[derive(Debug, Clone)]
pub struct LoggerOptions {
    /// Run prefix (`valhil/<prefix>/<stream>`).
    pub prefix: String,
    /// The `.rrd` file to write.
    pub rrd: PathBuf,
    /// Also stream to a viewer at this URL (`rerun+http://127.0.0.1:9876/proxy`).
    pub connect: Option<String>,
    /// Horizontal waypoints at `altitude_m`, drawn as the path (`world/path`).
    pub waypoints_m: Vec<[f64; 2]>,
    /// The mission's flight altitude (m).
    pub altitude_m: f64,
    /// The live parameters' values at the start (`valhil_core::params::live_keys`), logged at
    /// time 0 under `params/<key>` so each later change on the `params` stream is a step
    /// from them.
    pub params: Vec<(String, f64)>,
    /// How often the subscribers are drained.
    pub tick: Duration,
    /// How often the gathered samples are sent to Rerun.
    pub batch: Duration,
    /// How often the recording is flushed to its sinks (file and viewer).
    pub flush: Duration,
    /// Start a new file of the recording this often (`run.logger_segment_s`); `None`: one
    /// file for the whole run.
    pub segment: Option<Duration>,
}

impl LoggerOptions {
    /// Options with the default timing (drain at 50 Hz, batch every 1 s, flush every 1 s).
    pub fn new(prefix: impl Into<String>, rrd: impl Into<PathBuf>) -> Self {
        Self {
            prefix: prefix.into(),
            rrd: rrd.into(),
            connect: None,
            waypoints_m: Vec::new(),
            altitude_m: 0.0,
            params: Vec::new(),
            tick: Duration::from_millis(20),
            batch: Duration::from_secs(1),
            flush: Duration::from_secs(1),
            segment: None,
        }
    }
}

/// The logger's report and its per-stream counts: a contract with the supervisor, so the types
/// live in `valhil-core` (the logger serialises them, `valhil run` deserialises them).
pub use valhil_core::supervisor::summary::{LoggerReport, StreamCount};

/// One stream of scalars: its subscriber, its entity paths and the samples gathered since the
/// last batch.
struct ScalarStream<T: Sample + Channels> {
    name: String,
    sub: SampleSubscriber<T>,
    paths: Vec<String>,
    pending: Vec<T>,
    scratch: Vec<f64>,
}

impl<T: Sample + Channels> ScalarStream<T> {
    fn new(set: &ServiceSet, stream: Stream, root: &str) -> Result<Self, ServiceError> {
        Ok(Self {
            name: stream.name(),
            sub: set.subscriber::<T>(stream)?,
            paths: T::names(root),
            pending: Vec::new(),
            scratch: Vec::new(),
        })
    }

    fn drain(&mut self) -> Result<usize, ServiceError> {
        let pending = &mut self.pending;
        self.sub.drain(|s| pending.push(*s))
    }

    fn first_ns(&self) -> Option<u64> {
        self.pending.first().map(Sample::timestamp_ns)
    }

    /// Sends the pending samples, one `send_columns` per scalar path, leaving out the
    /// interior rows of runs of equal values ([`keep_rows`]).
    fn send(&mut self, rec: &RecordingStream, t0: u64) -> Result<(), LoggerError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let rows = self.pending.len();
        let width = self.paths.len();
        self.scratch.clear();
        self.scratch.reserve(rows * width);
        for s in &self.pending {
            s.values(&mut self.scratch);
        }
        let times: Vec<i64> = self
            .pending
            .iter()
            .map(|s| since(s.timestamp_ns(), t0))
            .collect();
        let seqs: Vec<i64> = self.pending.iter().map(|s| seq_i64(s.sequence())).collect();
        let mut column = Vec::with_capacity(rows);
        for (c, path) in self.paths.iter().enumerate() {
            column.clear();
            column.extend((0..rows).map(|r| self.scratch[r * width + c]));
            let keep = keep_rows(&column);
            let time = TimeColumn::new_duration_nanos("time", keep.iter().map(|&r| times[r]));
            let seq = TimeColumn::new_sequence("sequence", keep.iter().map(|&r| seqs[r]));
            let scalars = rerun::Scalars::new(keep.iter().map(|&r| column[r]))
                .columns_of_unit_batches()
                .map_err(LoggerError::rec)?;
            rec.send_columns(path.as_str(), [time, seq], scalars)
                .map_err(LoggerError::rec)?;
        }
        self.pending.clear();
        Ok(())
    }

    fn count(&self) -> StreamCount {
        let st = self.sub.stats();
        StreamCount {
            stream: self.name.clone(),
            received: st.received,
            lost: st.lost,
        }
    }
}

/// The rows of one batch of a scalar worth sending: the first and the last, and every row
/// whose value differs from its predecessor's or its successor's. Only the interior of a run
/// of equal values is left out, which a plot (a line through the points) draws the same, so
/// flags, counters and constants cost two rows per batch instead of one per sample.
///
/// ```
/// let v = [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 2.0, 2.0, 2.0];
/// assert_eq!(valhil_logger::keep_rows(&v), vec![0, 3, 4, 5, 6, 8]);
/// ```
pub fn keep_rows(values: &[f64]) -> Vec<usize> {
    let n = values.len();
    (0..n)
        .filter(|&r| {
            r == 0
                || r + 1 == n
                || values[r].to_bits() != values[r - 1].to_bits()
                || values[r].to_bits() != values[r + 1].to_bits()
        })
        .collect()
}

/// A producer's sequence number as a Rerun sequence index.
fn seq_i64(seq: u64) -> i64 {
    i64::try_from(seq).unwrap_or(i64::MAX)
}

/// Signed nanoseconds of `t` since `t0`.
fn since(t: u64, t0: u64) -> i64 {
    let d = i128::from(t) - i128::from(t0);
    d.clamp(i128::from(i64::MIN), i128::from(i64::MAX)) as i64
}

/// The `time` and `sequence` columns of a batch of samples.
fn time_columns<T: Sample>(samples: &[T], t0: u64) -> (TimeColumn, TimeColumn) {
    let time = TimeColumn::new_duration_nanos(
        "time",
        samples
            .iter()
            .map(|s| since(s.timestamp_ns(), t0))
            .collect::<Vec<_>>(),
    );
    let seq = TimeColumn::new_sequence(
        "sequence",
        samples
            .iter()
            .map(|s| seq_i64(s.sequence()))
            .collect::<Vec<_>>(),
    );
    (time, seq)
}

/// Trajectory points are kept at most this often (s of sample time), at first.
const TRAJECTORY_STEP_NS: u64 = 50_000_000;

/// The trajectory (`world/trajectory`, the path flown so far, logged whole every batch) holds
/// at most this many points: when full, every other point is dropped and the spacing
/// doubles. Without a bound a long run logged an ever longer line every second (an hour: 72 000
/// points, 0.9 MB a batch), and the file grew with the square of the run's length.
pub const MAX_TRAJECTORY_POINTS: usize = 2048;

/// The path flown so far: a point every `step_ns` of sample time, at most
/// [`MAX_TRAJECTORY_POINTS`] (then every other one is dropped and the step doubles).
///
/// ```
/// use valhil_logger::{MAX_TRAJECTORY_POINTS, Trajectory};
/// let mut t = Trajectory::new(10);
/// for i in 0..100_000u64 {
///     t.push(i * 10, [i as f32, 0.0, 0.0]);
/// }
/// assert!(t.points().len() <= MAX_TRAJECTORY_POINTS);
/// assert!(t.points().len() > MAX_TRAJECTORY_POINTS / 2);
/// // The whole path still: from the first point to near the last.
/// assert_eq!(t.points()[0], [0.0, 0.0, 0.0]);
/// assert!(t.points().last().unwrap()[0] > 99_000.0);
/// ```
#[derive(Debug, Clone)]
pub struct Trajectory {
    points: Vec<[f32; 3]>,
    last_ns: Option<u64>,
    step_ns: u64,
}

impl Trajectory {
    /// An empty path, a point kept every `step_ns` at first.
    pub fn new(step_ns: u64) -> Self {
        Self {
            points: Vec::new(),
            last_ns: None,
            step_ns: step_ns.max(1),
        }
    }

    /// Offers the position at `t_ns`: kept when a step has passed since the last one kept.
    pub fn push(&mut self, t_ns: u64, p: [f32; 3]) {
        if self
            .last_ns
            .is_some_and(|l| t_ns < l.saturating_add(self.step_ns))
        {
            return;
        }
        if self.points.len() >= MAX_TRAJECTORY_POINTS {
            let mut i = 0;
            self.points.retain(|_| {
                i += 1;
                i % 2 == 1
            });
            self.step_ns = self.step_ns.saturating_mul(2);
        }
        self.last_ns = Some(t_ns);
        self.points.push(p);
    }

    /// The points kept, oldest first.
    pub fn points(&self) -> &[[f32; 3]] {
        &self.points
    }
}

/// The logger: subscribers, the recording and what is pending.
pub struct Logger {
    rec: RecordingStream,
    rrd: PathBuf,
    segments: Segments,
    /// The live parameters' latest values, logged again at the start of every segment.
    current_params: Vec<(String, f64)>,
    waypoints_m: Vec<[f64; 2]>,
    altitude_m: f64,
    state: ScalarStream<StateEstimate>,
    setpoint: ScalarStream<SetpointSample>,
    command: ScalarStream<ActuatorCommand>,
    feedback: ScalarStream<ActuatorFeedback>,
    truth: ScalarStream<PlantTruth>,
    status: ScalarStream<RunStatus>,
    health: Vec<ScalarStream<LoopHealth>>,
    events: SampleSubscriber<Event>,
    operator: SampleSubscriber<OperatorCommand>,
    params: SampleSubscriber<ParamChange>,
    faults: SampleSubscriber<FaultCommand>,
    pending_events: Vec<Event>,
    pending_operator: Vec<OperatorCommand>,
    pending_faults: Vec<FaultCommand>,
    pending_params: Vec<ParamChange>,
    /// The start values, until they are logged (at the first send with a time origin).
    initial_params: Vec<(String, f64)>,
    trajectory: Trajectory,
    t0: Option<u64>,
    // Dropped last: the ports above belong to it.
    _services: ServiceSet,
}

impl Logger {
    /// Opens the run's services and the recording, and logs the static scene (coordinates,
    /// path).
    pub fn new(opts: &LoggerOptions) -> Result<Self, LoggerError> {
        let services = ServiceSet::builder()
            .prefix(&opts.prefix)
            .node_name("valhil-logger")
            .subscriber_buffer(valhil_core::ipc::services::MAX_SUBSCRIBER_BUFFER)
            .build()?;
        let mut health = Vec::new();
        for n in valhil_core::nodes::NODES.iter().map(|spec| spec.id) {
            health.push(ScalarStream::new(
                &services,
                Stream::Health(n),
                &format!("health/{n}"),
            )?);
        }
        let logger_streams = (
            ScalarStream::new(&services, Stream::State, "vehicle/state")?,
            ScalarStream::new(&services, Stream::Setpoint, "vehicle/setpoint")?,
            ScalarStream::new(&services, Stream::Command, "vehicle/command")?,
            ScalarStream::new(&services, Stream::Feedback, "vehicle/feedback")?,
            ScalarStream::new(&services, Stream::Truth, "vehicle/truth")?,
            ScalarStream::new(&services, Stream::Status, "run/status")?,
            services.subscriber::<Event>(Stream::Events)?,
            services.subscriber::<OperatorCommand>(Stream::Operator)?,
            services.subscriber::<ParamChange>(Stream::Params)?,
            services.subscriber::<FaultCommand>(Stream::Faults)?,
        );
        let (rec, segments) = open_recording(opts)?;
        let (state, setpoint, command, feedback, truth, status, events, operator, params, faults) =
            logger_streams;
        let logger = Self {
            rec,
            rrd: opts.rrd.clone(),
            segments,
            current_params: opts.params.clone(),
            waypoints_m: opts.waypoints_m.clone(),
            altitude_m: opts.altitude_m,
            state,
            setpoint,
            command,
            feedback,
            truth,
            status,
            health,
            events,
            operator,
            params,
            faults,
            pending_events: Vec::new(),
            pending_operator: Vec::new(),
            pending_faults: Vec::new(),
            pending_params: Vec::new(),
            initial_params: opts.params.clone(),
            trajectory: Trajectory::new(TRAJECTORY_STEP_NS),
            t0: None,
            _services: services,
        };
        blueprint()
            .send(
                &logger.rec,
                rerun::blueprint::BlueprintActivation::default(),
            )
            .map_err(LoggerError::rec)?;
        logger.log_scene()?;
        Ok(logger)
    }

    /// The static scene: the axes and the mission's path.
    fn log_scene(&self) -> Result<(), LoggerError> {
        let rec = &self.rec;
        rec.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())
            .map_err(LoggerError::rec)?;
        log_path(rec, &self.waypoints_m, self.altitude_m)
    }

    /// Finishes the recording's current file and goes on in the next one
    /// ([`valhil_core::supervisor::summary::rrd_segment_path`]): what was sent so far is
    /// flushed to the current file first, and the new one starts complete on its own (the
    /// header and blueprint, the static scene, and every live parameter's current value at
    /// the time now). Returns the new file. When it cannot be created the recording goes on in
    /// the current one, and the error says why.
    pub fn new_segment(&mut self) -> Result<PathBuf, LoggerError> {
        // Into the current file first; a slow viewer's error does not matter here (the
        // periodic flush reports it), and whatever is not flushed yet goes to the next file.
        let _ = self.rec.flush_with_timeout(Duration::from_secs(2));
        let path = self.segments.next()?;
        self.log_scene()?;
        if let Some(t0) = self.t0 {
            let rec = &self.rec;
            rec.set_duration_secs(
                "time",
                since(valhil_core::ipc::samples::now_ns(), t0) as f64 / 1e9,
            );
            // On `time` only: these values have no producer sequence number.
            rec.disable_timeline("sequence");
            for (key, value) in &self.current_params {
                rec.log(param_entity(key), &rerun::Scalars::single(*value))
                    .map_err(LoggerError::rec)?;
            }
        }
        Ok(path)
    }

    /// Every file of the recording so far, the first one first.
    pub fn segments(&self) -> Vec<PathBuf> {
        self.segments.paths()
    }

    /// Takes every queued sample off every subscriber; returns how many.
    pub fn drain(&mut self) -> Result<usize, LoggerError> {
        let mut n = self.state.drain()?;
        n += self.setpoint.drain()?;
        n += self.command.drain()?;
        n += self.feedback.drain()?;
        n += self.truth.drain()?;
        n += self.status.drain()?;
        for h in &mut self.health {
            n += h.drain()?;
        }
        let ev = &mut self.pending_events;
        n += self.events.drain(|e| ev.push(*e))?;
        let op = &mut self.pending_operator;
        n += self.operator.drain(|o| op.push(*o))?;
        let pp = &mut self.pending_params;
        n += self.params.drain(|p| pp.push(*p))?;
        let pf = &mut self.pending_faults;
        n += self.faults.drain(|f| pf.push(*f))?;
        Ok(n)
    }

    fn first_ns(&self) -> Option<u64> {
        [
            self.state.first_ns(),
            self.setpoint.first_ns(),
            self.command.first_ns(),
            self.feedback.first_ns(),
            self.truth.first_ns(),
            self.status.first_ns(),
            self.pending_events.first().map(|e| e.timestamp_ns),
            self.pending_operator.first().map(|o| o.timestamp_ns),
            self.pending_params.first().map(|p| p.timestamp_ns),
            self.pending_faults.first().map(|f| f.timestamp_ns),
        ]
        .into_iter()
        .chain(self.health.iter().map(ScalarStream::first_ns))
        .flatten()
        .min()
    }

    /// Sends everything drained since the last call to the recording.
    pub fn send(&mut self) -> Result<(), LoggerError> {
        if self.t0.is_none() {
            self.t0 = self.first_ns();
        }
        let Some(t0) = self.t0 else {
            return Ok(());
        };
        self.send_scene(t0)?;
        self.send_events(t0)?;
        self.send_params(t0)?;
        let rec = &self.rec;
        self.state.send(rec, t0)?;
        self.setpoint.send(rec, t0)?;
        self.command.send(rec, t0)?;
        self.feedback.send(rec, t0)?;
        self.truth.send(rec, t0)?;
        self.status.send(rec, t0)?;
        for h in &mut self.health {
            h.send(rec, t0)?;
        }
        Ok(())
    }

    /// Pose, arms and trajectory from the pending truth samples (before they are sent).
    fn send_scene(&mut self, t0: u64) -> Result<(), LoggerError> {
        let truth = &self.truth.pending;
        let Some(last) = truth.last() else {
            return Ok(());
        };
        let rec = &self.rec;
        let (time, seq) = time_columns(truth, t0);
        let pose = rerun::Transform3D::update_fields()
            .with_many_translation(truth.iter().map(|t| t.position_m.map(|v| v as f32)))
            .with_many_quaternion(
                truth
                    .iter()
                    .map(|t| rerun::Quaternion::from_xyzw(quaternion_zyx(t.attitude_rad))),
            )
            .columns_of_unit_batches()
            .map_err(LoggerError::rec)?;
        rec.send_columns("world/vehicle", [time, seq], pose)
            .map_err(LoggerError::rec)?;

        for t in truth {
            self.trajectory
                .push(t.timestamp_ns, t.position_m.map(|v| v as f32));
        }
        rec.set_duration_secs("time", since(last.timestamp_ns, t0) as f64 / 1e9);
        rec.set_time_sequence("sequence", seq_i64(last.sequence));
        rec.log(
            "world/vehicle/arms",
            &rerun::LineStrips3D::new(arm_strips(last.arm_m))
                .with_radii([0.015])
                .with_colors([
                    rerun::Color::from_rgb(230, 60, 60),
                    rerun::Color::from_rgb(60, 200, 60),
                    rerun::Color::from_rgb(60, 120, 230),
                    rerun::Color::from_rgb(230, 200, 60),
                ])
                .with_labels(["M1", "M2", "M3", "M4"]),
        )
        .map_err(LoggerError::rec)?;
        // The rotors at the arms' ends, sized like the paper's propellers' hubs.
        rec.log(
            "world/vehicle/rotors",
            &rerun::Points3D::new(arm_strips(last.arm_m).map(|s| s[1]))
                .with_radii([0.05])
                .with_colors([rerun::Color::from_rgb(40, 40, 40)]),
        )
        .map_err(LoggerError::rec)?;
        if self.trajectory.points().len() >= 2 {
            rec.log(
                "world/trajectory",
                &rerun::LineStrips3D::new([self.trajectory.points().to_vec()])
                    .with_colors([rerun::Color::from_rgb(40, 160, 250)]),
            )
            .map_err(LoggerError::rec)?;
        }
        Ok(())
    }

    /// The start values (once, at time 0), then each change at its stamp.
    fn send_params(&mut self, t0: u64) -> Result<(), LoggerError> {
        let rec = &self.rec;
        if !self.initial_params.is_empty() {
            rec.set_duration_secs("time", 0.0);
            rec.set_time_sequence("sequence", 0);
            for (key, value) in self.initial_params.drain(..) {
                rec.log(param_entity(&key), &rerun::Scalars::single(value))
                    .map_err(LoggerError::rec)?;
            }
        }
        for p in self.pending_params.drain(..) {
            rec.set_duration_secs("time", since(p.timestamp_ns, t0) as f64 / 1e9);
            rec.set_time_sequence("sequence", seq_i64(p.sequence));
            rec.log(param_entity(p.key()), &rerun::Scalars::single(p.value))
                .map_err(LoggerError::rec)?;
            match self.current_params.iter_mut().find(|(k, _)| k == p.key()) {
                Some((_, v)) => *v = p.value,
                None => self.current_params.push((p.key().to_string(), p.value)),
            }
        }
        Ok(())
    }

    fn send_events(&mut self, t0: u64) -> Result<(), LoggerError> {
        let rec = &self.rec;
        for e in self.pending_events.drain(..) {
            rec.set_duration_secs("time", since(e.timestamp_ns, t0) as f64 / 1e9);
            rec.set_time_sequence("sequence", seq_i64(e.sequence));
            let level = match e.event_level() {
                EventLevel::Debug => rerun::TextLogLevel::DEBUG,
                EventLevel::Info => rerun::TextLogLevel::INFO,
                EventLevel::Warn => rerun::TextLogLevel::WARN,
                EventLevel::Error => rerun::TextLogLevel::ERROR,
            };
            let text = format!("[{}] {} (code {})", e.node_id(), e.message(), e.code);
            rec.log("events", &rerun::TextLog::new(text).with_level(level))
                .map_err(LoggerError::rec)?;
        }
        for o in self.pending_operator.drain(..) {
            rec.set_duration_secs("time", since(o.timestamp_ns, t0) as f64 / 1e9);
            rec.set_time_sequence("sequence", seq_i64(o.sequence));
            let what = match o.kind() {
                Some(OperatorCode::Arm) => "arm".to_string(),
                Some(OperatorCode::Disarm) => "disarm".to_string(),
                None => format!("command {}", o.command),
            };
            rec.log(
                "events",
                &rerun::TextLog::new(format!("[operator] {what}"))
                    .with_level(rerun::TextLogLevel::INFO),
            )
            .map_err(LoggerError::rec)?;
        }
        for f in self.pending_faults.drain(..) {
            rec.set_duration_secs("time", since(f.timestamp_ns, t0) as f64 / 1e9);
            rec.set_time_sequence("sequence", seq_i64(f.sequence));
            let what = match FaultAction::from_code(f.action) {
                Some(FaultAction::Start) => format!("start {}", f.text().replace('\n', "; ")),
                Some(FaultAction::Clear) => "clear".to_string(),
                None => format!("action {}", f.action),
            };
            rec.log(
                "events",
                &rerun::TextLog::new(format!("[faults] {what}"))
                    .with_level(rerun::TextLogLevel::WARN),
            )
            .map_err(LoggerError::rec)?;
        }
        Ok(())
    }

    /// Flushes the recording to its sinks (the file, the viewer), waiting at most `timeout`.
    pub fn flush(&self, timeout: Duration) -> Result<(), LoggerError> {
        self.rec
            .flush_with_timeout(timeout)
            .map_err(LoggerError::rec)
    }

    /// Samples received so far, all streams.
    pub fn received(&self) -> u64 {
        self.counts().iter().map(|s| s.received).sum()
    }

    /// Received and lost counts so far, per stream.
    pub fn counts(&self) -> Vec<StreamCount> {
        let mut v = vec![
            self.state.count(),
            self.setpoint.count(),
            self.command.count(),
            self.feedback.count(),
            self.truth.count(),
            self.status.count(),
        ];
        v.extend(self.health.iter().map(ScalarStream::count));
        for (name, st) in [
            (Stream::Events.name(), self.events.stats()),
            (Stream::Operator.name(), self.operator.stats()),
            (Stream::Params.name(), self.params.stats()),
            (Stream::Faults.name(), self.faults.stats()),
        ] {
            v.push(StreamCount {
                stream: name,
                received: st.received,
                lost: st.lost,
            });
        }
        v
    }

    /// The `.rrd` file written.
    pub fn rrd(&self) -> &std::path::Path {
        &self.rrd
    }
}

/// The entity of live parameter `key`: `params/` and the key with its dots as `/`.
///
/// ```
/// assert_eq!(valhil_logger::param_entity("control.val.roll.kp"), "params/control/val/roll/kp");
/// ```
pub fn param_entity(key: &str) -> String {
    format!("params/{}", key.replace('.', "/"))
}

/// The mission's waypoints at the flight altitude, as a static line and points (`world/path`).
pub(crate) fn log_path(
    rec: &RecordingStream,
    waypoints_m: &[[f64; 2]],
    altitude_m: f64,
) -> Result<(), LoggerError> {
    if waypoints_m.is_empty() {
        return Ok(());
    }
    let alt = altitude_m as f32;
    let pts: Vec<[f32; 3]> = waypoints_m
        .iter()
        .map(|[x, y]| [*x as f32, *y as f32, alt])
        .collect();
    rec.log_static(
        "world/path",
        &rerun::LineStrips3D::new([pts.clone()])
            .with_colors([rerun::Color::from_rgb(120, 120, 120)]),
    )
    .map_err(LoggerError::rec)?;
    rec.log_static(
        "world/path/waypoints",
        &rerun::Points3D::new(pts)
            .with_radii([0.08])
            .with_colors([rerun::Color::from_rgb(250, 200, 40)]),
    )
    .map_err(LoggerError::rec)
}

/// Checks a `--connect` URL without connecting (`valhil-logger --check`).
pub fn check_connect_url(url: &str) -> Result<(), LoggerError> {
    proxy_uri(url).map(|_| ())
}

fn proxy_uri(url: &str) -> Result<rerun::external::re_uri::ProxyUri, LoggerError> {
    match url.parse::<RedapUri>() {
        Ok(RedapUri::Proxy(uri)) => Ok(uri),
        Ok(_) => Err(LoggerError::BadUrl {
            url: url.to_string(),
            why: "not a proxy URL".into(),
        }),
        Err(e) => Err(LoggerError::BadUrl {
            url: url.to_string(),
            why: e.to_string(),
        }),
    }
}

/// The run's recording: its file in segments ([`segments`]), and the viewer if one is asked
/// for.
fn open_recording(opts: &LoggerOptions) -> Result<(RecordingStream, Segments), LoggerError> {
    create_parent(&opts.rrd)?;
    let (file, segments) = segments::create(&opts.rrd)?;
    let rec = with_sinks(Some(Box::new(file)), opts.connect.as_deref(), &opts.prefix)?;
    Ok((rec, segments))
}

fn create_parent(rrd: &std::path::Path) -> Result<(), LoggerError> {
    if let Some(parent) = rrd.parent()
        && !parent.as_os_str().is_empty()
    {
        std::fs::create_dir_all(parent)
            .map_err(|e| LoggerError::Recording(format!("creating {}: {e}", parent.display())))?;
    }
    Ok(())
}

/// A recording named `name` to the file `rrd` (its folder created), and/or streamed to a
/// viewer at `connect`; at least one of them.
pub(crate) fn open_sinks(
    rrd: Option<&std::path::Path>,
    connect: Option<&str>,
    name: &str,
) -> Result<RecordingStream, LoggerError> {
    let file = match rrd {
        None => None,
        Some(rrd) => {
            create_parent(rrd)?;
            Some(Box::new(
                FileSink::new(rrd)
                    .map_err(|e| LoggerError::Recording(format!("{}: {e}", rrd.display())))?,
            ) as Box<dyn LogSink>)
        }
    };
    with_sinks(file, connect, name)
}

/// A recording named `name` to `file` and/or a viewer at `connect`; at least one of them.
fn with_sinks(
    file: Option<Box<dyn LogSink>>,
    connect: Option<&str>,
    name: &str,
) -> Result<RecordingStream, LoggerError> {
    let builder = RecordingStreamBuilder::new(APP_ID).recording_name(name.to_string());
    let mut sinks: Vec<Box<dyn LogSink>> = file.into_iter().collect();
    if let Some(url) = connect {
        let uri = proxy_uri(url)?;
        sinks.push(Box::new(ViewerSink::new(GrpcSink::new(uri), url)));
    }
    if sinks.is_empty() {
        return Err(LoggerError::Recording(
            "nowhere to record: give a file (--rrd) or a viewer (--connect)".into(),
        ));
    }
    builder.set_sinks(sinks).map_err(LoggerError::rec)
}

/// Messages and flushes a [`ViewerSink`] hands to a viewer it has not reached yet: well below
/// the 100 commands the Rerun gRPC client queues before `send` and `flush` block for good.
pub const VIEWER_BACKLOG: u64 = 50;

/// The live viewer's sink: Rerun's [`GrpcSink`], kept from ever blocking the logger.
///
/// Rerun's client queues at most 100 commands while it is not connected, and then blocks every
/// `send` and `flush` (and its drop) until a viewer appears, possibly forever: an unreachable
/// viewer stalled the logger's loop, so it ignored SIGTERM and was killed without a report.
/// This sink forwards everything while connected, at most [`VIEWER_BACKLOG`] messages and
/// flushes while still connecting, and drops the rest (counted, with one warning on stderr):
/// an unreachable viewer costs a warning, never the file or the shutdown.
struct ViewerSink {
    inner: GrpcSink,
    url: String,
    /// Messages and flushes forwarded while not connected.
    backlog: AtomicU64,
    /// Messages not sent to the viewer.
    dropped: AtomicU64,
    warned: AtomicBool,
}

impl ViewerSink {
    fn new(inner: GrpcSink, url: &str) -> Self {
        Self {
            inner,
            url: url.to_string(),
            backlog: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
            warned: AtomicBool::new(false),
        }
    }

    /// Whether one more message or flush may go to the client without blocking.
    fn may_forward(&self) -> bool {
        match self.inner.status() {
            GrpcSinkConnectionState::Connected => true,
            GrpcSinkConnectionState::Connecting { .. } => {
                self.backlog.fetch_add(1, Ordering::SeqCst) < VIEWER_BACKLOG
            }
            GrpcSinkConnectionState::Disconnected(_) => false,
        }
    }

    fn warn(&self) {
        if !self.warned.swap(true, Ordering::SeqCst) {
            eprintln!(
                "valhil-logger: warning: the viewer at {} is not reachable; live data to it is dropped (the file is complete)",
                self.url
            );
        }
    }
}

impl LogSink for ViewerSink {
    fn send(&self, msg: LogMsg) {
        if self.may_forward() {
            self.inner.send(msg);
        } else {
            self.dropped.fetch_add(1, Ordering::SeqCst);
            self.warn();
        }
    }

    fn flush_blocking(&self, timeout: Duration) -> Result<(), SinkFlushError> {
        if self.may_forward() {
            self.inner.flush_blocking(timeout)
        } else {
            self.warn();
            Err(SinkFlushError::failed(format!(
                "the viewer at {} is not reachable ({} messages dropped)",
                self.url,
                self.dropped.load(Ordering::SeqCst)
            )))
        }
    }

    fn default_batcher_config(&self) -> ChunkBatcherConfig {
        self.inner.default_batcher_config()
    }
}

impl Drop for ViewerSink {
    fn drop(&mut self) {
        let n = self.dropped.load(Ordering::SeqCst);
        if n > 0 {
            eprintln!(
                "valhil-logger: warning: {n} messages were not sent to the viewer at {}",
                self.url
            );
        }
    }
}

/// Longest wait for the final flush after a stop (file and viewer).
pub const FINAL_FLUSH_TIMEOUT: Duration = Duration::from_secs(5);
/// Longest wait for the recording to finish (the file's footer) after the final flush.
pub const FINISH_TIMEOUT: Duration = Duration::from_secs(5);

/// Runs the logger until `stop` is set: drains every tick, sends every batch, flushes every
/// flush period; on stop, drains and sends once more, flushes and returns the report.
/// `on_ready` is called once the subscribers are connected and the recording is open;
/// `on_flush(n)` after every periodic flush that completed, with `n` the samples received and
/// sent to the recording before it (all of them are in the file and the viewer by then).
/// After the stop, the final flush and the finishing of the file each wait a bounded time
/// ([`FINAL_FLUSH_TIMEOUT`], [`FINISH_TIMEOUT`]).
pub fn run(
    opts: &LoggerOptions,
    stop: Arc<AtomicBool>,
    on_ready: impl FnOnce(),
    mut on_flush: impl FnMut(u64),
) -> Result<LoggerReport, LoggerError> {
    let mut logger = Logger::new(opts)?;
    on_ready();
    let mut sent = 0u64;
    // Samples sent before the last flush that completed with the file still being written,
    // and why the file stopped being written, if it did.
    let mut in_file = 0u64;
    let mut file_error: Option<String> = None;
    let t_start = Instant::now();
    let mut busy = Duration::ZERO;
    let mut last_batch = Instant::now();
    let mut last_flush = Instant::now();
    let mut segment_start = Instant::now();
    let mut next_tick = Instant::now();
    loop {
        let stopping = stop.load(Ordering::SeqCst);
        let t = Instant::now();
        logger.drain()?;
        if stopping || last_batch.elapsed() >= opts.batch {
            logger.send()?;
            sent = logger.received();
            last_batch = Instant::now();
            if !stopping && opts.segment.is_some_and(|p| segment_start.elapsed() >= p) {
                segment_start = Instant::now();
                if let Err(e) = logger.new_segment() {
                    eprintln!(
                        "valhil-logger: warning: {e}; the recording goes on in its current file"
                    );
                }
            }
        }
        if !stopping && last_flush.elapsed() >= opts.flush {
            // A viewer that is gone must not stop the file: report and go on.
            match logger.flush(Duration::from_secs(2)) {
                Ok(()) => {
                    if file_error.is_none() {
                        in_file = sent;
                    }
                    on_flush(sent)
                }
                Err(e) => {
                    if file_error.is_none() && is_file_error(&e, opts) {
                        file_error = Some(e.to_string());
                    }
                    eprintln!("valhil-logger: flush: {e}");
                }
            }
            last_flush = Instant::now();
        }
        busy += t.elapsed();
        if stopping {
            break;
        }
        next_tick += opts.tick;
        let now = Instant::now();
        if next_tick > now {
            std::thread::sleep(next_tick - now);
        } else {
            next_tick = now;
        }
    }
    match logger.flush(FINAL_FLUSH_TIMEOUT) {
        Ok(()) => {
            if file_error.is_none() {
                in_file = sent;
            }
        }
        Err(e) => {
            // Without a viewer every sink is the file: a final flush that did not complete
            // (a timeout included) leaves what was sent since the last good flush unconfirmed,
            // and that counts as unwritten, never as a complete file.
            if file_error.is_none() && (opts.connect.is_none() || is_file_error(&e, opts)) {
                file_error = Some(format!("final flush: {e}"));
            }
            eprintln!("valhil-logger: final flush: {e}");
        }
    }
    let streams = logger.counts();
    let samples: u64 = streams.iter().map(|s| s.received).sum();
    let unwritten = if file_error.is_some() {
        samples.saturating_sub(in_file)
    } else {
        0
    };
    let lost = streams.iter().map(|s| s.lost).sum::<u64>() + unwritten;
    let busy_s = busy.as_secs_f64();
    let report = LoggerReport {
        rrd: logger.rrd().to_path_buf(),
        segments: logger.segments(),
        samples,
        lost,
        unwritten,
        file_error,
        streams,
        elapsed_s: t_start.elapsed().as_secs_f64(),
        busy_s,
        throughput_samples_per_busy_s: if busy_s > 0.0 {
            samples as f64 / busy_s
        } else {
            0.0
        },
    };
    // Dropping the recording finishes the file (footer) before the report is printed; in a
    // thread of its own, waited for at most FINISH_TIMEOUT, so that a sink that hangs cannot
    // keep the logger from exiting with its report.
    let Logger { rec, .. } = logger;
    let (done_tx, done_rx) = std::sync::mpsc::channel();
    let finisher = std::thread::Builder::new()
        .name("rrd-finish".into())
        .spawn(move || {
            drop(rec);
            let _ = done_tx.send(());
        });
    if finisher.is_ok() && done_rx.recv_timeout(FINISH_TIMEOUT).is_err() {
        eprintln!(
            "valhil-logger: warning: finishing the recording took over {} s; exiting without it (the file may lack its last second)",
            FINISH_TIMEOUT.as_secs()
        );
    }
    Ok(report)
}

/// Whether a failed flush is the file's (its writer stopped: a full disk, an I/O error)
/// rather than a slow or absent viewer's. Rerun's file writer thread ends at its first write
/// error, and every later flush says so; a timeout is not a failure of the file.
fn is_file_error(e: &LoggerError, opts: &LoggerOptions) -> bool {
    let msg = e.to_string();
    if msg.contains("timed out") {
        return false;
    }
    opts.connect.is_none()
        || msg.contains("File-writer")
        || msg.contains(&opts.rrd.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternion_of_zero_is_identity() {
        assert_eq!(quaternion_zyx([0.0; 3]), [0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn quaternion_rotates_like_zyx() {
        // Roll then pitch then yaw: rotate x by R = Rz Ry Rx and compare with the matrix.
        let (r, p, y) = (0.3f64, -0.2f64, 1.1f64);
        let [qx, qy, qz, qw] = quaternion_zyx([r, p, y]).map(f64::from);
        // First column of the rotation matrix from the quaternion.
        let c0 = [
            1.0 - 2.0 * (qy * qy + qz * qz),
            2.0 * (qx * qy + qz * qw),
            2.0 * (qx * qz - qy * qw),
        ];
        // First column of Rz(y) Ry(p) Rx(r).
        let m0 = [y.cos() * p.cos(), y.sin() * p.cos(), -p.sin()];
        for i in 0..3 {
            assert!((c0[i] - m0[i]).abs() < 1e-5, "{c0:?} vs {m0:?}");
        }
    }

    #[test]
    fn since_is_signed() {
        assert_eq!(since(5, 10), -5);
        assert_eq!(since(10, 5), 5);
        assert_eq!(since(u64::MAX, 0), i64::MAX);
    }

    #[test]
    fn bad_url_is_refused() {
        let prefix = format!("unit-logger-url-{}", std::process::id());
        let dir = std::env::temp_dir().join(&prefix);
        let mut opts = LoggerOptions::new(&prefix, dir.join("x.rrd"));
        opts.connect = Some("http://nope".into());
        let e = open_recording(&opts).err().map(|e| e.to_string());
        assert!(e.is_some_and(|e| e.contains("--connect")));
        let _ = std::fs::remove_dir_all(dir);
    }
}
