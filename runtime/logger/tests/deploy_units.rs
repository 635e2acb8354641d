//! The systemd units in `deploy/systemd/` can start: every `ExecStart=` command line is run
//! with `--check` (the dry run of `valhil node …` and `valhil-logger`: arguments and config
//! validated as at a start, nothing opened), with its paths mapped to this repository's
//! files: the binaries to the ones cargo built, `/etc/valhil/valhil.toml` to the file
//! `deploy/README.md` installs there, `/usr/local/lib/valhil/<script>` to `deploy/<script>`.
//! Lives in the logger crate, whose tests have both binaries.

use std::path::{Path, PathBuf};
use std::process::Command;

use valhil_tests::valhil_bin;

fn repo() -> PathBuf {
    // A test binary reused from a shared target dir must read this clone's files.
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
        .join("../..")
}

fn logger_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_valhil-logger"))
}

/// The repository file `deploy/README.md` installs as `/etc/valhil/valhil.toml`.
fn installed_config() -> PathBuf {
    let readme =
        std::fs::read_to_string(repo().join("deploy/README.md")).expect("deploy/README.md");
    let line = readme
        .lines()
        .find(|l| l.contains("install") && l.contains(" /etc/valhil/valhil.toml"))
        .expect("deploy/README.md installs /etc/valhil/valhil.toml");
    let src = line
        .split_whitespace()
        .find(|w| w.starts_with("deploy/") && w.ends_with(".toml"))
        .unwrap_or_else(|| panic!("which file is installed: {line}"));
    repo().join(src)
}

/// `ExecStart=` command lines of a unit, as words (the units quote nothing).
fn exec_starts(unit: &str) -> Vec<Vec<String>> {
    unit.lines()
        .filter_map(|l| l.trim().strip_prefix("ExecStart="))
        .filter(|c| !c.trim().is_empty())
        .map(|c| {
            assert!(
                !c.contains(['"', '\'', '$', '%']),
                "quoting, variables and specifiers are not mapped by this test: {c}"
            );
            c.split_whitespace().map(str::to_string).collect()
        })
        .collect()
}

/// Maps an installed path to this repository's file; `None` for one the test does not know.
fn map_path(word: &str, config: &Path) -> Option<PathBuf> {
    match word {
        "/usr/local/bin/valhil" => Some(valhil_bin()),
        "/usr/local/bin/valhil-logger" => Some(logger_bin()),
        "/etc/valhil/valhil.toml" => Some(config.to_path_buf()),
        w => w
            .strip_prefix("/usr/local/lib/valhil/")
            .map(|s| repo().join("deploy").join(s)),
    }
}

/// Runs one ExecStart line with `--check`; returns (success, stdout, stderr).
fn check(words: &[String], config: &Path) -> (bool, String, String) {
    let program = map_path(&words[0], config)
        .unwrap_or_else(|| panic!("unknown program {} in a unit", words[0]));
    let args: Vec<PathBuf> = words[1..]
        .iter()
        .map(|w| {
            if w.starts_with('/') {
                map_path(w, config).unwrap_or_else(|| panic!("unknown path {w} in a unit"))
            } else {
                PathBuf::from(w)
            }
        })
        .collect();
    let dir = std::env::temp_dir().join(format!("valhil-units-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = if program.extension().is_some_and(|e| e == "sh") {
        // A script is checked for syntax only (it changes network interfaces).
        assert!(program.exists(), "{} is missing", program.display());
        Command::new("bash").arg("-n").arg(&program).output()
    } else {
        Command::new(&program)
            .args(&args)
            .arg("--check")
            .current_dir(&dir)
            .output()
    }
    .unwrap_or_else(|e| panic!("running {}: {e}", program.display()));
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn units() -> Vec<(String, String)> {
    let dir = repo().join("deploy/systemd");
    let mut v: Vec<(String, String)> = std::fs::read_dir(&dir)
        .expect("deploy/systemd")
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "service"))
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read_to_string(&p).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

/// Every unit's command line passes its dry run with the installed config, and the README
/// installs and enables every unit and both binaries.
#[test]
fn every_unit_can_start_with_the_installed_config() {
    let config = installed_config();
    let units = units();
    assert!(units.len() >= 5, "{units:?}");
    let mut checked = 0;
    for (name, text) in &units {
        let lines = exec_starts(text);
        assert!(!lines.is_empty(), "{name} has no ExecStart=");
        for words in lines {
            let (ok, stdout, stderr) = check(&words, &config);
            assert!(ok, "{name}: `{}` --check failed: {stderr}", words.join(" "));
            if !words[0].ends_with(".sh") {
                assert!(stdout.contains("check passed"), "{name}: {stdout}");
            }
            checked += 1;
        }
    }
    assert!(checked >= units.len());
    let readme = std::fs::read_to_string(repo().join("deploy/README.md")).unwrap();
    for (name, _) in &units {
        assert!(
            readme.contains(name.as_str()),
            "deploy/README.md never names {name}"
        );
    }
    assert!(
        readme.contains("valhil valhil-logger /usr/local/bin/"),
        "deploy/README.md installs both binaries"
    );
}

/// The negative controls: what the units ran before (the logger as a node, and the shipped
/// defaults' empty prefix) fail their dry run, so the test above can fail.
#[test]
fn check_refuses_what_cannot_start() {
    let config = installed_config();
    let old_logger: Vec<String> =
        "/usr/local/bin/valhil node logger --config /etc/valhil/valhil.toml"
            .split_whitespace()
            .map(str::to_string)
            .collect();
    let (ok, _, stderr) = check(&old_logger, &config);
    assert!(!ok && stderr.contains("logger"), "{stderr}");

    let defaults = repo().join("deploy/valhil.toml");
    let control: Vec<String> =
        "/usr/local/bin/valhil node control --config /etc/valhil/valhil.toml"
            .split_whitespace()
            .map(str::to_string)
            .collect();
    let (ok, _, stderr) = check(&control, &defaults);
    assert!(!ok && stderr.contains("run.prefix"), "{stderr}");
    let logger: Vec<String> = "/usr/local/bin/valhil-logger --config /etc/valhil/valhil.toml"
        .split_whitespace()
        .map(str::to_string)
        .collect();
    let (ok, _, stderr) = check(&logger, &defaults);
    assert!(!ok && stderr.contains("run.prefix"), "{stderr}");

    // The plant node has nothing to run on the vehicle; the actuators need a pty for
    // emulated Tic boards.
    let plant: Vec<String> = "/usr/local/bin/valhil node plant --config /etc/valhil/valhil.toml"
        .split_whitespace()
        .map(str::to_string)
        .collect();
    let (ok, _, stderr) = check(&plant, &config);
    assert!(!ok && stderr.contains("run.simulated_plant"), "{stderr}");
    let sim = std::env::temp_dir().join(format!("valhil-units-sim-{}.toml", std::process::id()));
    std::fs::write(&sim, "[run]\nprefix = \"p\"\n").unwrap();
    let act: Vec<String> = "/usr/local/bin/valhil node actuators --config /etc/valhil/valhil.toml"
        .split_whitespace()
        .map(str::to_string)
        .collect();
    let (ok, _, stderr) = check(&act, &sim);
    assert!(!ok && stderr.contains("run.tic.ports"), "{stderr}");
    let _ = std::fs::remove_file(&sim);
}
