use super::*;
use crate::can::loopback::{LoopbackBus, LoopbackParticipant};
use crate::dronecan::{EscStatus, TransferId, encode_message};

const MS: u64 = 1_000_000;

fn setup(config: EscDriverConfig) -> (EscDriver<LoopbackParticipant>, LoopbackParticipant) {
    let hub = LoopbackBus::new("esc-unit", 4096);
    let peer = hub.participant();
    (EscDriver::new(hub.participant(), config).unwrap(), peer)
}

fn received(peer: &mut LoopbackParticipant) -> Vec<KnownMessage> {
    let mut dec = Decoder::new(ReassemblerConfig::default());
    let mut out = Vec::new();
    while let Some(f) = peer.try_recv().unwrap() {
        if let Ok(Some(r)) = dec.push(&f, 0) {
            out.push(r.message);
        }
    }
    out
}

fn status_frames(node: u8, esc_index: u8, rpm: i32, tid: u8) -> Frames {
    let s = EscStatus {
        rpm,
        esc_index,
        voltage_v: 15.5,
        ..Default::default()
    };
    encode_message(
        &s,
        NodeId::new(node).unwrap(),
        Priority::MEDIUM,
        TransferId::wrapping(tid),
    )
}

#[test]
fn rate_limit_caps_commands_and_keeps_the_latest_setpoint() {
    let (mut d, mut peer) = setup(EscDriverConfig::default());
    let mut sent = 0;
    for ms in 0..1000u64 {
        sent += usize::from(d.set_speeds([ms as f64; 4], ms * MS).unwrap());
    }
    assert_eq!(sent, 400);
    assert_eq!(d.counters().commands_sent, 400);
    assert_eq!(d.counters().commands_deferred, 600);
    let cmds = received(&mut peer)
        .into_iter()
        .filter(|m| matches!(m, KnownMessage::RpmCommand(_)))
        .count();
    assert_eq!(cmds, 400);
    // A setpoint between slots is not lost: the next tick with a slot due sends it.
    d.set_speeds([100.0; 4], 1000 * MS).unwrap();
    assert!(d.set_speeds([200.0; 4], 1000 * MS + 1).is_ok_and(|s| !s));
    assert_eq!(d.pending_speeds_rad_s(), Some([200.0; 4]));
    assert!(!d.tick(1001 * MS).unwrap().command_sent);
    assert!(d.tick(1003 * MS).unwrap().command_sent);
    assert_eq!(
        d.last_command().unwrap().motor_values,
        [rad_s_to_rpm(200.0); 4]
    );
    // ...but never repeated.
    assert!(!d.tick(1010 * MS).unwrap().command_sent);
    assert_eq!(d.pending_speeds_rad_s(), None);
}

#[test]
fn non_finite_speed_is_refused() {
    let (mut d, mut peer) = setup(EscDriverConfig::default());
    let e = d.set_speeds([1.0, f64::NAN, 1.0, 1.0], 0).unwrap_err();
    assert!(matches!(e, EscError::InvalidSpeed { motor: 1, .. }), "{e}");
    assert!(e.to_string().contains("M2"));
    assert!(d.set_speeds([1.0, 1.0, f64::INFINITY, 1.0], 0).is_err());
    assert!(received(&mut peer).is_empty());
    assert_eq!(d.pending_speeds_rad_s(), None);
}

#[test]
fn index_mapping_places_each_motor_at_its_esc_index() {
    for command in [CommandKind::Rpm, CommandKind::Raw] {
        let config = EscDriverConfig {
            command,
            motor_esc_index: [2, 0, 3, 1],
            ..Default::default()
        };
        let (mut d, mut peer) = setup(config);
        d.set_speeds([100.0, 200.0, 300.0, 400.0], 0).unwrap();
        let msgs = received(&mut peer);
        match (command, msgs.as_slice()) {
            (CommandKind::Rpm, [KnownMessage::RpmCommand(c)]) => {
                let expect = [200.0, 400.0, 100.0, 300.0].map(rad_s_to_rpm);
                assert_eq!(c.rpm.as_slice(), &expect);
            }
            (CommandKind::Raw, [KnownMessage::RawCommand(c)]) => {
                let expect = [200.0, 400.0, 100.0, 300.0].map(|w| rad_s_to_raw(w, 500.0));
                assert_eq!(c.cmd.as_slice(), &expect);
            }
            other => panic!("unexpected {other:?}"),
        }
    }
}

#[test]
fn disarm_sends_zeros_at_once() {
    let (mut d, mut peer) = setup(EscDriverConfig::default());
    d.set_speeds([300.0; 4], 0).unwrap();
    assert!(!d.set_speeds([310.0; 4], MS).unwrap());
    d.disarm(MS).unwrap();
    assert_eq!(d.pending_speeds_rad_s(), None);
    let msgs = received(&mut peer);
    assert_eq!(msgs.len(), 2);
    assert!(matches!(&msgs[1], KnownMessage::RpmCommand(c) if c.rpm.as_slice() == [0; 4]));
    assert!(!d.tick(100 * MS).unwrap().command_sent);
}

#[test]
fn conversions_round_and_saturate() {
    assert_eq!(rad_s_to_rpm(400.0), 3820); // 3819.72
    assert_eq!(rad_s_to_rpm(-400.0), -3820);
    assert_eq!(rad_s_to_rpm(1e9), RPM_MAX);
    assert_eq!(rad_s_to_rpm(f64::NAN), 0);
    assert_eq!(rad_s_to_raw(-1e9, 500.0), -8191);
    assert_eq!(raw_to_rad_s(-8192, 500.0), -500.0);
    assert_eq!(rad_s_to_raw(0.0, 500.0), 0);
}

