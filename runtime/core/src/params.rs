//! Live parameters: the config keys a run can change while it flies (`valhil param`).
//!
//! | keys | unit | node |
//! |---|---|---|
//! | `control.altitude.{kp,ki,kd}` | see [`crate::config::bounds::RANGES`] | control |
//! | `control.position.{kp,ki,kd}` | | control |
//! | `control.<airframe>.{roll,pitch,yaw}.{kp,ki,kd}` (the run's airframe only) | | control |
//! | `control.max_tilt_rad` | rad | control |
//! | `mission.path_speed_m_s` | m/s | control (the reference goes on from where it was: [`valhil_controllers::mission::Mission::set_path_speed`]) |
//! | `run.watchdog_timeout_s` | s | actuators (from its next tick) |
//!
//! Each key has the type (a number), the unit and the range the config loader checks
//! ([`crate::config::bounds::range_of`]), and a value is checked as a whole config would be:
//! [`set`] returns the changed config only when it loads ([`Config::validate`]). A key that is
//! not in the table is refused with the reason: not a key at all, a key of the other airframe
//! (it does not act on this run's controller), or a key that cannot change while the run flies
//! (the airframe, the bus, the rates, the mass: everything else).
//!
//! How a change travels: `valhil param set` asks the run's supervisor (the `param`
//! request-response service, [`crate::ipc::param`]); the supervisor checks it with [`set`],
//! records it in the run folder (`params.toml`, for a control node restarted later) and
//! forwards it on the `params` stream; the node the key belongs to ([`node_of`]) applies it at
//! its next tick boundary and reports an event with the old and the new value (the others
//! ignore it). The control node applies gains bumplessly
//! ([`valhil_controllers::cascade::FlightController::retune`]); the control and the actuators
//! nodes journal every change with the tick's inputs, so `valhil replay` re-applies it at the
//! same tick. A node started into the run later (a restart) applies the run's
//! changes from `params.toml` before its first tick ([`crate::nodes::NodeContext::live_params`]).
//!
//! Not live: the waypoints, the rates, the airframe and everything else a node sizes itself
//! by. The fault knobs are the faults' own (`valhil inject` sets and clears them in flight).
//!
//! ```
//! use valhil_core::config::Config;
//! use valhil_core::params;
//! let cfg = Config::default();
//! let tuned = params::set(&cfg, "control.val.roll.kp", 9.0).unwrap();
//! assert_eq!(params::get(&tuned, "control.val.roll.kp").unwrap(), 9.0);
//! let e = params::set(&cfg, "control.val.roll.kp", -1.0).unwrap_err();
//! assert!(e.to_string().contains("outside [0, 10000]"), "{e}");
//! let e = params::set(&cfg, "run.bus", 1.0).unwrap_err();
//! assert!(e.to_string().contains("cannot change while the run flies"), "{e}");
//! ```

use std::path::Path;

use valhil_controllers::cascade::ControlConfig;
use valhil_controllers::pid::PidConfig;

use crate::config::Config;
use crate::config::bounds::{Range, range_of};
use crate::nodes::NodeName;

/// Longest key (bytes) a [`crate::ipc::samples::ParamChange`] carries.
pub const PARAM_KEY_LEN: usize = 48;

/// Set by `valhil run` on the control node: the run's `params.toml` ([`write_changes`]).
pub const RUN_PARAMS_ENV: &str = "VALHIL_RUN_PARAMS";

/// The file name of the run's parameter changes in the run folder.
pub const RUN_PARAMS_FILE: &str = "params.toml";

/// Why a key or a value is refused; each names the key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParamError {
    /// Not a key of the config.
    #[error("`{key}` is not a live parameter of this run (`valhil param list` shows them)")]
    Unknown {
        /// The key asked for.
        key: String,
    },
    /// A key of the config that cannot change while the run flies.
    #[error("`{key}` cannot change while the run flies: {why}")]
    NotLive {
        /// The key.
        key: String,
        /// Why.
        why: String,
    },
    /// A value outside the key's range.
    #[error("`{key}`: {value} is outside {range}")]
    OutOfRange {
        /// The key.
        key: String,
        /// The value.
        value: f64,
        /// The range, as the config loader writes it.
        range: String,
    },
    /// A value inside its range that the config's checks across keys refuse.
    #[error("`{key}` = {value} refused: {why}")]
    Invalid {
        /// The key.
        key: String,
        /// The value.
        value: f64,
        /// The config's check.
        why: String,
    },
}

