//! Replays a control node's journal: rebuilds the node from the journaled config (optionally
//! changed), feeds it each tick's recorded input and compares each output with the recorded
//! one, bit for bit. The replay is open loop: the inputs stay as recorded whatever the
//! replayed node commands.

use std::collections::BTreeMap;

use anyhow::{Context, Result};

use super::codec::{Fields, Scalar};
use super::{ControlRecord, Journal};
use crate::config::Config;
use crate::nodes::Node;
use crate::nodes::control::{ControlIdentity, ControlNode, ControlOutput};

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
}

impl ReplayReport {
    /// No tick differed.
    pub fn is_identical(&self) -> bool {
        self.first.is_none() && self.identical == self.ticks
    }
}

/// The config a journal was recorded with.
pub fn journal_config(j: &Journal) -> Result<Config> {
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

fn scalars(o: &ControlOutput) -> Vec<(String, Scalar)> {
    let mut v = Vec::with_capacity(64);
    o.command
        .visit("command", &mut |n, s| v.push((n.to_string(), s)));
    o.setpoint
        .visit("setpoint", &mut |n, s| v.push((n.to_string(), s)));
    v
}

/// Replays `j`'s records on a control node built from `cfg` with the journal's incarnation
/// (its token is not journaled: the recorded token is carried over from the first recorded
/// command, so that only the step logic is compared).
pub fn replay_control(j: &Journal, cfg: &Config) -> Result<ReplayReport> {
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
    if let Some(r) = j.records.first() {
        node.start(r.tick.start_ns, &mut events)?;
    }
    let mut report = ReplayReport {
        ticks: 0,
        identical: 0,
        compared: 0,
        first: None,
        fields: Vec::new(),
    };
    // field -> (differing ticks, first record, sum of squares, max abs)
    let mut stats: BTreeMap<usize, (String, u64, u64, f64, f64)> = BTreeMap::new();
    for (i, rec) in j.records.iter().enumerate() {
        let ControlRecord {
            tick,
            input,
            output,
        } = rec;
        let replayed = node
            .tick(tick, *input, &mut events)
            .with_context(|| format!("replaying record {i} (tick {})", tick.index))?;
        report.ticks += 1;
        let mut diverge = |field: String, recorded: String, replayed: String| {
            if report.first.is_none() {
                report.first = Some(Divergence {
                    record: i as u64,
                    tick_index: tick.index,
                    wake_ns: tick.wake_ns,
                    t_s: tick.wake_ns.saturating_sub(t0) as f64 * 1e-9,
                    field,
                    recorded,
                    replayed,
                });
            }
        };
        match (output, replayed) {
            (None, None) => report.identical += 1,
            (Some(_), None) => diverge("output".into(), "published".into(), "none".into()),
            (None, Some(_)) => diverge("output".into(), "none".into(), "published".into()),
            (Some(a), Some(b)) => {
                report.compared += 1;
                let (sa, sb) = (scalars(a), scalars(&b));
                let mut same = true;
                for (k, ((name, x), (_, y))) in sa.iter().zip(sb.iter()).enumerate() {
                    let d = y.value() - x.value();
                    let e = stats.entry(k).or_insert((name.clone(), 0, 0, 0.0, 0.0));
                    if x.bits() != y.bits() {
                        if same {
                            diverge(name.clone(), x.to_string(), y.to_string());
                        }
                        same = false;
                        if e.1 == 0 {
                            e.2 = i as u64;
                        }
                        e.1 += 1;
                        if d.is_finite() {
                            e.3 += d * d;
                            e.4 = e.4.max(d.abs());
                        } else {
                            e.4 = f64::INFINITY;
                        }
                    }
                }
                if same {
                    report.identical += 1;
                }
            }
        }
    }
    let n = report.compared.max(1) as f64;
    report.fields = stats
        .into_values()
        .filter(|e| e.1 > 0)
        .map(
            |(field, differing_ticks, first_record, ss, max_abs)| FieldDifference {
                field,
                differing_ticks,
                first_record,
                rms: (ss / n).sqrt(),
                max_abs,
            },
        )
        .collect();
    Ok(report)
}
