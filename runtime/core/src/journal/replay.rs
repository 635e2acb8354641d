//! Replays a node's journal: rebuilds the node from the journaled config (optionally
//! changed), feeds it each tick's recorded input and compares each output with the recorded
//! one, bit for bit. The replay is open loop: the inputs stay as recorded whatever the
//! replayed node commands.
//!
//! The actuators, the sensors and the plant are built on test doubles of their devices
//! ([`ReplayBus`], [`ReplayTics`], [`ReplayTicBoards`]) that give the node, tick by tick, what
//! its devices gave it when it was recorded (the frames received and their stamps, the bus's
//! send time, the Tic boards' snapshot, the bytes read from the pty) and keep what it sends,
//! which is compared with the recorded frames, targets and bytes.

use std::cell::RefCell;
use std::collections::{HashMap, VecDeque};
use std::rc::Rc;
use std::time::Duration;

use anyhow::{Context, Result};
use valhil_drivers::can::{BusStats, CanBus, CanError, CanFrame, TimestampedFrame};

use super::codec::{Fields, Scalar};
use super::{
    ActuatorsJournal, ControlRecord, DeviceTape, Journal, NodeJournal, PlantJournal,
    SensorsJournal, SerialTape,
};
use crate::config::Config;
use crate::nodes::Node;
use crate::nodes::actuators::tic::{TicLink, TicSnapshot};
use crate::nodes::actuators::{ActuatorsDevices, ActuatorsNode};
use crate::nodes::control::{ControlIdentity, ControlNode, ControlOutput};
use crate::nodes::plant::{ArmBoards, PlantDevices, PlantNode};
use crate::nodes::sensors::SensorsNode;
use crate::supervision::CommandGuard;

/// The first output that differs.
#[derive(Debug, Clone, PartialEq)]
pub struct Divergence {
    /// The record's number in the journal (0-based).
    pub record: u64,
    /// The tick's grid index.
    pub tick_index: u64,
    /// The tick's actual time (`wake_ns`, ns).
    pub wake_ns: u64,
    /// The time since the journal's first tick (s).
    pub t_s: f64,
    /// The field (`command.rotor_speed_rad_s[2]`, or `output` when one side published
    /// nothing).
    pub field: String,
    /// The recorded value.
    pub recorded: String,
    /// The replayed value.
    pub replayed: String,
}

/// How one output field differs over the ticks where both sides published.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldDifference {
    /// The field.
    pub field: String,
    /// Ticks where it differs.
    pub differing_ticks: u64,
    /// The first record where it differs.
    pub first_record: u64,
    /// Root mean square of replayed - recorded over the compared ticks.
    pub rms: f64,
    /// Largest |replayed - recorded|.
    pub max_abs: f64,
}

/// What a replay showed.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayReport {
    /// Ticks replayed.
    pub ticks: u64,
    /// Ticks whose output was identical, bit for bit.
    pub identical: u64,
    /// Ticks where both sides published an output (the ones the field statistics cover).
    pub compared: u64,
    /// The first divergence, if any.
    pub first: Option<Divergence>,
    /// Per field that differs anywhere, in field order.
    pub fields: Vec<FieldDifference>,
    /// Where the node's safety-relevant outputs first came on, as recorded and as replayed
    /// (the actuators: `armed`, `failsafe`); empty for the other nodes.
    pub marks: Vec<Mark>,
}

/// The first tick at which an output came on (say the actuators' `failsafe`), as recorded and
/// as replayed: `(record, tick index)`, `None` when it never did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mark {
    /// What came on (`armed`, `failsafe`).
    pub what: &'static str,
    /// In the recording.
    pub recorded: Option<(u64, u64)>,
    /// In the replay.
    pub replayed: Option<(u64, u64)>,
}

impl Mark {
    fn new(what: &'static str) -> Self {
        Self {
            what,
            recorded: None,
            replayed: None,
        }
    }

    fn see(&mut self, i: usize, tick: &crate::rtloop::Tick, recorded: bool, replayed: bool) {
        let at = Some((i as u64, tick.index));
        if recorded && self.recorded.is_none() {
            self.recorded = at;
        }
        if replayed && self.replayed.is_none() {
            self.replayed = at;
        }
    }
}

impl ReplayReport {
    /// No tick differed.
    pub fn is_identical(&self) -> bool {
        self.first.is_none() && self.identical == self.ticks
    }
}

