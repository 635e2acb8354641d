//! The supervise loop of `valhil run`: resolves the config, takes the bus, starts the logger
//! and the nodes, watches the run through its services (restarting dead or stalled nodes when
//! the config says so), stops everything and builds the [`RunSummary`].

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use valhil_drivers::can::{BusOptions, open_bus};

use super::canlog::{CanWatcher, candump_iface};
use super::process::{
    NodeProc, Spawner, launch, restart_node, spawn_logger, stop_all, wait_or_kill,
};
use super::summary::{EventRecord, FlightTally, MAX_SUMMARY_EVENTS, faults_of};
use super::{
    FOREIGN_CONTROLLER_LISTEN, FOREIGN_CONTROLLER_POLL, LIVE_STATUS_PERIOD, LOGGER_FINISH_GRACE,
    LoggerReport, LoopSummary, NODE_LIVENESS_TIMEOUT, NODE_START_TIMEOUT, NodeFailedAtStart,
    RUN_STATUS_PERIOD, RrdStatus, RunOptions, RunSummary, SIM_TOML, STOP_GRACE, SUPERVISE_PERIOD,
    StartRefused, terminate,
};
use crate::config::{Config, RestartPolicy};
use crate::faults::{FaultSchedule, Transition, check_applicable, run_faults, run_time_s};
use crate::ipc::inject::{InjectReply, InjectRequest, InjectServer};
use crate::ipc::samples::{
    ActuatorCommand, ActuatorFeedback, Event, EventCode, EventLevel, LoopHealth, NodeId,
    PlantTruth, SetpointSample,
};
use crate::ipc::samples::{FaultAction, FaultCommand, NodeState, RunStatus, STATUS_NODES};
use crate::ipc::services::SamplePublisher;
use crate::ipc::services::{ServiceSet, Stream};
use crate::nodes::{NODES, NodeName, run_mass_kg};
use valhil_drivers::faults::{Fault, FaultKind, FaultSpec, FaultTarget, TargetClass};

/// The bitrate the bus load is a share of (bit/s): DroneCAN's 1 Mbit/s.
const BUS_BITRATE_BIT_S: f64 = 1e6;

/// `bits` on the wire over `seconds`, in % of [`BUS_BITRATE_BIT_S`]; 0 for no time.
fn bus_load_pct(bits: u64, seconds: f64) -> f64 {
    if seconds > 0.0 {
        100.0 * bits as f64 / seconds / BUS_BITRATE_BIT_S
    } else {
        0.0
    }
}

/// The process fields of `status` from the supervisor's table of processes; `ending`: every
/// node is being stopped.
fn fill_node_status(status: &mut RunStatus, procs: &[NodeProc], ending: bool) {
    status.node_state = [NodeState::Absent.code(); STATUS_NODES];
    for p in procs {
        let i = p.name as usize;
        if i >= STATUS_NODES {
            continue;
        }
        let state = if ending {
            NodeState::Exited
        } else if p.restart_at.is_some() {
            NodeState::Restarting
        } else if p.stalled {
            NodeState::Stalled
        } else if p.ticks.is_none() {
            NodeState::Starting
        } else {
            NodeState::Running
        };
        status.node_state[i] = state.code();
        status.node_restarts[i] = p.restarts;
        status.node_pid[i] = p.child.id();
    }
}

/// Reads the run's configuration and applies the overrides.
pub fn resolve_config(opts: &RunOptions) -> Result<Config> {
    let mut cfg = match &opts.config {
        Some(p) => Config::load(p).with_context(|| format!("reading config {}", p.display()))?,
        None => Config::from_toml_str(SIM_TOML, "deploy/sim.toml (built in)")?,
    };
    if let Some(a) = opts.airframe {
        cfg.run.airframe = a;
    }
    if let Some(p) = opts.payload_kg {
        cfg.run.payload_kg = p;
    }
    if let Some(b) = &opts.bus {
        cfg.run.bus = b.clone();
    }
    if opts.journal {
        cfg.run.journal = true;
    }
    if cfg.run.prefix.is_empty() {
        cfg.run.prefix = format!("run{}", std::process::id());
    }
    cfg.validate()
        .map_err(anyhow::Error::msg)
        .context("command-line overrides")?;
    Ok(cfg)
}

/// The journals in the run folder, sorted (`control-1.journal`, `control-2.journal`, ...).
fn journals_in(run_dir: &std::path::Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(run_dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "journal"))
        .collect();
    v.sort();
    v
}

