//! The range of every numeric configuration key, checked when a config is loaded, and the
//! bounds on durations and allocations that follow from them.
//!
//! [`RANGES`] gives each numeric key of [`Config`] (the `plant`, `control`, `mission`,
//! `criteria`, `sim` and `run` sections, the tables they embed from the controllers, the plant
//! and the drivers included) a closed range `[lo, hi]`; `deploy/valhil.toml` repeats each range
//! next to its key (a test keeps the two in step). [`check_ranges`] walks a config's values and
//! rejects the first one outside its range with an error that names the key by its full dotted
//! path (array elements as `key[i]`), the value and the range:
//!
//! ```
//! use valhil_core::config::Config;
//! let e = Config::from_toml_str("[run]\nrestart_delay_s = 1e300\n", "x.toml").unwrap_err();
//! assert!(e.to_string().contains("`run.restart_delay_s`: 1e300 is outside [0, 60] s"), "{e}");
//! ```
//!
//! The ranges are physically sensible and generous; a value inside its range can still be
//! refused by the section's own checks (which look at several keys together). [`check_bounded`]
//! is what the ranges and the checks across keys guarantee for a config that loaded (a
//! proptest feeds random values to every key to show it): every duration it implies is finite,
//! non-negative and at most [`MAX_DURATION_S`], and every allocation sized from it is bounded.
//!
//! The command line's numbers have ranges too: [`value_in`] (and its typed forms [`f64_in`],
//! [`usize_in`], [`u64_in`]) is the clap value parser that refuses a value outside one.

use std::fmt::Display;
use std::str::FromStr;
use std::time::Duration;

use crate::config::Config;

/// A key's allowed values: `lo <= v <= hi` (`hi` infinite: `inf` is allowed, meaning "no limit").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Range {
    /// Smallest allowed value.
    pub lo: f64,
    /// Largest allowed value (`f64::INFINITY`: `inf` allowed).
    pub hi: f64,
    /// Unit, for messages and docs (empty when dimensionless).
    pub unit: &'static str,
}

const fn r(lo: f64, hi: f64, unit: &'static str) -> Range {
    Range { lo, hi, unit }
}

/// Longest duration any key may imply (s): one day.
pub const MAX_DURATION_S: f64 = 86_400.0;
/// Most waypoints a mission may have.
pub const MAX_WAYPOINTS: usize = 1000;
/// Most CPUs one `cpu_affinity` list may name (a `cpu_set_t` holds 1024).
pub const MAX_CPUS: usize = 1024;
/// Longest sensor delay line (plant steps).
pub const MAX_DELAY_STEPS: usize = 100_000;