/// The config a journal was recorded with.
pub fn journal_config<R>(j: &NodeJournal<R>) -> Result<Config> {
    Config::from_toml_str(
        &j.header.config_toml,
        &format!("the config in the header of {}", j.path.display()),
    )
    .map_err(anyhow::Error::from)
}

/// `cfg` with the dotted `key` set to `value` (TOML syntax; a bare word is a string). The key
/// must exist; the result is validated as a loaded config is.
///
/// ```
/// let cfg = valhil_core::config::Config::default();
/// let c = valhil_core::journal::replay::with_set(&cfg, "mission.altitude_m", "3.5")?;
/// assert_eq!(c.mission.altitude_m, 3.5);
/// assert!(valhil_core::journal::replay::with_set(&cfg, "mission.no_such_key", "1").is_err());
/// # Ok::<(), anyhow::Error>(())
/// ```
pub fn with_set(cfg: &Config, key: &str, value: &str) -> Result<Config> {
    let mut root = toml::Value::try_from(cfg).context("serializing the config")?;
    let v: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    let mut slot = &mut root;
    for part in key.split('.') {
        slot = slot
            .get_mut(part)
            .with_context(|| format!("--set {key}={value}: no config key `{key}`"))?;
    }
    // An integer where the key holds a float (`--set control.kp=2`) means the float.
    *slot = match (&*slot, v) {
        (toml::Value::Float(_), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
        (_, v) => v,
    };
    let text = toml::to_string(&root).context("serializing the changed config")?;
    Config::from_toml_str(&text, &format!("--set {key}={value}")).map_err(anyhow::Error::from)
}

/// The names and values of a list of output scalars.
type Scalars = Vec<(String, Scalar)>;

fn scalars(o: &ControlOutput) -> Scalars {
    let mut v = Vec::with_capacity(64);
    o.command
        .visit("command", &mut |n, s| v.push((n.to_string(), s)));
    o.setpoint
        .visit("setpoint", &mut |n, s| v.push((n.to_string(), s)));
    v
}

/// Per field: differing ticks, first record, sum of squares, max abs.
#[derive(Default)]
struct FieldStat {
    differing: u64,
    first: u64,
    sum_sq: f64,
    max_abs: f64,
}

/// One output field over a replay: its recorded and its replayed value at each tick (NaN
/// where a side published nothing, or no such field).
#[derive(Debug, Clone, PartialEq)]
pub struct OverlaySeries {
    /// The field (`command.rotor_speed_rad_s[2]`).
    pub field: String,
    /// The recorded value per tick.
    pub recorded: Vec<f64>,
    /// The replayed value per tick.
    pub replayed: Vec<f64>,
}

/// The outputs of a replay next to the recorded ones, tick by tick, for a plot
/// (`valhil replay --rrd`): every floating-point field, and every other field that differs
/// anywhere.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Overlay {
    /// Each tick's time since the journal's first tick (s).
    pub t_s: Vec<f64>,
    /// The fields, in the order they were first seen.
    pub series: Vec<OverlaySeries>,
}

/// Where a field's series is: kept, or pending (an integer field, kept once it differs).
#[derive(Clone, Copy)]
enum Slot {
    Kept(usize),
    Pending(usize),
}

#[derive(Default)]
struct OverlayBuilder {
    overlay: Overlay,
    /// Every field seen.
    index: HashMap<String, Slot>,
    /// Integer fields not kept (yet): their values so far, both sides.
    pending: Vec<OverlaySeries>,
}

impl OverlayBuilder {
    fn tick(&mut self, t_s: f64, a: Option<&Scalars>, b: Option<&Scalars>) {
        let n = self.overlay.t_s.len();
        self.overlay.t_s.push(t_s);
        for s in self
            .overlay
            .series
            .iter_mut()
            .chain(self.pending.iter_mut())
        {
            s.recorded.push(f64::NAN);
            s.replayed.push(f64::NAN);
        }
        for (recorded, list) in [(true, a), (false, b)] {
            for (name, x) in list.into_iter().flatten() {
                let slot = match self.index.get(name) {
                    Some(&k) => k,
                    None => {
                        let series = OverlaySeries {
                            field: name.clone(),
                            recorded: vec![f64::NAN; n + 1],
                            replayed: vec![f64::NAN; n + 1],
                        };
                        let k = if matches!(x, Scalar::Float(_)) {
                            self.overlay.series.push(series);
                            Slot::Kept(self.overlay.series.len() - 1)
                        } else {
                            self.pending.push(series);
                            Slot::Pending(self.pending.len() - 1)
                        };
                        self.index.insert(name.clone(), k);
                        k
                    }
                };
                let s = match slot {
                    Slot::Kept(k) => &mut self.overlay.series[k],
                    Slot::Pending(k) => &mut self.pending[k],
                };
                let v = if recorded {
                    &mut s.recorded
                } else {
                    &mut s.replayed
                };
                v[n] = x.value();
            }
        }
    }

