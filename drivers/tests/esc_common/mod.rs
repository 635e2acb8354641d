//! Backend-independent ESC round-trip bodies: each takes a factory that opens one more
//! participant of the same bus, so loopback, shm and (with `vcan-tests`) vcan run the same
//! checks. Simulated time is passed as `now_ns`; real time only bounds how long a frame in
//! flight may take to arrive (a failure deadline, never a performance threshold).
#![allow(dead_code)]
// Motor-indexed loops over several per-motor arrays read clearer with an index.
#![allow(clippy::needless_range_loop)]

use std::f64::consts::PI;
use std::time::{Duration, Instant};

use valhil_drivers::can::CanBus;
use valhil_drivers::dronecan::{
    Decoder, Health, KnownMessage, NodeId, ReassemblerConfig, float16::quantize_f16,
};
use valhil_drivers::emulated::escs::{EmulatedEscConfig, EmulatedEscs, EscNodeLayout};
use valhil_drivers::esc::{CommandKind, EscDriver, EscDriverConfig, EscHealth, rad_s_to_rpm};

/// Generous bound for frames that must arrive.
pub const ARRIVES: Duration = Duration::from_secs(10);
const MS: u64 = 1_000_000;
const T0: u64 = 10_000 * MS;
/// Half an RPM in rad/s: the rounding of an RPMCommand.
const RPM_HALF_STEP_RAD_S: f64 = 0.5 * 2.0 * PI / 60.0;

/// Repeats `step` until it returns true; fails after [`ARRIVES`] of real time.
pub fn until(what: &str, mut step: impl FnMut() -> bool) {
    let start = Instant::now();
    while !step() {
        assert!(
            start.elapsed() < ARRIVES,
            "{what}: not done within {ARRIVES:?}"
        );
        std::thread::yield_now();
    }
}

fn layouts() -> [(EscNodeLayout, Vec<u8>); 2] {
    [
        (EscNodeLayout::PerEsc, vec![1, 2, 3, 4]),
        (EscNodeLayout::FourInOne, vec![1]),
    ]
}

/// The emulated ESCs receive every pending frame at `now_ns` until `done` holds.
fn escs_until<B: CanBus>(
    escs: &mut EmulatedEscs,
    bus: &mut B,
    now_ns: u64,
    what: &str,
    mut done: impl FnMut(&EmulatedEscs) -> bool,
) {
    until(what, || {
        escs.poll(bus, now_ns).expect("emulated ESC poll");
        done(escs)
    });
}

/// The driver ticks at `now_ns` until `done` holds.
fn driver_until<B: CanBus>(
    driver: &mut EscDriver<B>,
    now_ns: u64,
    what: &str,
    mut done: impl FnMut(&EscDriver<B>) -> bool,
) {
    until(what, || {
        driver.tick(now_ns).expect("driver tick");
        done(driver)
    });
}