/// One live key of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveKey {
    /// The dotted config key.
    pub key: String,
    /// Its range and unit (the config loader's).
    pub range: Range,
    /// The node that applies it.
    pub node: NodeName,
}

const PID_LOOPS: [&str; 2] = ["altitude", "position"];
const ATTITUDE_LOOPS: [&str; 3] = ["roll", "pitch", "yaw"];
const GAINS: [&str; 3] = ["kp", "ki", "kd"];

/// The `control.<airframe>` segment of a run's attitude gains.
fn airframe_key(cfg: &Config) -> &'static str {
    match cfg.run.airframe {
        valhil_plant::params::Airframe::Val => "val",
        valhil_plant::params::Airframe::Standard => "standard",
    }
}

/// The live keys of a run of `cfg`, in a stable order (the table above).
pub fn live_keys(cfg: &Config) -> Vec<LiveKey> {
    let af = airframe_key(cfg);
    let mut keys: Vec<String> = Vec::new();
    for l in PID_LOOPS {
        keys.extend(GAINS.iter().map(|g| format!("control.{l}.{g}")));
    }
    for l in ATTITUDE_LOOPS {
        keys.extend(GAINS.iter().map(|g| format!("control.{af}.{l}.{g}")));
    }
    keys.push("control.max_tilt_rad".into());
    keys.push("mission.path_speed_m_s".into());
    keys.push("run.watchdog_timeout_s".into());
    keys.into_iter()
        .filter_map(|key| {
            let range = range_of(&key)?;
            let node = node_for(&key);
            Some(LiveKey { key, range, node })
        })
        .collect()
}

/// The node that applies a live key (by its section).
fn node_for(key: &str) -> NodeName {
    if key.starts_with("run.") {
        NodeName::Actuators
    } else {
        NodeName::Control
    }
}

/// The node that applies the live key `key` of a run of `cfg`, or why it is not live.
///
/// ```
/// use valhil_core::{config::Config, nodes::NodeName, params};
/// let cfg = Config::default();
/// assert_eq!(params::node_of(&cfg, "run.watchdog_timeout_s"), Ok(NodeName::Actuators));
/// assert_eq!(params::node_of(&cfg, "mission.path_speed_m_s"), Ok(NodeName::Control));
/// assert!(params::node_of(&cfg, "run.bus").is_err());
/// ```
pub fn node_of(cfg: &Config, key: &str) -> Result<NodeName, ParamError> {
    check_live(cfg, key)?;
    Ok(node_for(key))
}

fn gain<'a>(pid: &'a mut PidConfig, g: &str) -> Option<&'a mut f64> {
    match g {
        "kp" => Some(&mut pid.kp),
        "ki" => Some(&mut pid.ki),
        "kd" => Some(&mut pid.kd),
        _ => None,
    }
}

/// The value behind a live key of a config.
fn slot<'a>(cfg: &'a mut Config, key: &str) -> Option<&'a mut f64> {
    let af = airframe_key(cfg);
    match key {
        "mission.path_speed_m_s" => Some(&mut cfg.mission.path_speed_m_s),
        "run.watchdog_timeout_s" => Some(&mut cfg.run.watchdog_timeout_s),
        _ => control_slot(&mut cfg.control, af, key.strip_prefix("control.")?),
    }
}

/// The value behind a live key in a controller config (`control.` stripped).
fn control_slot<'a>(c: &'a mut ControlConfig, af: &str, key: &str) -> Option<&'a mut f64> {
    let seg: Vec<&str> = key.split('.').collect();
    match seg.as_slice() {
        ["max_tilt_rad"] => Some(&mut c.max_tilt_rad),
        ["altitude", g] => gain(&mut c.altitude, g),
        ["position", g] => gain(&mut c.position, g),
        [a, l, g] if *a == af => {
            let att = if af == "val" {
                &mut c.val
            } else {
                &mut c.standard
            };
            let pid = match *l {
                "roll" => &mut att.roll,
                "pitch" => &mut att.pitch,
                "yaw" => &mut att.yaw,
                _ => return None,
            };
            gain(pid, g)
        }
        _ => None,
    }
}