    fn finish(self) -> Overlay {
        let mut o = self.overlay;
        o.series.extend(self.pending.into_iter().filter(|s| {
            s.recorded
                .iter()
                .zip(&s.replayed)
                .any(|(x, y)| x.to_bits() != y.to_bits())
        }));
        o
    }
}

/// Compares replayed outputs with recorded ones, tick by tick, into a [`ReplayReport`].
struct Comparison {
    report: ReplayReport,
    t0: u64,
    /// Fields in the order they were first seen, and where each one's statistics are.
    order: Vec<(String, FieldStat)>,
    index: HashMap<String, usize>,
    overlay: Option<OverlayBuilder>,
}

impl Comparison {
    fn new(t0: u64, overlay: bool) -> Self {
        Self {
            overlay: overlay.then(OverlayBuilder::default),
            report: ReplayReport {
                ticks: 0,
                identical: 0,
                compared: 0,
                first: None,
                fields: Vec::new(),
                marks: Vec::new(),
            },
            t0,
            order: Vec::new(),
            index: HashMap::new(),
        }
    }

    fn diverge(&mut self, i: usize, tick: &crate::rtloop::Tick, field: &str, a: String, b: String) {
        if self.report.first.is_none() {
            self.report.first = Some(Divergence {
                record: i as u64,
                tick_index: tick.index,
                wake_ns: tick.wake_ns,
                t_s: tick.wake_ns.saturating_sub(self.t0) as f64 * 1e-9,
                field: field.to_string(),
                recorded: a,
                replayed: b,
            });
        }
    }

    /// One tick, as [`tick`](Self::tick), on the outputs' encodings: equal bytes are equal
    /// outputs to the bit (the encoding holds every bit of every field), so the named scalars
    /// are built only when the bytes differ or the overlay needs them.
    fn tick_encoded(
        &mut self,
        i: usize,
        tick: &crate::rtloop::Tick,
        recorded: Option<(&[u8], &dyn Fn() -> Scalars)>,
        replayed: Option<(&[u8], &dyn Fn() -> Scalars)>,
    ) {
        if self.overlay.is_none()
            && let (Some((a, _)), Some((b, _))) = (recorded, replayed)
            && a == b
        {
            self.report.ticks += 1;
            self.report.compared += 1;
            self.report.identical += 1;
            return;
        }
        let a = recorded.map(|(_, named)| named());
        let b = replayed.map(|(_, named)| named());
        self.tick(i, tick, a.as_ref(), b.as_ref());
    }

    /// One tick: the recorded and the replayed outputs (`None`: nothing published).
    fn tick(
        &mut self,
        i: usize,
        tick: &crate::rtloop::Tick,
        recorded: Option<&Scalars>,
        replayed: Option<&Scalars>,
    ) {
        self.report.ticks += 1;
        if let Some(o) = &mut self.overlay {
            o.tick(
                tick.wake_ns.saturating_sub(self.t0) as f64 * 1e-9,
                recorded,
                replayed,
            );
        }
        let (a, b) = match (recorded, replayed) {
            (None, None) => {
                self.report.identical += 1;
                return;
            }
            (Some(_), None) => {
                return self.diverge(i, tick, "output", "published".into(), "none".into());
            }
            (None, Some(_)) => {
                return self.diverge(i, tick, "output", "none".into(), "published".into());
            }
            (Some(a), Some(b)) => (a, b),
        };
        self.report.compared += 1;
        let mut same = a.len() == b.len();
        let mut first_differing: Option<(String, String, String)> = None;
        for ((name, x), (_, y)) in a.iter().zip(b.iter()) {
            if x.bits() == y.bits() {
                continue;
            }
            same = false;
            if first_differing.is_none() {
                first_differing = Some((name.clone(), x.to_string(), y.to_string()));
            }
            let k = *self.index.entry(name.clone()).or_insert_with(|| {
                self.order.push((name.clone(), FieldStat::default()));
                self.order.len() - 1
            });
            let e = &mut self.order[k].1;
            if e.differing == 0 {
                e.first = i as u64;
            }
            e.differing += 1;
            let d = y.value() - x.value();
            if d.is_finite() {
                e.sum_sq += d * d;
                e.max_abs = e.max_abs.max(d.abs());
            } else {
                e.max_abs = f64::INFINITY;
            }
        }
        if a.len() != b.len() && first_differing.is_none() {
            first_differing = Some((
                "output fields".into(),
                a.len().to_string(),
                b.len().to_string(),
            ));
        }
        match first_differing {
            Some((f, x, y)) => self.diverge(i, tick, &f, x, y),
            None if same => self.report.identical += 1,
            None => {}
        }
    }

