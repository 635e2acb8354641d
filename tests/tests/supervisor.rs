//! `valhil run` when the supervisor or a node dies, hangs or is impersonated: every check is
//! made from outside (processes in /proc, the test's own participant on the run's CAN bus and
//! its own iceoryx2 subscribers, exit codes, the summary JSON). Deadlines are generous and only
//! bound the waits; no test asserts a time.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;
use valhil_core::ipc::samples::{
    ActuatorCommand, Event, EventCode, LoopHealth, NodeId, PlantTruth,
};
use valhil_core::ipc::services::{ServiceSet, Stream};
use valhil_drivers::can::{BusOptions, open_bus};
use valhil_drivers::dronecan::{Decoder, KnownMessage, ReassemblerConfig};
use valhil_tests::run::{
    Run, alive, node_pids, pids_of, scratch, serial, signal, unique, wait_for, write_config,
};
use valhil_tests::valhil_bin;

/// A run of this test: its own prefix, bus and folder.
struct SupRun {
    run: Run,
    prefix: String,
    bus: String,
    dir: PathBuf,
    config: PathBuf,
}

impl SupRun {
    /// Starts `valhil run --json --no-logger` with `[run]` keys `run_keys` (and the prefix).
    fn start(name: &str, run_keys: &str) -> SupRun {
        let dir = scratch(&format!("sup-{name}"));
        let prefix = unique(&format!("sup{name}"));
        let bus = format!("shm:{prefix}");
        let config = write_config(
            &dir,
            "run.toml",
            &format!(
                "[run]\nprefix = \"{prefix}\"\npayload_kg = 0.0\n{run_keys}\n[run.tic]\nports = [\"emulated\"]\n"
            ),
        );
        let run = Run::builder(&dir)
            .args(["--duration", "120"])
            .bus(&bus)
            .config(&config)
            .echo_stderr()
            .spawn();
        SupRun {
            run,
            prefix,
            bus,
            dir,
            config,
        }
    }

    fn services(&self) -> ServiceSet {
        ServiceSet::builder()
            .prefix(&self.prefix)
            .node_name("sup-observer")
            .build()
            .unwrap()
    }

    /// The pids of the run's node `name` (`valhil node <name> ... --prefix P`).
    fn node_pids(&self, name: &str) -> Vec<i32> {
        node_pids(name, &self.prefix)
    }

    /// SIGINT, then the summary.
    fn finish(self) -> (Value, String) {
        let out = self.run.finish().summary_and_stderr();
        std::fs::remove_dir_all(&self.dir).ok();
        out
    }
}

/// Waits until the plant's truth shows the vehicle above `z_m`.
fn wait_airborne(services: &ServiceSet, z_m: f64) {
    let mut truth = services.subscriber::<PlantTruth>(Stream::Truth).unwrap();
    let mut z = 0.0f64;
    wait_for(&format!("the vehicle above {z_m} m"), || {
        let _ = truth.drain(|t| z = t.position_m[2]);
        z > z_m
    });
}

/// Waits until `n` commands of control incarnation `incarnation` have come.
fn wait_commands(
    commands: &mut valhil_core::ipc::services::SampleSubscriber<ActuatorCommand>,
    incarnation: u64,
    n: usize,
) {
    let mut seen = 0;
    wait_for(
        &format!("commands of control incarnation {incarnation}"),
        || {
            let _ = commands.drain(|c| seen += usize::from(c.incarnation == incarnation));
            seen >= n
        },
    );
}

/// Waits until the loop of `node` has published its health (the supervisor watches its ticks
/// from then on; before, a silent node is still starting).
fn wait_health(services: &ServiceSet, node: NodeId) {
    let mut health = services
        .subscriber::<LoopHealth>(Stream::Health(node))
        .unwrap();
    let mut ticks = 0;
    wait_for(&format!("the {node} loop's health"), || {
        let _ = health.drain(|h| ticks = h.ticks);
        ticks > 0
    });
}

/// `valhil arm --prefix P`, retried until it succeeds.
fn arm(prefix: &str) {
    wait_for("arming", || {
        Command::new(valhil_bin())
            .args(["arm", "--prefix", prefix])
            .output()
            .expect("valhil arm")
            .status
            .success()
    });
}

