//! The closed-loop re-fly of a journaled run (`valhil replay RUN_DIR --closed-loop`): the four
//! nodes rebuilt from their journals (the config changed by `--set`), composed in one thread
//! and stepped on the recorded ticks, each fed by the others as re-flown, not by the
//! recording. A changed gain then acts on the vehicle, and the vehicle's answer acts on the
//! sensors, the controller and the actuators: what the open-loop replay
//! ([`super::replay`]) cannot show.
//!
//! What is kept from the recording, so that the re-fly sees the same timing:
//!
//! - **the ticks**: each node ticks on its recorded [`Tick`](crate::rtloop::Tick)s (index,
//!   wake and deadline times), in the order of their wake times, a tick running after every
//!   tick it was given something by;
//! - **the sample ages**: a node's tick gets the re-flown version of the stream sample it got
//!   when recorded (what the producer published in the tick that published it: the newest
//!   command, the state of that age), with the recorded sequence and stamp;
//! - **the frame ages**: a node's tick gets, in the recorded order and with the recorded
//!   receive stamps, the re-flown versions of the frames it received; each received frame is
//!   traced back to the tick and place of its sender that sent it (by its identifier and
//!   bytes, in each sender's order), so a frame dropped on the wire stays dropped, and a frame
//!   no node's tick sent (a corrupted one, a babbling node's, one sent as a node started) is
//!   given as recorded, as are the frames the plant's two participants pass each other within
//!   one tick (neither acts on the other's);
//! - **the rest of the world**: the operator's commands, the live faults and parameter changes
//!   as recorded; the seed and the `[[faults]]` schedule from the journaled config;
//! - **the Tic line's timing**: the actuators' Tic thread is not a node and has no journal of
//!   its own, but the plant's journal holds every byte its boards read, tick by tick. The
//!   re-flown boards read those very bytes at those very ticks, with each "set target
//!   position" carrying the re-flown target instead: the target of the actuators' tick whose
//!   recorded target the recorded command carried (the latest such tick before the plant
//!   read it). What the boards answered reaches the actuators as recorded (the arm lengths
//!   and states they report, which the control law does not use).
//!
//! So a re-fly without a change reproduces the recorded run bit for bit: every output of
//! every node, the truth included (a test checks it; the tolerance is zero, and any
//! difference is an error). With a change, the Tic commands go out when the recorded ones
//! did: a target that changes where the recorded one did not waits for the next recorded
//! command to that board (the thread resends every 200 ms at least).
//!
//! A node whose producer, re-flown, published nothing where the recording had a sample gets
//! none, and a frame its sender did not send again is not received: both are counted.
//!
//! Runs with a restarted node (more than one incarnation), runs on hardware (no plant
//! journal, or Tic ports that are not the emulated boards) and journals of different runs
//! cannot be re-flown: an error says which.
//!
//! Written by hand: no crate composes valhil's own nodes; the composition follows the
//! in-process lockstep of `runtime/core/tests/lockstep.rs`.

use std::cell::RefCell;
use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::rc::Rc;
use std::time::Duration;

use anyhow::{Context, Result};
use valhil_drivers::can::{CanFrame, TimestampedFrame};
use valhil_drivers::emulated::tic::TicBus;
use valhil_drivers::tic::decoder::{DecodeEvent, Decoder};
use valhil_drivers::tic::driver::TicDriverConfig;
use valhil_drivers::tic::protocol::{Command, Protocol};
use valhil_plant::params::Airframe;

use super::codec::Fields;
use super::replay::{ReplayBus, ReplayIo, ReplayOptions, config_with, journal_files, open_checked};
use super::{
    ActuatorsJournal, ActuatorsRecord, DeviceTape, Journal, JournalHeader, PlantJournal,
    SensorsJournal,
};
use crate::config::TicConfig;
use crate::ipc::samples::{ActuatorFeedback, EventCode, EventLevel, PlantTruth, Sample};
use crate::nodes::actuators::tic::{TicLink, TicSnapshot};
use crate::nodes::actuators::{ActuatorsDevices, ActuatorsInput, ActuatorsNode};
use crate::nodes::control::{ControlIdentity, ControlInput, ControlNode, ControlOutput};
use crate::nodes::plant::{ArmBoards, PlantDevices, PlantNode, board_arm_m, set_board_fault};
use crate::nodes::sensors::SensorsNode;
use crate::nodes::{Node, NodeName};
use crate::supervision::CommandGuard;
use crate::supervisor::{FlightFigures, FlightTally};

/// How many frames of one identifier a received frame may be behind its sender's next one
/// (frames lost on the wire in between) and still be traced back.
const TRACE_WINDOW: usize = 256;

// The nodes, in data-path order.
const PLANT: usize = 0;
const SENSORS: usize = 1;
const CONTROL: usize = 2;
const ACTUATORS: usize = 3;
const NODE_NAMES: [NodeName; 4] = [
    NodeName::Plant,
    NodeName::Sensors,
    NodeName::Control,
    NodeName::Actuators,
];

// The bus participants: the plant's two, the sensors', the actuators'.
const PART_ESC: usize = 0;
const PART_SENSOR: usize = 1;
const PART_SENSORS: usize = 2;
const PART_ACTUATORS: usize = 3;
const PART_NODE: [usize; 4] = [PLANT, PLANT, SENSORS, ACTUATORS];

/// Where a received frame came from.
#[derive(Debug, Clone, Copy)]
enum Source {
    /// Sent by participant `part` in its node's record `record`, the `ordinal`th frame of its
    /// identifier in that record.
    Sent {
        part: usize,
        record: usize,
        ordinal: usize,
    },
    /// Sent by no node's tick (injected or corrupted on the wire, or sent as a node
    /// started): given as recorded.
    Wire,
}

/// A frame a participant received in a recorded tick, and where it came from.
#[derive(Debug, Clone, Copy)]
struct Delivery {
    recorded: TimestampedFrame,
    source: Source,
}