    fn finish(mut self) -> (ReplayReport, Option<Overlay>) {
        let overlay = self.overlay.take().map(OverlayBuilder::finish);
        let n = self.report.compared.max(1) as f64;
        self.report.fields = self
            .order
            .into_iter()
            .map(|(field, e)| FieldDifference {
                field,
                differing_ticks: e.differing,
                first_record: e.first,
                rms: (e.sum_sq / n).sqrt(),
                max_abs: e.max_abs,
            })
            .collect();
        (self.report, overlay)
    }
}

/// Replays `j`'s records on a control node built from `cfg` with the journal's incarnation
/// (its token is not journaled: the recorded token is carried over from the first recorded
/// command, so that only the step logic is compared).
pub fn replay_control(j: &Journal, cfg: &Config) -> Result<ReplayReport> {
    replay_control_in(j, cfg, false).map(|r| r.0)
}

fn replay_control_in(
    j: &Journal,
    cfg: &Config,
    overlay: bool,
) -> Result<(ReplayReport, Option<Overlay>)> {
    let token = j
        .records
        .iter()
        .find_map(|r| r.output.map(|o| o.command.incarnation_token))
        .unwrap_or(0);
    let identity = ControlIdentity {
        incarnation: j.header.incarnation,
        token,
    };
    let mut node = ControlNode::new(cfg, identity).context("building the control node")?;
    let mut events = Vec::new();
    let t0 = j.records.first().map_or(0, |r| r.tick.wake_ns);
    if !j.records.is_empty() {
        node.start(j.start_ns(), &mut events)?;
    }
    let mut cmp = Comparison::new(t0, overlay);
    for (i, rec) in j.records.iter().enumerate() {
        let ControlRecord {
            tick,
            input,
            output,
        } = rec;
        let replayed = node
            .tick(tick, *input, &mut events)
            .with_context(|| format!("replaying record {i} (tick {})", tick.index))?;
        let (mut ea, mut eb) = (Vec::new(), Vec::new());
        let enc = |o: &ControlOutput, out: &mut Vec<u8>| {
            o.command.put(out);
            o.setpoint.put(out);
        };
        if let Some(o) = output {
            enc(o, &mut ea);
        }
        if let Some(o) = &replayed {
            enc(o, &mut eb);
        }
        let (na, nb) = (
            || output.as_ref().map(scalars).unwrap_or_default(),
            || replayed.as_ref().map(scalars).unwrap_or_default(),
        );
        cmp.tick_encoded(
            i,
            tick,
            output
                .as_ref()
                .map(|_| (&ea[..], &na as &dyn Fn() -> Scalars)),
            replayed
                .as_ref()
                .map(|_| (&eb[..], &nb as &dyn Fn() -> Scalars)),
        );
    }
    Ok(cmp.finish())
}

/// What the replay's device doubles give the node in the current tick, and what it gave them.
#[derive(Debug, Default)]
pub struct ReplayIo {
    /// Frames still to be received, in order.
    pub rx: VecDeque<TimestampedFrame>,
    /// The bus's send time (as recorded).
    pub last_send_ns: Option<u64>,
    /// The Tic boards' snapshot (as recorded).
    pub tics: TicSnapshot,
    /// Frames the node sent.
    pub tx: Vec<CanFrame>,
    /// The arm targets the node set (m).
    pub tic_targets_m: Option<[f64; 4]>,
}

impl ReplayIo {
    /// Loads a recorded tick's device inputs (its frames from `frames`) and forgets what the
    /// node sent before.
    fn load(&mut self, tape: &DeviceTape, frames: &[TimestampedFrame]) {
        self.rx.clear();
        self.rx.extend(frames.iter().copied());
        self.last_send_ns = tape.last_send_ns;
        self.tics = tape.tics.unwrap_or_default();
        self.tx.clear();
        self.tic_targets_m = None;
    }