/// The range of every numeric key, by pattern: `control.pid.<field>` stands for the fields of
/// every PID table (`control.altitude`, `control.position`, `control.val.roll`, ...),
/// `run.realtime.node.<field>` for each node's real-time table and `home.<field>` for both
/// home points (`run.emulated_sensors.home`, `run.sensor_reader.home`). Array keys give the
/// range of each element.
pub const RANGES: &[(&str, Range)] = &[
    ("plant.mass_kg", r(0.01, 100.0, "kg")),
    ("plant.gravity_m_s2", r(0.1, 100.0, "m/s^2")),
    ("plant.thrust_coeff", r(1e-9, 1.0, "N s^2")),
    ("plant.drag_coeff", r(0.0, 1.0, "N m s^2")),
    ("plant.inertia_kg_m2", r(1e-6, 1000.0, "kg m^2")),
    ("plant.translational_drag_n_s_m", r(0.0, 1000.0, "N s/m")),
    (
        "plant.rotational_drag_nm_s_rad",
        r(0.0, 1000.0, "N m s/rad"),
    ),
    ("plant.omega_max_rad_s", r(1.0, 10_000.0, "rad/s")),
    ("plant.standard_arm_m", r(0.001, 10.0, "m")),
    ("plant.motor_mass_kg", r(0.0, 10.0, "kg")),
    ("plant.arms.fixed_arm_m", r(0.001, 10.0, "m")),
    ("plant.arms.motor_diameter_m", r(0.0, 1.0, "m")),
    ("plant.arms.slide_margin_m", r(0.0, 10.0, "m")),
    ("plant.arms.dl", r(0.001, 1.0, "")),
    ("plant.rotor.time_constant_s", r(0.0, 10.0, "s")),
    ("plant.stepper.max_speed_m_s", r(1e-6, f64::INFINITY, "m/s")),
    (
        "plant.stepper.max_accel_m_s2",
        r(1e-6, f64::INFINITY, "m/s^2"),
    ),
    ("plant.sensors.position_noise_m", r(0.0, 100.0, "m")),
    ("plant.sensors.velocity_noise_m_s", r(0.0, 100.0, "m/s")),
    ("plant.sensors.attitude_noise_rad", r(0.0, 3.15, "rad")),
    ("plant.sensors.rate_noise_rad_s", r(0.0, 100.0, "rad/s")),
    ("plant.sensors.delay_s", r(0.0, 1.0, "s")),
    ("plant.sensors.seed", r(0.0, i64::MAX as f64, "")),
    ("plant.ground.crash_speed_m_s", r(0.01, 1000.0, "m/s")),
    ("plant.ground.crash_tilt_rad", r(0.01, 3.15, "rad")),
    ("control.max_tilt_rad", r(0.001, 1.57, "rad")),
    ("control.max_tilt_compensation", r(1.0, 100.0, "")),
    ("control.pid.kp", r(0.0, 10_000.0, "")),
    ("control.pid.ki", r(0.0, 10_000.0, "1/s")),
    ("control.pid.kd", r(0.0, 10_000.0, "s")),
    ("control.pid.derivative_filter_s", r(0.0, 10.0, "s")),
    ("control.pid.output_limit", r(1e-9, f64::INFINITY, "")),
    ("control.pid.integral_limit", r(1e-9, f64::INFINITY, "")),
    ("control.pid.tracking_gain", r(1e-6, 10_000.0, "1/s")),
    ("mission.altitude_m", r(0.1, 1000.0, "m")),
    ("mission.climb_rate_m_s", r(0.01, 100.0, "m/s")),
    ("mission.reach_tolerance_m", r(0.001, 100.0, "m")),
    ("mission.reach_speed_m_s", r(0.001, 100.0, "m/s")),
    ("mission.settle_s", r(0.0, 3600.0, "s")),
    ("mission.takeoff_timeout_s", r(0.1, 3600.0, "s")),
    ("mission.waypoints_m", r(-10_000.0, 10_000.0, "m")),
    ("mission.path_speed_m_s", r(0.01, 100.0, "m/s")),
    ("mission.hold_s", r(0.0, 3600.0, "s")),
    ("mission.yaw_rad", r(-6.3, 6.3, "rad")),
    ("criteria.max_rms_xy_m", r(1e-6, 10_000.0, "m")),
    ("criteria.max_xy_m", r(1e-6, 10_000.0, "m")),
    ("criteria.max_alt_dev_m", r(1e-6, 10_000.0, "m")),
    ("sim.dt_s", r(1e-5, 0.1, "s")),
    ("sim.control_every", r(1.0, 1000.0, "")),
    ("run.payload_kg", r(0.0, 100.0, "kg")),
    ("run.watchdog_timeout_s", r(0.001, 10.0, "s")),
    ("run.trigger_timeout_s", r(0.0001, 1.0, "s")),
    ("run.max_restarts", r(0.0, 100.0, "")),
    ("run.restart_delay_s", r(0.0, 60.0, "s")),
    ("run.logger_segment_s", r(0.0, 86_400.0, "s")),
    ("run.rates.plant_hz", r(1.0, 10_000.0, "Hz")),
    ("run.rates.sensors_hz", r(1.0, 10_000.0, "Hz")),
    ("run.rates.control_hz", r(1.0, 10_000.0, "Hz")),
    ("run.rates.actuators_hz", r(1.0, 10_000.0, "Hz")),
    ("run.tic.device_numbers", r(0.0, 127.0, "")),
    ("run.tic.baud", r(300.0, 4_000_000.0, "Bd")),
    ("run.tic.steps_per_m", r(-1e9, 1e9, "1/m")),
    (
        "run.tic.zero_offset_steps",
        r(-2_147_483_648.0, 2_147_483_647.0, ""),
    ),
    ("run.tic.response_timeout_ms", r(1.0, 10_000.0, "ms")),
    ("run.esc.node_id", r(1.0, 127.0, "")),
    ("run.esc.command_rate_hz", r(1.0, 10_000.0, "Hz")),
    ("run.esc.motor_esc_index", r(0.0, 19.0, "")),
    ("run.esc.status_node_ids", r(1.0, 127.0, "")),
    ("run.esc.status_timeout_ms", r(1.0, 10_000.0, "ms")),
    ("run.esc.raw_max_speed_rad_s", r(1.0, 10_000.0, "rad/s")),
    ("run.realtime.node.sched_fifo_priority", r(1.0, 99.0, "")),
    ("run.realtime.node.cpu_affinity", r(0.0, 1023.0, "")),
    ("run.realtime.node.timer_slack_ns", r(1.0, 1e9, "ns")),
    ("run.emulated_esc.node_id", r(1.0, 127.0, "")),
    ("run.emulated_esc.motor_esc_index", r(0.0, 19.0, "")),
    (
        "run.emulated_esc.command_timeout_ms",
        r(1.0, 10_000.0, "ms"),
    ),
    ("run.emulated_esc.status_rate_hz", r(0.1, 10_000.0, "Hz")),
    (
        "run.emulated_esc.raw_max_speed_rad_s",
        r(1.0, 10_000.0, "rad/s"),
    ),
    ("run.emulated_esc.battery_voltage_v", r(0.1, 1000.0, "V")),
    (
        "run.emulated_esc.battery_resistance_ohm",
        r(0.0, 100.0, "ohm"),
    ),
    ("run.emulated_esc.idle_current_a", r(0.0, 1000.0, "A")),
    ("run.emulated_esc.full_speed_current_a", r(0.0, 1000.0, "A")),
    (
        "run.emulated_esc.ambient_temperature_k",
        r(1.0, 1000.0, "K"),
    ),
    (
        "run.emulated_esc.temperature_rise_k_per_a",
        r(0.0, 100.0, "K/A"),
    ),
    ("run.emulated_sensors.ahrs_node_id", r(1.0, 127.0, "")),
    ("run.emulated_sensors.gnss_node_id", r(1.0, 127.0, "")),
    ("run.emulated_sensors.ahrs_rate_hz", r(0.1, 10_000.0, "Hz")),
    ("run.emulated_sensors.gnss_rate_hz", r(0.1, 10_000.0, "Hz")),
    (
        "run.emulated_sensors.geoid_undulation_m",
        r(-200.0, 200.0, "m"),
    ),
    ("run.emulated_sensors.sats_used", r(0.0, 63.0, "")),
    ("run.emulated_sensors.pdop", r(0.0, 1000.0, "")),
    (
        "run.emulated_sensors.horizontal_std_m",
        r(0.0, 10_000.0, "m"),
    ),
    ("run.emulated_sensors.vertical_std_m", r(0.0, 10_000.0, "m")),
    (
        "run.emulated_sensors.velocity_std_m_s",
        r(0.0, 1000.0, "m/s"),
    ),
    (
        "run.emulated_sensors.orientation_std_rad",
        r(0.0, 10.0, "rad"),
    ),
    (
        "run.emulated_sensors.angular_velocity_std_rad_s",
        r(0.0, 100.0, "rad/s"),
    ),
    (
        "run.emulated_sensors.linear_acceleration_std_m_s2",
        r(0.0, 1000.0, "m/s^2"),
    ),
    ("run.sensor_reader.ahrs_node_id", r(1.0, 127.0, "")),
    ("run.sensor_reader.gnss_node_id", r(1.0, 127.0, "")),
    ("run.sensor_reader.ahrs_timeout_ms", r(1.0, 10_000.0, "ms")),
    ("run.sensor_reader.gnss_timeout_ms", r(1.0, 10_000.0, "ms")),
    ("home.latitude_deg", r(-90.0, 90.0, "deg")),
    ("home.longitude_deg", r(-180.0, 180.0, "deg")),
    ("home.height_m", r(-10_000.0, 100_000.0, "m")),
];

