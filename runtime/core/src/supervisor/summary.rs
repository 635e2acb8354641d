//! The contracts between the processes of a run, as types: what `valhil run` prints at the end
//! ([`RunSummary`]) and what `valhil-logger --json` prints at exit ([`LoggerReport`]), each
//! serialised by serde on the writing side and deserialised on the reading side (the
//! supervisor reads the logger's report; the benchmarks read the summary), so that no process
//! reads another's JSON by string keys.
//!
//! The JSON on the wire is what serde makes of these types: same keys, same nesting as the
//! structs. A number that is not finite (NaN: no tracking samples, say) is written as `null`
//! by `serde_json` and read back as NaN. Reading tolerates keys it does not know (a newer
//! writer may add a figure without breaking an older reader) and refuses a missing one, naming
//! it ([`ContractError`]), because a report without its counts cannot be trusted.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Deserializer, Serialize};
use valhil_plant::params::Airframe;

use nalgebra::Vector3;
use valhil_controllers::mission::Phase;

use crate::config::Criteria;
use crate::ipc::samples::{
    ActuatorCommand, ActuatorFeedback, LoopHealth, PlantTruth, SetpointSample,
};
use crate::metrics::{SaturationFlags, TrackingMetrics, judge};

/// A document of another process that could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ContractError {
    /// The JSON does not hold the document: not JSON, a field missing or of the wrong type.
    /// `serde_json`'s message names the field and the place (`missing field `samples` at
    /// line 1 column 40`).
    #[error("{what}: {source}")]
    Json {
        /// Which document (`valhil-logger's report`, `valhil run's summary`).
        what: &'static str,
        /// What serde found wrong.
        #[source]
        source: serde_json::Error,
    },
}

/// `null` (how `serde_json` writes NaN and the infinities) as NaN; a number as itself.
fn f64_or_nan<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// Loop figures of one node in the summary.
#[derive(Debug, Clone, Serialize, Deserialize, Default, PartialEq)]
pub struct LoopSummary {
    /// Measured rate (Hz).
    #[serde(deserialize_with = "f64_or_nan")]
    pub rate_hz: f64,
    /// Deadline misses.
    pub misses: u64,
    /// Wake jitter p99 (µs).
    #[serde(deserialize_with = "f64_or_nan")]
    pub jitter_p99_us: f64,
    /// Ticks run.
    pub ticks: u64,
    /// `timer` or `triggered` (`run.schedule`; the plant is always on its timer). For a
    /// triggered loop `jitter_p99_us` is its trigger-to-start latency and `misses` its ticks
    /// on the deadline (no trigger within `run.trigger_timeout_s`).
    #[serde(default = "timer_name")]
    pub schedule: String,
    /// The loop thread's real-time setup as the kernel reported it to the node
    /// (`[run.realtime.<node>]` applied); `None` when the node did not say.
    pub realtime: Option<RealtimeSummary>,
}

fn timer_name() -> String {
    "timer".into()
}

/// One journal of a run, as its header says (see [`crate::journal`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JournalFigures {
    /// The file.
    pub path: PathBuf,
    /// The node that wrote it (empty when its header could not be read).
    pub node: String,
    /// Its incarnation.
    pub incarnation: u64,
    /// Records (ticks) written; 0 when the writer never closed it.
    pub records: u64,
    /// The file's size (bytes).
    pub bytes: u64,
    /// Closed by its writer, no record dropped.
    pub complete: bool,
    /// From the node's start to its last record (s); 0 when the writer never closed it.
    pub span_s: f64,
    /// `bytes` per minute of `span_s` (MB, 10^6 bytes); NaN (null in JSON) without a span.
    #[serde(deserialize_with = "f64_or_nan")]
    pub mb_per_min: f64,
}

impl JournalFigures {
    /// Reads the figures of the journal `path` from its header.
    pub fn of(path: &std::path::Path) -> Self {
        let bytes = std::fs::metadata(path).map_or(0, |m| m.len());
        let h = crate::journal::JournalHeader::read(path).ok();
        let span_s = h.as_ref().map_or(0.0, |h| h.span_s());
        Self {
            path: path.to_path_buf(),
            node: h.as_ref().map_or(String::new(), |h| h.node.clone()),
            incarnation: h.as_ref().map_or(0, |h| h.incarnation),
            records: h.as_ref().map_or(0, |h| h.records),
            bytes,
            complete: h.as_ref().is_some_and(|h| h.is_complete()),
            span_s,
            mb_per_min: if span_s > 0.0 {
                bytes as f64 / 1e6 / span_s * 60.0
            } else {
                f64::NAN
            },
        }
    }
}

/// Order statistics of a latency over a run (µs).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, Default, PartialEq)]
pub struct LatencyFigures {
    /// Median (µs).
    pub median_us: f64,
    /// 99th percentile (µs, nearest rank).
    pub p99_us: f64,
    /// Largest (µs).
    pub max_us: f64,
    /// Measurements the figures are of.
    pub samples: u64,
}

impl LatencyFigures {
    /// The figures of `ns` (nanoseconds, any order); all zero when it is empty.
    ///
    /// ```
    /// use valhil_core::supervisor::LatencyFigures;
    /// let f = LatencyFigures::of(&[3_000, 1_000, 2_000]);
    /// assert_eq!((f.median_us, f.max_us, f.samples), (2.0, 3.0, 3));
    /// ```
    pub fn of(ns: &[u64]) -> Self {
        if ns.is_empty() {
            return Self::default();
        }
        let mut v = ns.to_vec();
        v.sort_unstable();
        let at = |q: f64| crate::stats::nearest_rank(&v, q).unwrap_or(0) as f64 / 1000.0;
        Self {
            median_us: at(0.5),
            p99_us: at(0.99),
            max_us: v[v.len() - 1] as f64 / 1000.0,
            samples: v.len() as u64,
        }
    }
}

impl LoopSummary {
    /// The figures of a node's loop health sample.
    ///
    /// ```
    /// use valhil_core::ipc::samples::LoopHealth;
    /// use valhil_core::supervisor::LoopSummary;
    /// let mut h = LoopHealth::default();
    /// h.ticks = 10;
    /// h.jitter.p99_ns = 1500;
    /// h.rt_policy = -1;
    /// let l = LoopSummary::from_health(&h);
    /// assert_eq!((l.ticks, l.jitter_p99_us), (10, 1.5));
    /// assert!(l.realtime.is_none(), "a node that did not report its scheduling");
    /// ```
    pub fn from_health(h: &LoopHealth) -> Self {
        Self {
            rate_hz: h.measured_rate_hz,
            misses: h.deadline_misses,
            jitter_p99_us: h.jitter.p99_ns as f64 / 1000.0,
            ticks: h.ticks,
            schedule: crate::config::Schedule::from_code(h.schedule).map_or_else(
                || format!("schedule_{}", h.schedule),
                |s| s.name().to_string(),
            ),
            realtime: (h.rt_policy >= 0).then(|| RealtimeSummary {
                policy: crate::rtloop::sched_policy_name(h.rt_policy).to_string(),
                priority: h.rt_priority,
                affinity: crate::rtloop::cpus_of_mask(h.rt_affinity_mask),
                mlockall: h.rt_mlocked != 0,
            }),
        }
    }
}