    /// What the node gave its devices, as a tape's outputs.
    fn outputs(&self) -> DeviceTape {
        let mut t = DeviceTape::default();
        t.tx.clone_from(&self.tx);
        t.tic_targets_m = self.tic_targets_m;
        t
    }
}

/// The replay's bus: receives the recorded frames of the tick, keeps what is sent.
pub struct ReplayBus(pub Rc<RefCell<ReplayIo>>);

impl CanBus for ReplayBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        self.0.borrow_mut().tx.push(*frame);
        Ok(())
    }
    fn try_recv_timestamped(&mut self) -> Result<Option<TimestampedFrame>, CanError> {
        Ok(self.0.borrow_mut().rx.pop_front())
    }
    fn wait_readable(&mut self, _: Duration) -> Result<(), CanError> {
        Ok(())
    }
    /// Never waits: the next recorded frame, or none.
    fn recv_timestamped(&mut self, _: Duration) -> Result<Option<TimestampedFrame>, CanError> {
        self.try_recv_timestamped()
    }
    fn stats(&self) -> BusStats {
        BusStats::default()
    }
    fn name(&self) -> &str {
        "replay"
    }
    fn last_send_ns(&self) -> Option<u64> {
        self.0.borrow().last_send_ns
    }
}

/// The replay's Tic boards: report the recorded snapshot, keep the targets set.
pub struct ReplayTics(pub Rc<RefCell<ReplayIo>>);

impl TicLink for ReplayTics {
    fn snapshot(&self) -> TicSnapshot {
        self.0.borrow().tics
    }
    fn set_targets_m(&mut self, targets_m: [f64; 4]) {
        self.0.borrow_mut().tic_targets_m = Some(targets_m);
    }
}

fn tape_outputs(tape: &DeviceTape, v: &mut Scalars) {
    tape.visit_outputs("", &mut |n, s| v.push((n.to_string(), s)));
}

/// Replays `j`'s records on an actuators node built from `cfg` on [`ReplayBus`] and
/// [`ReplayTics`], with the journaled command secret: compares the feedback, the frames sent
/// and the arm targets.
pub fn replay_actuators(j: &ActuatorsJournal, cfg: &Config) -> Result<ReplayReport> {
    replay_actuators_in(j, cfg, false).map(|r| r.0)
}

fn replay_actuators_in(
    j: &ActuatorsJournal,
    cfg: &Config,
    overlay: bool,
) -> Result<(ReplayReport, Option<Overlay>)> {
    let io = Rc::new(RefCell::new(ReplayIo::default()));
    let devices = ActuatorsDevices {
        bus: ReplayBus(io.clone()),
        tics: ReplayTics(io.clone()),
        guard: CommandGuard::new(j.header.command_secret),
    };
    let mut node = ActuatorsNode::new(cfg, devices).context("building the actuators node")?;
    let mut events = Vec::new();
    if !j.records.is_empty() {
        node.start(j.start_ns(), &mut events)?;
    }
    let mut cmp = Comparison::new(j.records.first().map_or(0, |r| r.tick.wake_ns), overlay);
    let (mut armed, mut failsafe) = (Mark::new("armed"), Mark::new("failsafe"));
    for (i, rec) in j.records.iter().enumerate() {
        io.borrow_mut().load(&rec.tape, &rec.tape.rx);
        let out = node
            .tick(&rec.tick, rec.input.clone(), &mut events)
            .with_context(|| format!("replaying record {i} (tick {})", rec.tick.index))?;
        let replayed_tape = io.borrow().outputs();
        let named = |fb: &crate::ipc::samples::ActuatorFeedback, tape: &DeviceTape| {
            let mut v = Vec::with_capacity(128);
            fb.visit("feedback", &mut |n, s| v.push((n.to_string(), s)));
            tape_outputs(tape, &mut v);
            v
        };
        let enc = |fb: &crate::ipc::samples::ActuatorFeedback, tape: &DeviceTape| {
            let mut v = Vec::with_capacity(512);
            fb.put(&mut v);
            tape.encode_outputs(&mut v);
            v
        };
        let (ea, eb) = (enc(&rec.output, &rec.tape), enc(&out, &replayed_tape));
        let na = || named(&rec.output, &rec.tape);
        let nb = || named(&out, &replayed_tape);
        cmp.tick_encoded(i, &rec.tick, Some((&ea, &na)), Some((&eb, &nb)));
        armed.see(i, &rec.tick, rec.output.armed != 0, out.armed != 0);
        failsafe.see(i, &rec.tick, rec.output.failsafe != 0, out.failsafe != 0);
    }
    let (mut r, o) = cmp.finish();
    r.marks = vec![armed, failsafe];
    Ok((r, o))
}