const PID_FIELDS: [&str; 7] = [
    "kp",
    "ki",
    "kd",
    "derivative_filter_s",
    "output_limit",
    "integral_limit",
    "tracking_gain",
];

/// The [`RANGES`] pattern of a key path (`control.val.roll.kp[..]` -> `control.pid.kp`).
pub fn pattern_of(path: &str) -> String {
    let mut plain = String::with_capacity(path.len());
    let mut depth = 0usize;
    for c in path.chars() {
        match c {
            '[' => depth += 1,
            ']' => depth = depth.saturating_sub(1),
            c if depth == 0 => plain.push(c),
            _ => {}
        }
    }
    let seg: Vec<&str> = plain.split('.').collect();
    let last = seg.last().copied().unwrap_or_default();
    let pid_field = PID_FIELDS.contains(&last);
    match seg.as_slice() {
        ["control", "altitude" | "position", _] if pid_field => format!("control.pid.{last}"),
        ["control", "val" | "standard", _, _] if pid_field => format!("control.pid.{last}"),
        ["run", "realtime", _, _] => format!("run.realtime.node.{last}"),
        ["run", _, "home", _] => format!("home.{last}"),
        _ => plain,
    }
}

/// The range of the key at `path` (see [`pattern_of`]), if it is a numeric key.
pub fn range_of(path: &str) -> Option<Range> {
    let p = pattern_of(path);
    RANGES.iter().find(|(k, _)| *k == p).map(|(_, r)| *r)
}