/// The deliveries of one participant, per record: the frames before the tick (a triggered
/// loop's wait), then those in the tick.
type Deliveries = Vec<(Vec<Delivery>, Vec<Delivery>)>;

/// One frame some participant sent.
#[derive(Debug, Clone, Copy)]
struct Sent {
    part: usize,
    record: usize,
    ordinal: usize,
    frame: CanFrame,
}

/// Traces every frame received back to its sender ([module docs](self)).
struct Tracer {
    by_id: HashMap<u32, Vec<Sent>>,
    cursor: [HashMap<u32, usize>; 4],
}

impl Tracer {
    /// `sent[part]`: each record's wake time and frames sent, for each participant.
    fn new(sent: [Vec<(u64, &[CanFrame])>; 4]) -> Self {
        let mut all: Vec<(u64, Sent)> = Vec::new();
        for (part, records) in sent.iter().enumerate() {
            for (record, (wake_ns, frames)) in records.iter().enumerate() {
                let mut ordinals: HashMap<u32, usize> = HashMap::new();
                for frame in frames.iter() {
                    let o = ordinals.entry(frame.id()).or_default();
                    all.push((
                        *wake_ns,
                        Sent {
                            part,
                            record,
                            ordinal: *o,
                            frame: *frame,
                        },
                    ));
                    *o += 1;
                }
            }
        }
        // In time order; a stable sort keeps each sender's own order.
        all.sort_by_key(|(t, _)| *t);
        let mut by_id: HashMap<u32, Vec<Sent>> = HashMap::new();
        for (_, s) in all {
            by_id.entry(s.frame.id()).or_default().push(s);
        }
        Self {
            by_id,
            cursor: Default::default(),
        }
    }

    /// Where `f`, received by participant `me`, came from.
    fn trace(&mut self, me: usize, f: &TimestampedFrame) -> Source {
        let id = f.frame.id();
        let Some(list) = self.by_id.get(&id) else {
            return Source::Wire;
        };
        let cursor = self.cursor[me].entry(id).or_default();
        let mut seen = 0;
        for (i, s) in list.iter().enumerate().skip(*cursor) {
            if s.part == me {
                continue;
            }
            if s.frame == f.frame {
                *cursor = i + 1;
                return Source::Sent {
                    part: s.part,
                    record: s.record,
                    ordinal: s.ordinal,
                };
            }
            seen += 1;
            if seen >= TRACE_WINDOW {
                break;
            }
        }
        Source::Wire
    }

    fn tape(&mut self, me: usize, t: &DeviceTape) -> (Vec<Delivery>, Vec<Delivery>) {
        let mut one = |v: &[TimestampedFrame]| {
            v.iter()
                .map(|f| Delivery {
                    recorded: *f,
                    source: self.trace(me, f),
                })
                .collect::<Vec<_>>()
        };
        let wait = one(&t.wait_rx);
        (wait, one(&t.rx))
    }
}

/// A "set target position" on the Tic line, in the bytes a plant tick read.
#[derive(Debug, Clone, Copy)]
struct TargetCommand {
    /// Where its bytes start in the tick's bytes.
    start: usize,
    /// The board it addressed.
    device: u8,
    /// The arm that board moves.
    arm: usize,
    /// The actuators' record whose recorded target it carried; `None`: none found, the
    /// command is read as recorded.
    record: Option<usize>,
}

/// Finds the "set target position" commands in the bytes each plant tick read, and the
/// actuators' record each one's target came from.
fn trace_targets(j: &RunJournals, configs: &[TicDriverConfig]) -> Vec<Vec<TargetCommand>> {
    let act = &j.actuators.records;
    let mut decoder = Decoder::new(None);
    let mut out = Vec::with_capacity(j.plant.records.len());
    for rec in &j.plant.records {
        let mut found = Vec::new();
        for (i, b) in rec.serial.rx.iter().enumerate() {
            decoder.feed(&[*b], |e| {
                if let DecodeEvent::Frame(f) = e
                    && let (Command::SetTargetPosition(steps), Protocol::Pololu(device)) =
                        (f.command, f.address)
                    && let Ok(bytes) = f.command.to_bytes(f.address)
                    && let Some(start) = (i + 1).checked_sub(bytes.len())
                    && rec.serial.rx[start..=i] == bytes[..]
                    && let Some(arm) = configs.iter().position(|c| c.device_number == Some(device))
                {
                    // The newest actuators tick before this plant tick that set this target.
                    let before = act.partition_point(|a| a.tick.wake_ns < rec.tick.wake_ns);
                    let record = (0..before).rev().take(TRACE_WINDOW).find(|&m| {
                        act[m]
                            .tape
                            .tic_targets_m
                            .is_some_and(|t| target_steps(&configs[arm], t[arm]) == Some(steps))
                    });
                    found.push(TargetCommand {
                        start,
                        device,
                        arm,
                        record,
                    });
                }
            });
        }
        out.push(found);
    }
    out
}

/// The position (microsteps) the Tic driver commands for `arm_m`, or `None` where it
/// refuses the length (as `TicDriver::steps_from_arm_m`).
fn target_steps(c: &TicDriverConfig, arm_m: f64) -> Option<i32> {
    (arm_m.is_finite() && arm_m >= c.arm_min_m && arm_m <= c.arm_max_m)
        .then(|| (f64::from(c.zero_offset_steps) + arm_m * c.steps_per_m).round() as i32)
}

/// The plant's emulated Tic boards in the re-fly: served, each tick, the bytes of the
/// recorded tick (with the re-flown targets written in).
struct PlantBoards {
    bus: TicBus,
    tic: TicConfig,
    rx: Rc<RefCell<Vec<u8>>>,
}

