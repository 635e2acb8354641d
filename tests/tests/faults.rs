//! Faults in real multi-process runs, observed from outside the code that injects them: the
//! CAN traffic the supervisor's watcher logged (candump), the run's summary and event list,
//! `valhil run`'s and `valhil test`'s exit statuses and reports.
//!
//! The device-level behaviour of each kind is tested where the devices live (drivers/tests:
//! esc_faults, sensor_faults, the Tic emulator's fault tests, can::faulty); the scenario
//! library (tests/scenarios, run by the test command) shows each kind's effect on the whole
//! stack.

use std::collections::BTreeMap;
use std::path::Path;

use valhil_drivers::can::candump::read_log;
use valhil_drivers::can::faulty::frame_type_and_source;
use valhil_tests::run::{Run, scratch, serial, unique, valhil, valhil_stdout, write_config};

/// A short hover of run `prefix` at 2.5 kg.
fn hover(prefix: &str) -> String {
    format!(
        "[run]\nprefix = '{prefix}'\npayload_kg = 0.5\nauto_arm = true\nsimulated_plant = true\n\
         [run.tic]\nports = ['emulated']\n\
         [mission]\naltitude_m = 2.0\nwaypoints_m = [[0.0, 0.0]]\nhold_s = 4.0\n"
    )
}