#[test]
fn status_tracking_health_and_filtering() {
    let config = EscDriverConfig::default();
    // The default status timeout, whatever it is: fresh at it, lost 1 ns after.
    let timeout = (config.status_timeout_ms * 1e6) as u64;
    let (mut d, mut peer) = setup(config);
    assert_eq!(d.esc_health(0), [EscHealth::NoStatus; 4]);
    // ESC index 2 from node 3: motor M3.
    for f in &status_frames(3, 2, 1234, 0) {
        peer.send(f).unwrap();
    }
    // Same index from the wrong node, and an unmapped index: ignored.
    for f in status_frames(9, 2, 1, 0)
        .iter()
        .chain(&status_frames(1, 7, 1, 1))
    {
        peer.send(f).unwrap();
    }
    let report = d.tick(10 * MS).unwrap();
    assert_eq!(report.frames_received, 9);
    assert_eq!(d.counters().status_received, 1);
    assert_eq!(d.counters().status_ignored, 2);
    let t = d.esc_status(2).unwrap();
    assert_eq!(
        (t.rpm, t.node_id, t.esc_index, t.received_ns),
        (1234, 3, 2, 10 * MS)
    );
    assert_eq!(t.voltage_v, 15.5);
    let h = d.esc_health(10 * MS + timeout);
    assert_eq!(h[2], EscHealth::Ok);
    assert_eq!(h[0], EscHealth::NoStatus);
    assert!(!d.all_alive(10 * MS));
    assert_eq!(
        d.esc_health(10 * MS + timeout + 1)[2],
        EscHealth::Lost {
            age_ns: timeout + 1
        }
    );
    // A NodeStatus with a warning degrades a fresh ESC.
    let warn = NodeStatus {
        health: Health::Warning,
        uptime_sec: 5,
        ..Default::default()
    };
    for f in &encode_message(
        &warn,
        NodeId::new(3).unwrap(),
        Priority::LOWEST,
        TransferId::default(),
    ) {
        peer.send(f).unwrap();
    }
    d.tick(20 * MS).unwrap();
    assert_eq!(
        d.esc_health(20 * MS)[2],
        EscHealth::Degraded(Health::Warning)
    );
    assert!(d.esc_health(20 * MS)[2].is_alive());
    assert_eq!(d.node_status(3).unwrap().status.uptime_sec, 5);
}

#[test]
fn four_in_one_reports_all_motors_from_one_node() {
    let (mut d, mut peer) = setup(EscDriverConfig {
        status_node_ids: vec![7],
        ..Default::default()
    });
    for i in 0..4u8 {
        for f in &status_frames(7, i, 1000 + i32::from(i), i) {
            peer.send(f).unwrap();
        }
    }
    d.tick(MS).unwrap();
    assert!(d.all_alive(MS));
    assert_eq!(
        d.esc_statuses().map(|t| t.map(|t| t.rpm)),
        [1000, 1001, 1002, 1003].map(Some)
    );
}

#[test]
fn malformed_frames_are_counted_never_fatal() {
    let (mut d, mut peer) = setup(EscDriverConfig::default());
    let good = status_frames(1, 0, 42, 3);
    // Garbage: empty frame, a middle frame without its start, a corrupted CRC transfer.
    peer.send(&CanFrame::new(0x0104_0A01, &[]).unwrap())
        .unwrap();
    peer.send(&good[1]).unwrap();
    let mut bad = good;
    let f0 = bad[0];
    let mut data = f0.data().to_vec();
    data[0] ^= 0xFF;
    bad[0] = CanFrame::new(f0.id(), &data).unwrap();
    for f in &bad {
        peer.send(f).unwrap();
    }
    // Foreign traffic of an unknown type is not "malformed".
    peer.send(&CanFrame::new(0x1000_7F01, &[1, 2, 0xC0]).unwrap())
        .unwrap();
    for f in &good {
        peer.send(f).unwrap();
    }
    d.tick(MS).unwrap();
    assert_eq!(d.malformed_frames(), 3, "{:?}", d.rx_stats());
    assert_eq!(d.rx_stats().count(ErrorReason::UnknownDataType), 1);
    assert_eq!(d.esc_status(0).unwrap().rpm, 42);
}

#[test]
fn node_status_once_a_second_with_uptime() {
    let (mut d, mut peer) = setup(EscDriverConfig::default());
    let t0 = 5_000 * MS;
    let mut sent = Vec::new();
    for ms in 0..3500u64 {
        if d.tick(t0 + ms * MS).unwrap().node_status_sent {
            sent.push(ms);
        }
    }
    assert_eq!(sent, [0, 1000, 2000, 3000]);
    let uptimes: Vec<u32> = received(&mut peer)
        .into_iter()
        .filter_map(|m| match m {
            KnownMessage::NodeStatus(s) => Some(s.uptime_sec),
            _ => None,
        })
        .collect();
    assert_eq!(uptimes, [0, 1, 2, 3]);
    assert_eq!(d.counters().node_status_sent, 4);
}

#[test]
fn invalid_config_is_refused() {
    let hub = LoopbackBus::new("esc-unit-cfg", 16);
    let e = EscDriver::new(
        hub.participant(),
        EscDriverConfig {
            command_rate_hz: -1.0,
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("esc.command_rate_hz"), "{e}");
}
