//! The sample services across iceoryx2: round trips, `latest`, `drain` with gaps, isolation of
//! run prefixes, several publishers, clean shutdown, stale resources of a killed process, and
//! the `bench ipc` plumbing. Child processes are this test binary re-run (`--exact` on one
//! test, with an environment variable); synchronisation is by pipes and messages, never by
//! sleeping, and nothing asserts a time.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::Mutex;

use valhil_bench::ipc::{
    BenchIpcConfig, Transport, bench_ipc_with_peer, serve_bench_peer_if_requested,
};
use valhil_core::ipc::samples::*;
use valhil_core::ipc::services::*;

const CHILD_ENV: &str = "VALHIL_IPC_TEST_STALE_CHILD";

/// A run prefix unique to this process and test.
fn prefix(tag: &str) -> String {
    format!("t{}-{tag}", std::process::id())
}

fn set(prefix: &str, node: &str) -> ServiceSet {
    ServiceSet::builder()
        .prefix(prefix)
        .node_name(node)
        .build()
        .expect("service set")
}

/// Publishes `sample` on `stream` and reads it back through the service layer.
fn round_trip<T: Sample + PartialEq>(set: &ServiceSet, stream: Stream, sample: T) {
    let mut sub = set.subscriber::<T>(stream).unwrap();
    let publisher = set.publisher::<T>(stream).unwrap();
    assert_eq!(publisher.publish(&sample).unwrap(), 1, "{stream}");
    let got = sub.latest().unwrap().expect("sample arrives");
    assert_eq!(got, sample, "{stream}");
    assert_eq!(sub.latest().unwrap(), None);
}

#[test]
fn every_sample_type_round_trips() {
    let p = prefix("rt");
    let s = set(&p, "rt");
    let t = now_ns();
    round_trip(
        &s,
        Stream::State,
        StateEstimate {
            timestamp_ns: t,
            sequence: 1,
            position_m: [1.0, 2.0, 3.0],
            velocity_m_s: [0.1, 0.2, 0.3],
            attitude_rad: [0.01, -0.02, 1.5],
            rates_rad_s: [0.5, 0.6, 0.7],
            source_timestamp_ns: t - 10,
            source_sequence: 9,
        },
    );
    round_trip(
        &s,
        Stream::Setpoint,
        SetpointSample {
            timestamp_ns: t,
            sequence: 2,
            position_m: [4.0, 5.0, 6.0],
            velocity_m_s: [1.0, 0.0, 0.0],
            yaw_rad: 0.3,
            phase: PhaseCode::Path.code(),
            reached_altitude: 1,
        },
    );
    round_trip(
        &s,
        Stream::Command,
        ActuatorCommand {
            timestamp_ns: t,
            sequence: 3,
            rotor_speed_rad_s: [400.0, 401.0, 402.0, 403.0],
            arm_m: [0.25, 0.26, 0.27, 0.28],
            state_sequence: 1,
            state_timestamp_ns: t - 5,
            armed: 1,
            motor_saturated: [0, 1, 0, 0],
            arm_saturated: [0, 0, 1, 0],
            thrust_saturated: 1,
            torque_saturated: [0, 0, 1],
            incarnation: 2,
            incarnation_token: 0xDEAD_BEEF,
            source_timestamp_ns: t - 9,
        },
    );
    let mut fb = ActuatorFeedback {
        timestamp_ns: t,
        sequence: 4,
        rotor_speed_rad_s: [399.0; 4],
        arm_m: [0.25; 4],
        failsafe: 1,
        failsafe_reason: FailsafeBit::EscLost.code() | FailsafeBit::TicLost.code(),
        ..ActuatorFeedback::default()
    };
    fb.esc[2] = EscHealth {
        rpm: 3800.0,
        voltage_v: 15.9,
        current_a: 4.2,
        temperature_k: 310.0,
        error_count: 3,
        lost: 1,
    };
    fb.tic[1] = TicHealth {
        operation_state: 10,
        lost: 0,
        error_bits: 0x42,
    };
    round_trip(&s, Stream::Feedback, fb);
    round_trip(
        &s,
        Stream::Health(NodeId::Control),
        LoopHealth {
            timestamp_ns: t,
            sequence: 5,
            period_ns: 1_000_000,
            measured_rate_hz: 999.8,
            jitter: DurationStats {
                min_ns: -2_000,
                median_ns: 3_000,
                p99_ns: 20_000,
                max_ns: 80_000,
            },
            exec: DurationStats {
                min_ns: 10_000,
                median_ns: 12_000,
                p99_ns: 30_000,
                max_ns: 90_000,
            },
            deadline_misses: 1,
            overruns: 0,
            ticks: 1234,
            node: NodeId::Control.code(),
            ..LoopHealth::default()
        },
    );
    round_trip(
        &s,
        Stream::Truth,
        PlantTruth {
            timestamp_ns: t,
            sequence: 6,
            sim_time_s: 12.5,
            position_m: [1.0, 1.0, 10.0],
            inputs: [19.6, 0.1, -0.1, 0.01],
            on_ground: 0,
            airborne_once: 1,
            crashed: 0,
            ..PlantTruth::default()
        },
    );
    let mut ev = Event::new(
        EventLevel::Warn,
        EventCode::Failsafe,
        NodeId::Actuators,
        "ESC 3 lost",
    );
    ev.stamp(7, t);
    round_trip(&s, Stream::Events, ev);
}

