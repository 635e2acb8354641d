//! The actuators node's journal and its replay, in one process with no iceoryx2: the node
//! flies a scripted hover on an in-process bus with emulated ESCs on the other end, through
//! the taped devices a journaling process uses ([`TapedBus`], [`TapedTics`]), and each tick
//! is journaled as its ports journal it (the real writer: buffer pool and writer thread). The
//! ESCs go silent at tick 600: the replay fails safe at the recorded record, every output
//! identical to the bit; a changed key shows as a difference; a corrupted journal is an error,
//! never a panic.

use std::path::{Path, PathBuf};

use proptest::prelude::*;
use valhil_core::config::Config;
use valhil_core::ipc::samples::{
    ActuatorCommand, OperatorCode, OperatorCommand, ParamChange, StateEstimate,
};
use valhil_core::journal::replay::{replay_actuators, with_set};
use valhil_core::journal::{
    ActuatorsJournal, ActuatorsRecord, JournalHeader, JournalWriter, SensorsJournal,
};
use valhil_core::nodes::Node;
use valhil_core::nodes::actuators::safety::TIC_OPERATION_NORMAL;
use valhil_core::nodes::actuators::tic::{TicLink, TicSnapshot};
use valhil_core::nodes::actuators::{ActuatorsDevices, ActuatorsInput, ActuatorsNode};
use valhil_core::nodes::tape::{Tape, TapedBus, TapedTics};
use valhil_core::rtloop::Tick;
use valhil_core::supervision::CommandGuard;
use valhil_drivers::can::loopback::LoopbackBus;
use valhil_drivers::emulated::escs::EmulatedEscs;

const T0: u64 = 1_000_000_000;
const PERIOD: u64 = 2_500_000;
const TICKS: u64 = 1000;
/// From this tick on the ESCs send nothing.
const SILENT_FROM: u64 = 600;

/// Tic boards that are always ready and hold whatever target they were given.
struct ReadyTics(TicSnapshot);

