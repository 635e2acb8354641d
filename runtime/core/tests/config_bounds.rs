//! Every numeric config key has a range checked at load time: random values (NaN, infinities,
//! huge, tiny, negative) fed to every key through the loader give either a clean error naming
//! the key or a config whose durations and allocations are bounded; the ranges are documented
//! next to each key in `deploy/valhil.toml`.

use proptest::prelude::*;
use valhil_core::config::Config;
use valhil_core::config::bounds::{check_bounded, numeric_values, range_of};

/// The key path without array indices (`mission.waypoints_m[1][0]` -> `mission.waypoints_m`).
fn strip_indices(path: &str) -> String {
    let mut out = String::new();
    let mut depth = 0usize;
    for c in path.chars() {
        match c {
            '[' => depth += 1,
            ']' => depth = depth.saturating_sub(1),
            c if depth == 0 => out.push(c),
            _ => {}
        }
    }
    out
}

/// Every numeric key of the config: those the defaults hold, and the optional ones.
fn numeric_keys() -> Vec<(String, bool)> {
    let defaults = toml::Value::try_from(Config::default()).unwrap();
    let mut keys: Vec<(String, bool)> = numeric_values(&Config::default())
        .unwrap()
        .into_iter()
        .map(|(k, _)| {
            let is_int = matches!(lookup(&defaults, &k), Some(toml::Value::Integer(_)));
            (k, is_int)
        })
        .collect();
    for node in ["plant", "sensors", "control", "actuators"] {
        keys.push((format!("run.realtime.{node}.sched_fifo_priority"), true));
        keys.push((format!("run.realtime.{node}.timer_slack_ns"), true));
    }
    keys
}

/// Splits `a.b[1][0]` into segments `a`, `b`, `[1]`, `[0]`.
fn segments(path: &str) -> Vec<String> {
    let mut out = Vec::new();
    for part in path.split('.') {
        let mut rest = part;
        if let Some(i) = rest.find('[') {
            out.push(rest[..i].to_string());
            rest = &rest[i..];
            while let Some(end) = rest.find(']') {
                out.push(rest[..=end].to_string());
                rest = &rest[end + 1..];
            }
        } else {
            out.push(rest.to_string());
        }
    }
    out
}

fn lookup<'a>(v: &'a toml::Value, path: &str) -> Option<&'a toml::Value> {
    let mut cur = v;
    for s in segments(path) {
        cur = match s.strip_prefix('[').and_then(|s| s.strip_suffix(']')) {
            Some(i) => cur.as_array()?.get(i.parse::<usize>().ok()?)?,
            None => cur.as_table()?.get(&s)?,
        };
    }
    Some(cur)
}

/// The default config as TOML with the key at `path` set to `value`.
fn with_value(path: &str, value: toml::Value) -> String {
    let mut doc = toml::Value::try_from(Config::default()).unwrap();
    let segs = segments(path);
    let mut cur = &mut doc;
    for (n, s) in segs.iter().enumerate() {
        let last = n + 1 == segs.len();
        let next = match s.strip_prefix('[').and_then(|s| s.strip_suffix(']')) {
            Some(i) => {
                let i: usize = i.parse().unwrap();
                &mut cur.as_array_mut().unwrap()[i]
            }
            None => {
                let t = cur.as_table_mut().unwrap();
                if last {
                    t.insert(s.clone(), value.clone());
                    break;
                }
                t.get_mut(s).unwrap()
            }
        };
        if last {
            *next = value.clone();
            break;
        }
        cur = next;
    }
    toml::to_string(&doc).unwrap()
}

fn float_value() -> impl Strategy<Value = f64> {
    prop_oneof![
        Just(f64::NAN),
        Just(f64::INFINITY),
        Just(f64::NEG_INFINITY),
        Just(1e300),
        Just(-1e300),
        Just(1e-300),
        Just(-1e-300),
        Just(0.0),
        Just(-1.0),
        Just(1e10),
        -1e4..1e4f64,
        -2.0..2.0f64,
        any::<f64>(),
    ]
}

fn int_value() -> impl Strategy<Value = i64> {
    prop_oneof![
        Just(i64::MAX),
        Just(i64::MIN),
        Just(-1),
        Just(0),
        Just(1),
        Just(u32::MAX as i64 + 1),
        0..300i64,
        any::<i64>(),
    ]
}

#[test]
fn every_numeric_key_has_a_range_and_the_defaults_are_in_it() {
    for (k, _) in numeric_keys() {
        let r = range_of(&k).unwrap_or_else(|| panic!("no range for `{k}`"));
        if let Some((_, v)) = numeric_values(&Config::default())
            .unwrap()
            .into_iter()
            .find(|(p, _)| *p == k)
        {
            assert!(r.contains(v), "default of `{k}` = {v} outside {}", r.text());
        }
    }
}