/// `YYYYMMDDTHHMMSSZ` for now, UTC.
pub fn utc_stamp() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs()) as i64;
    let days = secs.div_euclid(86_400);
    let rem = secs.rem_euclid(86_400);
    // Civil from days (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// Keeps the newest loop health of each node, and hands `fresh` each node that sent one with
/// its tick count.
fn collect_health(
    subs: &mut [(NodeName, crate::ipc::services::SampleSubscriber<LoopHealth>)],
    health: &mut BTreeMap<String, LoopSummary>,
    mut fresh: impl FnMut(NodeName, u64),
) {
    for (n, sub) in subs {
        if let Ok(Some(h)) = sub.latest() {
            fresh(*n, h.ticks);
            health.insert(n.name().to_string(), LoopSummary::from_health(&h));
        }
    }
}

/// Every fault of the run, scheduled or injected (what a live injection must not overlap),
/// and the run folder's copy of the list for a restarted plant
/// ([`crate::faults::write_run_faults`]).
struct KnownFaults {
    faults: Vec<Fault>,
    file: std::path::PathBuf,
}

impl KnownFaults {
    /// Writes the list, with `extra` at its end when given, to the run folder.
    fn write(&self, extra: Option<&Fault>) -> std::io::Result<()> {
        match extra {
            None => crate::faults::write_run_faults(&self.file, &self.faults),
            Some(f) => {
                let mut with = self.faults.clone();
                with.push(f.clone());
                crate::faults::write_run_faults(&self.file, &with)
            }
        }
    }
}

/// Answers one `inject` request (see [`crate::ipc::inject`]): a clear ends every fault (node
/// faults here, the others in the plant); a fault is read with the config's parser, started
/// `at_s` from now, checked against this run and against the faults its target already has,
/// then scheduled here (node faults) or forwarded to the plant. The reply says what was applied
/// or why not.
fn handle_inject(
    req: &InjectRequest,
    now_run_s: f64,
    cfg: &Config,
    known: &mut KnownFaults,
    node_faults: &mut FaultSchedule,
    faults_pub: &mut SamplePublisher<FaultCommand>,
    cleared: &mut Vec<Transition>,
) -> InjectReply {
    match FaultAction::from_code(req.action) {
        Some(FaultAction::Clear) => {
            let n = crate::faults::end_all(&mut known.faults, now_run_s);
            cleared.extend(node_faults.clear());
            // A clear is the safe direction: it goes out even when the file cannot be written.
            let recorded = known.write(None);
            if faults_pub.publish_stamped(FaultCommand::clear()).is_err() {
                return InjectReply::new(false, "could not reach the plant (faults stream)");
            }
            match recorded {
                Ok(()) => InjectReply::new(true, &format!("cleared: {n} active faults ended")),
                Err(e) => InjectReply::new(
                    true,
                    &format!(
                        "cleared: {n} active faults ended, but writing {} failed ({e}): a restarted plant would apply them again",
                        known.file.display()
                    ),
                ),
            }
        }
        Some(FaultAction::Start) => {
            let mut spec: FaultSpec = match toml::from_str(req.text()) {
                Ok(s) => s,
                Err(e) => return InjectReply::new(false, &format!("inject: {e}")),
            };
            spec.at_s += now_run_s;
            let f = match spec.to_fault("inject") {
                Ok(f) => f,
                Err(e) => return InjectReply::new(false, &e.to_string()),
            };
            if let Err(why) = check_applicable(cfg, &f) {
                return InjectReply::new(false, &why);
            }
            if let Some(g) = known.faults.iter().find(|g| {
                g.target == f.target
                    && valhil_drivers::faults::slot(&g.kind)
                        == valhil_drivers::faults::slot(&f.kind)
                    && g.overlaps(&f)
            }) {
                return InjectReply::new(
                    false,
                    &format!(
                        "{} already has {} from {:.3} s{}: one fault per target at a time (valhil inject --clear ends it)",
                        f.target,
                        g.kind.name(),
                        g.at_s,
                        g.end_s()
                            .map_or_else(|| " to the end".to_string(), |e| format!(" to {e:.3} s"))
                    ),
                );
            }
            let when = format!(
                "at {:.3} s of run time{}",
                f.at_s,
                f.end_s().map_or_else(
                    || ", until cleared".to_string(),
                    |e| format!(" to {e:.3} s")
                )
            );
            // What the plant is sent (a node fault stays here).
            let text = if f.kind.class() == TargetClass::Node {
                None
            } else {
                match toml::to_string(&f.to_spec()) {
                    Ok(t) if t.len() <= crate::ipc::inject::INJECT_TEXT_LEN => Some(t),
                    Ok(t) => {
                        return InjectReply::new(
                            false,
                            &format!(
                                "internal: the fault takes {} bytes, the faults stream carries {}",
                                t.len(),
                                crate::ipc::inject::INJECT_TEXT_LEN
                            ),
                        );
                    }
                    Err(e) => return InjectReply::new(false, &format!("internal: {e}")),
                }
            };
            // Recorded before it is forwarded, so that a plant starting now finds it in the
            // file or on the stream; a fault that cannot be recorded is not applied.
            if let Err(e) = known.write(Some(&f)) {
                return InjectReply::new(
                    false,
                    &format!(
                        "could not record the fault in {}: {e}",
                        known.file.display()
                    ),
                );
            }
            match text {
                None => {
                    node_faults.push(f.clone());
                }
                Some(text) => {
                    if faults_pub
                        .publish_stamped(FaultCommand::start(&text))
                        .is_err()
                    {
                        // Not applied: the file goes back to what the run has.
                        let _ = known.write(None);
                        return InjectReply::new(
                            false,
                            "could not reach the plant (faults stream)",
                        );
                    }
                }
            }
            let d = f.describe();
            known.faults.push(f);
            InjectReply::new(true, &format!("{d} {when}"))
        }
        None => InjectReply::new(false, &format!("unknown action {}", req.action)),
    }
}

