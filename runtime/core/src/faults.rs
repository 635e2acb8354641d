//! Faults in a run: the config's `[[faults]]` checked against what this run can apply, the
//! run's clock they are scheduled on, and the schedule that turns them on and off.
//!
//! The kinds, their parameters and their targets are [`valhil_drivers::faults`]'. Who applies
//! them: the plant node (bus, emulated devices, airframe: see [`crate::nodes::plant`]) and the
//! supervisor (`node_kill`, `node_stall`). Each start and end is an event
//! ([`EventCode::FaultStart`], [`EventCode::FaultEnd`]) whose text is [`Fault::describe`], so
//! the event log, the Rerun recording and the run summary's `faults` list all say what was
//! injected, with its parameters.
//!
//! # The run's clock
//! `at_s` counts from the run's start: the `CLOCK_MONOTONIC` instant `valhil run` stamps
//! before it starts the nodes and hands to each in [`RUN_START_ENV`]. A node started by hand
//! counts from its own start. Because the schedule is in run time, a restarted plant applies
//! again the faults still active at its new start: it reads the run's whole list, injected
//! faults and clears included, from the run folder ([`write_run_faults`]).
//!
//! ```
//! use valhil_core::config::Config;
//! let cfg = Config::from_toml_str(
//!     "[[faults]]\nkind = 'esc_silent'\ntarget = 'esc2'\nat_s = 5.0\nduration_s = 1.0\n", "inline",
//! ).unwrap();
//! let faults = valhil_core::faults::run_faults(&cfg).unwrap();
//! assert_eq!(faults[0].describe(), "esc_silent esc2");
//!
//! let hw = Config::from_toml_str(
//!     "[run]\nsimulated_plant = false\n[run.tic]\nports = ['/dev/t0', '/dev/t1', '/dev/t2', '/dev/t3']\n\
//!      [[faults]]\nkind = 'wind'\nwind_m_s = [3, 0, 0]\n", "inline",
//! ).unwrap_err();
//! assert!(hw.to_string().contains("faults[0]"), "{hw}");
//! ```

use std::path::Path;

use valhil_drivers::faults::{Fault, FaultTarget, TargetClass, faults_from_specs};

use crate::config::Config;
use crate::ipc::samples::{EventCode, EventLevel};
use crate::nodes::{EventSink, NODES};

pub use valhil_drivers::faults::{FaultKind, FaultSpec};

/// Set by `valhil run` on every node: the run's start, `CLOCK_MONOTONIC` ns.
pub const RUN_START_ENV: &str = "VALHIL_RUN_START_NS";

/// The run's start from [`RUN_START_ENV`], if this process was started by `valhil run`.
pub fn run_start_from_env() -> Option<u64> {
    std::env::var(RUN_START_ENV).ok()?.parse().ok()
}

/// Set by `valhil run` on the plant node: the path of the run's fault file
/// ([`write_run_faults`]), `runs/<run>/faults.toml`.
pub const RUN_FAULTS_ENV: &str = "VALHIL_RUN_FAULTS";

/// The file name of the run's fault file in the run folder.
pub const RUN_FAULTS_FILE: &str = "faults.toml";

/// The run's fault file as `valhil run` keeps it: one `[[faults]]` list.
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct RunFaults {
    faults: Vec<FaultSpec>,
}

/// Writes every fault of the run as the supervisor knows it (the config's `[[faults]]`, then
/// each `valhil inject`, with `--clear` applied as [`end_all`] applies it) to `path`, as a
/// `[[faults]]` list with explicit seeds.
///
/// The supervisor writes it before the plant starts and again before it forwards each
/// injection or clear, so the file is never behind the `faults` stream. A plant started into
/// the run (a restart) reads it, after it subscribed to the stream, instead of the config's
/// list: every fault still active or to come is applied again, whatever was injected, and a
/// cleared fault stays ended. The write goes to a temporary file renamed over `path`, so a
/// reader sees one whole list or the previous one.
///
/// ```
/// let dir = std::env::temp_dir().join(format!("valhil-doc-faults-{}", std::process::id()));
/// std::fs::create_dir_all(&dir).unwrap();
/// let path = dir.join("faults.toml");
/// let f = valhil_core::faults::FaultSpec { kind: "esc_silent".into(), target: Some("esc2".into()), at_s: 3.0, ..Default::default() }
///     .to_fault("inject").unwrap();
/// valhil_core::faults::write_run_faults(&path, &[f.clone()]).unwrap();
/// assert_eq!(valhil_core::faults::read_run_faults(&path).unwrap(), vec![f]);
/// # std::fs::remove_dir_all(&dir).unwrap();
/// ```
pub fn write_run_faults(path: &Path, faults: &[Fault]) -> std::io::Result<()> {
    let text = toml::to_string(&RunFaults {
        faults: faults.iter().map(Fault::to_spec).collect(),
    })
    .map_err(std::io::Error::other)?;
    crate::files::write_replacing(path, &text)
}

