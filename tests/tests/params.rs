//! Live parameters of a real multi-process run (`valhil param`), observed from outside: the
//! tool's replies and exit statuses, the run's event log on stderr, the control and actuators
//! nodes' journals, a restarted control node, and `valhil replay`. The controller-level property (a
//! bumpless change that changes the response) is tested in the controllers crate
//! (`cascade::tests::a_retuned_roll_gain_changes_the_response_without_a_step`).

use std::path::{Path, PathBuf};

use valhil_core::journal::Journal;
use valhil_core::journal::replay::journal_config;
use valhil_tests::run::{
    Run, scratch, serial, unique, valhil, valhil_stdout, wait_for, write_config,
};

/// `valhil param ARGS --prefix P`: exit code, stdout and stderr.
fn param(prefix: &str, args: &[&str], dir: &Path) -> (Option<i32>, String, String) {
    let mut a = vec!["param", args[0], "--prefix", prefix];
    a.extend_from_slice(&args[1..]);
    let out = valhil(&a, dir);
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A hovering run: `list` and `get` answer, a roll gain set mid-flight is applied by the
/// control node and the watchdog's timeout by the actuators node (each event names the old and
/// the new value), refused keys and values say why with exit status 1; a control node and an
/// actuators node killed afterwards and restarted start with both changes (from the run
/// folder's `params.toml`); the first control incarnation's journal holds the changes, each at
/// one tick, and both journals replay to zero differences.
#[test]
fn a_gain_set_on_a_flying_run_acts_survives_a_restart_and_replays() {
    let _one = serial();
    let dir = scratch("params-live");
    let prefix = unique("prm");
    let cfg = write_config(
        &dir,
        "p.toml",
        &format!(
            "[run]\nprefix = '{prefix}'\npayload_kg = 0.5\nauto_arm = true\nsimulated_plant = true\n\
             restart = 'on_failure'\nstop_on_crash = false\njournal = true\n[run.tic]\nports = ['emulated']\n\
             [mission]\naltitude_m = 2.0\nwaypoints_m = [[0.0, 0.0]]\nhold_s = 60.0\n"
        ),
    );
    let mut run = Run::builder(&dir)
        .args(["--duration", "60"])
        .bus(&format!("shm:{prefix}"))
        .config(&cfg)
        .spawn();
    wait_for("the run to answer valhil param", || {
        param(&prefix, &["get", "control.val.roll.kp"], &dir).0 == Some(0)
    });
    let (code, out, err) = param(&prefix, &["list"], &dir);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(out.lines().count(), 18, "{out}");
    let roll = out
        .lines()
        .find(|l| l.starts_with("control.val.roll.kp "))
        .unwrap_or_else(|| panic!("{out}"));
    assert!(
        roll.contains("= 6 ") && roll.contains("[0, 10000]") && roll.ends_with("(control)"),
        "{roll}"
    );
    assert!(
        out.contains("control.max_tilt_rad") && out.contains("[0.001, 1.57] rad"),
        "{out}"
    );
    assert!(!out.contains("control.standard."), "{out}");
    for (key, node) in [
        ("mission.path_speed_m_s", "(control)"),
        ("run.watchdog_timeout_s", "(actuators)"),
    ] {
        assert!(
            out.lines()
                .any(|l| l.starts_with(&format!("{key} ")) && l.ends_with(node)),
            "{key}: {out}"
        );
    }
    wait_for("the vehicle to arm", || run.log_has("] Info: armed"));

    let (code, out, err) = param(&prefix, &["set", "control.val.roll.kp", "9"], &dir);
    assert_eq!(code, Some(0), "{err}");
    assert!(out.starts_with("control.val.roll.kp: 6 -> 9 at "), "{out}");
    wait_for("the control node to apply the change", || {
        run.log_has("[control] Info: param control.val.roll.kp: 6 -> 9 at tick ")
    });
    let (code, out, _) = param(&prefix, &["get", "control.val.roll.kp"], &dir);
    assert_eq!((code, out.trim()), (Some(0), "control.val.roll.kp = 9"));
    let (code, out, err) = param(&prefix, &["set", "run.watchdog_timeout_s", "0.2"], &dir);
    assert_eq!(code, Some(0), "{err}");
    assert!(
        out.starts_with("run.watchdog_timeout_s: 0.05 -> 0.2 at ")
            && out.contains("the actuators node applies it"),
        "{out}"
    );
    wait_for("the actuators node to apply the change", || {
        run.log_has("[actuators] Info: param run.watchdog_timeout_s: 0.05 -> 0.2 at tick ")
    });
    for (args, why) in [
        (
            &["set", "control.standard.roll.kp", "1"][..],
            "flies the val airframe",
        ),
        (
            &["set", "run.rates.control_hz", "500"][..],
            "cannot change while the run flies",
        ),
        (
            &["set", "control.val.roll.kp", "1e9"][..],
            "outside [0, 10000]",
        ),
        (
            &["set", "control.val.roll.kq", "1"][..],
            "not a live parameter",
        ),
    ] {
        let (code, _, err) = param(&prefix, args, &dir);
        assert_eq!(code, Some(1), "{args:?}: {err}");
        assert!(err.contains(why), "{args:?}: {err}");
    }
    let (code, _, err) = param("nosuchrun", &["get", "control.val.roll.kp"], &dir);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("no reply"), "{err}");

    // A control node and an actuators node killed now are restarted with both changes.
    for node in ["control", "actuators"] {
        let inject = valhil(
            &["inject", "--prefix", prefix.as_str(), "node_kill", node],
            &dir,
        );
        assert!(
            inject.status.success(),
            "{}",
            String::from_utf8_lossy(&inject.stderr)
        );
        wait_for(
            &format!("the restarted {node} node to apply the run's changes"),
            || {
                run.log_has(&format!(
                    "[{node}] Info: 2 live parameter changes of this run applied from "
                ))
            },
        );
    }
    let f = run.finish();
    let s = f.summary();
    let all: Vec<PathBuf> = s["journals"]
        .as_array()
        .unwrap_or_else(|| panic!("{s}"))
        .iter()
        .map(|j| PathBuf::from(j.as_str().unwrap()))
        .collect();
    let of = |node: &str| -> Vec<PathBuf> {
        all.iter()
            .filter(|p| {
                p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with(&format!("{node}-")))
            })
            .cloned()
            .collect()
    };
    let journals = of("control");
    assert_eq!(journals.len(), 2, "{s}");
    // The actuators journal the watchdog change with the tick's inputs too: the killed
    // incarnation's journal holds it, and replays identically as far as it goes.
    let actuators = of("actuators");
    assert!(!actuators.is_empty(), "{s}");
    let a = valhil_core::journal::ActuatorsJournal::open_with(&actuators[0], true).unwrap();
    let watchdog: Vec<f64> = a
        .records
        .iter()
        .filter_map(|r| {
            r.input
                .param
                .filter(|p| p.key() == "run.watchdog_timeout_s")
        })
        .map(|p| p.value)
        .collect();
    assert_eq!(watchdog, vec![0.2], "{}", actuators[0].display());
    let out = valhil_stdout(
        &[
            "replay",
            actuators[0].to_str().unwrap(),
            "--allow-incomplete",
        ],
        &dir,
        true,
    );
    assert!(out.contains("identical: every output"), "{out}");
    // The killed incarnation's journal was never closed: incomplete, read as such.
    let first = Journal::open_with(&journals[0], true).unwrap();
    let changes: Vec<(String, f64)> = first
        .records
        .iter()
        .filter_map(|r| r.input.param.map(|p| (p.key().to_string(), p.value)))
        .collect();
    assert_eq!(
        changes,
        vec![
            ("control.val.roll.kp".to_string(), 9.0),
            ("run.watchdog_timeout_s".to_string(), 0.2)
        ]
    );
    let second = Journal::open(&journals[1]).unwrap();
    assert_eq!(journal_config(&second).unwrap().control.val.roll.kp, 9.0);
    for (j, flag) in journals.iter().zip([Some("--allow-incomplete"), None]) {
        let mut args = vec!["replay", j.to_str().unwrap()];
        args.extend(flag);
        let out = valhil_stdout(&args, &dir, true);
        assert!(out.contains("identical"), "{out}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// Without `--duration` a run lasts as long as its mission may (take-off timeout, path and
/// hold, plus 10 s), and ends when the mission does. A path speed lowered in flight lengthens
/// the path, and the run waits for it: at the config's 0.5 m/s over 1 m the limit is
/// 6 + 2 + 0.5 + 10 = 18.5 s, and at 0.06 m/s, set during the take-off (the path starts 6 s
/// after arming; the change took about 3 s to arrive here), the path alone takes 16.7 s.
/// Seen on the `setpoint` stream while the run flies: the mission reaches its end (phase
/// `done`) before the run ends, later than the start limit, which a run that kept it would
/// have cut off.
#[test]
fn a_lowered_path_speed_lengthens_a_run_without_duration() {
    use valhil_core::ipc::samples::{PhaseCode, SetpointSample};
    use valhil_core::ipc::services::{ServiceSet, Stream};

    let _one = serial();
    let dir = scratch("params-speed");
    let prefix = unique("prs");
    let cfg = write_config(
        &dir,
        "p.toml",
        &format!(
            "[run]\nprefix = '{prefix}'\npayload_kg = 0.5\nauto_arm = true\nsimulated_plant = true\n\
             [run.tic]\nports = ['emulated']\n\
             [mission]\naltitude_m = 1.0\ntakeoff_timeout_s = 6.0\nwaypoints_m = [[0.0, 0.0], [1.0, 0.0]]\n\
             path_speed_m_s = 0.5\nhold_s = 0.5\n"
        ),
    );
    let mut run = Run::builder(&dir)
        .bus(&format!("shm:{prefix}"))
        .config(&cfg)
        .spawn();
    wait_for("the run to answer valhil param", || {
        param(&prefix, &["get", "mission.path_speed_m_s"], &dir).0 == Some(0)
    });
    let services = ServiceSet::builder()
        .prefix(&prefix)
        .node_name("params-test")
        .build()
        .expect("the run's services");
    let mut setpoints = services
        .subscriber::<SetpointSample>(Stream::Setpoint)
        .expect("a setpoint subscriber");
    let (code, out, err) = param(&prefix, &["set", "mission.path_speed_m_s", "0.06"], &dir);
    assert_eq!(code, Some(0), "{err}");
    assert!(out.contains("the control node applies it"), "{out}");
    wait_for("the control node to apply the change", || {
        run.log_has("[control] Info: param mission.path_speed_m_s: 0.5 -> 0.06 at tick ")
    });
    let mut done = false;
    wait_for("the mission's end or the run's", || {
        let _ = setpoints.drain(|sp| {
            done |= PhaseCode::from_code(sp.phase) == Some(PhaseCode::Done);
        });
        done || run.ended()
    });
    assert!(done, "the run ended before its mission: {}", run.text());
    let f = run.wait();
    assert_eq!(f.code, Some(0), "{}", f.stderr);
    let s = f.summary();
    let d = s["duration_s"].as_f64().unwrap_or(0.0);
    assert!(
        d > 18.5,
        "the mission outlasted the start limit: {d} s: {s}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