/// Applies a node fault's transition to the node's live process: `node_kill` sends SIGKILL at
/// the start (the restart policy then acts as on any crash), `node_stall` SIGSTOP at the start
/// and SIGCONT at the end.
fn signal_node_fault(procs: &[NodeProc], t: &Transition) -> Result<(), String> {
    let FaultTarget::Node(name) = &t.fault.target else {
        return Err(format!("{} is not a node", t.fault.target));
    };
    let sig = match (&t.fault.kind, t.start) {
        (FaultKind::NodeKill, true) => libc::SIGKILL,
        (FaultKind::NodeKill, false) => return Ok(()),
        (FaultKind::NodeStall, true) => libc::SIGSTOP,
        (FaultKind::NodeStall, false) => libc::SIGCONT,
        (k, _) => return Err(format!("{} is not a node fault", k.name())),
    };
    let p = procs
        .iter()
        .find(|p| p.name.name() == name && p.restart_at.is_none())
        .ok_or_else(|| format!("the {name} node is not running"))?;
    let pid = i32::try_from(p.child.id()).map_err(|e| e.to_string())?;
    // SAFETY: kill(2) on a child of ours, not yet reaped (restart_at is None).
    if unsafe { libc::kill(pid, sig) } != 0 {
        return Err(format!(
            "signalling the {name} node (pid {pid}): {}",
            std::io::Error::last_os_error()
        ));
    }
    Ok(())
}

/// Refuses a bus spec that cannot carry frames between the processes of a run
/// (`loopback:<name>` is a hub inside one process).
pub fn check_multiprocess_bus(bus: &str) -> Result<()> {
    use valhil_drivers::can::BusSpec;
    let spec: BusSpec = bus
        .parse()
        .with_context(|| format!("config key run.bus (or --bus) `{bus}`"))?;
    anyhow::ensure!(
        !matches!(spec, BusSpec::Loopback(_)),
        "run.bus (or --bus) `{bus}`: a loopback bus lives inside one process and cannot carry frames between the run's node processes; use shm:<name> (or vcan0, can0)"
    );
    Ok(())
}