#[test]
fn health_streams_are_per_node() {
    let p = prefix("health");
    let s = set(&p, "health");
    let mut control = s
        .subscriber::<LoopHealth>(Stream::Health(NodeId::Control))
        .unwrap();
    let mut sensors_pub = s
        .publisher::<LoopHealth>(Stream::Health(NodeId::Sensors))
        .unwrap();
    let mut control_pub = s
        .publisher::<LoopHealth>(Stream::Health(NodeId::Control))
        .unwrap();
    sensors_pub.publish_stamped(LoopHealth::default()).unwrap();
    assert_eq!(control.latest().unwrap(), None);
    control_pub.publish_stamped(LoopHealth::default()).unwrap();
    assert!(control.latest().unwrap().is_some());
    assert_eq!(control.service(), format!("valhil/{p}/health/control"));
}

#[test]
fn latest_returns_only_the_newest() {
    let p = prefix("latest");
    let s = set(&p, "latest");
    let mut sub = s.subscriber::<StateEstimate>(Stream::State).unwrap();
    let mut publisher = s.publisher::<StateEstimate>(Stream::State).unwrap();
    assert_eq!(sub.latest().unwrap(), None);
    assert_eq!(sub.last(), None);
    for i in 0..5u32 {
        let sent = publisher
            .publish_stamped(StateEstimate {
                position_m: [f64::from(i), 0.0, 0.0],
                ..StateEstimate::default()
            })
            .unwrap();
        assert_eq!(sent.sequence, u64::from(i));
    }
    let newest = sub.latest().unwrap().expect("newest");
    assert_eq!((newest.sequence, newest.position_m[0]), (4, 4.0));
    assert_eq!(sub.latest().unwrap(), None, "nothing new since");
    assert_eq!(sub.last().map(|s| s.sequence), Some(4));
    let st = sub.stats();
    assert_eq!((st.received, st.skipped, st.lost), (5, 4, 0));
}

#[test]
fn typestate_loan_write_send() {
    let p = prefix("loan");
    let s = set(&p, "loan");
    let mut sub = s.subscriber::<ActuatorCommand>(Stream::Command).unwrap();
    let publisher = s.publisher::<ActuatorCommand>(Stream::Command).unwrap();
    let mut written = publisher.loan().unwrap().write(ActuatorCommand::default());
    written.payload_mut().rotor_speed_rad_s = [1.0, 2.0, 3.0, 4.0];
    written.payload_mut().stamp(11, now_ns());
    assert_eq!(written.payload().sequence, 11);
    assert_eq!(written.send().unwrap(), 1);
    // A loan dropped without sending publishes nothing and returns its memory.
    for _ in 0..2 * MAX_LOANED_SAMPLES {
        drop(publisher.loan().unwrap());
    }
    let got = sub.latest().unwrap().unwrap();
    assert_eq!((got.sequence, got.rotor_speed_rad_s[3]), (11, 4.0));
    assert_eq!(sub.latest().unwrap(), None);
}