/// Replays `j`'s records on a sensors node built from `cfg` on a [`ReplayBus`]: the frames a
/// triggered loop read while it waited are handed to its wait first, then the tick's to the
/// tick; compares the state estimate and the frames sent.
pub fn replay_sensors(j: &SensorsJournal, cfg: &Config) -> Result<ReplayReport> {
    replay_sensors_in(j, cfg, false).map(|r| r.0)
}

fn replay_sensors_in(
    j: &SensorsJournal,
    cfg: &Config,
    overlay: bool,
) -> Result<(ReplayReport, Option<Overlay>)> {
    let io = Rc::new(RefCell::new(ReplayIo::default()));
    let mut node =
        SensorsNode::new(cfg, ReplayBus(io.clone())).context("building the sensors node")?;
    let mut events = Vec::new();
    if !j.records.is_empty() {
        node.start(j.start_ns(), &mut events)?;
    }
    let mut cmp = Comparison::new(j.records.first().map_or(0, |r| r.tick.wake_ns), overlay);
    let state = |s: &crate::ipc::samples::StateEstimate, tape: &DeviceTape| {
        let mut v = Vec::with_capacity(32);
        s.visit("state", &mut |n, x| v.push((n.to_string(), x)));
        tape_outputs(tape, &mut v);
        v
    };
    for (i, rec) in j.records.iter().enumerate() {
        io.borrow_mut().load(&rec.tape, &rec.tape.wait_rx);
        while !io.borrow().rx.is_empty() {
            node.wait_for_ahrs(Duration::ZERO)?;
        }
        let sent_while_waiting = std::mem::take(&mut io.borrow_mut().tx);
        io.borrow_mut().load(&rec.tape, &rec.tape.rx);
        io.borrow_mut().tx = sent_while_waiting;
        let out = node
            .tick(&rec.tick, (), &mut events)
            .with_context(|| format!("replaying record {i} (tick {})", rec.tick.index))?;
        let replayed_tape = io.borrow().outputs();
        let enc = |st: &crate::ipc::samples::StateEstimate, tape: &DeviceTape| {
            let mut v = Vec::with_capacity(256);
            st.put(&mut v);
            tape.encode_outputs(&mut v);
            v
        };
        let ea = rec.output.as_ref().map(|st| enc(st, &rec.tape));
        let eb = out.as_ref().map(|st| enc(st, &replayed_tape));
        let na = || {
            rec.output
                .as_ref()
                .map(|st| state(st, &rec.tape))
                .unwrap_or_default()
        };
        let nb = || {
            out.as_ref()
                .map(|st| state(st, &replayed_tape))
                .unwrap_or_default()
        };
        cmp.tick_encoded(
            i,
            &rec.tick,
            ea.as_deref().map(|e| (e, &na as &dyn Fn() -> Scalars)),
            eb.as_deref().map(|e| (e, &nb as &dyn Fn() -> Scalars)),
        );
    }
    Ok(cmp.finish())
}

/// The replay's emulated Tic boards of the plant: boards of their own, served the bytes the
/// plant's pty read in the tick; their answers are kept for the comparison.
pub struct ReplayTicBoards {
    bus: valhil_drivers::emulated::tic::TicBus,
    tic: crate::config::TicConfig,
    io: Rc<RefCell<SerialTape>>,
}

impl ArmBoards for ReplayTicBoards {
    /// What [`valhil_drivers::emulated::tic::TicPtyEmulator::service`] does with the bytes
    /// it read: advance the boards, then execute and answer.
    fn serve(&mut self, since_start_ns: u64) -> Result<()> {
        self.bus.advance_to_ns(since_start_ns);
        let mut io = self.io.borrow_mut();
        if !io.rx.is_empty() {
            let out = self.bus.receive(&io.rx);
            io.tx.extend_from_slice(&out);
        }
        Ok(())
    }

    fn arm_m(&self, i: usize) -> Option<f64> {
        crate::nodes::plant::board_arm_m(&self.bus, &self.tic, i)
    }

