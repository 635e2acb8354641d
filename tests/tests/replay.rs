//! `valhil run` journals every node (plant, sensors, control, actuators) and `valhil replay`
//! replays each journal to zero differences: once with `--journal` on the timer schedule, once
//! with `run.journal = true` on the triggered one. A changed key shows as a difference in each
//! node; a control node killed and restarted leaves one journal per incarnation; a run with an
//! ESC gone silent replays the plant's fault and the actuators' failsafe at the recorded tick.
//! Each run is also re-flown in closed loop (`--closed-loop`): to the bit unchanged, and with
//! a change that reaches the nodes it does not touch through the vehicle.

use std::path::{Path, PathBuf};

use valhil_tests::run::{
    Run, scratch, serial, unique, valhil, valhil_stdout as replay, wait_for, write_config,
};

/// The journaled nodes, in the order the summary lists their journals (sorted by name).
const JOURNALED: [&str; 4] = ["actuators", "control", "plant", "sensors"];

/// The tick count a node reported for its journal when it closed it: the line
/// "[<node>] Info: journal <path>: <n> ticks, <bytes> bytes" on the run's stderr.
fn reported_ticks(stderr: &str, path: &Path) -> u64 {
    let line = stderr
        .lines()
        .find(|l| l.contains(&format!("journal {}: ", path.display())))
        .unwrap_or_else(|| panic!("no journal report in:\n{stderr}"));
    line.rsplit(": ")
        .next()
        .and_then(|t| t.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{line}"))
}

/// Records a short run in `tag`'s scratch folder (`extra` args, `journal_key` and `more`
/// in the config's `[run]`), returns each journaled node's journal (as the summary lists
/// them: one per node) with the tick count the node reported for it.
fn record(
    tag: &str,
    extra: &[&str],
    journal_key: bool,
    more: &str,
) -> (Vec<(PathBuf, u64)>, PathBuf) {
    let dir = scratch(tag);
    let prefix = unique(tag);
    let cfg = write_config(
        &dir,
        "run.toml",
        &format!(
            "[run]\nprefix = \"{prefix}\"\nauto_arm = true\npayload_kg = 0.0\njournal = {journal_key}\n{more}"
        ),
    );
    let out = Run::builder(&dir)
        .config(&cfg)
        .bus(&format!("shm:{prefix}"))
        .args(["--duration", "3"])
        .args(extra)
        .output();
    assert_eq!(out.code, Some(0), "{}", out.stderr);
    let s = out.summary();
    let run_dir = PathBuf::from(s["run_dir"].as_str().unwrap());
    let journals: Vec<PathBuf> = s["journals"]
        .as_array()
        .expect("journals in the summary")
        .iter()
        .map(|j| PathBuf::from(j.as_str().unwrap()))
        .collect();
    let expected: Vec<PathBuf> = JOURNALED
        .iter()
        .map(|n| run_dir.join(format!("{n}-1.journal")))
        .collect();
    assert_eq!(journals, expected, "{s}");
    let figures = s["journal_figures"].as_array().expect("journal figures");
    let journals = journals
        .into_iter()
        .zip(figures)
        .zip(JOURNALED)
        .map(|((p, f), node)| {
            let ticks = reported_ticks(&out.stderr, &p);
            // 3 s at 400 Hz (actuators) or 1 kHz (the plant, always), or triggered at the
            // AHRS's 200 Hz.
            assert!(ticks > 300, "{}: {ticks} ticks", p.display());
            // The summary's figures come from the journal's header.
            assert_eq!(f["path"].as_str(), p.to_str(), "{f}");
            assert_eq!(f["node"], node, "{f}");
            assert_eq!(f["records"].as_u64(), Some(ticks), "{f}");
            assert_eq!(f["complete"], true, "{f}");
            let span = f["span_s"].as_f64().unwrap();
            assert!(span > 2.0 && span < 4.0, "{f}");
            let mb = f["mb_per_min"].as_f64().unwrap();
            let bytes = f["bytes"].as_f64().unwrap();
            assert!((mb - bytes / 1e6 / span * 60.0).abs() < 1e-9, "{f}");
            (p, ticks)
        })
        .collect();
    (journals, dir)
}

/// The run re-flown in closed loop (`--closed-loop`): unchanged, every node's every tick is
/// reproduced to the bit; with a heavier vehicle, the controller (which knows the mass)
/// commands more thrust, the plant moves otherwise and the sensors report it, though nothing
/// of the sensors changed: the open-loop replay of their journal with the same change stays
/// identical. A run folder without the plant's journal cannot be re-flown.
fn refly_reproduces(journals: &[(PathBuf, u64)], run_dir: &str, dir: &Path) {
    let out = replay(&["replay", run_dir, "--closed-loop"], dir, true);
    for (path, ticks) in journals {
        let name = path.file_name().unwrap().to_str().unwrap();
        let node = name.split('-').next().unwrap();
        assert!(
            out.contains(&format!(
                "  {node}: ticks {ticks}, outputs identical to the recording: {ticks}\n"
            )),
            "{out}"
        );
    }
    assert!(
        out.contains("position differs by at most 0e0 m") || out.contains("at most 0.000e0 m"),
        "{out}"
    );
    assert!(
        out.contains("reproduced: every output of every node, the truth included"),
        "{out}"
    );
    let out = replay(
        &[
            "replay",
            run_dir,
            "--closed-loop",
            "--set",
            "plant.mass_kg=2.3",
        ],
        dir,
        true,
    );
    let line = |node: &str| {
        out.lines()
            .find(|l| l.trim_start().starts_with(&format!("{node}: ticks")))
            .unwrap_or_else(|| panic!("no {node} line in:\n{out}"))
            .to_string()
    };
    for node in ["plant", "sensors", "control", "actuators"] {
        assert!(line(node).contains("first difference at record"), "{out}");
    }
    assert!(!out.contains("at most 0.000e0 m"), "{out}");
    assert!(out.contains("with plant.mass_kg=2.3"), "{out}");
    let sensors = journals[3].0.to_str().unwrap();
    let open = replay(
        &["replay", sensors, "--set", "plant.mass_kg=2.3"],
        dir,
        true,
    );
    assert!(
        open.contains("identical: every output replayed bit for bit"),
        "{open}"
    );
    // Without the plant's journal: refused, naming it.
    let partial = dir.join(format!(
        "no-plant-{}",
        Path::new(run_dir).file_name().unwrap().to_str().unwrap()
    ));
    std::fs::create_dir_all(&partial).unwrap();
    for (path, _) in journals
        .iter()
        .filter(|(p, _)| !p.ends_with("plant-1.journal"))
    {
        std::fs::copy(path, partial.join(path.file_name().unwrap())).unwrap();
    }
    let o = valhil(&["replay", partial.to_str().unwrap(), "--closed-loop"], dir);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains("no journal of the plant node"), "{err}");
    // The closed loop re-flies every node: `--node` does not go with it.
    let o = valhil(
        &["replay", run_dir, "--closed-loop", "--node", "control"],
        dir,
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("cannot be used with"),
        "{err}"
    );
}