/// Reads a run's fault file ([`write_run_faults`]); the error names the file and the entry
/// (`PATH: faults[i].key`).
pub fn read_run_faults(path: &Path) -> Result<Vec<Fault>, String> {
    let text =
        std::fs::read_to_string(path).map_err(|e| format!("reading {}: {e}", path.display()))?;
    let list: RunFaults =
        toml::from_str(&text).map_err(|e| format!("reading {}: {e}", path.display()))?;
    list.faults
        .iter()
        .enumerate()
        .map(|(i, s)| {
            s.to_fault(&format!("faults[{i}]"))
                .map_err(|e| format!("{}: {e}", path.display()))
        })
        .collect()
}

/// The config's faults, typed, each checked against this run: an emulated device or the plant
/// must exist (`run.simulated_plant`), a Tic board must be emulated (`run.tic.ports[i]`), a
/// node must be one of this run's. The error names the key.
pub fn run_faults(cfg: &Config) -> Result<Vec<Fault>, String> {
    let faults = faults_from_specs(&cfg.faults, "faults").map_err(|e| e.to_string())?;
    if !cfg.run.fault_injection && !faults.is_empty() {
        return Err(format!(
            "config key `run.fault_injection`: false, but [[faults]] lists {} fault(s)",
            faults.len()
        ));
    }
    for (i, f) in faults.iter().enumerate() {
        check_applicable(cfg, f).map_err(|why| format!("config key `faults[{i}]`: {why}"))?;
    }
    Ok(faults)
}

/// Whether this run can apply `f`; the reason when not (also used for `valhil inject`).
pub fn check_applicable(cfg: &Config, f: &Fault) -> Result<(), String> {
    let name = f.kind.name();
    if !cfg.run.fault_injection {
        return Err("run.fault_injection = false: this run takes no faults".into());
    }
    let class = f.kind.class();
    if class != TargetClass::Node && !cfg.run.simulated_plant {
        return Err(format!(
            "{name} acts on the simulated plant or its emulated devices, but run.simulated_plant = false: this run's devices are hardware"
        ));
    }
    match &f.target {
        FaultTarget::Tic(i) => {
            // One port serves all four boards; else one port per arm.
            let ports = &cfg.run.tic.ports;
            let port = if ports.len() == 1 {
                ports.first()
            } else {
                ports.get(*i)
            }
            .map(String::as_str);
            if port != Some("emulated") {
                return Err(format!(
                    "{} is not an emulated board (its port in run.tic.ports is {}): faults act only on emulated Tic boards",
                    f.target,
                    port.map_or_else(|| "absent".to_string(), |p| format!("{p:?}"))
                ));
            }
        }
        FaultTarget::Node(n) => {
            let spec = NODES.iter().find(|s| s.key == n).ok_or_else(|| {
                let keys: Vec<_> = NODES.iter().map(|s| s.key).collect();
                format!("`{n}` is not a node of a run (nodes: {})", keys.join(", "))
            })?;
            if spec.simulated_only && !cfg.run.simulated_plant {
                return Err(format!(
                    "the {n} node does not run with run.simulated_plant = false"
                ));
            }
        }
        _ => {}
    }
    Ok(())
}

/// A live fault as the supervisor forwards it ([`crate::ipc::samples::FaultCommand`]): a
/// `[[faults]]` table whose `at_s` is on the run's clock.
pub fn live_fault(toml_text: &str) -> Result<Fault, String> {
    let spec: FaultSpec = toml::from_str(toml_text).map_err(|e| format!("inject: {e}"))?;
    spec.to_fault("inject").map_err(|e| e.to_string())
}