/// The test's own participant on the run's bus: every ESC command (RPMCommand) it decodes.
struct EscWatch {
    stop: Arc<AtomicBool>,
    commands: Arc<Mutex<Vec<Vec<i32>>>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl EscWatch {
    fn open(bus: &str) -> Self {
        let mut bus = open_bus(bus, &BusOptions::default()).expect("open the run's shm bus");
        let stop = Arc::new(AtomicBool::new(false));
        let commands = Arc::new(Mutex::new(Vec::new()));
        let (s, c) = (stop.clone(), commands.clone());
        let thread = std::thread::spawn(move || {
            let mut dec = Decoder::new(ReassemblerConfig::default());
            let t0 = Instant::now();
            loop {
                let done = s.load(Ordering::SeqCst);
                // After the stop request: drain what is queued, then end.
                let frame = if done {
                    bus.try_recv()
                } else {
                    bus.recv_timeout(Duration::from_millis(20))
                };
                match frame {
                    Ok(Some(f)) => {
                        let now = t0.elapsed().as_nanos() as u64;
                        if let Ok(Some(r)) = dec.push(&f, now)
                            && let KnownMessage::RpmCommand(cmd) = r.message
                        {
                            c.lock().unwrap().push(cmd.rpm.as_slice().to_vec());
                        }
                    }
                    Ok(None) if done => break,
                    Ok(None) => {}
                    Err(e) => panic!("reading the bus: {e}"),
                }
            }
        });
        Self {
            stop,
            commands,
            thread: Some(thread),
        }
    }

    fn count(&self) -> usize {
        self.commands.lock().unwrap().len()
    }

    /// The commands decoded from index `from` on.
    fn since(&self, from: usize) -> Vec<Vec<i32>> {
        self.commands.lock().unwrap()[from..].to_vec()
    }

    /// Drains the bus and stops; returns every command decoded.
    fn stop(mut self) -> Vec<Vec<i32>> {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            t.join().unwrap();
        }
        std::mem::take(&mut *self.commands.lock().unwrap())
    }
}

/// `kill -9` of `valhil run` mid-flight: each node notices its supervisor is gone and stops;
/// the last ESC command on the bus (seen by the test's own bus participant) is zero on every
/// motor; `valhil clean` then leaves no file of the run behind. The time the nodes took to go
/// is printed, not asserted. (No logger: its SIGTERM handling is not part of this test.)
#[test]
fn killed_supervisor_takes_its_nodes_down_with_zero_rotor_commands() {
    let _one = serial();
    let run = SupRun::start("kill9", "auto_arm = true\nstop_on_crash = false");
    let esc = EscWatch::open(&run.bus);
    let services = run.services();
    wait_airborne(&services, 0.5);
    let nodes: Vec<i32> = ["plant", "sensors", "control", "actuators"]
        .iter()
        .flat_map(|n| run.node_pids(n))
        .collect();
    assert_eq!(nodes.len(), 4, "four nodes: {nodes:?}");
    assert!(
        esc.since(0).iter().any(|c| c.iter().any(|&r| r != 0)),
        "the rotors were commanded before the kill"
    );
    let t0 = Instant::now();
    run.run.kill9();
    wait_for("every node of the killed supervisor to exit", || {
        nodes.iter().all(|&p| !alive(p))
    });
    eprintln!(
        "nodes gone {:.3} s after the supervisor's SIGKILL",
        t0.elapsed().as_secs_f64()
    );
    let commands = esc.stop();
    let last = commands.last().expect("ESC commands on the bus");
    assert!(
        last.iter().all(|&r| r == 0),
        "last ESC command on the bus: {last:?}"
    );
    // The run's iceoryx2 files: what the dead supervisor left is removed by `valhil clean`.
    drop(services);
    let clean = Command::new(valhil_bin())
        .args(["clean", "--prefix", &run.prefix])
        .output()
        .unwrap();
    assert!(
        clean.status.success(),
        "valhil clean: {}",
        String::from_utf8_lossy(&clean.stdout)
    );
    let left = valhil_core::ipc::services::resource_files(&run.prefix);
    assert!(left.is_empty(), "stale files of the run: {left:?}");
    std::fs::remove_dir_all(&run.dir).ok();
}