/// Each journal replays to zero differences over as many ticks as its node ran; a changed
/// key that acts on a node's step shows as a difference, open loop.
fn replays_identically(journals: &[(PathBuf, u64)], dir: &Path) {
    for (path, ticks) in journals {
        let out = replay(&["replay", path.to_str().unwrap()], dir, true);
        assert!(
            out.contains(&format!("ticks replayed: {ticks}, identical: {ticks}")),
            "{out}"
        );
    }
    // The whole run folder at once: every journal, each identical.
    let run_dir = journals[0].0.parent().unwrap().to_str().unwrap();
    let out = replay(&["replay", run_dir], dir, true);
    assert_eq!(out.matches("identical: every output").count(), 4, "{out}");
    refly_reproduces(journals, run_dir, dir);
    // One node's journals only.
    let out = replay(&["replay", run_dir, "--node", "actuators"], dir, true);
    assert!(
        out.contains("(actuators node") && !out.contains("(control node"),
        "{out}"
    );
    // The actuators armed (auto-arm) and the replay armed them at the same tick.
    let armed = out
        .lines()
        .find(|l| l.trim_start().starts_with("armed: recorded at record"))
        .unwrap_or_else(|| panic!("{out}"));
    let (rec, rep) = armed.split_once(", replayed ").unwrap();
    assert_eq!(rec.split("recorded ").nth(1), Some(rep), "{armed}");
    // A changed roll gain: the control node's outputs differ, and it says it is open loop.
    let control = journals[1].0.to_str().unwrap();
    let out = replay(
        &["replay", control, "--set", "control.val.roll.kp=7.5"],
        dir,
        false,
    );
    assert!(
        out.contains("open loop") && out.contains("first divergence"),
        "{out}"
    );
    // A w_max the 2 kg vehicle cannot hover on: the actuators refuse to arm, so their
    // feedback (armed) and their ESC frames differ from the recording.
    let actuators = journals[0].0.to_str().unwrap();
    let out = replay(
        &["replay", actuators, "--set", "plant.omega_max_rad_s=300"],
        dir,
        false,
    );
    assert!(
        out.contains("field feedback.armed: recorded 1, replayed 0"),
        "{out}"
    );
    assert!(
        out.contains("armed: recorded at record") && out.contains("replayed never"),
        "{out}"
    );
    assert!(out.contains("tx[0].data: differs"), "{out}");
    // A heavier vehicle: the plant's truth differs from the first tick the rotors lift.
    let plant = journals[2].0.to_str().unwrap();
    let out = replay(&["replay", plant, "--set", "plant.mass_kg=2.2"], dir, false);
    assert!(
        out.contains("first divergence") && out.contains("field truth."),
        "{out}"
    );
    // A GNSS timeout far shorter than its period (2 ms against 20 ms at 50 Hz): the sensors
    // publish fewer estimates. Not 20 ms: on the triggered schedule the sensors tick on the
    // AHRS (200 Hz, the same absolute schedule), so a fix is never older than one period
    // and a timeout of one period only catches jitter (CI once saw none).
    let sensors = journals[3].0.to_str().unwrap();
    let out = replay(
        &[
            "replay",
            sensors,
            "--set",
            "run.sensor_reader.gnss_timeout_ms=2",
        ],
        dir,
        false,
    );
    assert!(
        out.contains("field output: recorded published, replayed none"),
        "{out}"
    );
}