/// A loop thread's scheduling as the kernel reports it (`sched_getscheduler`,
/// `sched_getparam`, `sched_getaffinity`, `VmLck`).
#[derive(Debug, Clone, Serialize, Deserialize, Default, PartialEq, Eq)]
pub struct RealtimeSummary {
    /// `SCHED_OTHER`, `SCHED_FIFO`, ...
    pub policy: String,
    /// Priority (0 under `SCHED_OTHER`).
    pub priority: i32,
    /// CPUs the thread may run on (0..=63).
    pub affinity: Vec<usize>,
    /// The node's memory is locked (mlockall).
    pub mlockall: bool,
}

/// What `valhil run` prints at the end (`--json`: this, serialised by serde; read back with
/// [`RunSummary::from_json`]).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RunSummary {
    /// `val` or `standard`.
    pub airframe: Airframe,
    /// Total mass flown (kg).
    #[serde(deserialize_with = "f64_or_nan")]
    pub mass_kg: f64,
    /// Payload (kg).
    #[serde(deserialize_with = "f64_or_nan")]
    pub payload_kg: f64,
    /// The bus used.
    pub bus: String,
    /// Service prefix of the run.
    pub prefix: String,
    /// Wall time (s).
    #[serde(deserialize_with = "f64_or_nan")]
    pub duration_s: f64,
    /// Reached the flight altitude.
    pub reached_altitude: bool,
    /// Highest altitude flown (m).
    #[serde(deserialize_with = "f64_or_nan")]
    pub max_altitude_m: f64,
    /// Altitude at the end (m).
    #[serde(deserialize_with = "f64_or_nan")]
    pub final_altitude_m: f64,
    /// RMS horizontal error over path and hold (m).
    #[serde(deserialize_with = "f64_or_nan")]
    pub rms_xy_m: f64,
    /// Max horizontal error (m).
    #[serde(deserialize_with = "f64_or_nan")]
    pub max_xy_m: f64,
    /// Max altitude deviation (m).
    #[serde(deserialize_with = "f64_or_nan")]
    pub max_alt_dev_m: f64,
    /// All criteria met.
    pub tracks: bool,
    /// The plant crashed.
    pub crashed: bool,
    /// Failsafes the actuator node entered.
    pub failsafes: u32,
    /// Node deaths seen, and restarts made.
    pub node_failures: u32,
    /// Restarts made.
    pub restarts: u32,
    /// Times a node stopped ticking for [`super::NODE_LIVENESS_TIMEOUT`] while its process was there
    /// (hung, or stopped by SIGSTOP).
    pub node_stalls: u32,
    /// Commands the actuators refused: not from the control node this run started.
    pub foreign_commands: u64,
    /// Per node loop figures.
    pub loops: BTreeMap<String, LoopSummary>,
    /// CAN bus load, % of 1 Mbit/s, averaged over the run.
    #[serde(deserialize_with = "f64_or_nan")]
    pub can_bus_load_pct: f64,
    /// Frames seen on the bus.
    pub can_frames: u64,
    /// Frames the supervisor's bus participant lost (receive buffer overruns).
    pub can_overruns: u64,
    /// The run's CAN traffic in candump log format (`[run] candump`), replayable with canplayer.
    pub candump: Option<PathBuf>,
    /// Whole lines written to the candump log (only lines that reached the file).
    pub candump_lines: u64,
    /// Frames seen that the candump log lost: lines that could not be written (a full disk).
    pub candump_lost_lines: u64,
    /// Samples the supervisor's subscriptions lost.
    pub lost_samples: u64,
    /// End-to-end latency from state sample to command (median, µs).
    #[serde(deserialize_with = "f64_or_nan")]
    pub state_to_command_median_us: f64,
    /// State sample to command: median, p99, max (µs).
    #[serde(default)]
    pub state_to_command: LatencyFigures,
    /// The whole path, sensor frame sent to ESC command frame sent (µs): once per sensor
    /// frame, at the first ESC command that carries a command computed from it (later frames
    /// that repeat it, as on the timer schedule, count not).
    #[serde(default)]
    pub sensor_to_esc: LatencyFigures,
    /// The run folder (config, logs).
    pub run_dir: PathBuf,
    /// The journals the run's nodes wrote (`run.journal`: the control, actuators and sensors
    /// nodes'), one per incarnation, for `valhil replay`.
    #[serde(default)]
    pub journals: Vec<PathBuf>,
    /// What each of [`Self::journals`] holds, from its header: ticks, bytes, the time it
    /// covers and its size per minute.
    #[serde(default)]
    pub journal_figures: Vec<JournalFigures>,
    /// The Rerun recording, when the logger ran (`valhil-logger`, `[run] logger`), also when
    /// it is only partly written (see [`Self::rrd_status`]): its first segment, when it is in
    /// several (see [`Self::rrd_segments`]).
    pub rrd: Option<PathBuf>,
    /// Every file of the recording, [`Self::rrd`] first, when the logger started a new one
    /// every `run.logger_segment_s` ([`rrd_segment_path`]); empty when there is no recording.
    #[serde(default)]
    pub rrd_segments: Vec<PathBuf>,
    /// What the recording holds, when the logger ran: `complete`, `partial` (the logger died
    /// or was killed before its report, or could not write everything: a full disk) or
    /// `missing` (no file at all).
    pub rrd_status: Option<RrdStatus>,
    /// Samples the logger recorded, from its exit report.
    pub logger_samples: Option<u64>,
    /// Samples the logger lost, from its exit report: its subscribers' sequence gaps plus
    /// [`Self::logger_unwritten_samples`].
    pub logger_lost_samples: Option<u64>,
    /// Samples the logger received but could not write to the file (a full disk).
    pub logger_unwritten_samples: Option<u64>,
    /// Samples the logger logged per second of its busy (not sleeping) time: what it could
    /// sustain.
    pub logger_throughput_samples_per_busy_s: Option<f64>,
    /// Share of the run the logger was busy (%).
    pub logger_busy_pct: Option<f64>,
    /// Criteria used.
    pub criteria: Criteria,
    /// The lowest true altitude from reaching the flight altitude to the end of the mission
    /// (m); `None` if it was never reached.
    #[serde(default)]
    pub min_altitude_after_reach_m: Option<f64>,
    /// The faults injected, paired start to end (from their events).
    #[serde(default)]
    pub faults: Vec<FaultRecord>,
    /// Every event of the run the supervisor received, oldest first (at most
    /// [`MAX_SUMMARY_EVENTS`]; `events_dropped` counts the rest).
    #[serde(default)]
    pub events: Vec<EventRecord>,
    /// Events beyond [`MAX_SUMMARY_EVENTS`], not listed.
    #[serde(default)]
    pub events_dropped: u64,
}