#[test]
fn the_found_values_give_errors_naming_key_value_and_range() {
    for (text, key, shown) in [
        (
            "[run]\nrestart_delay_s = 1e300\n",
            "run.restart_delay_s",
            "[0, 60] s",
        ),
        (
            "[run]\nwatchdog_timeout_s = 1e10\n",
            "run.watchdog_timeout_s",
            "[0.001, 10] s",
        ),
        (
            "[run.tic]\nresponse_timeout_ms = 9223372036854775807\n",
            "run.tic.response_timeout_ms",
            "[1, 10000] ms",
        ),
        (
            "[plant.sensors]\ndelay_s = 1e9\n",
            "plant.sensors.delay_s",
            "[0, 1] s",
        ),
        (
            "[mission]\nwaypoints_m = [[0.0, 0.0], [1e9, 0.0]]\n",
            "mission.waypoints_m[1][0]",
            "[-10000, 10000] m",
        ),
        (
            "[control.val.roll]\nkp = nan\n",
            "control.val.roll.kp",
            "[0, 10000]",
        ),
        (
            "[run.realtime.control]\ntimer_slack_ns = 0\n",
            "run.realtime.control.timer_slack_ns",
            "[1, 1e9] ns",
        ),
    ] {
        let e = Config::from_toml_str(text, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("x.toml") && e.contains(&format!("`{key}`")) && e.contains(shown),
            "{text:?}: {e}"
        );
    }
    // Across keys: a path too long for its speed, a Tic step range outside i32.
    let e = Config::from_toml_str(
        "[mission]\npath_speed_m_s = 0.01\nwaypoints_m = [[0.0, 0.0], [10000.0, 0.0]]\n",
        "x.toml",
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("mission.path_speed_m_s") && e.contains("86400"),
        "{e}"
    );
    let e = Config::from_toml_str(
        "[run.tic]\nsteps_per_m = 1e9\nzero_offset_steps = 2147483647\n",
        "x.toml",
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("run.tic.zero_offset_steps") && e.contains("i32"),
        "{e}"
    );
}

#[test]
fn one_prefix_rule_for_config_and_services() {
    use valhil_core::ipc::services::validate_prefix;
    for p in [
        "run-1",
        "a_b",
        "a/b",
        "x".repeat(49).as_str(),
        "ünï",
        "ok42",
    ] {
        let text = format!("[run]\nprefix = \"{p}\"\n");
        let cfg = Config::from_toml_str(&text, "p.toml");
        assert_eq!(
            cfg.is_ok(),
            validate_prefix(p).is_ok(),
            "prefix {p:?}: config says {cfg:?}"
        );
        if let Err(e) = cfg {
            assert!(e.to_string().contains("run.prefix"), "{e}");
        }
    }
    // Empty: the supervisor's `run<pid>`.
    assert!(Config::from_toml_str("[run]\nprefix = \"\"\n", "p.toml").is_ok());
}

#[test]
fn ranges_are_documented_next_to_each_key_in_deploy_valhil_toml() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/valhil.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let mut table = String::new();
    let mut documented = std::collections::BTreeSet::new();
    for line in text.lines() {
        let t = line.trim();
        if let Some(h) = t.strip_prefix('[').and_then(|h| h.strip_suffix(']'))
            && !t.starts_with("[[")
        {
            table = h.to_string();
            continue;
        }
        let t = t.trim_start_matches("# ");
        let Some((k, _)) = t.split_once(" = ") else {
            continue;
        };
        if !k.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') || line.starts_with(' ') {
            continue;
        }
        let key = format!("{table}.{k}");
        if let Some(r) = range_of(&key) {
            assert!(
                line.contains(&format!("# {}", r.text())),
                "deploy/valhil.toml: `{key}` should say its range `# {}`: {line:?}",
                r.text()
            );
            documented.insert(key);
        }
    }
    for (k, _) in numeric_keys() {
        let k = strip_indices(&k);
        assert!(
            documented.contains(&k),
            "deploy/valhil.toml does not document `{k}`"
        );
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    /// Any value for any one numeric key: a clean error naming the key (or, for a conflict
    /// between keys, its name), or a config whose every duration and allocation is bounded.
    #[test]
    fn any_value_of_any_key_is_refused_by_name_or_bounded(
        pick in any::<prop::sample::Index>(),
        f in float_value(),
        i in int_value(),
        as_float in proptest::bool::weighted(0.2),
    ) {
        let keys = numeric_keys();
        let (key, is_int) = &keys[pick.index(keys.len())];
        let value = if *is_int && !as_float {
            toml::Value::Integer(i)
        } else {
            toml::Value::Float(f)
        };
        let text = with_value(key, value.clone());
        match Config::from_toml_str(&text, "prop.toml") {
            Ok(cfg) => {
                if let Err(e) = check_bounded(&cfg) {
                    return Err(TestCaseError::fail(format!("`{key}` = {value}: loaded but {e}")));
                }
            }
            Err(e) => {
                let e = e.to_string();
                let name = strip_indices(key);
                let last = name.rsplit('.').next().unwrap_or_default();
                prop_assert!(
                    e.contains("prop.toml") && (e.contains(&name) || e.contains(last)),
                    "`{}` = {}: the error does not name the key: {}", key, value, e
                );
            }
        }
    }
}