/// `kill -9` of the plant with `restart = "on_failure"`: the supervisor starts a new plant (a
/// new Tic pty) and the actuators again on it, so that a new `valhil arm` succeeds and the
/// vehicle flies on (it climbs from the ground again).
#[test]
fn restarted_plant_keeps_the_tic_boards_reachable_and_flies_on() {
    let _one = serial();
    let run = SupRun::start(
        "plant",
        "auto_arm = false\nrestart = \"on_failure\"\nstop_on_crash = false",
    );
    let services = run.services();
    let mut events = services.subscriber::<Event>(Stream::Events).unwrap();
    arm(&run.prefix);
    wait_airborne(&services, 0.5);
    let plant = run.node_pids("plant");
    let actuators = run.node_pids("actuators");
    assert_eq!((plant.len(), actuators.len()), (1, 1));
    let _ = events.drain(|_| {});
    signal(plant[0], libc::SIGKILL);
    // A new plant and new actuators start.
    let (mut new_plant, mut new_actuators) = (false, None);
    wait_for("the plant and the actuators to start again", || {
        let _ = events.drain(|e| {
            if e.code == EventCode::NodeStart.code() {
                new_plant |= e.node_id() == NodeId::Plant;
                if e.node_id() == NodeId::Actuators {
                    new_actuators = Some(e.timestamp_ns);
                }
            }
        });
        new_plant && new_actuators.is_some()
    });
    let restarted_ns = new_actuators.unwrap();
    // The new plant starts on the ground; armed again, the vehicle climbs.
    let mut truth = services.subscriber::<PlantTruth>(Stream::Truth).unwrap();
    let mut low = false;
    wait_for("the new plant on the ground", || {
        let _ = truth.drain(|t| low |= t.position_m[2] < 0.1);
        low
    });
    arm(&run.prefix);
    wait_airborne(&services, 0.5);
    let mut tic_faults = Vec::new();
    let _ = events.drain(|e| {
        if e.code == EventCode::Failsafe.code()
            && e.message().contains("Tic")
            && e.timestamp_ns > restarted_ns
        {
            tic_faults.push(e.message().to_string());
        }
    });
    assert!(tic_faults.is_empty(), "{tic_faults:?}");
    drop((events, truth, services));
    let (doc, log) = run.finish();
    assert!(doc["restarts"].as_u64().unwrap() >= 2, "{doc}\n{log}");
    assert!(log.contains("the plant node exited"), "{log}");
}

/// SIGSTOP of the control node with `restart = "on_failure"`: the supervisor sees it stop
/// ticking, reports it (an event of its own, the summary), kills it and starts a new one.
#[test]
fn stopped_control_node_is_reported_killed_and_restarted() {
    let _one = serial();
    // On the ground (not armed): a stopped controller cannot crash the vehicle and end the run.
    let run = SupRun::start("stall", "auto_arm = false\nrestart = \"on_failure\"");
    let services = run.services();
    let mut events = services.subscriber::<Event>(Stream::Events).unwrap();
    let mut commands = services
        .subscriber::<ActuatorCommand>(Stream::Command)
        .unwrap();
    wait_commands(&mut commands, 1, 100);
    wait_health(&services, NodeId::Control);
    let control = run.node_pids("control");
    assert_eq!(control.len(), 1, "{control:?}");
    signal(control[0], libc::SIGSTOP);
    let mut stalled = None;
    let mut restarted = false;
    wait_for("the stall event and the restarted control node", || {
        let _ = events.drain(|e| {
            if e.code == EventCode::NodeStalled.code()
                && e.node_id() == NodeId::Supervisor
                && e.message().contains("control")
            {
                stalled.get_or_insert_with(|| e.message().to_string());
            }
            restarted |= e.code == EventCode::NodeStart.code() && e.node_id() == NodeId::Control;
        });
        stalled.is_some() && restarted
    });
    let stalled_msg = stalled.unwrap();
    assert!(stalled_msg.contains("stopped ticking"), "{stalled_msg}");
    // The stopped process was killed, and a new one commands.
    wait_for("the stopped control node to be gone", || !alive(control[0]));
    wait_commands(&mut commands, 2, 100);
    drop((events, commands, services));
    let (doc, log) = run.finish();
    assert_eq!(doc["node_stalls"], 1, "{doc}\n{log}");
    assert!(doc["restarts"].as_u64().unwrap() >= 1, "{doc}\n{log}");
}

/// SIGSTOP of the control node with `restart = "never"`: reported as stalled, not killed; after
/// SIGCONT reported as ticking again; the summary counts the stall.
#[test]
fn stopped_control_node_is_reported_without_restart() {
    let _one = serial();
    let run = SupRun::start("stallnr", "auto_arm = false\nrestart = \"never\"");
    let services = run.services();
    let mut events = services.subscriber::<Event>(Stream::Events).unwrap();
    let mut commands = services
        .subscriber::<ActuatorCommand>(Stream::Command)
        .unwrap();
    wait_commands(&mut commands, 1, 100);
    wait_health(&services, NodeId::Control);
    let control = run.node_pids("control");
    assert_eq!(control.len(), 1, "{control:?}");
    signal(control[0], libc::SIGSTOP);
    let (stalled, again) = (std::cell::Cell::new(false), std::cell::Cell::new(false));
    let on_event = |e: &Event| {
        if e.code == EventCode::NodeStalled.code() && e.node_id() == NodeId::Supervisor {
            stalled.set(stalled.get() || e.message().contains("stopped ticking"));
            again.set(again.get() || e.message().contains("ticks again"));
        }
    };
    wait_for("the stall event", || {
        let _ = events.drain(on_event);
        stalled.get()
    });
    assert!(alive(control[0]), "restart = never: the node is left alone");
    signal(control[0], libc::SIGCONT);
    wait_for("the node ticking again", || {
        let _ = events.drain(on_event);
        again.get()
    });
    drop((events, commands, services));
    let (doc, log) = run.finish();
    assert_eq!(doc["node_stalls"], 1, "{doc}\n{log}");
    assert_eq!(doc["restarts"], 0, "{doc}\n{log}");
}