impl ArmBoards for PlantBoards {
    fn serve(&mut self, since_start_ns: u64) -> Result<()> {
        self.bus.advance_to_ns(since_start_ns);
        let rx = std::mem::take(&mut *self.rx.borrow_mut());
        if !rx.is_empty() {
            let _answers = self.bus.receive(&rx);
        }
        Ok(())
    }

    fn arm_m(&self, i: usize) -> Option<f64> {
        board_arm_m(&self.bus, &self.tic, i)
    }

    fn set_fault(
        &mut self,
        i: usize,
        fault: Option<valhil_drivers::emulated::tic::TicFault>,
    ) -> Result<()> {
        set_board_fault(&mut self.bus, &self.tic, i, fault)
    }
}

/// The actuators' Tic link in the re-fly: the recorded snapshot of the tick, with the targets
/// the re-flown node set last.
#[derive(Default)]
struct TicIo {
    recorded: TicSnapshot,
    last_targets_m: Option<[f64; 4]>,
    set_m: Option<[f64; 4]>,
}

struct ActuatorsTics(Rc<RefCell<TicIo>>);

impl TicLink for ActuatorsTics {
    fn snapshot(&self) -> TicSnapshot {
        let io = self.0.borrow();
        let mut s = io.recorded;
        if let Some(t) = io.last_targets_m {
            s.targets_m = t;
        }
        s
    }

    fn set_targets_m(&mut self, targets_m: [f64; 4]) {
        let mut io = self.0.borrow_mut();
        io.set_m = Some(targets_m);
        io.last_targets_m = Some(targets_m);
    }
}

/// How one node's re-flown outputs compare with its recorded ones.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeComparison {
    /// The node.
    pub node: NodeName,
    /// Its journal.
    pub path: PathBuf,
    /// Ticks re-flown.
    pub ticks: u64,
    /// Ticks whose outputs are the recorded ones, to the bit.
    pub identical: u64,
    /// The first record whose outputs differ, and its time after the run's first tick (s).
    pub first_difference: Option<(u64, f64)>,
    /// Its first differing output, with the recorded and the re-flown value.
    pub first_field: Option<String>,
}

/// How the re-flown truth compares with the recorded one.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TruthComparison {
    /// The largest distance between the two positions (m), and when (s after the first tick).
    pub max_position_m: f64,
    /// When the largest distance was (s after the run's first tick).
    pub max_position_at_s: f64,
    /// The largest difference of an attitude angle (rad).
    pub max_attitude_rad: f64,
    /// The distance at the last tick (m).
    pub final_position_m: f64,
}

/// What the re-flown nodes were given.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct InputCounts {
    /// Stream samples taken from the re-flown producers.
    pub samples: u64,
    /// Stream samples the recording had and the re-flown producer did not publish (none given).
    pub samples_missing: u64,
    /// Frames taken from the re-flown senders.
    pub frames: u64,
    /// Frames no node's tick sent (injected or corrupted on the wire, or sent by a node
    /// outside its ticks, as it started), given as recorded.
    pub frames_from_wire: u64,
    /// Frames one of the plant's participants received from the other in the same tick,
    /// given as recorded (the re-flown frame is not sent yet when the tick starts). They do
    /// not act: the emulated sensors answer only service requests, which the emulated ESCs
    /// never send, and the emulated ESCs act only on ESC commands, which the sensors never
    /// send.
    pub frames_own: u64,
    /// Frames the recording had and the re-flown sender did not send (none given).
    pub frames_missing: u64,
    /// "Set target position" commands the plant's boards read with the re-flown target.
    pub tic_targets: u64,
    /// Such commands read as recorded: no actuators tick with that target was found, or
    /// the re-flown target is one the driver refuses.
    pub tic_targets_as_recorded: u64,
}

/// What a closed-loop re-fly found.
#[derive(Debug, Clone, PartialEq)]
pub struct ClosedLoopReport {
    /// The `--set` changes.
    pub changes: Vec<String>,
    /// The airframe flown.
    pub airframe: Airframe,
    /// Each node's outputs, in data-path order.
    pub nodes: Vec<NodeComparison>,
    /// The truth.
    pub truth: TruthComparison,
    /// What the nodes were given.
    pub inputs: InputCounts,
    /// The recorded flight.
    pub recorded: FlightFigures,
    /// The re-flown flight.
    pub reflown: FlightFigures,
}

impl ClosedLoopReport {
    /// Every node's outputs are the recorded ones, to the bit.
    pub fn is_identical(&self) -> bool {
        self.nodes.iter().all(|n| n.first_difference.is_none())
    }
}

/// The four journals of one run.
struct RunJournals {
    plant: PlantJournal,
    sensors: SensorsJournal,
    control: Journal,
    actuators: ActuatorsJournal,
}