/// Checks that `key` is a live key of a run of `cfg`; the error says why not.
fn check_live(cfg: &Config, key: &str) -> Result<(), ParamError> {
    if live_keys(cfg).iter().any(|k| k.key == key) {
        return Ok(());
    }
    let af = airframe_key(cfg);
    let other = if af == "val" { "standard" } else { "val" };
    if key.starts_with(&format!("control.{other}.")) {
        return Err(ParamError::NotLive {
            key: key.into(),
            why: format!(
                "this run flies the {af} airframe; control.{other}.* are the other airframe's gains and do not act on it"
            ),
        });
    }
    let is_config_key = crate::config::bounds::numeric_values(cfg)
        .map(|v| v.iter().any(|(k, _)| k == key))
        .unwrap_or(false)
        || toml::Value::try_from(cfg)
            .ok()
            .is_some_and(|v| key.split('.').try_fold(&v, |v, s| v.get(s)).is_some());
    if is_config_key {
        return Err(ParamError::NotLive {
            key: key.into(),
            why: "only the controller's gains, control.max_tilt_rad, mission.path_speed_m_s and run.watchdog_timeout_s change live (valhil param list); restart the run with the new value in its config".into(),
        });
    }
    Err(ParamError::Unknown { key: key.into() })
}

/// The value of the live key `key` in `cfg`.
pub fn get(cfg: &Config, key: &str) -> Result<f64, ParamError> {
    check_live(cfg, key)?;
    let mut c = cfg.clone();
    slot(&mut c, key)
        .map(|v| *v)
        .ok_or_else(|| ParamError::Unknown { key: key.into() })
}

/// `cfg` with the live key `key` set to `value`, checked as the config loader checks a file:
/// the key's range, then the config's checks across keys.
pub fn set(cfg: &Config, key: &str, value: f64) -> Result<Config, ParamError> {
    check_live(cfg, key)?;
    if let Some(r) = range_of(key)
        && !r.contains(value)
    {
        return Err(ParamError::OutOfRange {
            key: key.into(),
            value,
            range: r.text(),
        });
    }
    let mut new = cfg.clone();
    let v = slot(&mut new, key).ok_or_else(|| ParamError::Unknown { key: key.into() })?;
    *v = value;
    new.validate().map_err(|why| ParamError::Invalid {
        key: key.into(),
        value,
        why,
    })?;
    Ok(new)
}

/// One accepted change, as the run folder keeps it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Change {
    /// The key.
    pub key: String,
    /// The new value.
    pub value: f64,
    /// When the supervisor accepted it (s of run time).
    pub at_s: f64,
}

#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Changes {
    #[serde(default)]
    set: Vec<Change>,
}

/// Writes the run's accepted changes, in order, to `path` (`runs/<run>/params.toml`): a control
/// node started into the run later (a restart) applies them over its config before its first
/// tick, so a restart does not undo a tuning. Written through a temporary file renamed over
/// `path`.
pub fn write_changes(path: &Path, changes: &[Change]) -> std::io::Result<()> {
    let text = toml::to_string(&Changes {
        set: changes.to_vec(),
    })
    .map_err(std::io::Error::other)?;
    crate::files::write_replacing(path, &text)
}