/// On the timer schedule.
#[test]
fn a_run_with_journal_replays_to_zero_differences() {
    let _one = serial();
    let (journals, dir) = record(
        "replay-flag",
        &["--journal"],
        false,
        "schedule = \"timer\"\n",
    );
    replays_identically(&journals, &dir);
}

/// On the triggered schedule (the key's default), where the sensors read the bus while they
/// wait for an AHRS solution, and the journal key instead of the flag.
#[test]
fn the_run_journal_key_journals_every_node_on_the_triggered_schedule() {
    let _one = serial();
    let (journals, dir) = record("replay-key", &[], true, "");
    sensors_received_only_sensor_frames(&journals[3].0);
    replays_identically(&journals, &dir);
}

/// The sensors node's bus participant is opened with the reader's acceptance filters: every
/// frame its journal's tape holds (all it received) is an `ahrs.Solution` or a `gnss.Fix2`,
/// both are there, and none of the ESC traffic that shares the bus (the ESC commands,
/// `esc.Status`, the ESCs' `NodeStatus`) reached it.
fn sensors_received_only_sensor_frames(path: &Path) {
    use valhil_core::journal::SensorsJournal;
    use valhil_drivers::dronecan::{AhrsSolution, Fix2, Message};
    let j = SensorsJournal::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut by_type = std::collections::BTreeMap::<u32, u64>::new();
    for r in &j.records {
        for f in r.tape.wait_rx.iter().chain(&r.tape.rx) {
            *by_type.entry((f.frame.id() >> 8) & 0xFFFF).or_default() += 1;
        }
    }
    let types: Vec<u32> = by_type.keys().copied().collect();
    let sensors = [AhrsSolution::DATA_TYPE_ID, Fix2::DATA_TYPE_ID].map(u32::from);
    assert_eq!(types, sensors, "frames by data type: {by_type:?}");
    // 3 s of the AHRS at 200 Hz, each solution several frames.
    assert!(by_type[&sensors[0]] > 600, "{by_type:?}");
}