fn num(v: f64) -> String {
    if v.is_infinite() {
        if v > 0.0 { "inf".into() } else { "-inf".into() }
    } else if v != 0.0 && (v.abs() >= 1e7 || v.abs() < 1e-3) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

impl Range {
    /// `[lo, hi] unit`, as the errors and `deploy/valhil.toml` spell it.
    pub fn text(&self) -> String {
        let hi = if self.hi.is_infinite() {
            "inf (none)".to_string()
        } else {
            num(self.hi)
        };
        let s = format!("[{}, {hi}]", num(self.lo));
        if self.unit.is_empty() {
            s
        } else {
            format!("{s} {}", self.unit)
        }
    }

    /// Whether `v` lies within the range.
    pub fn contains(&self, v: f64) -> bool {
        v >= self.lo && v <= self.hi
    }
}

/// A number type a command-line option can take through [`value_in`]: parsed by [`FromStr`],
/// compared by [`PartialOrd`] (so NaN is never within a range) and shown by [`Display`].
pub trait OptionNumber:
    FromStr<Err: Display> + PartialOrd + Display + Copy + Send + Sync + 'static
{
    /// What a value that does not parse is not, in the error: `a number`, `a whole number`.
    const KIND: &'static str;
}

impl OptionNumber for f64 {
    const KIND: &'static str = "a number";
}

impl OptionNumber for usize {
    const KIND: &'static str = "a whole number";
}

impl OptionNumber for u64 {
    const KIND: &'static str = "a whole number";
}

/// A clap value parser for a number within `lo..=hi`: anything else (for `f64`, NaN and
/// infinities outside the range included) is refused naming the value and the range, with
/// `unit` after the range unless it is empty. The command line's ranges use it, through
/// [`f64_in`], [`usize_in`] and [`u64_in`], which fix the type for clap.
///
/// ```
/// use valhil_core::config::bounds::value_in;
/// let p = value_in(1_u64, 10, "");
/// assert_eq!(p(" 4 ").unwrap(), 4);
/// assert_eq!(p("11").unwrap_err(), "11 is outside [1, 10]");
/// assert!(p("x").unwrap_err().starts_with("`x` is not a whole number: "));
/// let p = value_in(0.5_f64, 2.0, "m");
/// assert_eq!(p("3").unwrap_err(), "3 is outside [0.5, 2] m");
/// ```
pub fn value_in<T: OptionNumber>(
    lo: T,
    hi: T,
    unit: &'static str,
) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync + 'static {
    move |s: &str| {
        let v: T = s
            .trim()
            .parse()
            .map_err(|e| format!("`{s}` is not {}: {e}", T::KIND))?;
        if v >= lo && v <= hi {
            Ok(v)
        } else if unit.is_empty() {
            Err(format!("{s} is outside [{lo}, {hi}]"))
        } else {
            Err(format!("{s} is outside [{lo}, {hi}] {unit}"))
        }
    }
}