/// Driver sets speeds -> the emulated ESCs command them (within rounding) -> they report the
/// measured speeds with voltage and current -> the driver tracks them, none lost. For both
/// command types and both node layouts.
pub fn round_trip<B: CanBus>(mut open: impl FnMut() -> B) {
    for command in [CommandKind::Rpm, CommandKind::Raw] {
        for (layout, status_node_ids) in layouts() {
            let what = format!("{command:?} {layout:?}");
            let mut driver = EscDriver::new(
                open(),
                EscDriverConfig {
                    command,
                    status_node_ids,
                    ..Default::default()
                },
            )
            .expect("driver");
            let mut plant = open();
            let esc_config = EmulatedEscConfig {
                layout,
                ..Default::default()
            };
            let mut escs = EmulatedEscs::new(esc_config.clone()).expect("escs");

            let speeds = [400.0, 410.5, 420.25, 430.125];
            assert!(driver.set_speeds(speeds, T0).expect("set_speeds"), "{what}");
            escs_until(&mut escs, &mut plant, T0, &what, |e| {
                e.counters().rpm_commands + e.counters().raw_commands == 1
            });
            let commanded = escs.commanded_rad_s(T0);
            let tol = match command {
                CommandKind::Rpm => RPM_HALF_STEP_RAD_S,
                CommandKind::Raw => 0.5 * 500.0 / 8191.0,
            };
            for m in 0..4 {
                assert!(
                    (commanded[m] - speeds[m]).abs() <= tol + 1e-12,
                    "{what}: M{} commanded {} for {}",
                    m + 1,
                    commanded[m],
                    speeds[m]
                );
                assert_ne!(commanded[m], 0.0);
            }

            // The plant spins the rotors a little below the command and the ESCs report it.
            let measured = commanded.map(|w| w - 3.0);
            escs.set_measured_rad_s(measured);
            let t1 = T0 + 20 * MS;
            let report = escs.poll(&mut plant, t1).expect("poll");
            assert_eq!(report.status_sent, 4, "{what}: one status per ESC at 50 Hz");
            let expected_rpm = measured.map(rad_s_to_rpm);
            driver_until(&mut driver, t1, &what, |d| {
                (0..4).all(|m| d.esc_status(m).is_some_and(|t| t.rpm == expected_rpm[m]))
            });
            let total_a: f64 = measured.iter().map(|&w| esc_config.current_a(w)).sum();
            let volts = 16.0 - 0.02 * total_a;
            for m in 0..4 {
                let t = driver.esc_status(m).expect("status");
                assert_eq!(t.received_ns, t1);
                assert_eq!(usize::from(t.esc_index), m);
                assert!((t.speed_rad_s() - measured[m]).abs() <= RPM_HALF_STEP_RAD_S + 1e-12);
                assert_eq!(t.voltage_v, quantize_f16(volts as f32), "{what}: voltage");
                assert_eq!(
                    t.current_a,
                    quantize_f16(esc_config.current_a(measured[m]) as f32)
                );
                assert!(t.current_a > 0.3 && t.voltage_v < 16.0 && t.voltage_v > 14.0);
                assert!(t.temperature_k > 298.15);
                assert_eq!(t.error_count, 0);
                assert!(t.power_rating_pct > 70 && t.power_rating_pct < 100);
            }
            assert_eq!(driver.esc_health(t1), [EscHealth::Ok; 4], "{what}");
            assert_eq!(driver.counters().status_ignored, 0, "{what}");
            assert_eq!(driver.malformed_frames(), 0, "{what}");
            assert!(driver.node_status(1).is_some(), "{what}: ESC NodeStatus");
            assert_eq!(escs.rx_stats().total_errors(), 0);
        }
    }
}

/// Without a command within 100 ms the emulated ESC commands zero, counts an error and its
/// node reports a warning, which the driver sees as a degraded ESC.
pub fn command_timeout_zeroes<B: CanBus>(mut open: impl FnMut() -> B) {
    let mut driver = EscDriver::new(open(), EscDriverConfig::default()).expect("driver");
    let mut plant = open();
    let mut escs = EmulatedEscs::new(EmulatedEscConfig::default()).expect("escs");
    driver.set_speeds([300.0; 4], T0).expect("set_speeds");
    escs_until(&mut escs, &mut plant, T0, "command", |e| {
        e.counters().rpm_commands == 1
    });
    assert!(
        escs.commanded_rad_s(T0 + 100 * MS)
            .iter()
            .all(|&w| (w - 300.0).abs() < 0.06)
    );
    assert_eq!(escs.in_command_timeout(T0 + 100 * MS), [false; 4]);
    assert_eq!(escs.commanded_rad_s(T0 + 100 * MS + 1), [0.0; 4]);
    assert_eq!(escs.in_command_timeout(T0 + 100 * MS + 1), [true; 4]);
    let poll = escs.poll(&mut plant, T0 + 101 * MS).expect("poll");
    assert_eq!(poll.status_sent, 4);
    assert_eq!(escs.counters().command_timeouts, 4);
    for m in 0..4 {
        let s = escs.status_of(m, T0 + 101 * MS).expect("status");
        assert_eq!((s.error_count, s.power_rating_pct), (1, 0));
    }
    // The next NodeStatus (1 s after the first) carries the warning.
    let t = T0 + 1000 * MS;
    assert_eq!(escs.poll(&mut plant, t).expect("poll").node_status_sent, 4);
    driver_until(&mut driver, t, "warning", |d| {
        (1..=4).all(|n| {
            d.node_status(n)
                .is_some_and(|s| s.status.health == Health::Warning)
        }) && (0..4).all(|m| d.esc_status(m).is_some_and(|s| s.error_count == 1))
    });
    assert_eq!(
        driver.esc_health(t),
        [EscHealth::Degraded(Health::Warning); 4]
    );
    // Commands return (every 10 ms for a second): speed and health recover, the health at
    // the next NodeStatus.
    for step in 0..=100u64 {
        let now = t + MS + step * 10 * MS;
        driver.set_speeds([310.0; 4], now).expect("set_speeds");
        let commands = 2 + step;
        escs_until(&mut escs, &mut plant, now, "commands", |e| {
            e.counters().rpm_commands == commands
        });
        assert!(escs.commanded_rad_s(now)[0] > 309.9);
        driver.tick(now).expect("tick");
    }
    let end = t + 1001 * MS;
    driver_until(&mut driver, end, "recovered", |d| {
        (1..=4).all(|n| {
            d.node_status(n)
                .is_some_and(|s| s.status.health == Health::Ok)
        })
    });
    assert_eq!(driver.esc_health(end), [EscHealth::Ok; 4]);
    assert_eq!(escs.counters().command_timeouts, 4);
}