/// Runs a whole HIL run and returns its summary. `stop` ends it early (Ctrl-C).
pub fn run(opts: &RunOptions, stop: Arc<AtomicBool>) -> Result<RunSummary> {
    if let Some(d) = opts.duration_s
        && !(d.is_finite() && d > 0.0)
    {
        return Err(
            anyhow::anyhow!("--duration {d}: must be a finite number of seconds > 0")
                .context(StartRefused),
        );
    }
    let cfg = resolve_config(opts).context(StartRefused)?;
    check_multiprocess_bus(&cfg.run.bus).context(StartRefused)?;
    let prefix = cfg.run.prefix.clone();
    if let Some(why) = crate::nodes::cannot_take_off(&cfg) {
        eprintln!("valhil run: warning: {why}");
    }
    // One controller per bus, held until this function returns (or the process dies).
    let _bus_lock = crate::supervisor::buslock::BusLock::acquire(&cfg.run.bus, &prefix)
        .map_err(anyhow::Error::from)
        .context(StartRefused)?;
    // Absolute, so that the summary's paths name the files wherever it is read.
    let absolute =
        |p: PathBuf| std::path::absolute(&p).with_context(|| format!("resolving {}", p.display()));
    let run_dir = absolute(PathBuf::from("runs").join(format!(
        "{}-{}",
        utc_stamp(),
        cfg.run.airframe.name()
    )))?;
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let config_path = run_dir.join("config.toml");
    std::fs::write(&config_path, toml::to_string_pretty(&cfg)?)
        .with_context(|| format!("writing {}", config_path.display()))?;
    let exe = std::env::current_exe().context("finding the valhil executable")?;

    let services = ServiceSet::builder()
        .prefix(&prefix)
        .node_name("valhil-run")
        .subscriber_buffer(512)
        .build()
        .with_context(|| format!("opening the services of run `{prefix}`"))?;
    let mut truth_sub = services.subscriber::<PlantTruth>(Stream::Truth)?;
    let mut sp_sub = services.subscriber::<SetpointSample>(Stream::Setpoint)?;
    let mut cmd_sub = services.subscriber::<ActuatorCommand>(Stream::Command)?;
    let mut fb_sub = services.subscriber::<ActuatorFeedback>(Stream::Feedback)?;
    let mut ev_sub = services.subscriber::<Event>(Stream::Events)?;
    // Shared by `report` and the loop, which connects late subscribers (a `valhil top`
    // attached now) to its history as the nodes do (crate::nodes::EVENTS_CONNECT_PERIOD_NS).
    let ev_pub = std::cell::RefCell::new(services.publisher::<Event>(Stream::Events)?);
    let mut ev_connected_ns = 0u64;
    let report = |level: EventLevel, code: EventCode, text: &str| {
        eprintln!("valhil run: {text}");
        let _ =
            ev_pub
                .borrow_mut()
                .publish_stamped(Event::new(level, code, NodeId::Supervisor, text));
    };
    let mut health_subs = Vec::new();
    for spec in &NODES {
        let (n, id) = (spec.name, spec.id);
        health_subs.push((n, services.subscriber::<LoopHealth>(Stream::Health(id))?));
    }
    let bus = open_bus(&cfg.run.bus, &BusOptions::default())
        .with_context(|| format!("opening CAN bus `{}` to watch it", cfg.run.bus))?;
    let candump_path = match (cfg.run.candump, &opts.candump) {
        (false, _) => None,
        (true, Some(p)) => Some(absolute(p.clone())?),
        (true, None) => Some(run_dir.with_extension("candump")),
    };
    let watcher = CanWatcher::start(bus, &candump_iface(&cfg.run.bus), candump_path.as_deref())
        .with_context(|| match &candump_path {
            Some(p) => format!("starting the CAN log {}", p.display()),
            None => "starting the CAN watcher".to_string(),
        })?;

    // The logger first, so that it sees the nodes' first samples.
    let rrd_path = match &opts.rrd {
        Some(p) => absolute(p.clone())?,
        None => run_dir.with_extension("rrd"),
    };
    // The recording of a logger that was asked for but did not start, or died during the
    // run: named in the summary as partial (a file was left) or missing, never as absent.
    let mut logger_gone: Option<PathBuf> = None;
    let mut logger = if cfg.run.logger && !opts.no_logger {
        let l = spawn_logger(
            &exe,
            &config_path,
            &prefix,
            &rrd_path,
            opts.connect.as_deref(),
        );
        if l.is_none() {
            logger_gone = Some(rrd_path.clone());
        }
        l
    } else {
        if opts.rrd.is_some() || opts.connect.is_some() {
            eprintln!("valhil run: warning: [run] logger = false, --rrd and --connect are ignored");
        }
        None
    };

    // Two controllers on one bus would drive each other's ESCs. Another valhil run is kept
    // off by the bus lock above; a controller that is not valhil (a flight controller on a
    // real can0) takes no lock, so also listen briefly before this run's nodes send anything
    // (ESCs are commanded at hundreds of Hz), and refuse if someone is commanding.
    let listen_until = Instant::now() + FOREIGN_CONTROLLER_LISTEN;
    while watcher.esc_commands() == 0 && Instant::now() < listen_until {
        std::thread::sleep(FOREIGN_CONTROLLER_POLL);
    }
    if watcher.esc_commands() > 0 {
        if let Some(mut l) = logger.take() {
            terminate(&l.child);
            wait_or_kill(&mut l.child, STOP_GRACE);
        }
        return Err(anyhow::anyhow!(
            "another controller is already commanding ESCs on the bus `{}` ({} ESC commands seen before this run started): give this run its own bus (--bus shm:<name>, or [run] bus)",
            cfg.run.bus,
            watcher.esc_commands()
        )
        .context(StartRefused));
    }

    // Start the nodes: the plant first, for its Tic pty. A node that cannot be started stops
    // and reaps the ones already started (and the logger) before the error is reported.
    // The run's clock: `[[faults]]` count from here, in every node (crate::faults).
    let run_start_ns = valhil_drivers::can::monotonic_ns();
    let config_faults = run_faults(&cfg)
        .map_err(anyhow::Error::msg)
        .context(StartRefused)?;
    // Every fault of the run, scheduled or injected: what a live injection must not overlap,
    // and, in the run folder, what a restarted plant applies (crate::faults::write_run_faults).
    let mut known_faults = KnownFaults {
        faults: config_faults.clone(),
        file: run_dir.join(crate::faults::RUN_FAULTS_FILE),
    };
    known_faults
        .write(None)
        .with_context(|| format!("writing {}", known_faults.file.display()))
        .context(StartRefused)?;
    let mut node_faults =
        FaultSchedule::new(config_faults, |f| f.kind.class() == TargetClass::Node);
    let mut inject_server = InjectServer::open(&services)?;
    let mut faults_pub = services.publisher::<FaultCommand>(Stream::Faults)?;
    // Live parameters (`valhil param`), recorded in the run folder for a restarted control node.
    let mut live_params =
        super::params::LiveParams::open(&services, &cfg, &run_dir).context(StartRefused)?;
    let mut status_pub = services.publisher::<RunStatus>(Stream::Status)?;
    let mut event_log: Vec<EventRecord> = Vec::new();
    let mut events_dropped = 0u64;
    let mut log_event = |e: &Event| {
        if event_log.len() < MAX_SUMMARY_EVENTS {
            event_log.push(EventRecord::of(e, run_start_ns));
        } else {
            events_dropped += 1;
        }
    };
    let mut spawner = Spawner {
        run_start_ns,
        exe: exe.clone(),
        config: config_path.clone(),
        prefix: prefix.clone(),
        secret: crate::supervision::new_secret(),
        incarnations: [0; 4],
        run_dir: run_dir.clone(),
        params_file: live_params.file().to_path_buf(),
    };
    let want_pty = cfg.run.tic.ports.iter().any(|p| p == "emulated");
    let mut procs: Vec<NodeProc> = Vec::new();
    let mut tic_pty: Option<String> = None;
    // The table's order is the data path's: the plant (when simulated) first, so that its pty
    // exists when the actuators start.
    let names: Vec<NodeName> = NODES
        .iter()
        .filter(|spec| cfg.run.simulated_plant || !spec.simulated_only)
        .map(|spec| spec.name)
        .collect();
    let launched = launch(&mut procs, &names, |n| match n {
        NodeName::Plant => {
            let (child, pty) = spawner.spawn_plant(want_pty)?;
            tic_pty = pty;
            Ok(child)
        }
        NodeName::Actuators => spawner.spawn(n, tic_pty.as_deref()),
        _ => spawner.spawn(n, None),
    });
    if let Err(e) = launched {
        if let Some(mut l) = logger.take() {
            terminate(&l.child);
            wait_or_kill(&mut l.child, LOGGER_FINISH_GRACE);
        }
        return Err(e
            .context(NodeFailedAtStart)
            .context(format!("starting run `{prefix}`")));
    }

    let t0 = Instant::now();
    // Without --duration the run lasts as long as the mission may, by the live config: a path
    // speed lowered in flight (`valhil param set mission.path_speed_m_s`) lengthens it.
    let limit_s = |live: &super::params::LiveParams| {
        opts.duration_s
            .unwrap_or(live.config().mission.max_duration_s() + 10.0)
    };
    let mut flight = FlightTally::new(cfg.mission.altitude_m);
    let mut failures = 0u32;
    let mut restarts = 0u32;
    let mut health: BTreeMap<String, LoopSummary> = BTreeMap::new();
    let mut fatal: Option<String> = None;
    let mut start_failure: Option<String> = None;
    let mut stalls = 0u32;
    let live = opts.live && std::io::stderr().is_terminal();
    let mut last_status = Instant::now();
    let mut run_status = RunStatus::default();
    let mut status_at: Option<(Instant, u64)> = None;
    loop {
        let _ = cmd_sub.drain(|c| flight.command(c));
        let _ = sp_sub.drain(|s| flight.setpoint(s));
        let _ = truth_sub.drain(|t| flight.truth(t));
        let _ = fb_sub.drain(|f| flight.feedback(f));
        let _ = ev_sub.drain(&mut log_event);
        let now_ns = valhil_drivers::can::monotonic_ns();
        if now_ns.saturating_sub(ev_connected_ns) >= crate::nodes::EVENTS_CONNECT_PERIOD_NS {
            ev_connected_ns = now_ns;
            let _ = ev_pub.borrow().update_connections();
        }
        // Live faults (`valhil inject`): checked and applied, or refused with the reason.
        let now_run_s = run_time_s(valhil_drivers::can::monotonic_ns(), run_start_ns);
        let mut cleared = Vec::new();
        inject_server.serve(|req| {
            let reply = handle_inject(
                req,
                now_run_s,
                &cfg,
                &mut known_faults,
                &mut node_faults,
                &mut faults_pub,
                &mut cleared,
            );
            eprintln!(
                "{}",
                super::reply_line("inject", reply.accepted != 0, reply.text())
            );
            reply
        });
        // Live parameters: checked, recorded and forwarded, or refused with the reason.
        live_params.serve(now_run_s, |line| eprintln!("{line}"));
        // Node faults (the plant applies the others): signals to the node's process.
        let due = node_faults.due(run_time_s(
            valhil_drivers::can::monotonic_ns(),
            run_start_ns,
        ));
        for t in cleared.into_iter().chain(due) {
            match signal_node_fault(&procs, &t) {
                Ok(()) => report(
                    if t.start {
                        EventLevel::Warn
                    } else {
                        EventLevel::Info
                    },
                    if t.start {
                        EventCode::FaultStart
                    } else {
                        EventCode::FaultEnd
                    },
                    &t.fault.describe(),
                ),
                Err(e) => report(
                    EventLevel::Error,
                    EventCode::Fault,
                    &format!("could not apply {}: {e}", t.fault.describe()),
                ),
            }
        }
        let now = Instant::now();
        collect_health(&mut health_subs, &mut health, |n, ticks| {
            for p in procs
                .iter_mut()
                .filter(|p| p.name == n && p.restart_at.is_none())
            {
                // Ticks from the previous incarnation (a sample still queued) do not count:
                // a new incarnation restarts its count, so any change is progress.
                if p.ticks != Some(ticks) {
                    p.ticks = Some(ticks);
                    p.progress_at = now;
                }
            }
        });
        // Supervise. A dead logger is reported, not fatal: the run does not need it.
        if let Some(l) = &mut logger
            && let Ok(Some(status)) = l.child.try_wait()
        {
            eprintln!("valhil run: warning: valhil-logger exited ({status}); recording stopped");
            logger_gone = Some(l.rrd.clone());
            logger = None;
        }
        for i in 0..procs.len() {
            let p = &mut procs[i];
            if let Some(at) = p.restart_at {
                if Instant::now() >= at && !stop.load(Ordering::SeqCst) {
                    p.restart_at = None;
                    let name = p.name;
                    match restart_node(&mut spawner, &mut procs, i, want_pty, &mut tic_pty) {
                        Ok(companion) => {
                            restarts += 1 + companion;
                            let p = &procs[i];
                            eprintln!(
                                "valhil run: restarted the {} node ({} of {}){}",
                                name.name(),
                                p.restarts,
                                cfg.run.max_restarts,
                                if companion > 0 {
                                    ", and the actuators node with its new Tic pty"
                                } else {
                                    ""
                                }
                            );
                        }
                        Err(e) => fatal = Some(format!("{e:#}")),
                    }
                }
                continue;
            }
            let name = p.name.name();
            let restartable = cfg.run.restart == RestartPolicy::OnFailure
                && p.restarts < cfg.run.max_restarts
                && !stop.load(Ordering::SeqCst);
            if let Ok(Some(status)) = p.child.try_wait() {
                failures += 1;
                eprintln!("valhil run: the {name} node exited ({status})");
                // A first start that ends in an error before the loop ever reported (a Tic
                // port that does not open, say) would fail the same way again: the run does
                // not start. A node killed by a signal is an ordinary failure.
                if p.ticks.is_none()
                    && p.first_start
                    && status.code().is_some()
                    && !stop.load(Ordering::SeqCst)
                {
                    start_failure = Some(format!(
                        "the {name} node failed at start ({status}; its error is above)"
                    ));
                } else if restartable {
                    p.restart_at =
                        Some(Instant::now() + Duration::from_secs_f64(cfg.run.restart_delay_s));
                } else {
                    fatal = Some(format!("the {name} node exited ({status})"));
                }
                continue;
            }
            // Liveness: the process is there, but does its loop tick?
            let now = Instant::now();
            if p.ticks.is_none() && p.first_start {
                if now.duration_since(p.started_at) > NODE_START_TIMEOUT {
                    start_failure = Some(format!(
                        "the {name} node did not start its loop within {NODE_START_TIMEOUT:?}"
                    ));
                }
                continue;
            }
            let silent = now.duration_since(if p.ticks.is_some() {
                p.progress_at
            } else {
                p.started_at
            });
            let limit = if p.ticks.is_some() {
                NODE_LIVENESS_TIMEOUT
            } else {
                NODE_START_TIMEOUT
            };
            if !p.stalled && silent > limit {
                p.stalled = true;
                stalls += 1;
                let pid = p.child.id();
                report(
                    EventLevel::Error,
                    EventCode::NodeStalled,
                    &format!(
                        "the {name} node (pid {pid}) stopped ticking: no loop progress for {:.1} s",
                        silent.as_secs_f64()
                    ),
                );
                if restartable {
                    failures += 1;
                    let _ = p.child.kill();
                    let _ = p.child.wait();
                    report(
                        EventLevel::Warn,
                        EventCode::NodeStalled,
                        &format!("killed the stalled {name} node (pid {pid}) to restart it"),
                    );
                    p.restart_at =
                        Some(Instant::now() + Duration::from_secs_f64(cfg.run.restart_delay_s));
                } else if cfg.run.restart == RestartPolicy::OnFailure {
                    fatal = Some(format!(
                        "the {name} node stopped ticking and has no restart left"
                    ));
                }
            } else if p.stalled && silent <= limit {
                p.stalled = false;
                report(
                    EventLevel::Info,
                    EventCode::NodeStalled,
                    &format!("the {name} node (pid {}) ticks again", p.child.id()),
                );
            }
        }
        let elapsed = t0.elapsed().as_secs_f64();
        let done = flight.mission_done();
        if status_at.is_none_or(|(at, _)| at.elapsed() >= RUN_STATUS_PERIOD) {
            let bits = watcher.bits();
            if let Some((at, before)) = status_at {
                run_status.bus_load_pct =
                    bus_load_pct(bits.saturating_sub(before), at.elapsed().as_secs_f64());
            }
            status_at = Some((Instant::now(), bits));
            run_status.elapsed_s = elapsed;
            run_status.bus_frames = watcher.frames();
            run_status.bus_overruns = watcher.overruns();
            run_status.rms_xy_m = flight.rms_xy_so_far_m();
            fill_node_status(&mut run_status, &procs, false);
            let _ = status_pub.publish_stamped(run_status);
        }
        if live && last_status.elapsed() >= LIVE_STATUS_PERIOD {
            last_status = Instant::now();
            let z = flight.altitude_now_m();
            let ctl = health
                .get(NodeName::Control.name())
                .map_or(0.0, |h| h.rate_hz);
            let misses: u64 = health.values().map(|h| h.misses).sum();
            eprint!(
                "\r{:6.1} s  z {:5.2} m  rms xy {:5.2} m  control {:6.1} Hz  misses {:4}  failsafes {}   ",
                elapsed,
                z,
                flight.rms_xy_so_far_m(),
                ctl,
                misses,
                flight.failsafes()
            );
            let _ = std::io::stderr().flush();
        }
        if flight.crashed() && cfg.run.stop_on_crash {
            eprintln!("valhil run: the plant crashed, ending the run (run.stop_on_crash = true)");
            break;
        }
        if stop.load(Ordering::SeqCst)
            || done
            || fatal.is_some()
            || start_failure.is_some()
            || elapsed >= limit_s(&live_params)
        {
            break;
        }
        std::thread::sleep(SUPERVISE_PERIOD);
    }
    if live {
        eprintln!();
    }
    let duration_s = t0.elapsed().as_secs_f64();
    // The last status: the run is ending (`valhil top` says so).
    run_status.elapsed_s = duration_s;
    run_status.ending = 1;
    fill_node_status(&mut run_status, &procs, true);
    let _ = status_pub.publish_stamped(run_status);
    // A node still stopped by a stall fault must run again to stop.
    for t in node_faults.clear() {
        if signal_node_fault(&procs, &t).is_ok() {
            report(EventLevel::Info, EventCode::FaultEnd, &t.fault.describe());
        }
    }
    // Stop every node and collect their last health.
    stop_all(&mut procs);
    let _ = ev_sub.drain(&mut log_event);
    // The logger last: it drains what the nodes sent last, finishes the file and reports.
    let mut rrd = None;
    let mut report: Option<LoggerReport> = None;
    let mut rrd_status = None;
    if let Some(mut l) = logger.take() {
        terminate(&l.child);
        wait_or_kill(&mut l.child, LOGGER_FINISH_GRACE);
        let mut lines = Vec::new();
        while let Ok(line) = l.lines.try_recv() {
            lines.push(line);
        }
        match LoggerReport::from_stdout_lines(lines) {
            Ok(r) => report = r,
            Err(e) => eprintln!(
                "valhil run: warning: {e}; the counts of the recording {} are unknown",
                l.rrd.display()
            ),
        }
        rrd_status = Some(match &report {
            Some(r) if r.wrote_everything() => RrdStatus::Complete,
            _ => RrdStatus::Partial,
        });
        rrd = Some(l.rrd);
    } else if let Some(p) = logger_gone {
        rrd_status = Some(RrdStatus::Partial);
        rrd = Some(p);
    }
    if let Some(p) = &rrd
        && !p.exists()
    {
        rrd_status = Some(RrdStatus::Missing);
    }
    collect_health(&mut health_subs, &mut health, |_, _| {});
    let _ = fb_sub.drain(|f| flight.feedback(f));
    let can = watcher.stop();
    if let Some(e) = &can.first_error {
        eprintln!(
            "valhil run: warning: CAN watcher: {e} ({} lines not written)",
            can.log_errors
        );
    }
    let lost =
        truth_sub.stats().lost + sp_sub.stats().lost + cmd_sub.stats().lost + fb_sub.stats().lost;
    if let Some(f) = fatal {
        eprintln!("valhil run: {f}");
    }
    if let Some(f) = start_failure {
        return Err(anyhow::anyhow!("{f}; every node of the run was stopped")
            .context(NodeFailedAtStart)
            .context(format!("starting run `{prefix}`")));
    }
    let mut summary = RunSummary {
        airframe: cfg.run.airframe,
        mass_kg: run_mass_kg(&cfg),
        payload_kg: cfg.run.payload_kg,
        bus: cfg.run.bus.clone(),
        prefix,
        duration_s,
        // The flight's fields: FlightTally::fill below.
        reached_altitude: false,
        max_altitude_m: 0.0,
        final_altitude_m: 0.0,
        rms_xy_m: 0.0,
        max_xy_m: 0.0,
        max_alt_dev_m: 0.0,
        tracks: false,
        crashed: false,
        failsafes: 0,
        node_failures: failures,
        restarts,
        node_stalls: stalls,
        foreign_commands: 0,
        loops: health,
        can_bus_load_pct: bus_load_pct(can.bits, duration_s),
        can_frames: can.frames,
        can_overruns: can.overruns,
        candump: can.log.clone(),
        candump_lines: can.logged,
        candump_lost_lines: can.log_errors,
        lost_samples: lost,
        state_to_command_median_us: 0.0,
        state_to_command: Default::default(),
        sensor_to_esc: Default::default(),
        journal_figures: journals_in(&run_dir)
            .iter()
            .map(|j| super::summary::JournalFigures::of(j))
            .collect(),
        journals: journals_in(&run_dir),
        run_dir,
        rrd_segments: match (&report, &rrd) {
            (Some(r), _) if !r.segments.is_empty() => r.segments.clone(),
            (_, Some(p)) => super::summary::rrd_segment_paths(p),
            _ => Vec::new(),
        },
        rrd,
        rrd_status,
        logger_samples: report.as_ref().map(|r| r.samples),
        logger_lost_samples: report.as_ref().map(|r| r.lost),
        logger_unwritten_samples: report.as_ref().map(|r| r.unwritten),
        logger_throughput_samples_per_busy_s: report
            .as_ref()
            .map(|r| r.throughput_samples_per_busy_s),
        logger_busy_pct: report.as_ref().and_then(LoggerReport::busy_pct),
        criteria: cfg.criteria,
        min_altitude_after_reach_m: None,
        faults: faults_of(&event_log),
        events: event_log,
        events_dropped,
    };
    flight.fill(&mut summary, &cfg.criteria);
    Ok(summary)
}