/// Most events a summary lists.
pub const MAX_SUMMARY_EVENTS: usize = 4096;

/// One event of the run, on the run's clock.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EventRecord {
    /// Run time (s since the run started; the producer's stamp).
    pub t_s: f64,
    /// The code's name ([`crate::ipc::samples::EventCode::name`]), or `code_<n>` for one this
    /// build does not know.
    pub code: String,
    /// `debug`, `info`, `warn` or `error`.
    pub level: String,
    /// The producing node.
    pub node: String,
    /// The text.
    pub text: String,
}

impl EventRecord {
    /// The record of `e` for a run that started at `run_start_ns`.
    pub fn of(e: &crate::ipc::samples::Event, run_start_ns: u64) -> Self {
        use crate::ipc::samples::{EventCode, EventLevel, NodeId};
        Self {
            t_s: (e.timestamp_ns as f64 - run_start_ns as f64) * 1e-9,
            code: EventCode::from_code(e.code)
                .map_or_else(|| format!("code_{}", e.code), EventCode::name),
            level: format!("{:?}", EventLevel::from_code(e.level)).to_lowercase(),
            node: NodeId::from_code(e.node).name(),
            text: e.message().to_string(),
        }
    }
}

/// One injected fault: what (`kind target params`), who applied it, when it started and
/// ended (run time, s; `None`: still active when the run ended).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct FaultRecord {
    /// `kind target params`, as in its events.
    pub fault: String,
    /// The node that applied it (`plant`, `supervisor`).
    pub node: String,
    /// Start (s).
    pub start_s: f64,
    /// End (s), if it ended.
    pub end_s: Option<f64>,
}

/// The faults of an event list: each `fault_start` paired with the next `fault_end` of the same
/// text from the same node.
pub fn faults_of(events: &[EventRecord]) -> Vec<FaultRecord> {
    let mut out: Vec<FaultRecord> = Vec::new();
    for e in events {
        match e.code.as_str() {
            "fault_start" => out.push(FaultRecord {
                fault: e.text.clone(),
                node: e.node.clone(),
                start_s: e.t_s,
                end_s: None,
            }),
            "fault_end" => {
                if let Some(r) = out
                    .iter_mut()
                    .find(|r| r.end_s.is_none() && r.fault == e.text && r.node == e.node)
                {
                    r.end_s = Some(e.t_s);
                }
            }
            _ => {}
        }
    }
    out
}

/// The file of segment `n` (from 1) of the recording `rrd`: `rrd` itself for the first, then
/// `<stem>.<n>.rrd` next to it. The logger starts a new segment every `run.logger_segment_s`,
/// each a complete Rerun file of the same recording (its footer holds an index of its chunks,
/// kept in memory until the file is finished: one file for a whole hour would keep the index of
/// some 600 000 chunks, about 1 GB).
///
/// ```
/// use std::path::Path;
/// use valhil_core::supervisor::summary::rrd_segment_path;
/// let rrd = Path::new("runs/20261217T065549Z-val.rrd");
/// assert_eq!(rrd_segment_path(rrd, 1), rrd);
/// assert_eq!(rrd_segment_path(rrd, 2), Path::new("runs/20261217T065549Z-val.2.rrd"));
/// ```
pub fn rrd_segment_path(rrd: &Path, n: u32) -> PathBuf {
    if n <= 1 {
        return rrd.to_path_buf();
    }
    let stem = rrd.file_stem().unwrap_or_default().to_string_lossy();
    let ext = rrd
        .extension()
        .map_or_else(String::new, |e| format!(".{}", e.to_string_lossy()));
    rrd.with_file_name(format!("{stem}.{n}{ext}"))
}

/// The files of the recording `rrd` that exist, in order: segment 1 (`rrd`), 2, … up to the
/// first one missing. Empty when `rrd` itself does not exist.
pub fn rrd_segment_paths(rrd: &Path) -> Vec<PathBuf> {
    (1..)
        .map(|n| rrd_segment_path(rrd, n))
        .take_while(|p| p.exists())
        .collect()
}

/// The command that opens a recording in the viewer: `rerun FILE`, or for a recording in
/// several segments the viewer given them all (one recording: they share its id).
///
/// ```
/// use std::path::PathBuf;
/// use valhil_core::supervisor::summary::rerun_command;
/// assert_eq!(rerun_command(&[PathBuf::from("r/a.rrd")]), "rerun r/a.rrd");
/// let two = [PathBuf::from("r/a.rrd"), PathBuf::from("r/a.2.rrd")];
/// assert_eq!(rerun_command(&two), "rerun r/a.rrd r/a.2.rrd");
/// ```
pub fn rerun_command(segments: &[PathBuf]) -> String {
    let mut s = "rerun".to_string();
    for p in segments {
        s += " ";
        s += &p.display().to_string();
    }
    s
}

/// What a run's `.rrd` file holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RrdStatus {
    /// The logger stopped cleanly, reported, and wrote everything it received.
    Complete,
    /// The file holds only part of the run: the logger died or was killed before its report
    /// (the file is readable up to its last flush), or it could not write everything.
    Partial,
    /// A recording was asked for but there is no file: the logger could not start (its
    /// warning says why) or left none.
    Missing,
}

impl RunSummary {
    /// Reads a summary from its JSON (`valhil run --json`). Keys it does not know are
    /// ignored; a missing one is an error naming it; a value of the wrong type, an error naming
    /// the type expected and where.
    pub fn from_json(json: &str) -> Result<Self, ContractError> {
        serde_json::from_str(json).map_err(|source| ContractError::Json {
            what: "valhil run's summary",
            source,
        })
    }

    /// The exit status `valhil run` ends with for this summary (see [`super::exit_code`]).
    pub fn exit_code(&self) -> i32 {
        if self.crashed {
            super::exit_code::CRASH
        } else if self.failsafes > 0 {
            super::exit_code::FAILSAFE
        } else if self.node_failures > 0 || self.node_stalls > 0 {
            super::exit_code::NODE_FAILURE
        } else {
            super::exit_code::OK
        }
    }