/// `valhil inject --prefix P ARGS`: exit code, stdout and stderr.
fn inject(prefix: &str, args: &[&str], dir: &Path) -> (Option<i32>, String, String) {
    let mut a = vec!["inject", "--prefix", prefix];
    a.extend_from_slice(args);
    let out = valhil(&a, dir);
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Frames per source node in a candump log.
fn frames_by_source(path: &Path) -> BTreeMap<u8, u64> {
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut by = BTreeMap::new();
    for l in read_log(std::io::BufReader::new(f)).unwrap() {
        let (_, src) = frame_type_and_source(l.frame.id());
        *by.entry(src).or_insert(0) += 1;
    }
    by
}

/// `[[faults]]` of a config act on the wire of a real run, from its start: with `esc_silent`
/// on ESC 2 the bus carries no frame from node 2 at all, while nodes 1, 3 and 4 report; with
/// `can_drop` of probability 0.3 on node 3's frames, node 3's frame count is 0.7 of node 4's
/// (which sends the same messages at the same rates) within five binomial standard deviations.
/// Both faults are listed in the summary with their parameters, started within the first
/// second of the run, and the arming is refused (ESC 2 is lost).
#[test]
fn config_faults_reach_the_wire_of_a_run() {
    let _one = serial();
    let dir = scratch("faults-wire");
    let prefix = unique("fwire");
    let cfg = write_config(
        &dir,
        "f.toml",
        &format!(
            "{}[[faults]]\nkind = 'esc_silent'\ntarget = 'esc2'\n\
             [[faults]]\nkind = 'can_drop'\nprobability = 0.3\nsource_nodes = [3]\n",
            hover(&prefix)
        ),
    );
    let done = Run::builder(&dir)
        .args(["--duration", "4"])
        .bus(&format!("shm:{prefix}"))
        .config(&cfg)
        .output();
    let s = done.summary();
    let faults = s["faults"].as_array().unwrap();
    let texts: Vec<&str> = faults
        .iter()
        .map(|f| f["fault"].as_str().unwrap())
        .collect();
    assert_eq!(
        texts,
        [
            "esc_silent esc2",
            "can_drop bus probability=0.3 source_nodes=[3]"
        ],
        "{s}"
    );
    for f in faults {
        assert!(f["start_s"].as_f64().unwrap() < 1.0, "{f}");
        assert!(f["end_s"].is_null(), "{f}");
    }
    let events = s["events"].as_array().unwrap();
    assert!(
        events
            .iter()
            .any(|e| e["code"] == "arm_refused" && e["text"].as_str().unwrap().contains("ESC")),
        "{}",
        done.stderr
    );
    let by = frames_by_source(Path::new(s["candump"].as_str().unwrap()));
    assert_eq!(
        by.get(&2),
        None,
        "no frame from the silent ESC's node: {by:?}"
    );
    for n in [1, 4] {
        assert!(
            by.get(&n).copied().unwrap_or(0) > 300,
            "node {n} reports: {by:?}"
        );
    }
    let (k, n) = (by.get(&3).copied().unwrap_or(0) as f64, by[&4] as f64);
    let sd = (n * 0.3 * 0.7).sqrt();
    assert!(
        (k - 0.7 * n).abs() <= 5.0 * sd + 4.0,
        "node 3 sent {k} frames against node 4's {n}: not 0.7 of them"
    );
}

/// A fault the run cannot apply is refused before any node starts, naming the key: an ESC
/// this vehicle does not have, and a Tic board that is hardware.
#[test]
fn faults_a_run_cannot_apply_refuse_it() {
    let dir = scratch("faults-refused");
    for (fault, needle) in [
        (
            "kind = 'esc_silent'\ntarget = 'esc7'",
            "faults[0].target`: `esc7` is not one of esc1..esc4",
        ),
        (
            "kind = 'tic_stall'\ntarget = 'tic2'",
            "tic2 is not an emulated board",
        ),
        (
            "kind = 'can_drop'\nprobability = 1.5",
            "faults[0].probability`: must be in [0, 1]",
        ),
    ] {
        let tic = if fault.contains("tic") {
            "[run.tic]\nports = ['/dev/null', '/dev/null', '/dev/null', '/dev/null']\n"
        } else {
            ""
        };
        let cfg = write_config(&dir, "bad.toml", &format!("{tic}[[faults]]\n{fault}\n"));
        let out = valhil(
            &["run", "--config", cfg.to_str().unwrap(), "--no-logger"],
            &dir,
        );
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{fault}: {err}");
        assert!(err.contains(needle), "{fault}: `{needle}` in {err}");
    }
}

/// `valhil test` runs scenarios as real runs and reports per expectation, with exit status
/// and JUnit XML: a passing scenario and a documented known weakness that still fails keep it
/// at 0; a known weakness whose expectations all pass turns it to 1 (XPASS: update the
/// scenario); an invalid scenario file is exit 2, naming the file and the key.
#[test]
fn valhil_test_judges_scenarios_and_writes_junit() {
    let _one = serial();
    let dir = scratch("faults-scenarios");
    let sc = dir.join("scen");
    std::fs::create_dir_all(&sc).unwrap();
    // One silent ESC: the failsafe has one possible reason. (A bus-off, used here before,
    // also cuts the AHRS frames, so the command watchdog and the ESC timeout trip about 200 ms
    // after it within a few ms of each other, on either schedule: a race, which once made
    // this test fail with `command_timeout`.) At 1.5 s: after the actuators' 1 s ESC grace.
    let base = "[config.run]\npayload_kg = 0.5\n[config.mission]\naltitude_m = 1.0\nwaypoints_m = [[0.0, 0.0]]\nhold_s = 1.0\n";
    std::fs::write(
        sc.join("a-esc-silent.toml"),
        format!(
            "title = 'ESC 2 silent from 1.5 s'\nduration_s = 3.0\n{base}[[faults]]\nkind = 'esc_silent'\ntarget = 'esc2'\nat_s = 1.5\n\
             [expect]\nevents = ['fault_start']\nfailsafe = 'esc_lost'\nfailsafe_within_ms = 500\n"
        ),
    )
    .unwrap();
    std::fs::write(
        sc.join("b-weak.toml"),
        format!(
            "title = 'expected to fail'\nknown_weakness = 'no failsafe on a silent ESC (not true)'\nduration_s = 3.0\n{base}\
             [[faults]]\nkind = 'esc_silent'\ntarget = 'esc2'\nat_s = 1.5\n[expect]\nfailsafe = 'none'\n"
        ),
    )
    .unwrap();
    let junit = dir.join("j.xml");
    let out = valhil(
        &[
            "test",
            sc.to_str().unwrap(),
            "--junit",
            junit.to_str().unwrap(),
            "--out",
            dir.join("out").to_str().unwrap(),
        ],
        &dir,
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("PASS  a-esc-silent"), "{text}");
    assert!(
        text.contains("ok   failsafe = esc_lost: esc_lost at"),
        "{text}"
    );
    assert!(text.contains("XFAIL b-weak"), "{text}");
    assert!(text.contains("FAIL failsafe = none: esc_lost at"), "{text}");
    let x = std::fs::read_to_string(&junit).unwrap();
    assert!(
        x.contains("tests=\"4\" failures=\"0\" errors=\"0\" skipped=\"1\""),
        "{x}"
    );
    // The weakness "fixed": every expectation passes, the command turns red.
    std::fs::write(
        sc.join("b-weak.toml"),
        format!(
            "title = 'expected to fail'\nknown_weakness = 'stale'\nduration_s = 3.0\n{base}\
             [[faults]]\nkind = 'esc_silent'\ntarget = 'esc2'\nat_s = 1.5\n[expect]\nfailsafe = 'esc_lost'\n"
        ),
    )
    .unwrap();
    let out = valhil(
        &[
            "test",
            sc.join("b-weak.toml").to_str().unwrap(),
            "--out",
            dir.join("out").to_str().unwrap(),
        ],
        &dir,
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{text}");
    assert!(text.contains("XPASS b-weak"), "{text}");
    // An invalid scenario: exit 2, naming the file and the key.
    std::fs::write(
        sc.join("c-bad.toml"),
        "title = 'x'\n[expect]\ncrashd = false\n",
    )
    .unwrap();
    let out = valhil(&["test", sc.join("c-bad.toml").to_str().unwrap()], &dir);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("c-bad.toml") && err.contains("crashd"),
        "{err}"
    );
}

/// `valhil inject` on a live run: the run applies a fault (the plant reports its start), refuses
/// a second fault on the same target naming the one it has, and `--clear` ends it (the plant
/// reports its end); bad arguments are refused before anything is sent (exit 2, naming the
/// key), and a prefix no run serves is exit 2 too. The plant journals the injection and the
/// clear, and its replay applies them at the same ticks.
#[test]
fn valhil_inject_applies_refuses_and_clears_on_a_live_run() {
    let _one = serial();
    let dir = scratch("faults-inject");
    let prefix = unique("finj");
    let cfg = write_config(
        &dir,
        "f.toml",
        &hover(&prefix)
            .replace("hold_s = 4.0", "hold_s = 60.0")
            .replace("auto_arm = true", "auto_arm = true\njournal = true"),
    );
    let mut run = Run::builder(&dir)
        .args(["--duration", "60"])
        .bus(&format!("shm:{prefix}"))
        .config(&cfg)
        .spawn();
    let inject = |args: &[&str]| inject(&prefix, args, &dir);
    // The run answers once its supervisor serves (a clear changes nothing yet).
    valhil_tests::run::wait_for("the run to answer valhil inject", || {
        inject(&["--clear"]).0 == Some(0)
    });
    let (code, out, err) = inject(&["esc_silent", "esc2"]);
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.starts_with("applied: esc_silent esc2 at "), "{out}");
    let (code, _, err) = inject(&["esc_reboot", "esc2", "down_s=0.1"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("refused: esc2 already has esc_silent"),
        "{err}"
    );
    let (code, _, err) = inject(&["tic_stall", "tic9"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("inject.target") && err.contains("tic9"),
        "{err}"
    );
    let (code, _, err) = inject(&["can_drop", "probability=2"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("inject.probability"), "{err}");
    valhil_tests::run::wait_for("the plant to report the fault's start", || {
        run.log_has("[plant] Warn: esc_silent esc2")
    });
    let (code, out, err) = inject(&["--clear"]);
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.contains("1 active faults ended"), "{out}");
    valhil_tests::run::wait_for("the plant to report the fault's end", || {
        run.log_has("[plant] Info: esc_silent esc2")
    });
    run.signal(libc::SIGINT);
    let s = run.wait().summary();
    let f = &s["faults"][0];
    assert_eq!(f["fault"], "esc_silent esc2", "{s}");
    assert!(
        f["end_s"].as_f64().unwrap() > f["start_s"].as_f64().unwrap(),
        "{f}"
    );
    // The plant journaled the live injection and the clear as its inputs, and its replay
    // applies them at the recorded ticks: every output (the ESC 2 status frames that stopped
    // and came back among them) identical.
    let plant = std::path::PathBuf::from(s["run_dir"].as_str().unwrap()).join("plant-1.journal");
    let j = valhil_core::journal::PlantJournal::open(&plant).unwrap();
    let commands: usize = j.records.iter().map(|r| r.input.len()).sum();
    assert!(commands >= 2, "{commands} live fault commands journaled");
    let out = valhil_stdout(&["replay", plant.to_str().unwrap()], &dir, true);
    assert!(out.contains("identical: every output"), "{out}");
    let (code, _, err) = {
        let out = valhil(&["inject", "--prefix", "nosuchrun", "--clear"], &dir);
        (
            out.status.code(),
            (),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("no reply"), "{err}");
}

/// A plant restarted in the middle of a run applies again every fault injected before (not
/// only the last one forwarded), from the run's fault file, which lists them all: two faults
/// injected, then the plant killed (`node_kill`) and restarted (`restart = "on_failure"`);
/// both faults start again in the new plant, and `faults.toml` in the run folder has the three.
#[test]
fn a_restarted_plant_applies_every_injected_fault_again() {
    let _one = serial();
    let dir = scratch("faults-restart");
    let prefix = unique("frst");
    let cfg = write_config(
        &dir,
        "f.toml",
        &hover(&prefix)
            .replace("hold_s = 4.0", "hold_s = 60.0")
            .replace(
                "[run]\n",
                "[run]\nrestart = 'on_failure'\nstop_on_crash = false\n",
            ),
    );
    let mut run = Run::builder(&dir)
        .args(["--duration", "60"])
        .bus(&format!("shm:{prefix}"))
        .config(&cfg)
        .spawn();
    let inject = |args: &[&str]| inject(&prefix, args, &dir);
    valhil_tests::run::wait_for("the run to answer valhil inject", || {
        inject(&["--clear"]).0 == Some(0)
    });
    let silent = "[plant] Warn: esc_silent esc2";
    let noise = "[plant] Warn: sensor_noise ahrs";
    for (args, line) in [
        (&["esc_silent", "esc2"][..], silent),
        (&["sensor_noise", "ahrs", "sigma=0.01"][..], noise),
    ] {
        let (code, out, err) = inject(args);
        assert_eq!(code, Some(0), "{out}{err}");
        valhil_tests::run::wait_for("the plant to report the fault's start", || {
            run.log_has(line)
        });
    }
    let (code, out, err) = inject(&["node_kill", "plant"]);
    assert_eq!(code, Some(0), "{out}{err}");
    let count = |run: &mut Run, line: &str| run.text().matches(line).count();
    valhil_tests::run::wait_for("the restarted plant to start both faults again", || {
        count(&mut run, silent) >= 2 && count(&mut run, noise) >= 2
    });
    let f = run.finish();
    let s = f.summary();
    assert!(s["restarts"].as_u64().unwrap() >= 1, "{s}");
    let file = std::path::Path::new(s["run_dir"].as_str().unwrap()).join("faults.toml");
    let kinds: Vec<String> = valhil_core::faults::read_run_faults(&file)
        .unwrap()
        .iter()
        .map(|f| f.describe())
        .collect();
    assert_eq!(
        kinds,
        vec![
            "esc_silent esc2",
            "sensor_noise ahrs sigma=0.01",
            "node_kill plant"
        ],
        "{}",
        f.stderr
    );
    std::fs::remove_dir_all(&dir).ok();
}