/// The driver marks an ESC lost once its status is older than the timeout, and alive again
/// when status returns.
pub fn lost_after_timeout<B: CanBus>(mut open: impl FnMut() -> B) {
    let config = EscDriverConfig::default();
    // The default status timeout, whatever it is: fresh at it, lost 1 ns after.
    let timeout = (config.status_timeout_ms * 1e6) as u64;
    let mut driver = EscDriver::new(open(), config).expect("driver");
    let mut plant = open();
    let mut escs = EmulatedEscs::new(EmulatedEscConfig::default()).expect("escs");
    assert_eq!(driver.esc_health(T0), [EscHealth::NoStatus; 4]);
    assert_eq!(escs.poll(&mut plant, T0).expect("poll").status_sent, 4);
    driver_until(&mut driver, T0, "status", |d| {
        (0..4).all(|m| d.esc_status(m).is_some())
    });
    assert_eq!(driver.esc_health(T0 + timeout), [EscHealth::Ok; 4]);
    assert!(driver.all_alive(T0 + timeout));
    assert_eq!(
        driver.esc_health(T0 + timeout + 1),
        [EscHealth::Lost {
            age_ns: timeout + 1
        }; 4]
    );
    assert!(!driver.all_alive(T0 + timeout + 1));
    // The ESCs speak again.
    let t = T0 + 300 * MS;
    assert_eq!(escs.poll(&mut plant, t).expect("poll").status_sent, 4);
    driver_until(&mut driver, t, "status again", |d| {
        (0..4).all(|m| d.esc_status(m).is_some_and(|s| s.received_ns == t))
    });
    assert_eq!(driver.esc_health(t), [EscHealth::Ok; 4]);
    let h = driver.esc_health(t + timeout + 50 * MS);
    assert!(
        h.iter()
            .all(|h| matches!(h, EscHealth::Lost { age_ns } if *age_ns == timeout + 50 * MS))
    );
}