/// Ends every fault of `faults` at run time `now_s` (`valhil inject --clear`): an active one
/// ends now, a pending one never starts (its window shrinks to an instant at `now_s`), one that
/// ended stays as it was. Returns how many were active. The faults' windows then say what a new
/// fault may overlap.
pub fn end_all(faults: &mut [Fault], now_s: f64) -> usize {
    let mut active = 0;
    for f in faults {
        if f.end_s().unwrap_or(f64::INFINITY) <= now_s {
            continue;
        }
        if f.at_s <= now_s {
            active += 1;
        } else {
            f.at_s = now_s;
        }
        f.duration_s = Some((now_s - f.at_s).max(1e-9));
    }
    active
}

/// Where a fault stands in its schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultState {
    /// Not started.
    Pending,
    /// Started, not ended.
    Active,
    /// Ended (or a one-shot that happened).
    Done,
}

/// A change the schedule asks for: start or end `fault`.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    /// The fault.
    pub fault: Fault,
    /// `true` to start it, `false` to end it.
    pub start: bool,
}

/// Faults in run time: [`FaultSchedule::due`] says which start and which end.
#[derive(Debug, Clone, Default)]
pub struct FaultSchedule {
    entries: Vec<(Fault, FaultState)>,
}

impl FaultSchedule {
    /// A schedule of `faults` for which `keep` holds (the plant keeps the device faults, the
    /// supervisor the node faults).
    pub fn new(faults: Vec<Fault>, keep: impl Fn(&Fault) -> bool) -> Self {
        Self {
            entries: faults
                .into_iter()
                .filter(|f| keep(f))
                .map(|f| (f, FaultState::Pending))
                .collect(),
        }
    }

    /// Marks as done, without a transition, every fault whose whole window ended before run
    /// time `t_s`; returns how many. A node restarted in the middle of a run calls it at
    /// start: the faults it missed are not reported again (their start and end were, by its
    /// previous incarnation), while those active now still start on its first tick.
    pub fn skip_ended(&mut self, t_s: f64) -> usize {
        let mut n = 0;
        for (f, s) in &mut self.entries {
            if *s == FaultState::Pending && f.end_s().is_some_and(|e| e <= t_s) {
                *s = FaultState::Done;
                n += 1;
            }
        }
        n
    }

    /// Adds a fault (a live injection), unless the schedule has it already; returns whether it
    /// was added. A restarted plant can read one injection twice, in the run's fault file and on
    /// the stream ([`write_run_faults`]); no two distinct injections are equal, since one target
    /// takes one fault at a time.
    pub fn push(&mut self, f: Fault) -> bool {
        if self.entries.iter().any(|(g, _)| *g == f) {
            return false;
        }
        self.entries.push((f, FaultState::Pending));
        true
    }

    /// The faults and where each stands.
    pub fn entries(&self) -> &[(Fault, FaultState)] {
        &self.entries
    }

    /// Whether any fault is active or still to come.
    pub fn is_idle(&self) -> bool {
        self.entries.iter().all(|(_, s)| *s == FaultState::Done)
    }

    /// The transitions due at run time `t_s`: ends first (so that a fault that ends as another
    /// starts on its target frees the target), then starts, each in schedule order. A fault
    /// whose whole window passed between two calls starts and ends in the same call.
    pub fn due(&mut self, t_s: f64) -> Vec<Transition> {
        let mut out = Vec::new();
        for (f, s) in &mut self.entries {
            if *s == FaultState::Active && f.end_s().is_some_and(|e| t_s >= e) {
                *s = FaultState::Done;
                out.push(Transition {
                    fault: f.clone(),
                    start: false,
                });
            }
        }
        for (f, s) in &mut self.entries {
            if *s == FaultState::Pending && t_s >= f.at_s {
                out.push(Transition {
                    fault: f.clone(),
                    start: true,
                });
                if f.end_s().is_some_and(|e| t_s >= e) {
                    *s = FaultState::Done;
                    out.push(Transition {
                        fault: f.clone(),
                        start: false,
                    });
                } else {
                    *s = FaultState::Active;
                }
            }
        }
        out
    }

    /// Ends every active fault (a `valhil inject --clear`): their end transitions.
    pub fn clear(&mut self) -> Vec<Transition> {
        let mut out = Vec::new();
        for (f, s) in &mut self.entries {
            match s {
                FaultState::Active => {
                    *s = FaultState::Done;
                    out.push(Transition {
                        fault: f.clone(),
                        start: false,
                    });
                }
                FaultState::Pending => *s = FaultState::Done,
                FaultState::Done => {}
            }
        }
        out
    }
}