/// A clap value parser for a number within `lo..=hi` (`unit` for the message): anything
/// else, NaN and infinities included, is refused naming the value and the range
/// ([`value_in`] for `f64`).
///
/// ```
/// let p = valhil_core::config::bounds::f64_in(0.1, 600.0, "s");
/// assert_eq!(p("20").unwrap(), 20.0);
/// assert!(p("1e300").unwrap_err().contains("outside [0.1, 600] s"));
/// assert!(p("NaN").is_err());
/// ```
pub fn f64_in(
    lo: f64,
    hi: f64,
    unit: &'static str,
) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    value_in(lo, hi, unit)
}

/// A clap value parser for a whole number within `lo..=hi` ([`value_in`] for `usize`).
///
/// ```
/// let p = valhil_core::config::bounds::usize_in(1, 1024);
/// assert_eq!(p("4").unwrap(), 4);
/// assert!(p("0").unwrap_err().contains("outside [1, 1024]"));
/// ```
pub fn usize_in(
    lo: usize,
    hi: usize,
) -> impl Fn(&str) -> Result<usize, String> + Clone + Send + Sync + 'static {
    value_in(lo, hi, "")
}

/// A clap value parser for a whole number within `lo..=hi` ([`value_in`] for `u64`).
///
/// ```
/// let p = valhil_core::config::bounds::u64_in(1, 10_000_000_000);
/// assert_eq!(p("2000000").unwrap(), 2_000_000);
/// assert!(p("-1").unwrap_err().contains("is not a whole number"));
/// ```
pub fn u64_in(
    lo: u64,
    hi: u64,
) -> impl Fn(&str) -> Result<u64, String> + Clone + Send + Sync + 'static {
    value_in(lo, hi, "")
}

/// Every numeric value of `cfg` with its key path (`a.b`, `a.b[2]`, `a.b[1][0]`).
pub fn numeric_values(cfg: &Config) -> Result<Vec<(String, f64)>, String> {
    let v =
        toml::Value::try_from(cfg).map_err(|e| format!("the config does not serialize: {e}"))?;
    let mut out = Vec::new();
    walk(&v, String::new(), &mut out);
    Ok(out)
}

fn walk(v: &toml::Value, path: String, out: &mut Vec<(String, f64)>) {
    match v {
        toml::Value::Integer(i) => out.push((path, *i as f64)),
        toml::Value::Float(f) => out.push((path, *f)),
        toml::Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                walk(x, format!("{path}[{i}]"), out);
            }
        }
        toml::Value::Table(t) => {
            for (k, x) in t {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                walk(x, p, out);
            }
        }
        _ => {}
    }
}