#[test]
fn drain_sees_every_sample_and_counts_gaps() {
    let p = prefix("drain");
    let s = set(&p, "logger");
    let mut logger = s.subscriber::<SetpointSample>(Stream::Setpoint).unwrap();
    let publisher = s.publisher::<SetpointSample>(Stream::Setpoint).unwrap();
    let publish_seq = |seq: u64| {
        let mut sp = SetpointSample::default();
        sp.stamp(seq, now_ns());
        publisher.publish(&sp).unwrap();
    };
    // A gap of two (3 and 4 never sent).
    for seq in [0, 1, 2, 5, 6] {
        publish_seq(seq);
    }
    let mut seen = Vec::new();
    assert_eq!(logger.drain(|s| seen.push(s.sequence)).unwrap(), 5);
    assert_eq!(seen, [0, 1, 2, 5, 6]);
    assert_eq!(logger.stats().lost, 2);

    // A logger lagging 100 ms at 1 kHz loses nothing.
    for seq in 7..107 {
        publish_seq(seq);
    }
    let mut n = 0;
    let mut in_order = true;
    let mut expect = 7;
    logger
        .drain(|s| {
            in_order &= s.sequence == expect;
            expect += 1;
            n += 1;
        })
        .unwrap();
    assert_eq!((n, in_order, logger.stats().lost), (100, true, 2));

    // Overrunning the buffer drops the oldest samples, and the gap is counted.
    let overrun = 50;
    for seq in 107..107 + DEFAULT_SUBSCRIBER_BUFFER as u64 + overrun {
        publish_seq(seq);
    }
    let mut first = None;
    let n = logger.drain(|s| {
        first.get_or_insert(s.sequence);
    });
    assert_eq!(n.unwrap(), DEFAULT_SUBSCRIBER_BUFFER);
    assert_eq!(first, Some(107 + overrun));
    assert_eq!(logger.stats().lost, 2 + overrun);
}

#[test]
fn run_prefixes_are_isolated() {
    let (pa, pb) = (prefix("isoa"), prefix("isob"));
    let a = set(&pa, "a");
    let b = set(&pb, "b");
    let mut sub_b = b.subscriber::<StateEstimate>(Stream::State).unwrap();
    let mut sub_a = a.subscriber::<StateEstimate>(Stream::State).unwrap();
    // Each run has its own single `state` publisher.
    let mut pub_a = a.publisher::<StateEstimate>(Stream::State).unwrap();
    let _pub_b = b.publisher::<StateEstimate>(Stream::State).unwrap();
    pub_a.publish_stamped(StateEstimate::default()).unwrap();
    assert!(sub_a.latest().unwrap().is_some());
    assert_eq!(sub_b.latest().unwrap(), None);

    let files_a = a.resource_files();
    let files_b = resource_files(&pb);
    assert!(!files_a.is_empty() && !files_b.is_empty());
    let name = |p: &PathBuf| p.file_name().unwrap().to_string_lossy().into_owned();
    assert!(
        files_a
            .iter()
            .all(|f| name(f).starts_with(&file_prefix(&pa)))
    );
    assert!(
        files_b
            .iter()
            .all(|f| name(f).starts_with(&file_prefix(&pb)))
    );
    assert!(files_a.iter().all(|f| !files_b.contains(f)));
}

#[test]
fn single_producer_streams_refuse_a_second_publisher() {
    let p = prefix("single");
    let s = set(&p, "one");
    let other = set(&p, "two");
    let _first = s.publisher::<StateEstimate>(Stream::State).unwrap();
    let e = other
        .publisher::<StateEstimate>(Stream::State)
        .expect_err("second state publisher");
    assert!(e.to_string().contains(&format!("valhil/{p}/state")), "{e}");
}