impl TicLink for ReadyTics {
    fn snapshot(&self) -> TicSnapshot {
        self.0
    }
    fn set_targets_m(&mut self, targets_m: [f64; 4]) {
        self.0.targets_m = targets_m;
        self.0.measured_m = targets_m;
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "valhil-journal-devices-{name}-{}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn tick(i: u64) -> Tick {
    Tick {
        index: i,
        seq: i,
        deadline_ns: T0 + i * PERIOD,
        wake_ns: T0 + i * PERIOD + (i * 7919) % 50_000,
        skipped: 0,
        period_ns: PERIOD,
        start_ns: T0,
    }
}

/// Tick `i`'s stream inputs: a fresh state every tick, a new command every other tick (the
/// rotors at 400 rad/s with a small wobble), the operator's arm request at tick 450 (after the
/// ESCs' start-up grace of 1 s) and, at `watchdog_at`, a live change of the watchdog to 1 ms
/// (shorter than the 5 ms between commands).
fn input(i: u64, watchdog_at: Option<u64>) -> ActuatorsInput {
    let now = tick(i).wake_ns;
    let command = (i >= 2).then(|| {
        let k = i - i % 2;
        ActuatorCommand {
            sequence: k,
            timestamp_ns: T0 + k * PERIOD,
            rotor_speed_rad_s: std::array::from_fn(|m| 400.0 + ((k + m as u64) % 5) as f64),
            arm_m: [0.25; 4],
            ..ActuatorCommand::default()
        }
    });
    ActuatorsInput {
        operator: if i == 450 {
            vec![OperatorCommand {
                timestamp_ns: now - 1000,
                sequence: 1,
                command: OperatorCode::Arm.code(),
            }]
        } else {
            Vec::new()
        },
        command,
        state: Some(StateEstimate {
            timestamp_ns: now - 100_000,
            ..StateEstimate::default()
        }),
        param: (Some(i) == watchdog_at)
            .then(|| ParamChange::new("run.watchdog_timeout_s", 0.001).unwrap()),
    }
}

/// Flies the script with `cfg` and journals it to `path` as the actuators' ports do.
fn record(cfg: &Config, path: &Path, watchdog_at: Option<u64>) {
    let hub = LoopbackBus::new("journal-devices", 4096);
    let mut esc_bus = hub.participant();
    let tape = Tape::default();
    let neutral = cfg.plant.arms.nominal_m();
    let tics = ReadyTics(TicSnapshot {
        targets_m: [neutral; 4],
        measured_m: [neutral; 4],
        operation_state: [TIC_OPERATION_NORMAL; 4],
        ..TicSnapshot::default()
    });
    let devices = ActuatorsDevices {
        bus: TapedBus::new(hub.participant(), Some(tape.clone())),
        tics: TapedTics::new(tics, Some(tape.clone())),
        guard: CommandGuard::new(None),
    };
    let mut node = ActuatorsNode::new(cfg, devices).unwrap();
    let mut escs = EmulatedEscs::new(cfg.run.emulated_esc.clone()).unwrap();
    let header = JournalHeader::new("actuators", 1, cfg).unwrap();
    let w = JournalWriter::create_sized(path, header, 2048, 4096).unwrap();
    let mut events = Vec::new();
    node.start(T0, &mut events).unwrap();
    w.set_start_ns(T0);
    for i in 0..TICKS {
        let t = tick(i);
        let inp = input(i, watchdog_at);
        tape.borrow_mut().begin_tick();
        let fb = node.tick(&t, inp.clone(), &mut events).unwrap();
        {
            let mut tp = tape.borrow_mut();
            w.push_with(&t, |out| {
                ActuatorsRecord::encode_parts(&t, &inp, &tp, &fb, out)
            });
            tp.clear();
        }
        if i < SILENT_FROM {
            escs.poll(&mut esc_bus, t.wake_ns).unwrap();
        } else {
            while esc_bus_drain(&mut esc_bus) {}
        }
    }
    let s = w.close().unwrap();
    assert_eq!((s.records, s.dropped), (TICKS, 0));
}

/// Reads one frame off the ESCs' participant (the commands they no longer answer).
fn esc_bus_drain(bus: &mut impl valhil_drivers::can::CanBus) -> bool {
    bus.try_recv().ok().flatten().is_some()
}

fn config() -> Config {
    let mut cfg = Config::default();
    cfg.run.payload_kg = 0.0;
    cfg.validate().unwrap();
    cfg
}

fn recorded() -> (PathBuf, Vec<u8>) {
    static B: std::sync::OnceLock<(PathBuf, Vec<u8>)> = std::sync::OnceLock::new();
    B.get_or_init(|| {
        let path = temp_dir("flight").join("actuators-1.journal");
        record(&config(), &path, None);
        let b = std::fs::read(&path).unwrap();
        (path, b)
    })
    .clone()
}

/// The recorded flight arms, receives the ESCs' status frames, sends commands, and fails
/// safe after the ESCs go silent; replayed, every output of every tick is identical, and the
/// arming and the failsafe come at the recorded records.
#[test]
fn a_journaled_actuators_flight_replays_identically_failsafe_included() {
    let (path, _) = recorded();
    let j = ActuatorsJournal::open(&path).unwrap();
    assert_eq!(j.records.len() as u64, TICKS);
    assert_eq!(j.header.start_ns, T0);
    assert_eq!(j.header.end_ns, tick(TICKS - 1).wake_ns);
    // What the tape holds: ESC status frames received, commands sent, targets set.
    let with_frames = j.records[..SILENT_FROM as usize]
        .iter()
        .filter(|r| !r.tape.rx.is_empty())
        .count();
    assert!(with_frames > 50, "{with_frames} ticks received frames");
    assert!(j.records.iter().all(|r| r.tape.tic_targets_m.is_some()));
    assert!(j.records.iter().filter(|r| !r.tape.tx.is_empty()).count() > 500);
    assert!(j.records[700..].iter().all(|r| r.tape.rx.is_empty()));
    let armed_at = j.records.iter().position(|r| r.output.armed == 1).unwrap() as u64;
    let failsafe_at = j
        .records
        .iter()
        .position(|r| r.output.failsafe == 1)
        .unwrap() as u64;
    assert_eq!(armed_at, 450);
    assert!(failsafe_at > SILENT_FROM, "{failsafe_at}");
    let r = replay_actuators(&j, &config()).unwrap();
    assert!(r.is_identical(), "{r:?}");
    assert_eq!((r.ticks, r.identical, r.compared), (TICKS, TICKS, TICKS));
    let mark = |what: &str| r.marks.iter().find(|m| m.what == what).unwrap().clone();
    assert_eq!(mark("armed").recorded, Some((armed_at, armed_at)));
    assert_eq!(mark("armed").replayed, mark("armed").recorded);
    assert_eq!(mark("failsafe").recorded, Some((failsafe_at, failsafe_at)));
    assert_eq!(mark("failsafe").replayed, mark("failsafe").recorded);
}

/// A longer ESC status timeout, replayed open loop on the same inputs: the failsafe comes
/// later than recorded, and the first difference is the failsafe flag at the recorded
/// failsafe's record.
#[test]
fn a_longer_esc_timeout_delays_the_replayed_failsafe() {
    let (path, _) = recorded();
    let j = ActuatorsJournal::open(&path).unwrap();
    let cfg = config();
    let old = cfg.run.esc.status_timeout_ms;
    let changed = with_set(&cfg, "run.esc.status_timeout_ms", &format!("{}", old * 3.0)).unwrap();
    assert_eq!(changed.run.esc.status_timeout_ms, old * 3.0);
    let r = replay_actuators(&j, &changed).unwrap();
    assert!(!r.is_identical());
    let m = r.marks.iter().find(|m| m.what == "failsafe").unwrap();
    let (rec, _) = m.recorded.unwrap();
    let (rep, _) = m.replayed.unwrap();
    assert!(rep > rec, "{m:?}");
    let first = r.first.unwrap();
    assert_eq!(first.record, rec, "{first:?}");
}

/// A live watchdog change is journaled with the tick's inputs: the recorded flight fails
/// safe on the command timeout right after it (before the ESCs go silent), and the replay
/// applies it at the same tick and fails safe at the same record.
#[test]
fn a_live_watchdog_change_replays_at_its_tick() {
    const AT: u64 = 520;
    let path = temp_dir("watchdog").join("actuators-1.journal");
    record(&config(), &path, Some(AT));
    let j = ActuatorsJournal::open(&path).unwrap();
    assert!(j.records[AT as usize].input.param.is_some());
    let failsafe_at = j
        .records
        .iter()
        .position(|r| r.output.failsafe == 1)
        .unwrap() as u64;
    assert!(
        failsafe_at > AT && failsafe_at < SILENT_FROM,
        "{failsafe_at}"
    );
    let r = replay_actuators(&j, &config()).unwrap();
    assert!(r.is_identical(), "{r:?}");
    let m = r.marks.iter().find(|m| m.what == "failsafe").unwrap();
    assert_eq!(m.recorded, Some((failsafe_at, failsafe_at)));
    assert_eq!(m.replayed, m.recorded);
}

/// A sensors journal is not an actuators journal: reading one as the other names both.
#[test]
fn a_journal_read_as_another_nodes_names_both() {
    let (path, _) = recorded();
    let e = SensorsJournal::open(&path).unwrap_err().to_string();
    assert!(
        e.contains("a journal of the `actuators` node, read as one of the `sensors` node"),
        "{e}"
    );
    let h = JournalHeader::read(&path).unwrap();
    assert_eq!((h.node.as_str(), h.records), ("actuators", TICKS));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    /// Any changed byte and any cut of an actuators journal: an error, never a panic.
    #[test]
    fn corrupted_actuators_journals_are_errors_not_panics(
        at in any::<prop::sample::Index>(),
        xor in 1u8..=255,
        cut in any::<prop::sample::Index>(),
    ) {
        let (_, b) = recorded();
        let p = Path::new("fuzz.journal");
        let mut flipped = b.clone();
        flipped[at.index(b.len())] ^= xor;
        prop_assert!(ActuatorsJournal::parse(p, &flipped, false).is_err());
        let _ = ActuatorsJournal::parse(p, &flipped, true);
        let c = cut.index(b.len());
        prop_assert!(ActuatorsJournal::parse(p, &b[..c], false).is_err());
        let _ = ActuatorsJournal::parse(p, &b[..c], true);
    }
}