    /// A readable summary.
    pub fn render(&self) -> String {
        let mut s = format!(
            "valhil run: {} at {:.2} kg ({:.2} kg payload) on {} for {:.1} s\n  reached altitude: {}, tracks: {} (rms xy {:.3} m, max xy {:.3} m, max altitude deviation {:.3} m), crashed: {}\n  failsafes: {}, node failures: {}, restarts: {}\n  CAN bus load: {:.1} % of 1 Mbit/s ({} frames), state-to-command latency median {:.0} us, lost samples {}\n",
            self.airframe,
            self.mass_kg,
            self.payload_kg,
            self.bus,
            self.duration_s,
            self.reached_altitude,
            self.tracks,
            self.rms_xy_m,
            self.max_xy_m,
            self.max_alt_dev_m,
            self.crashed,
            self.failsafes,
            self.node_failures,
            self.restarts,
            self.can_bus_load_pct,
            self.can_frames,
            self.state_to_command_median_us,
            self.lost_samples
        );
        let (l, c) = (&self.sensor_to_esc, &self.state_to_command);
        s += &format!(
            "  latency: sensor frame to ESC command median {:.0} us, p99 {:.0} us, max {:.0} us ({} sensor frames); state to command median {:.0} us, p99 {:.0} us\n",
            l.median_us, l.p99_us, l.max_us, l.samples, c.median_us, c.p99_us
        );
        if self.node_stalls > 0 || self.foreign_commands > 0 {
            s += &format!(
                "  node stalls: {}, foreign commands refused: {}\n",
                self.node_stalls, self.foreign_commands
            );
        }
        let mut names: Vec<&String> = self.loops.keys().collect();
        names.sort();
        for n in names {
            let l = &self.loops[n];
            s += &format!(
                "  {:<10} {:8.1} Hz  misses {:6}  {} p99 {:8.1} us  ticks {}{}\n",
                n,
                l.rate_hz,
                l.misses,
                if l.schedule == "triggered" {
                    "trigger latency"
                } else {
                    "jitter"
                },
                l.jitter_p99_us,
                l.ticks,
                l.realtime.as_ref().map_or(String::new(), |r| format!(
                    "  {}{}",
                    r.policy,
                    if r.priority > 0 {
                        format!(" {}", r.priority)
                    } else {
                        String::new()
                    }
                ))
            );
        }
        for f in &self.faults {
            s += &format!(
                "  fault: {} at {:.3} s{}\n",
                f.fault,
                f.start_s,
                f.end_s
                    .map_or_else(|| ", to the end".to_string(), |e| format!(" to {e:.3} s"))
            );
        }
        s += &format!("  run folder: {}\n", self.run_dir.display());
        if let Some(c) = &self.candump {
            s += &format!(
                "  CAN log: {} ({} frames{}; replay with `canplayer -I {} vcan0={}`)\n",
                c.display(),
                self.candump_lines,
                if self.candump_lost_lines > 0 {
                    format!(", {} lost: not written", self.candump_lost_lines)
                } else {
                    String::new()
                },
                c.display(),
                super::canlog::candump_iface(&self.bus)
            );
        }
        for j in &self.journals {
            let f = self.journal_figures.iter().find(|f| &f.path == j);
            let what = f.map_or(String::new(), |f| {
                if f.complete {
                    format!(
                        "{} ticks, {:.2} MB over {:.1} s: {:.1} MB per minute; ",
                        f.records,
                        f.bytes as f64 / 1e6,
                        f.span_s,
                        f.mb_per_min
                    )
                } else {
                    format!("incomplete, {:.2} MB; ", f.bytes as f64 / 1e6)
                }
            });
            s += &format!(
                "  journal: {} ({what}replay it with `valhil replay {}`)\n",
                j.display(),
                j.display()
            );
        }
        if let (Some(rrd), Some(RrdStatus::Missing)) = (&self.rrd, self.rrd_status) {
            s += &format!(
                "  recording (missing: no file): {} (see the logger's warning above)\n",
                rrd.display()
            );
        } else if let Some(rrd) = &self.rrd {
            let one = [rrd.clone()];
            let files: &[PathBuf] = if self.rrd_segments.is_empty() {
                &one
            } else {
                &self.rrd_segments
            };
            s += &format!(
                "  recording{}: {}{} ({} samples, {} lost; view it with `{}`)\n",
                match self.rrd_status {
                    Some(RrdStatus::Partial) => " (partial)",
                    _ => "",
                },
                rrd.display(),
                if files.len() > 1 {
                    format!(" and {} more segments", files.len() - 1)
                } else {
                    String::new()
                },
                self.logger_samples
                    .map_or_else(|| "?".to_string(), |n| n.to_string()),
                self.logger_lost_samples
                    .map_or_else(|| "?".to_string(), |n| n.to_string()),
                rerun_command(files)
            );
        }
        s
    }
}

/// What the supervisor gathers from the run's streams for its summary, fed sample by sample
/// (so that it works without processes: a test feeds it by hand): the tracking over the path
/// and the hold against the setpoint of the moment, the altitude, a crash, failsafes, refused
/// foreign commands and the state-to-command latency.
#[derive(Debug, Clone)]
pub struct FlightTally {
    altitude_m: f64,
    metrics: TrackingMetrics,
    last_setpoint: Option<SetpointSample>,
    last_saturation: SaturationFlags,
    last_truth: Option<PlantTruth>,
    reached: bool,
    crashed: bool,
    max_altitude_m: f64,
    failsafes: u32,
    foreign_commands: u64,
    latencies_ns: Vec<u64>,
    sensor_to_esc_ns: Vec<u64>,
    last_source_ns: u64,
    min_after_reach_m: Option<f64>,
}

impl FlightTally {
    /// Latencies kept at most (the median is of the first this many commands).
    pub const MAX_LATENCIES: usize = 1_000_000;

    /// An empty tally for a mission flown at `altitude_m`.
    pub fn new(altitude_m: f64) -> Self {
        Self {
            altitude_m,
            metrics: TrackingMetrics::default(),
            last_setpoint: None,
            last_saturation: SaturationFlags::default(),
            last_truth: None,
            reached: false,
            crashed: false,
            max_altitude_m: 0.0,
            failsafes: 0,
            foreign_commands: 0,
            latencies_ns: Vec::new(),
            sensor_to_esc_ns: Vec::new(),
            last_source_ns: 0,
            min_after_reach_m: None,
        }
    }