/// A control node killed mid-run (`node_kill` at 1.5 s) and restarted by the supervisor
/// leaves one journal per incarnation, kept apart: the killed one's writer never closed it,
/// so it replays only with `--allow-incomplete`, every record it holds identical; the
/// restarted one is complete and replays to zero differences.
#[test]
fn a_killed_and_restarted_control_node_replays_each_incarnation() {
    let _one = serial();
    let dir = scratch("replay-restart");
    let prefix = unique("rrs");
    let cfg = write_config(
        &dir,
        "run.toml",
        &format!(
            "[run]\nprefix = \"{prefix}\"\nauto_arm = true\npayload_kg = 0.0\njournal = true\n\
             restart = \"on_failure\"\nstop_on_crash = false\n\
             [[faults]]\nkind = \"node_kill\"\ntarget = \"control\"\nat_s = 1.5\n"
        ),
    );
    let out = Run::builder(&dir)
        .config(&cfg)
        .bus(&format!("shm:{prefix}"))
        .args(["--duration", "5"])
        .output();
    let s = out.summary();
    assert!(s["restarts"].as_u64().unwrap_or(0) >= 1, "{}", out.stderr);
    let run_dir = PathBuf::from(s["run_dir"].as_str().unwrap());
    let journals: Vec<PathBuf> = s["journals"]
        .as_array()
        .expect("journals in the summary")
        .iter()
        .map(|j| PathBuf::from(j.as_str().unwrap()))
        .collect();
    assert_eq!(
        journals,
        vec![
            run_dir.join("actuators-1.journal"),
            run_dir.join("control-1.journal"),
            run_dir.join("control-2.journal"),
            run_dir.join("plant-1.journal"),
            run_dir.join("sensors-1.journal"),
        ],
        "{}",
        out.stderr
    );
    // A run with a restarted node is not re-flown: which incarnation would fly?
    let o = valhil(
        &["replay", run_dir.to_str().unwrap(), "--closed-loop"],
        &dir,
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains("the control node has 2 journals"), "{err}");
    let first = journals[1].to_str().unwrap();
    let o = valhil(&["replay", first], &dir);
    assert!(!o.status.success(), "a killed node's journal is incomplete");
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("never closed"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    for (path, extra) in [
        (first, Some("--allow-incomplete")),
        (journals[2].to_str().unwrap(), None),
        (journals[0].to_str().unwrap(), None),
        (journals[3].to_str().unwrap(), None),
        (journals[4].to_str().unwrap(), None),
    ] {
        let mut args = vec!["replay", path];
        args.extend(extra);
        let o = valhil(&args, &dir);
        let text = String::from_utf8_lossy(&o.stdout);
        assert!(
            o.status.success(),
            "{text}{}",
            String::from_utf8_lossy(&o.stderr)
        );
        // "ticks replayed: N, identical: N" with N > 0.
        let counts: Vec<u64> = text
            .lines()
            .find(|l| l.contains("ticks replayed:"))
            .unwrap_or_else(|| panic!("{text}"))
            .split(|c: char| !c.is_ascii_digit())
            .filter_map(|n| n.parse().ok())
            .collect();
        assert!(
            counts.len() >= 2 && counts[0] > 100 && counts[0] == counts[1],
            "{path}: {text}"
        );
    }
}

/// ESC 2 goes silent in hover (the `esc-silent-hover` scenario, shortened): the actuators fail
/// safe, and their replay fails safe at the same record and tick, with every output identical.
#[test]
fn an_esc_gone_silent_replays_its_failsafe_at_the_recorded_tick() {
    let _one = serial();
    let dir = scratch("replay-failsafe");
    let prefix = unique("rfs");
    let cfg = write_config(
        &dir,
        "run.toml",
        &format!(
            "[run]\nprefix = \"{prefix}\"\nauto_arm = true\npayload_kg = 0.0\njournal = true\n\
             stop_on_crash = false\n\
             [mission]\naltitude_m = 1.0\nwaypoints_m = [[0.0, 0.0]]\nhold_s = 6.0\n\
             [[faults]]\nkind = \"esc_silent\"\ntarget = \"esc2\"\nat_s = 2.0\n"
        ),
    );
    let out = Run::builder(&dir)
        .config(&cfg)
        .bus(&format!("shm:{prefix}"))
        .args(["--duration", "3"])
        .output();
    let s = out.summary();
    assert!(s["failsafes"].as_u64().unwrap_or(0) >= 1, "{}", out.stderr);
    let run_dir = PathBuf::from(s["run_dir"].as_str().unwrap());
    let actuators = run_dir.join("actuators-1.journal");
    let out = replay(&["replay", actuators.to_str().unwrap()], &dir, true);
    assert!(
        out.contains("identical: every output replayed bit for bit"),
        "{out}"
    );
    let line = out
        .lines()
        .find(|l| l.trim_start().starts_with("failsafe: recorded at record"))
        .unwrap_or_else(|| panic!("no failsafe in the replay:\n{out}"));
    let (rec, rep) = line.split_once(", replayed ").unwrap();
    assert_eq!(rec.split("recorded ").nth(1), Some(rep), "{line}");
    // Re-flown in closed loop, the fault and the failsafe come again, bit for bit.
    let out = replay(
        &["replay", run_dir.to_str().unwrap(), "--closed-loop"],
        &dir,
        true,
    );
    assert!(
        out.contains("reproduced: every output of every node"),
        "{out}"
    );
    let failsafes: Vec<u64> = out
        .lines()
        .find(|l| l.trim_start().starts_with("failsafes"))
        .unwrap_or_else(|| panic!("{out}"))
        .split_whitespace()
        .skip(1)
        .map(|n| n.parse().unwrap())
        .collect();
    assert!(failsafes.len() == 2 && failsafes[0] >= 1, "{out}");
    assert_eq!(failsafes[0], failsafes[1], "{out}");
}

/// Journals of two runs gathered in one folder are not re-flown together: the closed loop
/// refuses them, naming a journal that is not of the plant's run (its ticks span another
/// time), where it would otherwise feed one run's nodes with another run's vehicle.
#[test]
fn journals_of_different_runs_are_not_re_flown_together() {
    let _one = serial();
    let (first, dir) = record("replay-mix-a", &["--journal"], false, "");
    let (second, _) = record("replay-mix-b", &["--journal"], false, "");
    let mixed = dir.join("mixed");
    std::fs::create_dir_all(&mixed).unwrap();
    // The plant of the first run, the other nodes of the second.
    let plant = first
        .iter()
        .map(|(p, _)| p)
        .find(|p| p.ends_with("plant-1.journal"))
        .unwrap();
    std::fs::copy(plant, mixed.join("plant-1.journal")).unwrap();
    for (path, _) in second
        .iter()
        .filter(|(p, _)| !p.ends_with("plant-1.journal"))
    {
        std::fs::copy(path, mixed.join(path.file_name().unwrap())).unwrap();
    }
    let o = valhil(&["replay", mixed.to_str().unwrap(), "--closed-loop"], &dir);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("is not of the run of") && err.contains("plant-1.journal"),
        "{err}"
    );
    // Each run's own folder re-flies: the refusal is the mix's.
    let own = second[0].0.parent().unwrap().to_str().unwrap();
    let out = replay(&["replay", own, "--closed-loop"], &dir, true);
    assert!(
        out.contains("reproduced: every output of every node"),
        "{out}"
    );
}