/// `cfg` with the changes of the file at `path` ([`write_changes`]) applied in order; the error
/// names the file and the change.
pub fn apply_changes(cfg: &Config, path: &Path) -> Result<(Config, usize), String> {
    let text =
        std::fs::read_to_string(path).map_err(|e| format!("reading {}: {e}", path.display()))?;
    let list: Changes =
        toml::from_str(&text).map_err(|e| format!("reading {}: {e}", path.display()))?;
    let mut cfg = cfg.clone();
    for (i, c) in list.set.iter().enumerate() {
        cfg =
            set(&cfg, &c.key, c.value).map_err(|e| format!("{}: set[{i}]: {e}", path.display()))?;
    }
    Ok((cfg, list.set.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn standard() -> Config {
        Config::from_toml_str("[run]\nairframe = 'standard'\n", "inline").unwrap()
    }

    /// Every live key reads back what was set, only its own value changes, and the key list
    /// follows the run's airframe.
    #[test]
    fn each_live_key_sets_and_reads_back_only_itself() {
        for cfg in [Config::default(), standard()] {
            let keys = live_keys(&cfg);
            assert_eq!(keys.len(), 18);
            let af = airframe_key(&cfg);
            assert!(keys.iter().any(|k| k.key == format!("control.{af}.yaw.kd")));
            for k in &keys {
                let old = get(&cfg, &k.key).unwrap();
                let new_value = (old * 0.5).max(k.range.lo + 1e-3).min(k.range.hi);
                let new = set(&cfg, &k.key, new_value).unwrap_or_else(|e| panic!("{e}"));
                assert_eq!(get(&new, &k.key).unwrap(), new_value, "{}", k.key);
                for other in keys.iter().filter(|o| o.key != k.key) {
                    assert_eq!(
                        get(&new, &other.key),
                        get(&cfg, &other.key),
                        "{}",
                        other.key
                    );
                }
            }
        }
    }

    #[test]
    fn refusals_name_the_key_and_the_reason() {
        let cfg = Config::default();
        let e = set(&cfg, "control.standard.roll.kp", 1.0).unwrap_err();
        assert!(
            matches!(e, ParamError::NotLive { .. })
                && e.to_string().contains("flies the val airframe"),
            "{e}"
        );
        let e = set(&standard(), "control.val.roll.kp", 1.0).unwrap_err();
        assert!(e.to_string().contains("flies the standard airframe"), "{e}");
        for key in [
            "run.airframe",
            "run.bus",
            "plant.mass_kg",
            "control.altitude.output_limit",
        ] {
            let e = set(&cfg, key, 1.0).unwrap_err();
            assert!(
                matches!(e, ParamError::NotLive { .. }) && e.to_string().contains(key),
                "{key}: {e}"
            );
        }
        let e = set(&cfg, "control.val.roll.kq", 1.0).unwrap_err();
        assert!(matches!(e, ParamError::Unknown { .. }), "{e}");
        let e = set(&cfg, "control.max_tilt_rad", 2.0).unwrap_err();
        assert!(
            e.to_string()
                .contains("`control.max_tilt_rad`: 2 is outside [0.001, 1.57] rad"),
            "{e}"
        );
        let e = set(&cfg, "control.val.roll.kp", f64::NAN).unwrap_err();
        assert!(matches!(e, ParamError::OutOfRange { .. }), "{e}");
    }

    /// The run folder's changes are applied in order over the config; a bad one is named.
    #[test]
    fn recorded_changes_apply_in_order() {
        let dir = std::env::temp_dir().join(format!("valhil-params-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(RUN_PARAMS_FILE);
        let changes = vec![
            Change {
                key: "control.val.roll.kp".into(),
                value: 7.0,
                at_s: 1.0,
            },
            Change {
                key: "control.altitude.ki".into(),
                value: 0.5,
                at_s: 2.0,
            },
            Change {
                key: "control.val.roll.kp".into(),
                value: 8.0,
                at_s: 3.0,
            },
        ];
        write_changes(&path, &changes).unwrap();
        let (cfg, n) = apply_changes(&Config::default(), &path).unwrap();
        assert_eq!(n, 3);
        assert_eq!(get(&cfg, "control.val.roll.kp").unwrap(), 8.0);
        assert_eq!(get(&cfg, "control.altitude.ki").unwrap(), 0.5);
        std::fs::write(&path, "[[set]]\nkey = 'run.bus'\nvalue = 1.0\nat_s = 0.0\n").unwrap();
        let e = apply_changes(&Config::default(), &path).unwrap_err();
        assert!(
            e.contains(RUN_PARAMS_FILE) && e.contains("set[0]") && e.contains("run.bus"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