/// Reports a transition as an event: [`EventCode::FaultStart`] or [`EventCode::FaultEnd`],
/// the text [`Fault::describe`] (the summary pairs starts and ends by it).
pub fn report(events: &mut dyn EventSink, t: &Transition) {
    let (level, code) = if t.start {
        (EventLevel::Warn, EventCode::FaultStart)
    } else {
        (EventLevel::Info, EventCode::FaultEnd)
    };
    events.event(level, code, &t.fault.describe());
}

/// Seconds of run time at `now_ns` for a run that started at `start_ns`.
pub fn run_time_s(now_ns: u64, start_ns: u64) -> f64 {
    now_ns.saturating_sub(start_ns) as f64 * 1e-9
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(text: &str) -> Result<Config, String> {
        Config::from_toml_str(text, "inline").map_err(|e| e.to_string())
    }

    #[test]
    fn applicability_names_the_fault_and_the_reason() {
        let e = cfg("[run.tic]\nports = ['emulated', '/dev/ttyACM1', 'emulated', 'emulated']\n[[faults]]\nkind = 'tic_stall'\ntarget = 'tic2'\n").unwrap_err();
        assert!(
            e.contains("faults[0]") && e.contains("tic2 is not an emulated board"),
            "{e}"
        );
        let e = cfg("[[faults]]\nkind = 'node_kill'\ntarget = 'logger'\n").unwrap_err();
        assert!(e.contains("`logger` is not a node of a run"), "{e}");
        let e = cfg("[run]\nsimulated_plant = false\n[run.tic]\nports = ['/dev/t0', '/dev/t1', '/dev/t2', '/dev/t3']\n[[faults]]\nkind = 'node_kill'\ntarget = 'plant'\n").unwrap_err();
        assert!(e.contains("the plant node does not run"), "{e}");
        // A node fault on hardware is fine.
        cfg("[run]\nsimulated_plant = false\n[run.tic]\nports = ['/dev/t0', '/dev/t1', '/dev/t2', '/dev/t3']\n[[faults]]\nkind = 'node_kill'\ntarget = 'control'\n")
            .unwrap();
        let e = cfg("[[faults]]\nkind = 'esc_silent'\ntarget = 'esc7'\n").unwrap_err();
        assert!(e.contains("faults[0].target"), "{e}");
    }

    #[test]
    fn schedule_starts_and_ends_in_run_time() {
        let c = cfg(
            "[[faults]]\nkind = 'esc_silent'\ntarget = 'esc1'\nat_s = 1.0\nduration_s = 0.5\n\
             [[faults]]\nkind = 'wind'\nwind_m_s = [1, 0, 0]\nat_s = 1.2\n\
             [[faults]]\nkind = 'node_kill'\ntarget = 'control'\nat_s = 0.1\n",
        )
        .unwrap();
        let faults = run_faults(&c).unwrap();
        let mut s = FaultSchedule::new(faults, |f| f.kind.class() != TargetClass::Node);
        assert_eq!(s.entries().len(), 2);
        assert!(s.due(0.99).is_empty());
        let t = s.due(1.0);
        assert_eq!(
            (t.len(), t[0].start, t[0].fault.kind.name()),
            (1, true, "esc_silent")
        );
        let t = s.due(1.5);
        assert_eq!(t.len(), 2, "{t:?}");
        assert_eq!((t[0].start, t[0].fault.kind.name()), (false, "esc_silent"));
        assert_eq!((t[1].start, t[1].fault.kind.name()), (true, "wind"));
        assert!(s.due(100.0).is_empty(), "wind lasts to the end");
        assert!(!s.is_idle());
        let t = s.clear();
        assert_eq!((t.len(), t[0].start), (1, false));
        assert!(s.is_idle());
    }

    #[test]
    fn end_all_ends_active_faults_and_frees_the_targets_of_pending_ones() {
        let c = cfg(
            "[[faults]]\nkind = 'esc_silent'\ntarget = 'esc1'\nat_s = 1.0\n\
             [[faults]]\nkind = 'esc_silent'\ntarget = 'esc2'\nat_s = 10.0\n\
             [[faults]]\nkind = 'esc_silent'\ntarget = 'esc3'\nat_s = 1.0\nduration_s = 1.0\n",
        )
        .unwrap();
        let mut faults = run_faults(&c).unwrap();
        assert_eq!(end_all(&mut faults, 5.0), 1, "only esc1 is active at 5 s");
        assert_eq!(faults[0].end_s(), Some(5.0));
        assert_eq!(
            faults[2].end_s(),
            Some(2.0),
            "an ended fault is left as it was"
        );
        // A new fault from 5.1 s on, to the end, overlaps none of them: not the cleared
        // active one, not the pending one that will never start.
        for target in ["esc1", "esc2", "esc3"] {
            let mut spec: FaultSpec =
                toml::from_str(&format!("kind = 'esc_silent'\ntarget = '{target}'")).unwrap();
            spec.at_s = 5.1;
            let new = spec.to_fault("inject").unwrap();
            assert!(faults.iter().all(|f| !f.overlaps(&new)), "{target}");
        }
    }

    /// What a restarted plant rebuilds from the run's fault file: every fault still active or
    /// to come, injected ones included, and no cleared one; an injection it reads twice (file
    /// and stream) is scheduled once.
    #[test]
    fn the_run_fault_file_gives_a_restarted_plant_the_whole_run() {
        let dir = std::env::temp_dir().join(format!("valhil-run-faults-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(RUN_FAULTS_FILE);
        let c = cfg(
            "[[faults]]\nkind = 'wind'\nwind_m_s = [1, 0, 0]\nat_s = 1.0\n\
             [[faults]]\nkind = 'node_kill'\ntarget = 'control'\nat_s = 30.0\n",
        )
        .unwrap();
        let mut known = run_faults(&c).unwrap();
        let inject = |text: &str, at_s: f64| {
            let mut spec: FaultSpec = toml::from_str(text).unwrap();
            spec.at_s = at_s;
            spec.to_fault("inject").unwrap()
        };
        known.push(inject("kind = 'esc_silent'\ntarget = 'esc2'", 2.0));
        known.push(inject(
            "kind = 'sensor_bias'\ntarget = 'ahrs'\noffset = [0.1, 0, 0]",
            3.0,
        ));
        write_run_faults(&path, &known).unwrap();
        let restarted = |t_s: f64| {
            let mut s = FaultSchedule::new(read_run_faults(&path).unwrap(), |f| {
                f.kind.class() != TargetClass::Node
            });
            s.skip_ended(t_s);
            let mut started: Vec<String> = s
                .due(t_s)
                .iter()
                .filter(|t| t.start)
                .map(|t| t.fault.describe())
                .collect();
            started.sort();
            (s, started)
        };
        // Restarted at 4 s: the wind of the config and both injections start again.
        let (mut s, started) = restarted(4.0);
        assert_eq!(
            started,
            vec![
                "esc_silent esc2",
                "sensor_bias ahrs offset=[0.1, 0, 0]",
                "wind plant wind_m_s=[1, 0, 0] gust_m_s=0 gust_period_s=5"
            ]
        );
        assert!(
            !s.push(known[3].clone()),
            "read in the file and again on the stream"
        );
        // Cleared at 5 s (the node fault to come too), one more injection at 6 s.
        end_all(&mut known, 5.0);
        known.push(inject("kind = 'gnss_loss'", 6.0));
        write_run_faults(&path, &known).unwrap();
        let (_, started) = restarted(7.0);
        assert_eq!(started, vec!["gnss_loss gnss"]);
        assert!(read_run_faults(&path).unwrap().iter().all(|f| {
            // A pending fault cleared shrinks to an instant at the clear.
            f.kind.name() != "node_kill" || f.end_s().is_some_and(|e| e <= 5.0 + 1e-6)
        }));
        // A damaged file is named, with the entry.
        std::fs::write(&path, "[[faults]]\nkind = 'esc_silent'\ntarget = 'esc9'\n").unwrap();
        let e = read_run_faults(&path).unwrap_err();
        assert!(
            e.contains(RUN_FAULTS_FILE) && e.contains("faults[0].target"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_window_passed_between_calls_starts_and_ends_at_once() {
        let c = cfg("[[faults]]\nkind = 'can_bus_off'\nat_s = 1.0\nduration_s = 0.2\n").unwrap();
        let mut s = FaultSchedule::new(run_faults(&c).unwrap(), |_| true);
        let t = s.due(5.0);
        assert_eq!(
            t.iter().map(|t| t.start).collect::<Vec<_>>(),
            vec![true, false]
        );
        let mut ev: Vec<(EventLevel, EventCode, String)> = Vec::new();
        for x in &t {
            report(&mut ev, x);
        }
        assert_eq!(ev[0].1, EventCode::FaultStart);
        assert_eq!(ev[1].1, EventCode::FaultEnd);
        assert_eq!(ev[1].2, "can_bus_off bus");
    }
}