/// Checks every numeric value of `cfg` against its range; the error names the key (full
/// dotted path), the value and the range. A numeric key without a range is an error too (so
/// a new key cannot slip past). The `[[faults]]` tables are the fault parser's to check
/// ([`valhil_drivers::faults::FaultSpec::to_fault`]: each kind has its own ranges).
pub fn check_ranges(cfg: &Config) -> Result<(), String> {
    for (path, v) in numeric_values(cfg)? {
        if path.starts_with("faults[") {
            continue;
        }
        let Some(range) = range_of(&path) else {
            return Err(format!(
                "config key `{path}`: internal: no range is defined for this key"
            ));
        };
        if !range.contains(v) {
            return Err(format!(
                "config key `{path}`: {} is outside {}",
                num(v),
                range.text()
            ));
        }
    }
    Ok(())
}

fn duration(what: &str, s: f64) -> Result<Duration, String> {
    if !(s.is_finite() && (0.0..=MAX_DURATION_S).contains(&s)) {
        return Err(format!(
            "{what}: {s} s is not a duration within [0, {MAX_DURATION_S}] s"
        ));
    }
    Duration::try_from_secs_f64(s).map_err(|e| format!("{what}: {s} s: {e}"))
}

/// What a loaded config implies, checked: every duration (timeouts, delays, periods, the
/// mission's length, the watchdog) is finite, non-negative and at most [`MAX_DURATION_S`]
/// (and the watchdog at most 1 s, so it is never off), and every allocation sized from the
/// config (the sensor delay line, the mission's path, per-node lists) is bounded. Returns what
/// is wrong. [`Config::validate`] makes this hold; the config proptest checks that it does.
pub fn check_bounded(cfg: &Config) -> Result<(), String> {
    let run = &cfg.run;
    let watchdog = duration("run.watchdog_timeout_s", run.watchdog_timeout_s)?;
    if watchdog.is_zero() || watchdog > Duration::from_secs(10) {
        return Err(format!(
            "run.watchdog_timeout_s: {watchdog:?} is not within (0, 10] s"
        ));
    }
    duration("run.restart_delay_s", run.restart_delay_s)?;
    duration("run.logger_segment_s", run.logger_segment_s)?;
    duration("run.trigger_timeout_s", run.trigger_timeout_s)?;
    duration("plant.sensors.delay_s", cfg.plant.sensors.delay_s)?;
    duration(
        "plant.rotor.time_constant_s",
        cfg.plant.rotor.time_constant_s,
    )?;
    duration("sim.dt_s", cfg.sim.dt_s)?;
    duration("mission.settle_s", cfg.mission.settle_s)?;
    duration("mission.hold_s", cfg.mission.hold_s)?;
    duration("mission.takeoff_timeout_s", cfg.mission.takeoff_timeout_s)?;
    duration("mission (longest duration)", cfg.mission.max_duration_s())?;
    for (k, ms) in [
        (
            "run.tic.response_timeout_ms",
            run.tic.response_timeout_ms as f64,
        ),
        ("run.esc.status_timeout_ms", run.esc.status_timeout_ms),
        (
            "run.emulated_esc.command_timeout_ms",
            run.emulated_esc.command_timeout_ms,
        ),
        (
            "run.sensor_reader.ahrs_timeout_ms",
            run.sensor_reader.ahrs_timeout_ms,
        ),
        (
            "run.sensor_reader.gnss_timeout_ms",
            run.sensor_reader.gnss_timeout_ms,
        ),
    ] {
        duration(k, ms / 1000.0)?;
    }
    let node_rates = run.rates.per_node().map(|(k, hz)| (format!("run.{k}"), hz));
    for (k, hz) in node_rates.chain(
        [
            ("run.esc.command_rate_hz", run.esc.command_rate_hz),
            (
                "run.emulated_esc.status_rate_hz",
                run.emulated_esc.status_rate_hz,
            ),
            (
                "run.emulated_sensors.ahrs_rate_hz",
                run.emulated_sensors.ahrs_rate_hz,
            ),
            (
                "run.emulated_sensors.gnss_rate_hz",
                run.emulated_sensors.gnss_rate_hz,
            ),
        ]
        .map(|(k, hz)| (k.to_string(), hz)),
    ) {
        let period = duration(&k, 1.0 / hz)?;
        if period.is_zero() {
            return Err(format!("{k}: {hz} Hz has a zero period"));
        }
    }
    for (k, rt) in run.realtime.per_node() {
        if let Some(ns) = rt.timer_slack_ns {
            duration(
                &format!("run.realtime.{k}.timer_slack_ns"),
                ns as f64 * 1e-9,
            )?;
        }
        if rt.cpu_affinity.len() > MAX_CPUS {
            return Err(format!(
                "run.realtime.{k}.cpu_affinity: more than {MAX_CPUS} CPUs"
            ));
        }
    }
    // Allocations: the sensor delay line of the in-process simulation and of the plant node.
    for dt_s in [cfg.sim.dt_s, 1.0 / run.rates.plant_hz] {
        let steps = (cfg.plant.sensors.delay_s / dt_s).round();
        if !(steps.is_finite() && steps <= MAX_DELAY_STEPS as f64) {
            return Err(format!(
                "plant.sensors.delay_s: a delay line of {steps} steps exceeds {MAX_DELAY_STEPS}"
            ));
        }
    }
    if cfg.mission.waypoints_m.len() > MAX_WAYPOINTS {
        return Err(format!(
            "mission.waypoints_m: more than {MAX_WAYPOINTS} waypoints"
        ));
    }
    if run.tic.ports.len() > 4 || run.esc.status_node_ids.len() > 4 {
        return Err("run.tic.ports / run.esc.status_node_ids: more than 4 entries".into());
    }
    Ok(())
}