    /// A command of the control node: its saturation, and its latency from the state it was
    /// computed from.
    pub fn command(&mut self, c: &ActuatorCommand) {
        self.last_saturation = SaturationFlags {
            motor: c.motor_saturated.iter().any(|&m| m != 0),
            arm: c.arm_saturated.iter().any(|&a| a != 0),
            torque: c.torque_saturated.iter().any(|&t| t != 0),
        };
        if c.state_timestamp_ns > 0 && self.latencies_ns.len() < Self::MAX_LATENCIES {
            self.latencies_ns
                .push(c.timestamp_ns.saturating_sub(c.state_timestamp_ns));
        }
    }

    /// A setpoint: the mission's reference and phase from now on.
    pub fn setpoint(&mut self, s: &SetpointSample) {
        self.reached |= s.reached_altitude != 0;
        self.last_setpoint = Some(*s);
    }

    /// The plant's true state, tracked against the last setpoint during the path and the hold.
    pub fn truth(&mut self, t: &PlantTruth) {
        self.crashed |= t.crashed != 0;
        self.max_altitude_m = self.max_altitude_m.max(t.position_m[2]);
        if self.reached && !self.mission_done() {
            let z = t.position_m[2];
            self.min_after_reach_m = Some(self.min_after_reach_m.map_or(z, |m| m.min(z)));
        }
        if let Some(sp) = &self.last_setpoint
            && matches!(sp.mission_phase(), Some(Phase::Path | Phase::Hold))
        {
            self.metrics.add(
                &Vector3::from(t.position_m),
                &Vector3::from(sp.position_m),
                self.altitude_m,
                self.last_saturation,
            );
        }
        self.last_truth = Some(*t);
    }

    /// The actuators' feedback: their failsafe and foreign-command counts (running totals),
    /// and the end-to-end latency of the ESC command the tick sent, once per sensor frame.
    pub fn feedback(&mut self, f: &ActuatorFeedback) {
        self.failsafes = self.failsafes.max(f.failsafe_count);
        self.foreign_commands = self.foreign_commands.max(f.foreign_commands);
        if let Some(ns) = f.end_to_end_ns()
            && f.esc_command_source_ns != self.last_source_ns
            && self.sensor_to_esc_ns.len() < Self::MAX_LATENCIES
        {
            self.last_source_ns = f.esc_command_source_ns;
            self.sensor_to_esc_ns.push(ns);
        }
    }

    /// Sensor frame to ESC command frame, so far.
    pub fn sensor_to_esc(&self) -> LatencyFigures {
        LatencyFigures::of(&self.sensor_to_esc_ns)
    }

    /// The plant has crashed.
    pub fn crashed(&self) -> bool {
        self.crashed
    }

    /// Failsafes the actuators entered so far.
    pub fn failsafes(&self) -> u32 {
        self.failsafes
    }

    /// The mission's last setpoint says it is done.
    pub fn mission_done(&self) -> bool {
        self.last_setpoint
            .as_ref()
            .and_then(SetpointSample::mission_phase)
            == Some(Phase::Done)
    }

    /// The plant's altitude now (m), 0 before its first sample.
    pub fn altitude_now_m(&self) -> f64 {
        self.last_truth.map_or(0.0, |t| t.position_m[2])
    }

    /// RMS horizontal error so far (m), 0 before the path.
    pub fn rms_xy_so_far_m(&self) -> f64 {
        if self.metrics.samples() > 0 {
            self.metrics.rms_xy_m()
        } else {
            0.0
        }
    }

    /// Median state-to-command latency (µs), 0 without a command.
    pub fn state_to_command_median_us(&self) -> f64 {
        let mut l = self.latencies_ns.clone();
        l.sort_unstable();
        l.get(l.len() / 2).map_or(0.0, |&n| n as f64 / 1000.0)
    }

    /// The flight's figures so far, its tracking judged by `criteria` (what [`Self::fill`]
    /// puts in a summary; the closed-loop re-fly compares two).
    pub fn figures(&self, criteria: &Criteria) -> FlightFigures {
        let (rms, max, alt_dev) = (
            self.metrics.rms_xy_m(),
            self.metrics.max_xy_m(),
            self.metrics.max_alt_dev_m(),
        );
        FlightFigures {
            reached_altitude: self.reached,
            crashed: self.crashed,
            max_altitude_m: self.max_altitude_m,
            rms_xy_m: rms,
            max_xy_m: max,
            max_alt_dev_m: alt_dev,
            failsafes: self.failsafes,
            tracks: judge(criteria, self.reached, self.crashed, rms, max, alt_dev),
        }
    }

    /// Fills the flight's fields of `summary` (the tracking, judged by `criteria`, the
    /// altitudes, crash, failsafes, foreign commands, latency); the others stay as they are.
    pub fn fill(&self, summary: &mut RunSummary, criteria: &Criteria) {
        let (rms, max, alt_dev) = (
            self.metrics.rms_xy_m(),
            self.metrics.max_xy_m(),
            self.metrics.max_alt_dev_m(),
        );
        summary.reached_altitude = self.reached;
        summary.max_altitude_m = self.max_altitude_m;
        summary.min_altitude_after_reach_m = self.min_after_reach_m;
        summary.final_altitude_m = self.altitude_now_m();
        summary.rms_xy_m = rms;
        summary.max_xy_m = max;
        summary.max_alt_dev_m = alt_dev;
        summary.tracks = judge(criteria, self.reached, self.crashed, rms, max, alt_dev);
        summary.crashed = self.crashed;
        summary.failsafes = self.failsafes;
        summary.foreign_commands = self.foreign_commands;
        summary.state_to_command_median_us = self.state_to_command_median_us();
        summary.state_to_command = LatencyFigures::of(&self.latencies_ns);
        summary.sensor_to_esc = self.sensor_to_esc();
        summary.criteria = *criteria;
    }
}

/// A flight's outcome and tracking, as [`FlightTally::figures`] reports it.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct FlightFigures {
    /// The setpoint said the altitude was reached.
    pub reached_altitude: bool,
    /// The plant crashed.
    pub crashed: bool,
    /// Highest altitude (m).
    pub max_altitude_m: f64,
    /// RMS horizontal error over the path and the hold (m; infinite without those phases).
    pub rms_xy_m: f64,
    /// Largest horizontal error over the path and the hold (m).
    pub max_xy_m: f64,
    /// Largest altitude deviation over the path and the hold (m).
    pub max_alt_dev_m: f64,
    /// Failsafes the actuators entered.
    pub failsafes: u32,
    /// The tracking criteria were met.
    pub tracks: bool,
}

/// Samples received and lost on one stream of the logger.
#[derive(Debug, Clone, Serialize, Deserialize, Default, PartialEq, Eq)]
pub struct StreamCount {
    /// Stream name (`state`, `health/control`, …).
    pub stream: String,
    /// Samples logged.
    pub received: u64,
    /// Samples lost (sequence gaps: a full subscriber buffer overwrote them).
    pub lost: u64,
}