impl RunJournals {
    /// The journals among `paths` (run folders or journal files): one per node, each the
    /// node's only incarnation.
    fn open(paths: &[PathBuf], o: &ReplayOptions) -> Result<Self> {
        let files = journal_files(paths)?;
        let mut by_node: [Vec<PathBuf>; 4] = Default::default();
        for f in files {
            let h = JournalHeader::read(&f)?;
            let Some(i) = NODE_NAMES
                .iter()
                .position(|n| Some(*n) == NodeName::from_key(&h.node))
            else {
                anyhow::bail!(
                    "{}: a journal of the unknown node `{}`",
                    f.display(),
                    h.node
                );
            };
            by_node[i].push(f);
        }
        for (i, v) in by_node.iter().enumerate() {
            let node = NODE_NAMES[i].name();
            anyhow::ensure!(
                !v.is_empty(),
                "--closed-loop re-flies a whole run: no journal of the {node} node among {}{}",
                paths
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", "),
                if i == PLANT {
                    " (a run on hardware has no plant to re-fly)"
                } else {
                    ""
                }
            );
            anyhow::ensure!(
                v.len() == 1,
                "--closed-loop re-flies a run whose every node ran once: the {node} node has {} journals ({}); replay them open loop",
                v.len(),
                v.iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        let j = Self {
            plant: open_checked(&by_node[PLANT][0], o)?,
            sensors: open_checked(&by_node[SENSORS][0], o)?,
            control: open_checked(&by_node[CONTROL][0], o)?,
            actuators: open_checked(&by_node[ACTUATORS][0], o)?,
        };
        // One run: every node ticked while the plant did.
        let span = |first: Option<u64>, last: Option<u64>| first.zip(last);
        let plant = span(
            j.plant.records.first().map(|r| r.tick.wake_ns),
            j.plant.records.last().map(|r| r.tick.wake_ns),
        );
        for (path, s) in [
            (
                &j.sensors.path,
                span(
                    j.sensors.records.first().map(|r| r.tick.wake_ns),
                    j.sensors.records.last().map(|r| r.tick.wake_ns),
                ),
            ),
            (
                &j.control.path,
                span(
                    j.control.records.first().map(|r| r.tick.wake_ns),
                    j.control.records.last().map(|r| r.tick.wake_ns),
                ),
            ),
            (
                &j.actuators.path,
                span(
                    j.actuators.records.first().map(|r| r.tick.wake_ns),
                    j.actuators.records.last().map(|r| r.tick.wake_ns),
                ),
            ),
        ] {
            if let (Some((a, b)), Some((pa, pb))) = (s, plant) {
                anyhow::ensure!(
                    a <= pb && pa <= b,
                    "{} is not of the run of {}: its ticks span {a} to {b} ns, the plant's {pa} to {pb} ns",
                    path.display(),
                    j.plant.path.display()
                );
            }
        }
        Ok(j)
    }
}

/// The re-fly in progress.
struct Refly<'a> {
    j: &'a RunJournals,
    t0: u64,
    plant: PlantNode<ReplayBus, PlantBoards>,
    sensors: SensorsNode<ReplayBus>,
    control: ControlNode,
    actuators: ActuatorsNode<ReplayBus, ActuatorsTics>,
    io: [Rc<RefCell<ReplayIo>>; 4],
    tic_io: Rc<RefCell<TicIo>>,
    serial_rx: Rc<RefCell<Vec<u8>>>,
    /// Per plant record, the Tic target commands in its bytes.
    targets: Vec<Vec<TargetCommand>>,
    tic_configs: Vec<TicDriverConfig>,
    /// Per actuators record run, the targets it set (re-flown).
    set_targets: Vec<Option<[f64; 4]>>,
    /// Per participant, per record: the frames it received and where they came from.
    deliveries: [Deliveries; 4],
    /// Per participant, per record run: the frames it sent, re-flown.
    sent: [Vec<Vec<CanFrame>>; 4],
    /// The wake time and record of each tick that published, per producer: the sensors'
    /// states, control's commands, the actuators' feedback.
    state_records: Vec<(u64, usize)>,
    command_records: Vec<(u64, usize)>,
    feedback_records: Vec<(u64, usize)>,
    /// The re-flown outputs so far.
    states: Vec<Option<crate::ipc::samples::StateEstimate>>,
    commands: Vec<Option<ControlOutput>>,
    feedback: Vec<ActuatorFeedback>,
    /// Records run per node, and the nodes running now (a dependency on one of them is a
    /// cycle, given as recorded).
    done: [usize; 4],
    busy: [bool; 4],
    events: Vec<(EventLevel, EventCode, String)>,
    inputs: InputCounts,
    identical: [u64; 4],
    first_difference: [Option<(u64, f64)>; 4],
    first_field: [Option<String>; 4],
    truth: TruthComparison,
    tally_recorded: FlightTally,
    tally_reflown: FlightTally,
}

/// `v`'s journal encoding: equal encodings, equal values to the bit.
fn encoded<T: Fields>(v: &T) -> Vec<u8> {
    let mut out = Vec::with_capacity(T::SIZE);
    v.put(&mut out);
    out
}

/// The first scalar of `name` that differs between `a` and `b`, with both values.
fn first_field<T: Fields>(name: &str, a: &T, b: &T) -> Option<String> {
    let scalars = |v: &T| {
        let mut out = Vec::new();
        v.visit(name, &mut |n, s| out.push((n.to_string(), s)));
        out
    };
    let (va, vb) = (scalars(a), scalars(b));
    va.iter()
        .zip(&vb)
        .find(|(x, y)| x.1.bits() != y.1.bits())
        .map(|(x, y)| {
            format!(
                "{}: recorded {}, re-flown {}",
                x.0,
                x.1.value(),
                y.1.value()
            )
        })
}

/// What differs between two lists of frames sent.
fn frames_field(name: &str, a: &[CanFrame], b: &[CanFrame]) -> Option<String> {
    if a.len() != b.len() {
        return Some(format!(
            "{name}: recorded {} frames, re-flown {}",
            a.len(),
            b.len()
        ));
    }
    a.iter()
        .zip(b)
        .position(|(x, y)| x != y)
        .map(|i| format!("{name}[{i}]: recorded {:?}, re-flown {:?}", a[i], b[i]))
}