/// After the control node dies, a `valhil node control --prefix P` started by hand takes the
/// command stream, and the vehicle is armed: the actuators refuse its commands (an
/// event, counted in the summary), and every ESC command on the bus stays zero.
#[test]
fn foreign_control_node_cannot_command_the_rotors() {
    let _one = serial();
    // No restart within the test: the foreign node has the command stream to itself. On the
    // ground, not armed: the dead controller cannot crash the vehicle and end the run.
    let run = SupRun::start(
        "foreign",
        "auto_arm = false\nrestart = \"on_failure\"\nrestart_delay_s = 60.0",
    );
    let esc = EscWatch::open(&run.bus);
    let services = run.services();
    let mut events = services.subscriber::<Event>(Stream::Events).unwrap();
    let mut commands = services
        .subscriber::<ActuatorCommand>(Stream::Command)
        .unwrap();
    wait_commands(&mut commands, 1, 100);
    let control = run.node_pids("control");
    assert_eq!(control.len(), 1, "{control:?}");
    signal(control[0], libc::SIGKILL);
    wait_for("the control node to be gone", || !alive(control[0]));
    let mut foreign = Command::new(valhil_bin())
        .args(["node", "control", "--config"])
        .arg(&run.config)
        .args(["--prefix", &run.prefix])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn the foreign control node");
    let mut flying = 0;
    wait_for("non-zero commands from the foreign control node", || {
        let _ = commands.drain(|c| {
            flying +=
                usize::from(c.incarnation == 0 && c.rotor_speed_rad_s.iter().any(|&w| w > 0.0))
        });
        flying > 50
    });
    // Arm while the foreign node commands, and watch the bus.
    let from = esc.count();
    let prefix = run.prefix.clone();
    let arming = std::thread::spawn(move || {
        Command::new(valhil_bin())
            .args(["arm", "--prefix", &prefix])
            .output()
            .expect("valhil arm")
    });
    let arm_out = arming.join().unwrap();
    let after_arm = esc.count();
    wait_for("ESC commands after arming", || {
        esc.count() > after_arm + 400
    });
    let mut refused = false;
    wait_for("the actuators' refusal event", || {
        let _ = events.drain(|e| {
            refused |=
                e.code == EventCode::ForeignCommand.code() && e.node_id() == NodeId::Actuators
        });
        refused
    });
    let seen = esc.since(from);
    let nonzero: Vec<&Vec<i32>> = seen.iter().filter(|c| c.iter().any(|&r| r != 0)).collect();
    assert!(
        nonzero.is_empty(),
        "{} of {} ESC commands after arming were non-zero (arm: {}), first {:?}",
        nonzero.len(),
        seen.len(),
        arm_out.status,
        nonzero.first()
    );
    signal(foreign.id() as i32, libc::SIGTERM);
    foreign.wait().unwrap();
    drop(esc.stop());
    drop((events, commands, services));
    let (doc, log) = run.finish();
    assert!(
        doc["foreign_commands"].as_u64().unwrap() > 0,
        "{doc}\n{log}"
    );
}

/// A run whose actuators fail at start (their Tic port does not exist) does not start: the
/// error names the node and the port, the exit status is a failure, and no process of the run
/// (node or logger) is left, even with `restart = "on_failure"`.
#[test]
fn a_node_failing_at_start_stops_the_whole_run() {
    let _one = serial();
    let dir = scratch("sup-startfail");
    let prefix = unique("supstartfail");
    let port = format!("/nonexistent/valhil-tic-{}", std::process::id());
    let config = write_config(
        &dir,
        "run.toml",
        &format!(
            "[run]\nprefix = \"{prefix}\"\nauto_arm = true\nrestart = \"on_failure\"\n[run.tic]\nports = [\"{port}\"]\n"
        ),
    );
    let out = Run::builder(&dir)
        .with_logger()
        .args(["--duration", "30"])
        .bus(&format!("shm:{prefix}"))
        .config(&config)
        .output();
    let stderr = &out.stderr;
    assert_ne!(out.code, Some(0), "the run started: {stderr}");
    assert!(
        stderr.contains("actuators node failed at start") && stderr.contains(&port),
        "{stderr}"
    );
    let left = pids_of(&format!("--prefix {prefix}"));
    assert!(left.is_empty(), "processes of the run left: {left:?}");
    assert!(
        out.stdout.is_empty(),
        "no summary of a run that did not start"
    );
    std::fs::remove_dir_all(&dir).ok();
}