/// `valhil bench journal`, one short pair: both variants flown, the journaled run's four
/// journals sized and replayed identically here, the other run's none (no timing is judged).
#[test]
fn bench_journal_flies_both_variants_and_replays_the_journals() {
    let _one = serial();
    let dir = scratch("bench-journal");
    let o = valhil(
        &[
            "bench",
            "journal",
            "--pairs",
            "1",
            "--duration-s",
            "3",
            "--json",
        ],
        &dir,
    );
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"));
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2, "{v}");
    // ABBA: the first pair flies without the journal first.
    assert_eq!(runs[0]["journal"], false, "{v}");
    assert_eq!(runs[1]["journal"], true, "{v}");
    let list = |run: &serde_json::Value, key: &str| run[key].as_array().unwrap().clone();
    assert!(
        list(&runs[0], "mb_per_min").iter().all(|x| x.is_null()),
        "{v}"
    );
    for key in ["mb_per_min", "replay_speed_x", "jitter_p99_us"] {
        let on = list(&runs[1], key);
        assert_eq!(on.len(), 4, "{v}");
        assert!(
            on.iter().all(|x| x.as_f64().is_some_and(|x| x > 0.0)),
            "{key}: {v}"
        );
    }
    assert_eq!(runs[1]["replays_identical"], true, "{v}");
    assert_eq!(v["ratios"][2].as_array().unwrap().len(), 1, "{v}");
}