    fn set_fault(
        &mut self,
        i: usize,
        fault: Option<valhil_drivers::emulated::tic::TicFault>,
    ) -> Result<()> {
        crate::nodes::plant::set_board_fault(&mut self.bus, &self.tic, i, fault)
    }
}

/// Replays `j`'s records on a plant node built from `cfg` (whose `[[faults]]` are the list the
/// recorded plant flew) on two [`ReplayBus`]es and, when the arms are emulated, a
/// [`ReplayTicBoards`]: compares the truth, the frames each participant sent and the bytes the
/// boards answered.
pub fn replay_plant(j: &PlantJournal, cfg: &Config) -> Result<ReplayReport> {
    replay_plant_in(j, cfg, false).map(|r| r.0)
}

fn replay_plant_in(
    j: &PlantJournal,
    cfg: &Config,
    overlay: bool,
) -> Result<(ReplayReport, Option<Overlay>)> {
    let esc = Rc::new(RefCell::new(ReplayIo::default()));
    let sensor = Rc::new(RefCell::new(ReplayIo::default()));
    let serial = Rc::new(RefCell::new(SerialTape::default()));
    let arms = cfg
        .run
        .tic
        .ports
        .iter()
        .any(|p| p == "emulated")
        .then(|| ReplayTicBoards {
            bus: crate::nodes::plant::emulated_tic_bus(),
            tic: cfg.run.tic.clone(),
            io: serial.clone(),
        });
    let devices = PlantDevices {
        esc_bus: ReplayBus(esc.clone()),
        sensor_bus: ReplayBus(sensor.clone()),
        arms,
        run_start_ns: (j.header.run_start_ns != 0).then_some(j.header.run_start_ns),
    };
    let mut node = PlantNode::new(cfg, devices).context("building the plant node")?;
    let mut events = Vec::new();
    if !j.records.is_empty() {
        node.start(j.start_ns(), &mut events)?;
    }
    let mut cmp = Comparison::new(j.records.first().map_or(0, |r| r.tick.wake_ns), overlay);
    let outputs = |truth: &crate::ipc::samples::PlantTruth,
                   esc: &DeviceTape,
                   sensor: &DeviceTape,
                   serial: &SerialTape| {
        let mut v = Vec::with_capacity(96);
        truth.visit("truth", &mut |n, x| v.push((n.to_string(), x)));
        esc.visit_outputs("esc.", &mut |n, x| v.push((n.to_string(), x)));
        sensor.visit_outputs("sensor.", &mut |n, x| v.push((n.to_string(), x)));
        serial.visit_outputs(&mut |n, x| v.push((n.to_string(), x)));
        v
    };
    let (mut crashed, mut airborne) = (Mark::new("crashed"), Mark::new("airborne"));
    for (i, rec) in j.records.iter().enumerate() {
        esc.borrow_mut().load(&rec.esc, &rec.esc.rx);
        sensor.borrow_mut().load(&rec.sensor, &rec.sensor.rx);
        {
            let mut s = serial.borrow_mut();
            s.rx.clone_from(&rec.serial.rx);
            s.tx.clear();
        }
        let out = node
            .tick(&rec.tick, rec.input.clone(), &mut events)
            .with_context(|| format!("replaying record {i} (tick {})", rec.tick.index))?;
        let (esc_out, sensor_out) = (esc.borrow().outputs(), sensor.borrow().outputs());
        let serial_out = serial.borrow().clone();
        let enc = |truth: &crate::ipc::samples::PlantTruth,
                   esc: &DeviceTape,
                   sensor: &DeviceTape,
                   serial: &SerialTape| {
            let mut v = Vec::with_capacity(512);
            truth.put(&mut v);
            esc.encode_outputs(&mut v);
            sensor.encode_outputs(&mut v);
            super::codec::put_vec(&serial.tx, &mut v);
            v
        };
        let ea = enc(&rec.output, &rec.esc, &rec.sensor, &rec.serial);
        let eb = enc(&out, &esc_out, &sensor_out, &serial_out);
        let na = || outputs(&rec.output, &rec.esc, &rec.sensor, &rec.serial);
        let nb = || outputs(&out, &esc_out, &sensor_out, &serial_out);
        cmp.tick_encoded(i, &rec.tick, Some((&ea, &na)), Some((&eb, &nb)));
        airborne.see(
            i,
            &rec.tick,
            rec.output.airborne_once != 0,
            out.airborne_once != 0,
        );
        crashed.see(i, &rec.tick, rec.output.crashed != 0, out.crashed != 0);
    }
    let (mut r, o) = cmp.finish();
    r.marks = vec![airborne, crashed];
    Ok((r, o))
}