/// What the logger did, printed at exit (`valhil-logger --json`: one line of JSON on stdout,
/// read by the supervisor with [`LoggerReport::from_json`]).
#[derive(Debug, Clone, Serialize, Deserialize, Default, PartialEq)]
pub struct LoggerReport {
    /// The file written: the first segment, when the recording is in several.
    pub rrd: PathBuf,
    /// Every file written, [`Self::rrd`] first: one per `run.logger_segment_s`
    /// ([`rrd_segment_path`]).
    pub segments: Vec<PathBuf>,
    /// Samples logged, all streams.
    pub samples: u64,
    /// Samples lost, all streams: the subscribers' lost counts plus [`Self::unwritten`].
    pub lost: u64,
    /// Samples received that did not reach the file: once writing the `.rrd` failed (a full
    /// disk), every sample after the last flush that completed.
    pub unwritten: u64,
    /// Why writing the `.rrd` failed, if it did (the file holds what was flushed before).
    pub file_error: Option<String>,
    /// Per stream.
    pub streams: Vec<StreamCount>,
    /// Wall time the logger ran (s).
    #[serde(deserialize_with = "f64_or_nan")]
    pub elapsed_s: f64,
    /// Time spent draining and sending, not sleeping (s).
    #[serde(deserialize_with = "f64_or_nan")]
    pub busy_s: f64,
    /// Samples logged per second of busy time: what the logger could sustain.
    #[serde(deserialize_with = "f64_or_nan")]
    pub throughput_samples_per_busy_s: f64,
}

impl LoggerReport {
    /// Reads a report from its JSON. Keys it does not know are ignored; a missing one is an
    /// error naming it; a value of the wrong type, an error naming the type expected and where.
    ///
    /// ```
    /// use valhil_core::supervisor::summary::LoggerReport;
    /// let r = LoggerReport::from_json(r#"{"rrd":"a.rrd","segments":["a.rrd"],"samples":3,"lost":0,"unwritten":0,
    ///     "file_error":null,"streams":[],"elapsed_s":1.0,"busy_s":0.25,
    ///     "throughput_samples_per_busy_s":12.0,"a_newer_figure":1}"#).unwrap();
    /// assert_eq!(r.samples, 3);
    /// assert_eq!(r.busy_pct(), Some(25.0));
    /// let e = LoggerReport::from_json(r#"{"rrd":"a.rrd","segments":[],"lost":0}"#).unwrap_err();
    /// assert!(e.to_string().contains("missing field `samples`"), "{e}");
    /// ```
    pub fn from_json(json: &str) -> Result<Self, ContractError> {
        serde_json::from_str(json).map_err(|source| ContractError::Json {
            what: "valhil-logger's report",
            source,
        })
    }

    /// The report among the lines `valhil-logger --json` printed on stdout: the last line that
    /// is a JSON object (the others, `ready` and `flushed <n>`, are not JSON). `Ok(None)` when
    /// there is none (the logger died before its report).
    pub fn from_stdout_lines(
        lines: impl IntoIterator<Item = String>,
    ) -> Result<Option<Self>, ContractError> {
        lines
            .into_iter()
            .filter(|l| l.trim_start().starts_with('{'))
            .last()
            .map(|l| Self::from_json(&l))
            .transpose()
    }

    /// The share of its run the logger was busy (%), `None` when it ran no time at all.
    pub fn busy_pct(&self) -> Option<f64> {
        (self.elapsed_s > 0.0).then(|| 100.0 * self.busy_s / self.elapsed_s)
    }

    /// Whether everything the logger received reached the file.
    pub fn wrote_everything(&self) -> bool {
        self.unwritten == 0
    }