/// NodeStatus at 1 Hz in both directions, with uptime in seconds.
pub fn node_status_at_1_hz<B: CanBus>(mut open: impl FnMut() -> B) {
    let mut driver = EscDriver::new(open(), EscDriverConfig::default()).expect("driver");
    let mut plant = open();
    let mut sniffer = open();
    let mut escs = EmulatedEscs::new(EmulatedEscConfig::default()).expect("escs");
    let mut dec = Decoder::new(ReassemblerConfig::default());
    let mut driver_uptimes = Vec::new();
    let mut sniff = |dec: &mut Decoder, out: &mut Vec<u32>| {
        while let Some(f) = sniffer.try_recv().expect("recv") {
            if let Ok(Some(r)) = dec.push(&f, 0)
                && let KnownMessage::NodeStatus(s) = r.message
                && r.id.source() == NodeId::new(100).ok()
            {
                out.push(s.uptime_sec);
            }
        }
    };
    let mut esc1_uptimes = Vec::new();
    for step in 0..=350u64 {
        let now = T0 + step * 10 * MS;
        escs.poll(&mut plant, now).expect("poll");
        let report = driver.tick(now).expect("tick");
        assert_eq!(report.node_status_sent, step % 100 == 0, "step {step}");
        if let Some(s) = driver.node_status(1)
            && esc1_uptimes.last() != Some(&(s.status.uptime_sec, s.received_ns))
        {
            esc1_uptimes.push((s.status.uptime_sec, s.received_ns));
        }
        sniff(&mut dec, &mut driver_uptimes);
    }
    // Frames may still be in flight.
    until("driver NodeStatus", || {
        sniff(&mut dec, &mut driver_uptimes);
        driver_uptimes.len() >= 4
    });
    assert_eq!(driver_uptimes, [0, 1, 2, 3]);
    assert_eq!(driver.counters().node_status_sent, 4);
    // The ESC nodes' NodeStatus, as the driver received them: once a second. On buses that
    // deliver asynchronously a message can be read a tick (10 ms) late.
    let uptimes: Vec<u32> = esc1_uptimes.iter().map(|(u, _)| *u).collect();
    assert_eq!(uptimes, [0, 1, 2, 3]);
    for (i, (_, at)) in esc1_uptimes.iter().enumerate() {
        let nominal = T0 + i as u64 * 1000 * MS;
        assert!(
            *at >= nominal && *at <= nominal + 10 * MS,
            "NodeStatus {i} read at {at}"
        );
    }
}

/// Motor -> ESC index mapping: both ends configured alike deliver each motor's speed to its
/// rotor and each status back to its motor; a plant wired differently sees them permuted.
pub fn index_mapping<B: CanBus>(mut open: impl FnMut() -> B) {
    let map = [2, 0, 3, 1];
    let mut driver = EscDriver::new(
        open(),
        EscDriverConfig {
            motor_esc_index: map,
            ..Default::default()
        },
    )
    .expect("driver");
    let mut plant = open();
    let mut escs = EmulatedEscs::new(EmulatedEscConfig {
        motor_esc_index: map,
        ..Default::default()
    })
    .expect("escs");
    let mut identity = EmulatedEscs::new(EmulatedEscConfig::default()).expect("escs");
    let speeds = [100.0, 200.0, 300.0, 400.0];
    driver.set_speeds(speeds, T0).expect("set_speeds");
    until("command", || {
        while let Some(f) = plant.try_recv().expect("recv") {
            escs.handle_frame(&f, T0);
            identity.handle_frame(&f, T0);
        }
        escs.counters().rpm_commands == 1
    });
    let got = escs.commanded_rad_s(T0);
    assert!((0..4).all(|m| (got[m] - speeds[m]).abs() < 0.06), "{got:?}");
    // ESC index i carries motor map^-1(i): [M2, M4, M1, M3].
    let permuted = identity.commanded_rad_s(T0);
    let expect = [200.0, 400.0, 100.0, 300.0];
    assert!(
        (0..4).all(|i| (permuted[i] - expect[i]).abs() < 0.06),
        "{permuted:?}"
    );
    // Status comes back by ESC index and lands on the right motor.
    escs.set_measured_rad_s([110.0, 210.0, 310.0, 410.0]);
    escs.poll(&mut plant, T0 + 20 * MS).expect("poll");
    let want = [110.0, 210.0, 310.0, 410.0].map(rad_s_to_rpm);
    driver_until(&mut driver, T0 + 20 * MS, "status", |d| {
        (0..4).all(|m| d.esc_status(m).is_some_and(|s| s.rpm == want[m]))
    });
    for m in 0..4 {
        assert_eq!(driver.esc_status(m).expect("status").esc_index, map[m]);
    }
}