/// How [`replay_journal`] replays.
#[derive(Debug, Clone, Default)]
pub struct ReplayOptions {
    /// `KEY=VALUE` config changes (TOML values), applied in order ([`with_set`]).
    pub set: Vec<String>,
    /// Replay a journal marked incomplete as far as its records go.
    pub allow_incomplete: bool,
    /// Replay a journal another valhil version wrote.
    pub any_version: bool,
    /// Keep the recorded and replayed outputs per tick ([`Overlay`]).
    pub overlay: bool,
}

/// What [`replay_journal`] found.
#[derive(Debug, Clone)]
pub struct ReplayOutcome {
    /// The journal.
    pub path: std::path::PathBuf,
    /// Its header.
    pub header: super::JournalHeader,
    /// The comparison.
    pub report: ReplayReport,
    /// The outputs side by side, with [`ReplayOptions::overlay`].
    pub overlay: Option<Overlay>,
}

/// The journals among `paths`: a journal file stands for itself, a folder for the `*.journal`
/// files in it (sorted); a folder without one is an error naming it.
pub fn journal_files(paths: &[std::path::PathBuf]) -> Result<Vec<std::path::PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut v: Vec<std::path::PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("reading {}", p.display()))?
                .flatten()
                .map(|e| e.path())
                .filter(|f| f.extension().is_some_and(|x| x == "journal"))
                .collect();
            anyhow::ensure!(
                !v.is_empty(),
                "{}: no *.journal in this folder (record with `valhil run --journal` or run.journal = true)",
                p.display()
            );
            v.sort();
            out.extend(v);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

pub(super) fn open_checked<R: super::Record>(
    path: &std::path::Path,
    o: &ReplayOptions,
) -> Result<NodeJournal<R>> {
    let j = NodeJournal::<R>::open_with(path, o.allow_incomplete)?;
    anyhow::ensure!(
        o.any_version || j.header.valhil_version == super::VALHIL_VERSION,
        "{}: written by valhil {}, this is valhil {}: outputs may differ by design; --any-version replays it anyway",
        path.display(),
        j.header.valhil_version,
        super::VALHIL_VERSION
    );
    Ok(j)
}

pub(super) fn config_with<R>(j: &NodeJournal<R>, o: &ReplayOptions) -> Result<Config> {
    let mut cfg = journal_config(j)?;
    for kv in &o.set {
        let (k, v) = kv
            .split_once('=')
            .with_context(|| format!("--set {kv}: expected KEY=VALUE"))?;
        cfg = with_set(&cfg, k.trim(), v.trim())?;
    }
    Ok(cfg)
}

/// Replays the journal `path` of whichever node wrote it (its header says), with `o`.
pub fn replay_journal(path: &std::path::Path, o: &ReplayOptions) -> Result<ReplayOutcome> {
    use crate::nodes::NodeName;
    let node = super::JournalHeader::read(path)?.node;
    let ctx = || format!("replaying {}", path.display());
    let (header, (report, overlay)) = match NodeName::from_key(&node) {
        Some(NodeName::Control) => {
            let j: Journal = open_checked(path, o)?;
            let r = replay_control_in(&j, &config_with(&j, o)?, o.overlay).with_context(ctx)?;
            (j.header, r)
        }
        Some(NodeName::Actuators) => {
            let j: ActuatorsJournal = open_checked(path, o)?;
            let r = replay_actuators_in(&j, &config_with(&j, o)?, o.overlay).with_context(ctx)?;
            (j.header, r)
        }
        Some(NodeName::Sensors) => {
            let j: SensorsJournal = open_checked(path, o)?;
            let r = replay_sensors_in(&j, &config_with(&j, o)?, o.overlay).with_context(ctx)?;
            (j.header, r)
        }
        Some(NodeName::Plant) => {
            let j: PlantJournal = open_checked(path, o)?;
            let r = replay_plant_in(&j, &config_with(&j, o)?, o.overlay).with_context(ctx)?;
            (j.header, r)
        }
        None => anyhow::bail!(
            "{}: a journal of the `{node}` node, which valhil does not know",
            path.display()
        ),
    };
    Ok(ReplayOutcome {
        path: path.to_path_buf(),
        header,
        report,
        overlay,
    })
}
