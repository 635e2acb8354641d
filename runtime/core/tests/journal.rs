//! Journals of the control node and their replay, in one process with no iceoryx2: a scripted
//! flight is journaled through the real writer (ring and writer thread) and read back;
//! the replay is identical to the bit, a changed gain is reported from the first tick it
//! can act on, and corrupted journals are refused with errors naming the file and the
//! offset or the versions, never with a panic.

use std::path::{Path, PathBuf};

use proptest::prelude::*;
use valhil_core::config::Config;
use valhil_core::ipc::samples::{ActuatorFeedback, ParamChange, StateEstimate};
use valhil_core::journal::replay::{journal_config, replay_control, with_set};
use valhil_core::journal::{
    ControlRecord, FLAG_CLOSED, FLAG_DROPPED, FORMAT_VERSION, Journal, JournalError, JournalHeader,
    JournalWriter, crc,
};
use valhil_core::nodes::Node;
use valhil_core::nodes::control::{ControlIdentity, ControlInput, ControlNode};
use valhil_core::rtloop::Tick;

const TICKS: u64 = 3000;
const T0: u64 = 1_000_000_000;
const PERIOD: u64 = 1_000_000;
const ARM_TICK: u64 = 50;
/// The tick whose input carries a live parameter change.
const PARAM_TICK: u64 = 2200;

fn config() -> Config {
    let mut cfg = Config::default();
    cfg.run.payload_kg = 0.0;
    cfg.mission.altitude_m = 1.0;
    cfg.mission.waypoints_m = vec![[0.0, 0.0], [0.5, 0.0]];
    cfg.validate().unwrap();
    cfg
}

/// The inputs of tick `i` of a scripted flight: a climb with a roll and pitch wobble, the
/// state missing on every third tick and for 120 ms from tick 1500 (so the node goes stale
/// and publishes nothing), the actuators' feedback every fourth tick, armed from tick 50.
fn scripted_input(i: u64) -> ControlInput {
    let now = T0 + i * PERIOD;
    let t = i as f64 * 1e-3;
    let gap = (1500..1620).contains(&i);
    let state = (i >= 5 && !i.is_multiple_of(3) && !gap).then(|| StateEstimate {
        timestamp_ns: now - 400_000,
        sequence: i,
        position_m: [0.02 * (3.0 * t).sin(), 0.01 * t, (0.4 * t).min(1.0)],
        velocity_m_s: [
            0.06 * (3.0 * t).cos(),
            0.01,
            if t < 2.5 { 0.4 } else { 0.0 },
        ],
        attitude_rad: [0.05 * (6.0 * t).sin(), 0.03 * (4.0 * t).cos(), 0.001 * t],
        rates_rad_s: [0.3 * (6.0 * t).cos(), -0.12 * (4.0 * t).sin(), 0.001],
        source_timestamp_ns: now - 400_000,
        source_sequence: i,
    });
    let feedback = (i % 4 == 1).then(|| ActuatorFeedback {
        timestamp_ns: now - 200_000,
        sequence: i / 4,
        armed: u8::from(i >= ARM_TICK),
        rotor_speed_rad_s: [400.0 + t; 4],
        arm_m: [0.2; 4],
        ..ActuatorFeedback::default()
    });
    // A live parameter change mid-flight (`valhil param set`), journaled with the tick.
    let param = (i == PARAM_TICK).then(|| ParamChange::new("control.val.pitch.kp", 9.0).unwrap());
    ControlInput {
        state,
        feedback,
        param,
    }
}