/// The checks of a loaded config that look at several keys at once and bound what they imply
/// together: the number of waypoints, the mission's longest duration, the Tic boards' step
/// range. Called by [`Config::validate`] after the ranges and the sections' own checks.
pub(crate) fn check_derived(cfg: &Config) -> Result<(), String> {
    let m = &cfg.mission;
    if m.waypoints_m.len() > MAX_WAYPOINTS {
        return Err(format!(
            "config key `mission.waypoints_m`: {} waypoints, at most {MAX_WAYPOINTS}",
            m.waypoints_m.len()
        ));
    }
    let longest = m.max_duration_s();
    if !(longest.is_finite() && longest <= MAX_DURATION_S) {
        return Err(format!(
            "config keys `mission.waypoints_m` / `mission.path_speed_m_s`: the mission (take-off timeout, path at {} m/s, hold) may take {} s, at most {MAX_DURATION_S} s",
            m.path_speed_m_s,
            num(longest)
        ));
    }
    for c in cfg.run.tic_driver_configs(&cfg.plant) {
        c.validate().map_err(|e| {
            format!(
                "config keys `run.tic.steps_per_m` = {} and `run.tic.zero_offset_steps` = {}, with the arm range of `plant.arms` ({:.3}..={:.3} m): {e}",
                cfg.run.tic.steps_per_m,
                cfg.run.tic.zero_offset_steps,
                c.arm_min_m,
                c.arm_max_m
            )
        })?;
    }
    for (k, rt) in cfg.run.realtime.per_node() {
        if rt.cpu_affinity.len() > MAX_CPUS {
            return Err(format!(
                "config key `run.realtime.{k}.cpu_affinity`: {} CPUs listed, at most {MAX_CPUS}",
                rt.cpu_affinity.len()
            ));
        }
    }
    Ok(())
}