#[test]
fn events_from_several_publishers_all_reach_the_logger() {
    let p = prefix("events");
    let logger_set = set(&p, "logger");
    let mut logger = logger_set.subscriber::<Event>(Stream::Events).unwrap();
    let nodes = [NodeId::Sensors, NodeId::Control, NodeId::Actuators];
    let sets: Vec<ServiceSet> = nodes.iter().map(|n| set(&p, &n.name())).collect();
    let mut pubs: Vec<_> = sets
        .iter()
        .map(|s| s.publisher::<Event>(Stream::Events).unwrap())
        .collect();
    // A second subscriber (a monitor) on the same stream.
    let mut monitor = logger_set.subscriber::<Event>(Stream::Events).unwrap();
    for round in 0..3 {
        for (node, publisher) in nodes.iter().zip(&mut pubs) {
            let e = Event::new(
                EventLevel::Info,
                EventCode::NodeStart,
                *node,
                &format!("{node} round {round}"),
            );
            assert_eq!(publisher.publish_stamped(e).unwrap().sequence, round);
        }
    }
    let mut got = Vec::new();
    logger
        .drain(|e| got.push((e.node_id(), e.message().to_string())))
        .unwrap();
    assert_eq!(got.len(), 9);
    for node in nodes {
        let mine: Vec<_> = got
            .iter()
            .filter(|(n, _)| *n == node)
            .map(|(_, m)| m.clone())
            .collect();
        let want: Vec<_> = (0..3).map(|r| format!("{node} round {r}")).collect();
        assert_eq!(mine, want, "per-publisher order");
    }
    // Every publisher numbers from 0: no false gaps.
    assert_eq!(logger.stats().lost, 0);
    assert_eq!(monitor.drain(|_| {}).unwrap(), 9);

    // A late logger gets the recent events from the history once the publishers send again
    // (or update their connections).
    let mut late = logger_set.subscriber::<Event>(Stream::Events).unwrap();
    for publisher in &pubs {
        publisher.update_connections().unwrap();
    }
    assert_eq!(late.drain(|_| {}).unwrap(), 9);
}

#[test]
fn late_joiner_gets_the_newest_health_from_history_and_only_fresh_state() {
    let p = prefix("history");
    let s = set(&p, "history");
    let mut health = s
        .publisher::<LoopHealth>(Stream::Health(NodeId::Control))
        .unwrap();
    let mut state = s.publisher::<StateEstimate>(Stream::State).unwrap();
    for _ in 0..3 {
        health.publish_stamped(LoopHealth::default()).unwrap();
        state.publish_stamped(StateEstimate::default()).unwrap();
    }
    let mut late_health = s
        .subscriber::<LoopHealth>(Stream::Health(NodeId::Control))
        .unwrap();
    let mut late_state = s.subscriber::<StateEstimate>(Stream::State).unwrap();
    health.update_connections().unwrap();
    state.update_connections().unwrap();
    assert_eq!(late_health.latest().unwrap().map(|s| s.sequence), Some(2));
    // The data path keeps no history: nothing from before the subscriber joined, then the
    // next sample.
    assert_eq!(late_state.latest().unwrap(), None);
    state.publish_stamped(StateEstimate::default()).unwrap();
    assert_eq!(late_state.latest().unwrap().map(|s| s.sequence), Some(3));
    // Nor the operator's requests: an arm sent before a node started never reaches it.
    let mut operator = s.publisher::<OperatorCommand>(Stream::Operator).unwrap();
    operator
        .publish_stamped(OperatorCommand {
            command: OperatorCode::Arm.code(),
            ..OperatorCommand::default()
        })
        .unwrap();
    let mut late_operator = s.subscriber::<OperatorCommand>(Stream::Operator).unwrap();
    operator.update_connections().unwrap();
    assert_eq!(late_operator.drain(|_| {}).unwrap(), 0);
}

#[test]
fn clean_shutdown_leaves_nothing() {
    let p = prefix("shutdown");
    assert!(resource_files(&p).is_empty());
    {
        let a = set(&p, "a");
        let b = set(&p, "b");
        let mut state_pub = a.publisher::<StateEstimate>(Stream::State).unwrap();
        let mut state_sub = b.subscriber::<StateEstimate>(Stream::State).unwrap();
        let mut ev_a = a.publisher::<Event>(Stream::Events).unwrap();
        let ev_b = b.publisher::<Event>(Stream::Events).unwrap();
        let mut ev_sub = a.subscriber::<Event>(Stream::Events).unwrap();
        let _truth = b.publisher::<PlantTruth>(Stream::Truth).unwrap();
        let _health = a
            .subscriber::<LoopHealth>(Stream::Health(NodeId::Logger))
            .unwrap();
        state_pub.publish_stamped(StateEstimate::default()).unwrap();
        ev_a.publish_stamped(Event::default()).unwrap();
        ev_b.publish(&Event::default()).unwrap();
        assert!(state_sub.latest().unwrap().is_some());
        assert_eq!(ev_sub.drain(|_| {}).unwrap(), 2);
        let during = resource_files(&p);
        assert!(
            during.iter().any(|f| f.starts_with("/dev/shm")),
            "services live in /dev/shm: {during:?}"
        );
        assert!(
            during.iter().any(|f| f.starts_with("/tmp/iceoryx2")),
            "node and service files under /tmp/iceoryx2: {during:?}"
        );
        // Ports drop first (declared last), then the sets.
    }
    assert_eq!(resource_files(&p), Vec::<PathBuf>::new());
}