fn tick(i: u64) -> Tick {
    Tick {
        index: i,
        seq: i,
        deadline_ns: T0 + i * PERIOD,
        // The actual wake time jitters by a few µs, as a real loop's does.
        wake_ns: T0 + i * PERIOD + (i * 7919) % 13_000,
        skipped: 0,
        period_ns: PERIOD,
        start_ns: T0,
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("valhil-journal-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Flies the scripted flight on a control node of `cfg` and journals it to `path` through
/// the writer's ring and thread; returns the records as the loop produced them.
fn record_flight(cfg: &Config, path: &Path) -> Vec<ControlRecord> {
    let mut node = ControlNode::new(
        cfg,
        ControlIdentity {
            incarnation: 2,
            token: 99,
        },
    )
    .unwrap();
    let header = JournalHeader::new("control", 2, cfg).unwrap();
    // A ring as large as the flight: the writer can never fall behind by a full ring.
    let w = JournalWriter::create(path, header, TICKS as usize).unwrap();
    let mut events = Vec::new();
    node.start(T0, &mut events).unwrap();
    let mut recs = Vec::new();
    for i in 0..TICKS {
        let (t, input) = (tick(i), scripted_input(i));
        let output = node.tick(&t, input, &mut events).unwrap();
        let r = ControlRecord {
            tick: t,
            input,
            output,
        };
        w.push(r);
        recs.push(r);
    }
    let stats = w.close().unwrap();
    assert_eq!((stats.records, stats.dropped), (TICKS, 0));
    assert_eq!(stats.bytes, std::fs::metadata(path).unwrap().len());
    recs
}

fn recorded() -> (PathBuf, Vec<ControlRecord>) {
    let dir = temp_dir("flight");
    let path = dir.join(format!("control-{:?}.journal", std::thread::current().id()));
    let recs = record_flight(&config(), &path);
    (path, recs)
}

/// The journal holds what the loop produced, and the replay of it on a node rebuilt from
/// the journaled config is identical to the bit: every tick, outputs present and absent.
#[test]
fn a_journaled_flight_replays_identically() {
    let (path, recs) = recorded();
    let j = Journal::open(&path).unwrap();
    assert!(j.header.is_complete());
    assert_eq!(j.header.incarnation, 2);
    assert_eq!(j.header.node, "control");
    assert_eq!(j.records, recs);
    let changes: Vec<u64> = j
        .records
        .iter()
        .filter(|r| {
            r.input
                .param
                .is_some_and(|p| p.key() == "control.val.pitch.kp" && p.value == 9.0)
        })
        .map(|r| r.tick.index)
        .collect();
    assert_eq!(
        changes,
        vec![PARAM_TICK],
        "the change is journaled at its tick"
    );
    let cfg = journal_config(&j).unwrap();
    assert_eq!(cfg, config());
    let r = replay_control(&j, &cfg).unwrap();
    assert_eq!(r.ticks, TICKS);
    assert_eq!(r.identical, TICKS);
    assert!(r.is_identical(), "{r:?}");
    assert!(r.fields.is_empty());
    // The flight covers both kinds of tick: outputs published and nothing published.
    let silent = recs.iter().filter(|r| r.output.is_none()).count();
    assert!(silent > 10 && silent < 200, "{silent} silent ticks");
    assert_eq!(r.compared as usize, recs.len() - silent);
    // Setting a key to its own value changes nothing.
    let same = with_set(&cfg, "control.val.roll.kp", "6.0").unwrap();
    assert!(replay_control(&j, &same).unwrap().is_identical());
}

/// The scripted flight's parameter change acts from its tick on: flown again without it, every
/// output before the tick is the same and some after it differ, so a replay that reproduces the
/// recorded outputs has re-applied it at that tick. The node reports it as an event.
#[test]
fn a_live_parameter_change_acts_from_its_tick() {
    let fly = |with_change: bool| {
        let mut node = ControlNode::new(&config(), ControlIdentity::default()).unwrap();
        let mut events = Vec::new();
        node.start(T0, &mut events).unwrap();
        let outputs: Vec<_> = (0..TICKS)
            .map(|i| {
                let mut input = scripted_input(i);
                if !with_change {
                    input.param = None;
                }
                node.tick(&tick(i), input, &mut events).unwrap()
            })
            .collect();
        (outputs, events, node.config().control.val.pitch.kp)
    };
    let (changed, events, kp) = fly(true);
    let (plain, plain_events, plain_kp) = fly(false);
    assert_eq!((kp, plain_kp), (9.0, 6.0));
    let k = PARAM_TICK as usize;
    assert_eq!(changed[..k], plain[..k]);
    assert!(changed[k..].iter().zip(&plain[k..]).any(|(a, b)| a != b));
    let texts: Vec<String> = events.iter().map(|(_, _, t)| t.clone()).collect();
    assert!(
        texts.iter().any(|t| t.starts_with(&format!(
            "param control.val.pitch.kp: 6 -> 9 at tick {PARAM_TICK} (bumpless: pitch)"
        ))),
        "{texts:?}"
    );
    assert!(
        plain_events
            .iter()
            .all(|(_, _, t)| !t.starts_with("param "))
    );
}

/// A changed roll gain is reported from the first tick where it can act (the first whose
/// roll torque is not clipped; the wobble gives a roll error throughout); a changed altitude
/// gain only once the mission starts at arming, since
/// before that the setpoint is the estimated position and the altitude error is zero. Both
/// report per-field statistics.
#[test]
fn a_changed_gain_is_reported_from_the_first_tick_it_can_act_on() {
    let (path, recs) = recorded();
    let j = Journal::open(&path).unwrap();
    let cfg = journal_config(&j).unwrap();
    // While the roll torque demand is clipped a larger roll gain (the same sign, a larger
    // demand) cannot change the command: it can act from the first published tick whose
    // roll torque is not saturated.
    let first_free = recs
        .iter()
        .position(|r| r.output.is_some_and(|o| o.command.torque_saturated[0] == 0))
        .unwrap() as u64;
    assert!(recs[first_free as usize - 1].output.is_some());

    let roll = with_set(&cfg, "control.val.roll.kp", "7.5").unwrap();
    assert_eq!(roll.control.val.roll.kp, 7.5);
    let r = replay_control(&j, &roll).unwrap();
    assert!(!r.is_identical());
    let d = r.first.clone().unwrap();
    assert_eq!(d.record, first_free, "{d:?}");
    assert!(d.field.starts_with("command."), "{d:?}");
    assert_ne!(d.recorded, d.replayed);
    // The VAL airframe rolls by moving its arms.
    let arm = r
        .fields
        .iter()
        .find(|f| f.field == "command.arm_m[0]")
        .unwrap_or_else(|| panic!("{:?}", r.fields));
    assert!(arm.rms > 0.0 && arm.max_abs >= arm.rms, "{arm:?}");
    assert_eq!(arm.first_record, first_free);
    // The setpoint does not depend on the roll gain in open loop.
    assert!(r.fields.iter().all(|f| !f.field.starts_with("setpoint.")));

    let alt = with_set(&cfg, "control.altitude.kp", "2").unwrap();
    let r = replay_control(&j, &alt).unwrap();
    let d = r.first.unwrap();
    assert!(d.tick_index >= ARM_TICK, "{d:?}");
    assert!(d.t_s > 0.0);
}

/// Unknown keys and values the loader refuses are errors naming the key.
#[test]
fn set_refuses_unknown_keys_and_bad_values() {
    let cfg = config();
    let e = with_set(&cfg, "control.val.roll.kpp", "1").unwrap_err();
    assert!(format!("{e:#}").contains("control.val.roll.kpp"), "{e:#}");
    let e = with_set(&cfg, "control.val.roll.kp", "-1").unwrap_err();
    assert!(format!("{e:#}").contains("control.val.roll.kp"), "{e:#}");
}

fn journal_bytes() -> (PathBuf, Vec<u8>) {
    let (path, _) = recorded();
    let b = std::fs::read(&path).unwrap();
    (path, b)
}

fn header_len(b: &[u8]) -> usize {
    u32::from_le_bytes(b[12..16].try_into().unwrap()) as usize
}

fn rewrite_header(b: &mut [u8], f: impl FnOnce(&mut JournalHeader)) {
    let (mut h, len) = JournalHeader::decode(Path::new("x"), b).unwrap();
    f(&mut h);
    let e = h.encode();
    assert_eq!(e.len(), len);
    b[..len].copy_from_slice(&e);
}

#[test]
fn a_truncated_journal_names_the_record_and_its_offset() {
    let (path, b) = journal_bytes();
    let cut = b.len() - 100;
    let e = Journal::parse(&path, &b[..cut], false).unwrap_err();
    let m = e.to_string();
    assert!(matches!(e, JournalError::BadRecord { .. }), "{m}");
    assert!(
        m.contains(&path.display().to_string()) && m.contains("truncated"),
        "{m}"
    );
    assert!(m.contains(&format!("record {}", TICKS - 1)), "{m}");
    // Cut at a record boundary: the header's count says records are missing.
    let h = header_len(&b);
    let first = u32::from_le_bytes(b[h..h + 4].try_into().unwrap()) as usize + 8;
    let e = Journal::parse(&path, &b[..h + first], false).unwrap_err();
    assert!(
        e.to_string()
            .contains(&format!("counts {TICKS} records, the file holds 1")),
        "{e}"
    );
}

#[test]
fn a_flipped_byte_fails_a_crc_at_its_offset() {
    let (path, mut b) = journal_bytes();
    let h = header_len(&b);
    let at = h + 40; // inside the first record's tick
    b[at] ^= 0x10;
    let m = Journal::parse(&path, &b, false).unwrap_err().to_string();
    assert!(m.contains(&format!("record 0 at byte offset {h}")), "{m}");
    assert!(m.contains("CRC mismatch"), "{m}");
    b[at] ^= 0x10;
    b[h - 10] ^= 1; // inside the config text
    let m = Journal::parse(&path, &b, false).unwrap_err().to_string();
    assert!(m.contains("header CRC mismatch"), "{m}");
    b[h - 10] ^= 1;
    b[0] = b'X';
    let m = Journal::parse(&path, &b, false).unwrap_err().to_string();
    assert!(m.contains("not a valhil journal"), "{m}");
}

#[test]
fn another_format_version_is_refused_naming_both_versions() {
    let (path, mut b) = journal_bytes();
    let h = header_len(&b);
    b[8..10].copy_from_slice(&7u16.to_le_bytes());
    let c = crc::crc32(&b[..h - 4]);
    b[h - 4..h].copy_from_slice(&c.to_le_bytes());
    let e = Journal::parse(&path, &b, false).unwrap_err();
    let m = e.to_string();
    assert!(matches!(e, JournalError::Version { found: 7, .. }), "{m}");
    assert!(m.contains("format version 7"), "{m}");
    assert!(
        m.contains(&format!("reads format version {FORMAT_VERSION}")),
        "{m}"
    );
    assert!(m.contains(env!("CARGO_PKG_VERSION")), "{m}");
}

/// A journal its writer never closed, or that dropped records, is refused as incomplete;
/// `allow_incomplete` reads the records it holds.
#[test]
fn an_incomplete_journal_is_refused_unless_allowed() {
    let (path, mut b) = journal_bytes();
    rewrite_header(&mut b, |h| h.flags &= !FLAG_CLOSED);
    let m = Journal::parse(&path, &b, false).unwrap_err().to_string();
    assert!(
        m.contains("incomplete journal") && m.contains("never closed"),
        "{m}"
    );
    // Killed mid-record: the records before the cut are read.
    let j = Journal::parse(&path, &b[..b.len() - 50], true).unwrap();
    assert_eq!(j.records.len() as u64, TICKS - 1);

    let (_, mut b) = journal_bytes();
    rewrite_header(&mut b, |h| {
        h.flags |= FLAG_DROPPED;
        h.dropped = 12;
    });
    let m = Journal::parse(&path, &b, false).unwrap_err().to_string();
    assert!(m.contains("12 records were dropped"), "{m}");
    assert_eq!(
        Journal::parse(&path, &b, true).unwrap().records.len() as u64,
        TICKS
    );
}

fn small_journal() -> Vec<u8> {
    let dir = temp_dir("small");
    let path = dir.join("control-1.journal");
    let cfg = config();
    let header = JournalHeader::new("control", 1, &cfg).unwrap();
    let w = JournalWriter::create(&path, header, 64).unwrap();
    let mut node = ControlNode::new(&cfg, ControlIdentity::default()).unwrap();
    for i in 0..40 {
        let (t, input) = (tick(i), scripted_input(i + 45));
        let output = node.tick(&t, input, &mut Vec::new()).unwrap();
        w.push(ControlRecord {
            tick: t,
            input,
            output,
        });
    }
    w.close().unwrap();
    std::fs::read(&path).unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    /// Any changed byte, any cut and any garbage: an error, never a panic (and never a
    /// journal read as good when a byte changed or bytes are missing).
    #[test]
    fn corrupted_journals_are_errors_not_panics(
        at in any::<prop::sample::Index>(),
        xor in 1u8..=255,
        cut in any::<prop::sample::Index>(),
        garbage in prop::collection::vec(any::<u8>(), 0..300),
    ) {
        let b = small_journal_cached();
        let p = Path::new("fuzz.journal");
        let mut flipped = b.clone();
        flipped[at.index(b.len())] ^= xor;
        prop_assert!(Journal::parse(p, &flipped, false).is_err());
        let _ = Journal::parse(p, &flipped, true);
        let c = cut.index(b.len());
        prop_assert!(Journal::parse(p, &b[..c], false).is_err());
        let _ = Journal::parse(p, &b[..c], true);
        let mut g = b[..c.min(200)].to_vec();
        g.extend_from_slice(&garbage);
        let _ = Journal::parse(p, &g, true);
        prop_assert!(Journal::parse(p, &garbage, false).is_err());
    }
}

fn small_journal_cached() -> Vec<u8> {
    static B: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    B.get_or_init(small_journal).clone()
}

/// Overflow is counted, never silent: every pushed record is either written or counted as
/// dropped, and a journal that dropped any is read back as incomplete (with
/// `allow_incomplete`, the records written). How many a one-record ring drops depends on
/// the writer thread's scheduling; the accounting holds whatever it is.
#[test]
fn overflow_is_counted_and_marks_the_journal_incomplete() {
    let dir = temp_dir("overflow");
    let path = dir.join("control-1.journal");
    let header = JournalHeader::new("control", 1, &config()).unwrap();
    let w = JournalWriter::create(&path, header, 1).unwrap();
    let n = 20_000u64;
    for i in 0..n {
        w.push(ControlRecord {
            tick: tick(i),
            input: scripted_input(i),
            output: None,
        });
    }
    let s = w.close().unwrap();
    assert_eq!(s.records + s.dropped, n, "{s:?}");
    if s.dropped > 0 {
        let m = Journal::open(&path).unwrap_err().to_string();
        assert!(
            m.contains(&format!("{} records were dropped", s.dropped)),
            "{m}"
        );
    }
    let j = Journal::open_with(&path, true).unwrap();
    assert_eq!(j.records.len() as u64, s.records);
    assert_eq!(j.header.dropped, s.dropped);
}