    /// One line for the console.
    pub fn render(&self) -> String {
        format!(
            "valhil-logger: {} samples in {:.1} s ({:.0} samples/s, busy {:.1} %: {:.0} samples per busy s), lost {} ({} not written{}) -> {}",
            self.samples,
            self.elapsed_s,
            if self.elapsed_s > 0.0 {
                self.samples as f64 / self.elapsed_s
            } else {
                0.0
            },
            if self.elapsed_s > 0.0 {
                100.0 * self.busy_s / self.elapsed_s
            } else {
                0.0
            },
            self.throughput_samples_per_busy_s,
            self.lost,
            self.unwritten,
            self.file_error
                .as_ref()
                .map(|e| format!(": {e}"))
                .unwrap_or_default(),
            if self.segments.len() > 1 {
                rerun_command(&self.segments)
                    .trim_start_matches("rerun ")
                    .to_string()
            } else {
                self.rrd.display().to_string()
            }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary() -> RunSummary {
        let mut loops = BTreeMap::new();
        loops.insert(
            "control".to_string(),
            LoopSummary {
                rate_hz: 499.5,
                misses: 3,
                jitter_p99_us: 41.25,
                ticks: 12_000,
                schedule: "triggered".into(),
                realtime: Some(RealtimeSummary {
                    policy: "SCHED_FIFO".into(),
                    priority: 80,
                    affinity: vec![1],
                    mlockall: true,
                }),
            },
        );
        loops.insert("plant".to_string(), LoopSummary::default());
        RunSummary {
            airframe: Airframe::Val,
            mass_kg: 3.37,
            payload_kg: 1.37,
            bus: "shm:t".into(),
            prefix: "run1".into(),
            duration_s: 62.5,
            reached_altitude: true,
            max_altitude_m: 2.01,
            final_altitude_m: 1.99,
            rms_xy_m: 0.031,
            max_xy_m: 0.12,
            max_alt_dev_m: 0.05,
            tracks: true,
            crashed: false,
            failsafes: 1,
            node_failures: 2,
            restarts: 2,
            node_stalls: 1,
            foreign_commands: 7,
            loops,
            can_bus_load_pct: 31.5,
            can_frames: 250_000,
            can_overruns: 0,
            candump: Some("/tmp/x.candump".into()),
            candump_lines: 250_000,
            candump_lost_lines: 0,
            lost_samples: 0,
            state_to_command_median_us: 180.0,
            state_to_command: LatencyFigures {
                median_us: 180.0,
                p99_us: 410.0,
                max_us: 900.0,
                samples: 60_000,
            },
            sensor_to_esc: LatencyFigures {
                median_us: 95.0,
                p99_us: 240.0,
                max_us: 1_300.0,
                samples: 12_000,
            },
            run_dir: "/tmp/run".into(),
            journals: Vec::new(),
            journal_figures: Vec::new(),
            rrd: Some("/tmp/x.rrd".into()),
            rrd_segments: vec!["/tmp/x.rrd".into()],
            rrd_status: Some(RrdStatus::Partial),
            logger_samples: Some(1_000_000),
            logger_lost_samples: Some(4),
            logger_unwritten_samples: Some(0),
            logger_throughput_samples_per_busy_s: Some(1.5e5),
            logger_busy_pct: Some(3.1),
            criteria: Criteria::default(),
            min_altitude_after_reach_m: Some(1.9),
            faults: vec![FaultRecord {
                fault: "esc_silent esc2".into(),
                node: "plant".into(),
                start_s: 12.0,
                end_s: Some(13.0),
            }],
            events: vec![EventRecord {
                t_s: 12.0,
                code: "fault_start".into(),
                level: "warn".into(),
                node: "plant".into(),
                text: "esc_silent esc2".into(),
            }],
            events_dropped: 0,
        }
    }

    #[test]
    fn faults_pair_starts_with_ends_by_text_and_node() {
        let ev = |t_s: f64, code: &str, node: &str, text: &str| EventRecord {
            t_s,
            code: code.into(),
            level: "warn".into(),
            node: node.into(),
            text: text.into(),
        };
        let events = [
            ev(1.0, "fault_start", "plant", "esc_silent esc2"),
            ev(1.5, "fault_start", "supervisor", "node_stall control"),
            ev(1.6, "fault_end", "supervisor", "node_stall control"),
            ev(2.0, "failsafe", "actuators", "failsafe (esc_lost): ..."),
            ev(3.0, "fault_end", "plant", "esc_silent esc2"),
            ev(4.0, "fault_start", "plant", "esc_silent esc2"),
        ];
        let f = faults_of(&events);
        assert_eq!(f.len(), 3);
        assert_eq!((f[0].start_s, f[0].end_s), (1.0, Some(3.0)));
        assert_eq!((f[1].node.as_str(), f[1].end_s), ("supervisor", Some(1.6)));
        assert_eq!(f[2].end_s, None);
        assert!(
            summary()
                .render()
                .contains("fault: esc_silent esc2 at 12.000 s to 13.000 s")
        );
    }

    fn report() -> LoggerReport {
        LoggerReport {
            rrd: "/tmp/x.rrd".into(),
            segments: vec!["/tmp/x.rrd".into()],
            samples: 10,
            lost: 1,
            unwritten: 0,
            file_error: None,
            streams: vec![StreamCount {
                stream: "state".into(),
                received: 10,
                lost: 1,
            }],
            elapsed_s: 2.0,
            busy_s: 0.5,
            throughput_samples_per_busy_s: 20.0,
        }
    }

    /// The rendered summary says which recording it is: partial, missing (no "view it"), or
    /// whole.
    #[test]
    fn the_rendered_summary_names_the_recording_and_its_status() {
        let mut s = summary();
        s.rrd = Some(PathBuf::from("/r/run.rrd"));
        s.rrd_segments = vec![PathBuf::from("/r/run.rrd")];
        s.rrd_status = Some(RrdStatus::Partial);
        let partial = s.render();
        assert!(
            partial.contains("recording (partial): /r/run.rrd"),
            "{partial}"
        );
        s.rrd_status = Some(RrdStatus::Missing);
        let missing = s.render();
        assert!(
            missing.contains("recording (missing: no file): /r/run.rrd"),
            "{missing}"
        );
        assert!(!missing.contains("view it"), "{missing}");
        s.rrd_status = Some(RrdStatus::Complete);
        let whole = s.render();
        assert!(whole.contains("recording: /r/run.rrd ("), "{whole}");
        assert!(whole.contains("view it with `rerun /r/run.rrd`"), "{whole}");
        s.rrd_segments = vec![
            PathBuf::from("/r/run.rrd"),
            PathBuf::from("/r/run.2.rrd"),
            PathBuf::from("/r/run.3.rrd"),
        ];
        let three = s.render();
        assert!(
            three.contains("recording: /r/run.rrd and 2 more segments ("),
            "{three}"
        );
        assert!(
            three.contains("view it with `rerun /r/run.rrd /r/run.2.rrd /r/run.3.rrd`"),
            "{three}"
        );
    }

    /// A summary serialised and read back is the same summary, and serialises to the same
    /// bytes again.
    #[test]
    fn a_summary_round_trips() {
        let s = summary();
        let json = serde_json::to_string_pretty(&s).unwrap();
        let back = RunSummary::from_json(&json).unwrap();
        assert_eq!(back, s);
        assert_eq!(serde_json::to_string_pretty(&back).unwrap(), json);
    }

    /// NaN (no tracking samples) goes out as `null`, as before, and comes back as NaN.
    #[test]
    fn nan_figures_round_trip_as_null() {
        let mut s = summary();
        s.rms_xy_m = f64::NAN;
        s.max_xy_m = f64::NAN;
        let json = serde_json::to_string(&s).unwrap();
        assert!(json.contains(r#""rms_xy_m":null"#), "{json}");
        let back = RunSummary::from_json(&json).unwrap();
        assert!(back.rms_xy_m.is_nan() && back.max_xy_m.is_nan());
        assert_eq!(back.max_alt_dev_m, s.max_alt_dev_m);
        assert_eq!(serde_json::to_string(&back).unwrap(), json);
    }

    /// The keys of the summary on the wire, in order: what `valhil run --json` printed before
    /// the summary became a shared type (scripts and the HIL tests read these names).
    #[test]
    fn the_summary_keeps_its_keys() {
        let v = serde_json::to_value(summary()).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        let mut want = vec![
            "airframe",
            "mass_kg",
            "payload_kg",
            "bus",
            "prefix",
            "duration_s",
            "reached_altitude",
            "max_altitude_m",
            "final_altitude_m",
            "rms_xy_m",
            "max_xy_m",
            "max_alt_dev_m",
            "tracks",
            "crashed",
            "failsafes",
            "node_failures",
            "restarts",
            "node_stalls",
            "foreign_commands",
            "loops",
            "can_bus_load_pct",
            "can_frames",
            "can_overruns",
            "candump",
            "candump_lines",
            "candump_lost_lines",
            "lost_samples",
            "state_to_command_median_us",
            "state_to_command",
            "sensor_to_esc",
            "run_dir",
            "journals",
            "journal_figures",
            "rrd",
            "rrd_segments",
            "rrd_status",
            "logger_samples",
            "logger_lost_samples",
            "logger_unwritten_samples",
            "logger_throughput_samples_per_busy_s",
            "logger_busy_pct",
            "criteria",
            "min_altitude_after_reach_m",
            "faults",
            "events",
            "events_dropped",
        ];
        let mut got = keys.clone();
        got.sort_unstable();
        want.sort_unstable();
        assert_eq!(got, want);
        let lp = &v["loops"]["control"];
        let mut lk: Vec<&str> = lp.as_object().unwrap().keys().map(String::as_str).collect();
        lk.sort_unstable();
        assert_eq!(
            lk,
            [
                "jitter_p99_us",
                "misses",
                "rate_hz",
                "realtime",
                "schedule",
                "ticks"
            ]
        );
        assert_eq!(v["rrd_status"], "partial");
        assert_eq!(v["airframe"], "val");
    }

    /// The logger's report round-trips, and its keys are the ones the logger always wrote.
    #[test]
    fn a_logger_report_round_trips() {
        let r = report();
        let json = serde_json::to_string(&r).unwrap();
        assert_eq!(
            json,
            r#"{"rrd":"/tmp/x.rrd","segments":["/tmp/x.rrd"],"samples":10,"lost":1,"unwritten":0,"file_error":null,"streams":[{"stream":"state","received":10,"lost":1}],"elapsed_s":2.0,"busy_s":0.5,"throughput_samples_per_busy_s":20.0}"#
        );
        assert_eq!(LoggerReport::from_json(&json).unwrap(), r);
        assert_eq!(r.busy_pct(), Some(25.0));
    }

    /// A key the supervisor does not know (a newer logger's figure) is ignored: the counts
    /// it does know are not lost over it.
    #[test]
    fn an_unknown_key_in_the_logger_report_is_tolerated() {
        let mut v = serde_json::to_value(report()).unwrap();
        v["a_newer_figure"] = serde_json::json!(42);
        let r = LoggerReport::from_json(&v.to_string()).unwrap();
        assert_eq!(r, report());
    }

    /// A key the report must have, missing, is an error that names the key and the document.
    #[test]
    fn a_missing_key_in_the_logger_report_is_named() {
        for key in ["samples", "lost", "unwritten", "streams", "busy_s"] {
            let mut v = serde_json::to_value(report()).unwrap();
            v.as_object_mut().unwrap().remove(key);
            let e = LoggerReport::from_json(&v.to_string()).unwrap_err();
            let msg = e.to_string();
            assert!(msg.contains(&format!("missing field `{key}`")), "{msg}");
            assert!(msg.starts_with("valhil-logger's report"), "{msg}");
        }
        // `file_error` is optional: absent is no error.
        let mut v = serde_json::to_value(report()).unwrap();
        v.as_object_mut().unwrap().remove("file_error");
        assert_eq!(LoggerReport::from_json(&v.to_string()).unwrap(), report());
    }

    /// A value of the wrong type is an error naming the type expected.
    #[test]
    fn a_mistyped_value_in_the_logger_report_is_an_error() {
        let mut v = serde_json::to_value(report()).unwrap();
        v["samples"] = serde_json::json!("many");
        let e = LoggerReport::from_json(&v.to_string()).unwrap_err();
        assert!(e.to_string().contains("expected u64"), "{e}");
    }

    /// Among the logger's stdout lines, the report is the JSON line; `ready` and progress
    /// lines are skipped; no JSON line is no report; a broken one is an error.
    #[test]
    fn the_report_is_found_among_the_logger_lines() {
        let json = serde_json::to_string(&report()).unwrap();
        let lines = ["ready".to_string(), "flushed 10".into(), json];
        assert_eq!(
            LoggerReport::from_stdout_lines(lines).unwrap(),
            Some(report())
        );
        assert_eq!(
            LoggerReport::from_stdout_lines(["ready".to_string()]).unwrap(),
            None
        );
        let e = LoggerReport::from_stdout_lines(["ready".to_string(), r#"{"rrd":"x""#.into()])
            .unwrap_err();
        assert!(e.to_string().starts_with("valhil-logger's report"), "{e}");
    }

    /// A summary without a key it must have is refused, naming the key.
    #[test]
    fn a_missing_key_in_the_summary_is_named() {
        let mut v = serde_json::to_value(summary()).unwrap();
        v.as_object_mut().unwrap().remove("duration_s");
        let e = RunSummary::from_json(&v.to_string()).unwrap_err();
        assert!(e.to_string().contains("missing field `duration_s`"), "{e}");
    }

    /// The tally tracks only over the path and the hold, keeps the highest failsafe count,
    /// takes the median latency and judges by the criteria it is given.
    #[test]
    fn the_flight_tally_fills_the_summary() {
        let mut t = FlightTally::new(2.0);
        let mut sp = SetpointSample {
            position_m: [0.0, 0.0, 2.0],
            phase: SetpointSample::phase_code(Phase::TakeOff),
            ..SetpointSample::default()
        };
        t.setpoint(&sp);
        // Off by 5 m during the take-off: not tracked.
        t.truth(&PlantTruth {
            position_m: [5.0, 0.0, 1.0],
            ..PlantTruth::default()
        });
        sp.phase = SetpointSample::phase_code(Phase::Path);
        sp.reached_altitude = 1;
        t.setpoint(&sp);
        t.truth(&PlantTruth {
            position_m: [0.03, 0.04, 2.1],
            ..PlantTruth::default()
        });
        for (ts, state) in [(1_000, 800), (2_000, 1_500), (3_000, 0), (4_000, 3_900)] {
            t.command(&ActuatorCommand {
                timestamp_ns: ts,
                state_timestamp_ns: state,
                ..ActuatorCommand::default()
            });
        }
        for n in [1, 3, 2] {
            t.feedback(&ActuatorFeedback {
                failsafe_count: n,
                ..ActuatorFeedback::default()
            });
        }
        assert!(!t.mission_done());
        sp.phase = SetpointSample::phase_code(Phase::Done);
        t.setpoint(&sp);
        assert!(t.mission_done());

        let mut s = summary();
        t.fill(&mut s, &Criteria::default());
        assert!(s.reached_altitude);
        assert!((s.rms_xy_m - 0.05).abs() < 1e-9, "{}", s.rms_xy_m);
        assert!((s.max_alt_dev_m - 0.1).abs() < 1e-9, "{}", s.max_alt_dev_m);
        assert_eq!(s.max_altitude_m, 2.1);
        assert_eq!(s.final_altitude_m, 2.1);
        assert_eq!(s.failsafes, 3);
        // Latencies 100, 200 and 500 ns (the command without a state stamp is skipped).
        assert_eq!(s.state_to_command_median_us, 0.2);
        assert!(s.tracks, "5 cm RMS is within the default 0.5 m");
        let strict = Criteria {
            max_rms_xy_m: 0.01,
            ..Criteria::default()
        };
        t.fill(&mut s, &strict);
        assert!(!s.tracks);
        assert_eq!(s.criteria, strict);
    }
}