/// Serialises the tests that create dead nodes or clean every run, so that one test's
/// `clean(None)` cannot remove another test's dead node before that test looks at it.
static DEAD_NODES: Mutex<()> = Mutex::new(());

fn lock_dead_nodes() -> std::sync::MutexGuard<'static, ()> {
    DEAD_NODES.lock().unwrap_or_else(|e| e.into_inner())
}

const STALE_TEST: &str = "stale_resources_of_a_killed_process_are_removed";

/// The child of [`STALE_TEST`]: takes the single `state` publisher slot, says so, and waits to
/// be killed.
fn stale_child(prefix: &str) {
    let s = set(prefix, "stale-child");
    let mut publisher = s.publisher::<StateEstimate>(Stream::State).unwrap();
    let mut events = s.publisher::<Event>(Stream::Events).unwrap();
    publisher.publish_stamped(StateEstimate::default()).unwrap();
    let up = Event::new(
        EventLevel::Info,
        EventCode::NodeStart,
        NodeId::Estimator,
        "up",
    );
    events.publish_stamped(up).unwrap();
    println!("\nREADY {}", std::process::id());
    // Blocks until the parent kills this process (the parent keeps stdin open).
    let mut line = String::new();
    let _ = std::io::stdin().read_line(&mut line);
    panic!("the stale child was not killed");
}