impl Refly<'_> {
    fn t_s(&self, wake_ns: u64) -> f64 {
        wake_ns.saturating_sub(self.t0) as f64 * 1e-9
    }

    fn compare(
        &mut self,
        node: usize,
        record: usize,
        wake_ns: u64,
        same: bool,
        field: impl FnOnce() -> Option<String>,
    ) {
        if same {
            self.identical[node] += 1;
        } else if self.first_difference[node].is_none() {
            self.first_difference[node] = Some((record as u64, self.t_s(wake_ns)));
            self.first_field[node] = field();
        }
    }

    /// Runs `node` up to and including its record `record`; false when that needs the node
    /// while it is running (a cycle).
    fn ensure(&mut self, node: usize, record: usize) -> Result<bool> {
        if self.done[node] > record {
            return Ok(true);
        }
        if self.busy[node] {
            return Ok(false);
        }
        self.busy[node] = true;
        let mut r = Ok(());
        while self.done[node] <= record && r.is_ok() {
            r = self.run_one(node);
        }
        self.busy[node] = false;
        r.map(|()| true)
    }

    /// The frames participant `part` receives for one recorded list, re-flown.
    fn frames(&mut self, list: &[Delivery]) -> Result<VecDeque<TimestampedFrame>> {
        let mut out = VecDeque::with_capacity(list.len());
        for d in list {
            match d.source {
                Source::Wire => {
                    self.inputs.frames_from_wire += 1;
                    out.push_back(d.recorded);
                }
                Source::Sent {
                    part,
                    record,
                    ordinal,
                } => {
                    if !self.ensure(PART_NODE[part], record)? {
                        self.inputs.frames_own += 1;
                        out.push_back(d.recorded);
                        continue;
                    }
                    let id = d.recorded.frame.id();
                    match self.sent[part]
                        .get(record)
                        .and_then(|v| v.iter().filter(|f| f.id() == id).nth(ordinal))
                    {
                        Some(f) => {
                            self.inputs.frames += 1;
                            out.push_back(TimestampedFrame {
                                frame: *f,
                                timestamp_ns: d.recorded.timestamp_ns,
                            });
                        }
                        None => self.inputs.frames_missing += 1,
                    }
                }
            }
        }
        Ok(out)
    }

    /// The re-flown version of the sample `recorded`, with its sequence and stamp: what the
    /// producer published in the tick that published `recorded` (the last of its ticks that
    /// woke before the sample's stamp; publishing is the tick's last act, so this holds even
    /// where a publish failed and the sequence numbers skip a tick).
    fn sample<T: Sample>(
        &mut self,
        recorded: Option<T>,
        producer: usize,
        records: impl Fn(&Self) -> &[(u64, usize)],
        value: impl Fn(&Self, usize) -> Option<T>,
    ) -> Result<Option<T>> {
        let Some(rec) = recorded else {
            return Ok(None);
        };
        let list = records(self);
        let published = list
            .partition_point(|(wake_ns, _)| *wake_ns <= rec.timestamp_ns())
            .checked_sub(1)
            .map(|i| list[i].1);
        let Some(record) = published else {
            self.inputs.samples_missing += 1;
            return Ok(None);
        };
        if !self.ensure(producer, record)? {
            return Ok(Some(rec));
        }
        match value(self, record) {
            Some(mut v) => {
                v.stamp(rec.sequence(), rec.timestamp_ns());
                self.inputs.samples += 1;
                Ok(Some(v))
            }
            None => {
                self.inputs.samples_missing += 1;
                Ok(None)
            }
        }
    }

    fn load(&self, part: usize, rx: VecDeque<TimestampedFrame>, tape: &DeviceTape) {
        let mut io = self.io[part].borrow_mut();
        io.rx = rx;
        io.last_send_ns = tape.last_send_ns;
        io.tx.clear();
        io.tic_targets_m = None;
    }

    /// The bytes plant record `k`'s boards read, with the re-flown targets written in.
    fn serial_bytes(&mut self, k: usize) -> Result<Vec<u8>> {
        let j = self.j;
        let mut bytes = j.plant.records[k].serial.rx.clone();
        for c in std::mem::take(&mut self.targets[k]) {
            let Some(m) = c.record else {
                self.inputs.tic_targets_as_recorded += 1;
                continue;
            };
            if !self.ensure(ACTUATORS, m)? {
                self.inputs.tic_targets_as_recorded += 1;
                continue;
            }
            let target = self.set_targets[..=m]
                .iter()
                .rev()
                .find_map(|t| *t)
                .and_then(|t| target_steps(&self.tic_configs[c.arm], t[c.arm]));
            match target
                .map(|steps| Command::SetTargetPosition(steps).to_bytes(Protocol::Pololu(c.device)))
            {
                Some(Ok(new)) if bytes.get(c.start..c.start + new.len()).is_some() => {
                    bytes[c.start..c.start + new.len()].copy_from_slice(&new);
                    self.inputs.tic_targets += 1;
                }
                _ => self.inputs.tic_targets_as_recorded += 1,
            }
        }
        Ok(bytes)
    }

    /// Runs `node`'s next record.
    fn run_one(&mut self, node: usize) -> Result<()> {
        let k = self.done[node];
        let j = self.j;
        match node {
            PLANT => {
                let rec = &j.plant.records[k];
                let (we, te) = std::mem::take(&mut self.deliveries[PART_ESC][k]);
                let (ws, ts) = std::mem::take(&mut self.deliveries[PART_SENSOR][k]);
                let mut esc = self.frames(&we)?;
                esc.extend(self.frames(&te)?);
                let mut sensor = self.frames(&ws)?;
                sensor.extend(self.frames(&ts)?);
                let serial = self.serial_bytes(k)?;
                *self.serial_rx.borrow_mut() = serial;
                self.load(PART_ESC, esc, &rec.esc);
                self.load(PART_SENSOR, sensor, &rec.sensor);
                let out = self
                    .plant
                    .tick(&rec.tick, rec.input.clone(), &mut self.events)
                    .with_context(|| format!("re-flying plant record {k}"))?;
                for part in [PART_ESC, PART_SENSOR] {
                    let tx = std::mem::take(&mut self.io[part].borrow_mut().tx);
                    self.sent[part].push(tx);
                }
                let same = encoded(&rec.output) == encoded(&out)
                    && self.sent[PART_ESC][k] == rec.esc.tx
                    && self.sent[PART_SENSOR][k] == rec.sensor.tx;
                let field = || {
                    first_field("truth", &rec.output, &out)
                        .or_else(|| frames_field("esc.tx", &rec.esc.tx, &self.sent[PART_ESC][k]))
                        .or_else(|| {
                            frames_field("sensor.tx", &rec.sensor.tx, &self.sent[PART_SENSOR][k])
                        })
                };
                let field = if same { None } else { field() };
                self.compare(PLANT, k, rec.tick.wake_ns, same, || field);
                self.see_truth(&rec.output, &out, rec.tick.wake_ns);
            }
            SENSORS => {
                let rec = &j.sensors.records[k];
                let (w, t) = std::mem::take(&mut self.deliveries[PART_SENSORS][k]);
                let wait = self.frames(&w)?;
                let tick_rx = self.frames(&t)?;
                self.load(PART_SENSORS, wait, &rec.tape);
                while !self.io[PART_SENSORS].borrow().rx.is_empty() {
                    self.sensors.wait_for_ahrs(Duration::ZERO)?;
                }
                let waited = std::mem::take(&mut self.io[PART_SENSORS].borrow_mut().tx);
                self.load(PART_SENSORS, tick_rx, &rec.tape);
                self.io[PART_SENSORS].borrow_mut().tx = waited;
                let out = self
                    .sensors
                    .tick(&rec.tick, (), &mut self.events)
                    .with_context(|| format!("re-flying sensors record {k}"))?;
                let tx = std::mem::take(&mut self.io[PART_SENSORS].borrow_mut().tx);
                let same = out.as_ref().map(encoded) == rec.output.as_ref().map(encoded)
                    && tx == rec.tape.tx;
                let field = match (&rec.output, &out) {
                    (Some(a), Some(b)) => first_field("state", a, b),
                    (a, b) if a.is_some() != b.is_some() => Some(format!(
                        "state: recorded {}, re-flown {}",
                        if a.is_some() { "published" } else { "none" },
                        if b.is_some() { "published" } else { "none" }
                    )),
                    _ => None,
                }
                .or_else(|| frames_field("tx", &rec.tape.tx, &tx))
                .filter(|_| !same);
                self.sent[PART_SENSORS].push(tx);
                self.states.push(out);
                self.compare(SENSORS, k, rec.tick.wake_ns, same, || field);
            }
            CONTROL => {
                let rec = &j.control.records[k];
                let state = self.sample(
                    rec.input.state,
                    SENSORS,
                    |s| &s.state_records,
                    |s, r| s.states.get(r).copied().flatten(),
                )?;
                let feedback = self.sample(
                    rec.input.feedback,
                    ACTUATORS,
                    |s| &s.feedback_records,
                    |s, r| s.feedback.get(r).copied(),
                )?;
                let input = ControlInput {
                    state,
                    feedback,
                    param: rec.input.param,
                };
                let out = self
                    .control
                    .tick(&rec.tick, input, &mut self.events)
                    .with_context(|| format!("re-flying control record {k}"))?;
                let enc = |o: &Option<ControlOutput>| {
                    o.map(|o| (encoded(&o.command), encoded(&o.setpoint)))
                };
                let same = enc(&out) == enc(&rec.output);
                if let Some(o) = &rec.output {
                    self.tally_recorded.setpoint(&o.setpoint);
                    self.tally_recorded.command(&o.command);
                }
                if let Some(o) = &out {
                    self.tally_reflown.setpoint(&o.setpoint);
                    self.tally_reflown.command(&o.command);
                }
                let field = || match (&rec.output, &out) {
                    (Some(a), Some(b)) => first_field("command", &a.command, &b.command)
                        .or_else(|| first_field("setpoint", &a.setpoint, &b.setpoint)),
                    (a, b) => Some(format!(
                        "output: recorded {}, re-flown {}",
                        if a.is_some() { "published" } else { "none" },
                        if b.is_some() { "published" } else { "none" }
                    )),
                };
                let field = if same { None } else { field() };
                self.commands.push(out);
                self.compare(CONTROL, k, rec.tick.wake_ns, same, || field);
            }
            _ => {
                let rec: &ActuatorsRecord = &j.actuators.records[k];
                let command = self.sample(
                    rec.input.command,
                    CONTROL,
                    |s| &s.command_records,
                    |s, r| s.commands.get(r).copied().flatten().map(|o| o.command),
                )?;
                let state = self.sample(
                    rec.input.state,
                    SENSORS,
                    |s| &s.state_records,
                    |s, r| s.states.get(r).copied().flatten(),
                )?;
                let (w, t) = std::mem::take(&mut self.deliveries[PART_ACTUATORS][k]);
                let mut rx = self.frames(&w)?;
                rx.extend(self.frames(&t)?);
                self.load(PART_ACTUATORS, rx, &rec.tape);
                {
                    let mut t = self.tic_io.borrow_mut();
                    t.recorded = rec.tape.tics.unwrap_or_default();
                    t.set_m = None;
                }
                let input = ActuatorsInput {
                    operator: rec.input.operator.clone(),
                    command,
                    state,
                    param: rec.input.param,
                };
                let out = self
                    .actuators
                    .tick(&rec.tick, input, &mut self.events)
                    .with_context(|| format!("re-flying actuators record {k}"))?;
                let tx = std::mem::take(&mut self.io[PART_ACTUATORS].borrow_mut().tx);
                let same = encoded(&rec.output) == encoded(&out) && tx == rec.tape.tx;
                let set = self.tic_io.borrow_mut().set_m.take();
                let same = same
                    && set.map(|t| t.map(f64::to_bits))
                        == rec.tape.tic_targets_m.map(|t| t.map(f64::to_bits));
                self.set_targets.push(set);
                let field = if same {
                    None
                } else {
                    first_field("feedback", &rec.output, &out)
                        .or_else(|| frames_field("tx", &rec.tape.tx, &tx))
                        .or_else(|| {
                            Some(format!(
                                "tic_targets_m: recorded {:?}, re-flown {:?}",
                                rec.tape.tic_targets_m, set
                            ))
                        })
                };
                self.sent[PART_ACTUATORS].push(tx);
                self.tally_recorded.feedback(&rec.output);
                self.tally_reflown.feedback(&out);
                self.feedback.push(out);
                self.compare(ACTUATORS, k, rec.tick.wake_ns, same, || field);
            }
        }
        self.done[node] += 1;
        Ok(())
    }

    fn see_truth(&mut self, recorded: &PlantTruth, reflown: &PlantTruth, wake_ns: u64) {
        self.tally_recorded.truth(recorded);
        self.tally_reflown.truth(reflown);
        let d = (0..3)
            .map(|i| (recorded.position_m[i] - reflown.position_m[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        let a = (0..3)
            .map(|i| (recorded.attitude_rad[i] - reflown.attitude_rad[i]).abs())
            .fold(0.0, f64::max);
        // A NaN distance (a re-flown state gone non-finite) counts as infinitely far.
        let d = if d.is_nan() { f64::INFINITY } else { d };
        if d > self.truth.max_position_m {
            self.truth.max_position_m = d;
            self.truth.max_position_at_s = self.t_s(wake_ns);
        }
        self.truth.max_attitude_rad = self.truth.max_attitude_rad.max(a);
        self.truth.final_position_m = d;
    }
}

/// Re-flies the run whose journals are in `paths` (a run folder, or its journal files) in
/// closed loop, with `o.set`'s config changes (see the [module docs](self)).
pub fn refly(paths: &[PathBuf], o: &ReplayOptions) -> Result<ClosedLoopReport> {
    let j = RunJournals::open(paths, o)?;
    let cfgs = [
        config_with(&j.plant, o)?,
        config_with(&j.sensors, o)?,
        config_with(&j.control, o)?,
        config_with(&j.actuators, o)?,
    ];
    let act_cfg = &cfgs[ACTUATORS];
    let airframe = act_cfg.run.airframe;
    let val = airframe == Airframe::Val;
    anyhow::ensure!(
        !val || act_cfg.run.tic.ports.iter().all(|p| p == "emulated"),
        "--closed-loop needs the plant's emulated Tic boards: config key run.tic.ports is {:?} in {}",
        act_cfg.run.tic.ports,
        j.actuators.path.display()
    );
    let io: [Rc<RefCell<ReplayIo>>; 4] = Default::default();
    let serial_rx = Rc::new(RefCell::new(Vec::new()));
    let plant_cfg = &cfgs[PLANT];
    let plant = PlantNode::new(
        plant_cfg,
        PlantDevices {
            esc_bus: ReplayBus(io[PART_ESC].clone()),
            sensor_bus: ReplayBus(io[PART_SENSOR].clone()),
            arms: plant_cfg
                .run
                .tic
                .ports
                .iter()
                .any(|p| p == "emulated")
                .then(|| PlantBoards {
                    bus: crate::nodes::plant::emulated_tic_bus(),
                    tic: plant_cfg.run.tic.clone(),
                    rx: serial_rx.clone(),
                }),
            run_start_ns: (j.plant.header.run_start_ns != 0).then_some(j.plant.header.run_start_ns),
        },
    )
    .context("building the plant node")?;
    let sensors = SensorsNode::new(&cfgs[SENSORS], ReplayBus(io[PART_SENSORS].clone()))
        .context("building the sensors node")?;
    let token = j
        .control
        .records
        .iter()
        .find_map(|r| r.output.map(|o| o.command.incarnation_token))
        .unwrap_or(0);
    let control = ControlNode::new(
        &cfgs[CONTROL],
        ControlIdentity {
            incarnation: j.control.header.incarnation,
            token,
        },
    )
    .context("building the control node")?;
    let tic_io = Rc::new(RefCell::new(TicIo::default()));
    let actuators = ActuatorsNode::new(
        act_cfg,
        ActuatorsDevices {
            bus: ReplayBus(io[PART_ACTUATORS].clone()),
            tics: ActuatorsTics(tic_io.clone()),
            guard: CommandGuard::new(j.actuators.header.command_secret),
        },
    )
    .context("building the actuators node")?;
    let tic_configs = act_cfg.run.tic_driver_configs(&act_cfg.plant);
    let targets = trace_targets(&j, &tic_configs);

    let mut tracer = Tracer::new([
        j.plant
            .records
            .iter()
            .map(|r| (r.tick.wake_ns, &r.esc.tx[..]))
            .collect(),
        j.plant
            .records
            .iter()
            .map(|r| (r.tick.wake_ns, &r.sensor.tx[..]))
            .collect(),
        j.sensors
            .records
            .iter()
            .map(|r| (r.tick.wake_ns, &r.tape.tx[..]))
            .collect(),
        j.actuators
            .records
            .iter()
            .map(|r| (r.tick.wake_ns, &r.tape.tx[..]))
            .collect(),
    ]);
    let deliveries = [
        j.plant
            .records
            .iter()
            .map(|r| tracer.tape(PART_ESC, &r.esc))
            .collect(),
        j.plant
            .records
            .iter()
            .map(|r| tracer.tape(PART_SENSOR, &r.sensor))
            .collect(),
        j.sensors
            .records
            .iter()
            .map(|r| tracer.tape(PART_SENSORS, &r.tape))
            .collect(),
        j.actuators
            .records
            .iter()
            .map(|r| tracer.tape(PART_ACTUATORS, &r.tape))
            .collect(),
    ];
    let t0 = [
        j.plant.records.first().map(|r| r.tick.wake_ns),
        j.sensors.records.first().map(|r| r.tick.wake_ns),
        j.control.records.first().map(|r| r.tick.wake_ns),
        j.actuators.records.first().map(|r| r.tick.wake_ns),
    ]
    .into_iter()
    .flatten()
    .min()
    .unwrap_or(0);
    let altitude_m = cfgs[CONTROL].mission.altitude_m;
    let mut r = Refly {
        j: &j,
        t0,
        plant,
        sensors,
        control,
        actuators,
        io,
        tic_io,
        serial_rx,
        targets,
        tic_configs,
        set_targets: Vec::with_capacity(j.actuators.records.len()),
        deliveries,
        sent: Default::default(),
        state_records: j
            .sensors
            .records
            .iter()
            .enumerate()
            .filter_map(|(i, r)| r.output.map(|_| (r.tick.wake_ns, i)))
            .collect(),
        command_records: j
            .control
            .records
            .iter()
            .enumerate()
            .filter_map(|(i, r)| r.output.map(|_| (r.tick.wake_ns, i)))
            .collect(),
        feedback_records: j
            .actuators
            .records
            .iter()
            .enumerate()
            .map(|(i, r)| (r.tick.wake_ns, i))
            .collect(),
        states: Vec::with_capacity(j.sensors.records.len()),
        commands: Vec::with_capacity(j.control.records.len()),
        feedback: Vec::with_capacity(j.actuators.records.len()),
        done: [0; 4],
        busy: [false; 4],
        events: Vec::new(),
        inputs: InputCounts::default(),
        identical: [0; 4],
        first_difference: [None; 4],
        first_field: Default::default(),
        truth: TruthComparison::default(),
        tally_recorded: FlightTally::new(altitude_m),
        tally_reflown: FlightTally::new(altitude_m),
    };
    r.plant.start(j.plant.start_ns(), &mut r.events)?;
    r.sensors.start(j.sensors.start_ns(), &mut r.events)?;
    r.control.start(j.control.start_ns(), &mut r.events)?;
    r.actuators.start(j.actuators.start_ns(), &mut r.events)?;

    // Every record in the order of its recorded wake time (ties in data-path order); each
    // runs after what it was given, which `ensure` runs first where it woke later.
    let lens = [
        j.plant.records.len(),
        j.sensors.records.len(),
        j.control.records.len(),
        j.actuators.records.len(),
    ];
    let wake = |node: usize, k: usize| match node {
        PLANT => j.plant.records[k].tick.wake_ns,
        SENSORS => j.sensors.records[k].tick.wake_ns,
        CONTROL => j.control.records[k].tick.wake_ns,
        _ => j.actuators.records[k].tick.wake_ns,
    };
    let mut order: Vec<(u64, usize, usize)> = (0..4)
        .flat_map(|n| (0..lens[n]).map(move |k| (n, k)))
        .map(|(n, k)| (wake(n, k), n, k))
        .collect();
    order.sort_unstable();
    for (_, node, k) in order {
        r.ensure(node, k)?;
    }
    let criteria = &cfgs[CONTROL].criteria;
    let nodes = (0..4)
        .map(|n| NodeComparison {
            node: NODE_NAMES[n],
            path: match n {
                PLANT => j.plant.path.clone(),
                SENSORS => j.sensors.path.clone(),
                CONTROL => j.control.path.clone(),
                _ => j.actuators.path.clone(),
            },
            ticks: lens[n] as u64,
            identical: r.identical[n],
            first_difference: r.first_difference[n],
            first_field: r.first_field[n].take(),
        })
        .collect();
    Ok(ClosedLoopReport {
        changes: o.set.clone(),
        airframe,
        nodes,
        truth: r.truth,
        inputs: r.inputs,
        recorded: r.tally_recorded.figures(criteria),
        reflown: r.tally_reflown.figures(criteria),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use valhil_drivers::tic::driver::TicDriver;
    use valhil_drivers::tic::transport::MemoryPort;

    fn frame(id: u32, b: u8) -> CanFrame {
        CanFrame::new(id, &[b, 0xC0]).unwrap()
    }

    fn stamped(f: CanFrame) -> TimestampedFrame {
        TimestampedFrame {
            frame: f,
            timestamp_ns: 1,
        }
    }

    /// A frame is traced to the tick and place its sender sent it; one lost on the wire is
    /// skipped over; one that no participant sent (its bytes changed on the wire) is the
    /// wire's; a participant's own frames are never its source.
    #[test]
    fn received_frames_are_traced_to_their_sender() {
        let (a, b, c) = (frame(7, 1), frame(7, 2), frame(7, 3));
        let first = [a, b];
        let second = [c];
        let mut t = Tracer::new([
            vec![(10, &first[..]), (20, &second[..])],
            vec![],
            vec![(15, &[a][..])],
            vec![],
        ]);
        // `a` lost on the wire to participant 3: `b` is the first frame it got.
        assert!(matches!(
            t.trace(3, &stamped(b)),
            Source::Sent {
                part: 0,
                record: 0,
                ordinal: 1
            }
        ));
        // Corrupted on the wire: sent by nobody.
        assert!(matches!(t.trace(3, &stamped(frame(7, 9))), Source::Wire));
        assert!(matches!(
            t.trace(3, &stamped(c)),
            Source::Sent {
                part: 0,
                record: 1,
                ordinal: 0
            }
        ));
        // Participant 2 sent an `a` of its own; what it receives is participant 0's.
        assert!(matches!(
            t.trace(2, &stamped(a)),
            Source::Sent {
                part: 0,
                record: 0,
                ordinal: 0
            }
        ));
        // Participant 2's `a` (sent at 15 ns) is behind participant 3's place in the list
        // (past `c`, sent at 20 ns): out of its senders' order, it is the wire's.
        assert!(matches!(t.trace(3, &stamped(a)), Source::Wire));
    }

    /// The re-fly writes the position the Tic driver would command, and refuses what the
    /// driver refuses.
    #[test]
    fn target_steps_are_the_drivers() {
        let cfg = crate::config::Config::default();
        for c in cfg.run.tic_driver_configs(&cfg.plant) {
            let d = TicDriver::new(MemoryPort::new(), c.clone()).unwrap();
            for arm_m in [0.2, 0.2123456, 0.25, 0.2999999, 0.3, 0.19, 0.31, f64::NAN] {
                assert_eq!(
                    target_steps(&c, arm_m),
                    d.steps_from_arm_m(arm_m).ok(),
                    "{arm_m}"
                );
            }
        }
    }
}