/// A node started alone (as systemd starts it: no `valhil run`, so no run folder and no
/// incarnation handed out) journals into `runs/<stamp>-<node>-0.journal` under its working
/// folder, and that journal replays identically; a malformed incarnation in a node's
/// environment (`VALHIL_NODE_INCARNATION`, read by every node but control, which has its own
/// identity from the supervisor) is refused, naming the variable and the value.
#[test]
fn a_node_started_alone_journals_into_runs() {
    use std::process::{Command, Stdio};
    let _one = serial();
    let dir = scratch("replay-alone");
    let prefix = unique("ral");
    let cfg = write_config(
        &dir,
        "run.toml",
        &format!("[run]\nprefix = \"{prefix}\"\njournal = true\n"),
    );
    // Killed when the test ends, however it ends.
    struct Child(std::process::Child);
    impl Drop for Child {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let node = |name: &str, incarnation: Option<&str>| {
        let mut c = Command::new(valhil_tests::valhil_bin());
        c.args(["node", name, "--config"])
            .arg(&cfg)
            .args(["--prefix", &prefix])
            .current_dir(&dir)
            .env_remove("VALHIL_RUN_DIR")
            .env_remove("VALHIL_NODE_INCARNATION")
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        if let Some(v) = incarnation {
            c.env("VALHIL_NODE_INCARNATION", v);
        }
        c
    };
    let mut bad = Child(
        node("sensors", Some("second"))
            .spawn()
            .expect("spawn valhil node"),
    );
    let stderr = valhil_tests::run::lines_of(bad.0.stderr.take().unwrap(), false);
    let mut status = None;
    wait_for("the sensors node to refuse its incarnation", || {
        status = bad.0.try_wait().unwrap();
        status.is_some()
    });
    let err: Vec<String> = stderr.iter().collect();
    assert!(status.is_some_and(|s| !s.success()), "{err:?}");
    assert!(
        err.iter()
            .any(|l| l.contains("VALHIL_NODE_INCARNATION=second: not an incarnation number")),
        "{err:?}"
    );
    let mut child = Child(node("control", None).spawn().expect("spawn valhil node"));
    let stderr = valhil_tests::run::lines_of(child.0.stderr.take().unwrap(), false);
    let journal = || {
        std::fs::read_dir(dir.join("runs"))
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path())
            .find(|p| p.to_string_lossy().ends_with("-control-0.journal"))
    };
    wait_for("the journal file", || journal().is_some());
    let path = journal().unwrap();
    let size = || std::fs::metadata(&path).map_or(0, |m| m.len());
    let header = size();
    wait_for("the first records on disk", || size() > header);
    valhil_tests::run::signal(child.0.id() as i32, libc::SIGTERM);
    let mut status = None;
    wait_for("the control node to stop on SIGTERM", || {
        status = child.0.try_wait().unwrap();
        status.is_some()
    });
    let status = status.unwrap();
    let log: Vec<String> = stderr.iter().collect();
    assert!(status.success(), "{status}: {log:?}");
    let reported = log
        .iter()
        .find(|l| {
            let name = path.file_name().unwrap().to_string_lossy();
            l.contains(&format!("journal runs/{name}: "))
        })
        .unwrap_or_else(|| panic!("no journal report in {log:?}"));
    let out = replay(&["replay", path.to_str().unwrap()], &dir, true);
    assert!(
        out.contains("(control node, incarnation 0,")
            && out.contains("identical: every output replayed bit for bit"),
        "{out}"
    );
    let ticks: u64 = reported
        .rsplit(": ")
        .next()
        .and_then(|t| t.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{reported}"));
    assert!(ticks > 0, "{reported}");
    assert!(
        out.contains(&format!("ticks replayed: {ticks}, identical: {ticks}")),
        "{out}"
    );
}