/// Starts a [`stale_child`] on run `prefix`, waits until it holds its ports, SIGKILLs it and
/// returns its pid.
fn spawn_and_kill_stale_child(prefix: &str, before_kill: impl FnOnce(i64)) -> i64 {
    let exe = std::env::current_exe().unwrap();
    let mut child = Command::new(exe)
        .args([STALE_TEST, "--exact", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, prefix)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("spawning the child");
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let pid = loop {
        let line = lines
            .next()
            .expect("the child exited before it was ready")
            .unwrap();
        if let Some(pid) = line.strip_prefix("READY ") {
            break pid.trim().parse::<i64>().unwrap();
        }
    };
    assert_eq!(pid, i64::from(child.id()));
    before_kill(pid);
    child.kill().unwrap(); // SIGKILL: no destructor runs in the child
    child.wait().unwrap();
    pid
}

#[test]
fn stale_resources_of_a_killed_process_are_removed() {
    if let Ok(p) = std::env::var(CHILD_ENV) {
        stale_child(&p);
        return;
    }
    let _guard = lock_dead_nodes();

    // 1. `clean` removes a killed process's node.
    let p = prefix("stale");
    let parent = ServiceSet::builder()
        .prefix(&p)
        .node_name("parent")
        .clean_on_start(false)
        .build()
        .unwrap();
    let child_pid = spawn_and_kill_stale_child(&p, |pid| {
        // The live child holds the only `state` publisher slot, and `clean` leaves it alone.
        assert!(parent.publisher::<StateEstimate>(Stream::State).is_err());
        let alive = clean(Some(&p));
        assert!(alive.dead_nodes_removed.is_empty(), "{}", alive.render());
        assert!(
            alive
                .alive_nodes
                .iter()
                .any(|n| n.pid == pid && n.name == "stale-child"),
            "{}",
            alive.render()
        );
    });
    // Nothing may open a service of the run before `clean` looks: iceoryx2 0.10 itself
    // removes dead nodes of a service whenever the service is opened.
    let report = clean(Some(&p));
    assert!(report.is_ok(), "{}", report.render());
    assert_eq!(report.prefixes, std::slice::from_ref(&p));
    assert_eq!(report.dead_nodes_removed.len(), 1, "{}", report.render());
    let dead = &report.dead_nodes_removed[0];
    assert_eq!((dead.pid, dead.name.as_str()), (child_pid, "stale-child"));
    assert!(report.alive_nodes.iter().any(|n| n.name == "parent"));
    assert!(!report.removed_files.is_empty(), "{}", report.render());
    assert!(
        report.removed_files.iter().all(|f| !f.exists()),
        "{}",
        report.render()
    );
    assert!(report.render().contains("stale-child"));
    assert!(
        !std::path::Path::new("/tmp/iceoryx2/nodes")
            .join(&dead.id)
            .exists(),
        "the dead node's directory is gone"
    );
    // Nothing dead is left, and the slot is free again.
    assert!(clean(Some(&p)).dead_nodes_removed.is_empty());
    let mut publisher = parent.publisher::<StateEstimate>(Stream::State).unwrap();
    let mut sub = parent.subscriber::<StateEstimate>(Stream::State).unwrap();
    publisher.publish_stamped(StateEstimate::default()).unwrap();
    assert_eq!(sub.latest().unwrap().map(|s| s.sequence), Some(0));
    drop((publisher, sub, parent));
    assert_eq!(resource_files(&p), Vec::<PathBuf>::new());

    // 2. The next `ServiceSet` of the run does the same at start-up.
    let p = prefix("startup");
    let child_pid = spawn_and_kill_stale_child(&p, |_| {});
    let s = set(&p, "restarted");
    let report = s.startup_clean();
    assert_eq!(report.dead_nodes_removed.len(), 1, "{}", report.render());
    assert_eq!(report.dead_nodes_removed[0].pid, child_pid);
    let mut publisher = s.publisher::<StateEstimate>(Stream::State).unwrap();
    publisher.publish_stamped(StateEstimate::default()).unwrap();
    drop((publisher, s));
    assert_eq!(resource_files(&p), Vec::<PathBuf>::new());
}

#[test]
fn clean_all_lists_live_runs_and_leaves_them_alone() {
    let _guard = lock_dead_nodes();
    let p = prefix("all");
    let s = set(&p, "alive");
    let publisher = s.publisher::<SetpointSample>(Stream::Setpoint).unwrap();
    let report = clean(None);
    assert!(report.prefixes.contains(&p), "{}", report.render());
    assert!(
        report
            .alive_nodes
            .iter()
            .any(|n| n.prefix == p && n.name == "alive"),
        "{}",
        report.render()
    );
    assert!(report.dead_nodes_removed.iter().all(|n| n.prefix != p));
    // Still working.
    let mut sub = s.subscriber::<SetpointSample>(Stream::Setpoint).unwrap();
    publisher.publish(&SetpointSample::default()).unwrap();
    assert!(sub.latest().unwrap().is_some());
}

#[test]
fn bench_ipc_measures_every_transport() {
    if let Some(result) = serve_bench_peer_if_requested() {
        result.expect("bench peer");
        return;
    }
    let mut peer = Command::new(std::env::current_exe().unwrap());
    peer.args([
        "bench_ipc_measures_every_transport",
        "--exact",
        "--test-threads=1",
    ]);
    let cfg = BenchIpcConfig {
        rounds: 200,
        warmup: 10,
        blocks: 4,
        ..BenchIpcConfig::default()
    };
    let report = bench_ipc_with_peer(peer, &cfg).expect("bench");
    assert_eq!(report.series.len(), Transport::ALL.len());
    for t in Transport::ALL {
        let s = report.get(t).unwrap();
        assert_eq!(s.samples, 200, "{t:?}");
        assert!(s.min_ns <= s.median_ns && s.median_ns <= s.p99_ns && s.p99_ns <= s.max_ns);
    }
    assert!(report.valhil_over_raw_median > 0.0 && report.udp_over_valhil_median > 0.0);
    // The split multiplies back to the whole (each ratio is of the medians).
    let split = report.settings_over_raw_median * report.valhil_over_settings_median;
    assert!(
        (split - report.valhil_over_raw_median).abs() < 1e-9 * split.max(1.0),
        "{report:?}"
    );
    let text = report.render();
    assert!(
        text.contains("valhil / raw")
            && text.contains("half the round trip")
            && text.contains("raw, valhil settings")
            && text.contains("of which the settings"),
        "{text}"
    );
    assert!(
        serde_json::to_string(&report)
            .unwrap()
            .contains("valhil_over_raw_median")
    );
    // The bench's runs are gone once it returns.
    let tag = format!("valhil_bench{}-", std::process::id());
    let left: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&tag))
        .map(|e| e.path())
        .collect();
    assert!(left.is_empty(), "{left:?}");
}
