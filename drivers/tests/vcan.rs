//! SocketCAN tests against a real `vcan0` interface, for the VM harness.
//!
//! Compiled only with `--features vcan-tests` (without it this binary has no tests, which the
//! test summary shows as `running 0 tests`), so a machine without kernel CAN never passes them
//! vacuously. They fail with a clear message when `vcan0` is missing. They share one interface,
//! so each takes a process-wide lock and they run one at a time.
//!
//! ```text
//! sudo modprobe vcan && sudo ip link add vcan0 type vcan && sudo ip link set vcan0 up
//! cargo test -p valhil-drivers --features vcan-tests --test vcan
//! ```
#![cfg(feature = "vcan-tests")]

mod common;

use std::sync::{Mutex, MutexGuard};

use socketcan::{
    CanDataFrame, CanErrorFrame, CanRemoteFrame, CanSocket, EmbeddedFrame, Socket, StandardId,
};
use valhil_drivers::can::socketcan_bus::SocketCanBus;
use valhil_drivers::can::{BusOptions, CanBus, monotonic_ns, open_bus};

const IFACE: &str = "vcan0";
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn exclusive() -> MutexGuard<'static, ()> {
    ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn vcan() -> SocketCanBus {
    SocketCanBus::open(IFACE).unwrap_or_else(|e| {
        panic!(
            "the vcan tests need {IFACE} (modprobe vcan; ip link add {IFACE} type vcan; \
             ip link set {IFACE} up): {e}"
        )
    })
}

fn raw_socket() -> CanSocket {
    CanSocket::open(IFACE).unwrap_or_else(|e| panic!("raw socket on {IFACE}: {e}"))
}

#[test]
fn vcan_socketcan_round_trip() {
    let _one = exclusive();
    common::send_receive_between_two(vcan);
}

#[test]
fn vcan_three_participants() {
    let _one = exclusive();
    common::three_participants(vcan);
}

#[test]
fn vcan_own_frames_not_echoed() {
    let _one = exclusive();
    common::own_frames_not_echoed(vcan);
}

#[test]
fn vcan_ordering_per_sender() {
    let _one = exclusive();
    common::ordering_per_sender(vcan);
}

#[test]
fn vcan_try_recv_empty_returns_none() {
    let _one = exclusive();
    common::try_recv_empty_returns_none(vcan);
}

#[test]
fn vcan_recv_timeout_returns_none() {
    let _one = exclusive();
    common::recv_timeout_returns_none(vcan);
}

#[test]
fn vcan_blocking_receive_wakes_up() {
    let _one = exclusive();
    common::blocking_receive_wakes_up(vcan);
}

#[test]
fn vcan_timestamps_are_monotonic() {
    let _one = exclusive();
    common::timestamps_are_monotonic(vcan);
}

/// The receive stamp is the kernel's, not the read's: a frame that waited in the socket's
/// queue is stamped before the read began (the stamp taken at the read, as before, fails
/// this), and not before it was sent. The 1 ms allowance is for turning the kernel's
/// wall-clock stamp into `CLOCK_MONOTONIC`, not a latency bound.
#[test]
fn vcan_receive_stamp_is_the_kernels_not_the_read() {
    let _one = exclusive();
    let mut a = vcan();
    let mut b = vcan();
    let before_send = monotonic_ns();
    a.send(&common::frame(0x1234, &[7])).unwrap();
    // Readable: the kernel has queued the frame, and stamped it.
    b.wait_readable(common::ARRIVES).unwrap();
    let queued = monotonic_ns();
    // The frame waits in the queue for 20 ms: not to synchronise (it is there), but so that
    // a stamp taken at the read would be visibly later than the queueing.
    while monotonic_ns() < queued + 20_000_000 {
        std::hint::spin_loop();
    }
    let read_from = monotonic_ns();
    let f = b
        .try_recv_timestamped()
        .unwrap()
        .expect("the frame poll(2) said was queued");
    assert_eq!(f.frame.data(), &[7]);
    assert!(
        f.timestamp_ns < read_from,
        "stamped at {} ns, the read began at {read_from} ns: the stamp is the read's",
        f.timestamp_ns
    );
    assert!(
        f.timestamp_ns + 1_000_000 >= before_send,
        "stamped at {} ns, sent at {before_send} ns",
        f.timestamp_ns
    );
    assert_eq!(
        b.read_stamped_frames(),
        0,
        "a frame came without SO_TIMESTAMPNS"
    );
}

#[test]
fn vcan_open_bus_selects_socketcan() {
    let _one = exclusive();
    let opts = BusOptions::new();
    common::send_receive_between_two(|| open_bus(IFACE, &opts).expect("open_bus(vcan0)"));
}

#[test]
fn vcan_error_frames_are_counted_not_returned() {
    let _one = exclusive();
    let mut bus = vcan();
    let raw = raw_socket();
    let error = CanErrorFrame::new_error(0x004, &[0, 0x04]).expect("error frame");
    raw.write_frame(&error)
        .expect("sending an error frame on vcan0");
    let data = common::frame(0x1ABC_DEF0, &[1, 2]);
    let id = socketcan::ExtendedId::new(data.id()).expect("extended id");
    raw.write_frame(&CanDataFrame::new(id, data.data()).expect("data frame"))
        .expect("sending a data frame on vcan0");
    assert_eq!(bus.recv_timeout(common::ARRIVES).unwrap(), Some(data));
    assert_eq!(bus.stats().error_frames, 1);
    assert_eq!(bus.stats().rx_frames, 1);
}

#[test]
fn vcan_standard_and_remote_frames_are_filtered() {
    let _one = exclusive();
    let mut bus = vcan();
    let raw = raw_socket();
    let std_id = StandardId::new(0x123).expect("standard id");
    raw.write_frame(&CanDataFrame::new(std_id, &[1]).expect("standard frame"))
        .expect("sending a standard frame");
    let ext = socketcan::ExtendedId::new(0x0123_4567).expect("extended id");
    raw.write_frame(&CanRemoteFrame::new_remote(ext, 0).expect("remote frame"))
        .expect("sending a remote frame");
    let data = common::frame(0x0123_4567, &[9]);
    raw.write_frame(&CanDataFrame::new(ext, data.data()).expect("data frame"))
        .expect("sending a data frame");
    assert_eq!(bus.recv_timeout(common::ARRIVES).unwrap(), Some(data));
    assert_eq!(bus.try_recv().unwrap(), None);
    assert_eq!(bus.stats().error_frames, 0);
}

/// Acceptance filters are the kernel's: a socket opened with the sensors' filters (through
/// `open_bus`, as the sensors node opens it) reads only the frames that pass, of data
/// frames of every other type, a remote frame and a standard frame with a matching id, all
/// sent first. `rx_frames` counts every data frame read from the socket (the backend filters
/// nothing itself), so 2 shows the kernel dropped the rest; an error frame still arrives.
#[test]
fn vcan_acceptance_filters_are_the_kernels() {
    use valhil_drivers::dronecan::{CanId, NodeId, Priority};
    use valhil_drivers::sensors::SensorReader;
    let _one = exclusive();
    let opts = BusOptions::new().filters(SensorReader::bus_filters());
    let mut bus = open_bus(IFACE, &opts).expect("open_bus(vcan0) with filters");
    let raw = raw_socket();
    let id = |t| CanId::message(Priority::new(16).unwrap(), t, NodeId::new(20).unwrap()).to_raw();
    let send = |frame: &valhil_drivers::can::CanFrame| {
        let ext = socketcan::ExtendedId::new(frame.id()).expect("extended id");
        raw.write_frame(&CanDataFrame::new(ext, frame.data()).expect("data frame"))
            .expect("sending a data frame on vcan0");
    };
    for t in [341, 1030, 1031, 1034] {
        send(&common::frame(id(t), &[1, 2, 3]));
    }
    let ahrs = socketcan::ExtendedId::new(id(1000)).expect("extended id");
    raw.write_frame(&CanRemoteFrame::new_remote(ahrs, 0).expect("remote frame"))
        .expect("sending a remote frame");
    raw.write_frame(&CanDataFrame::new(StandardId::new(0x3E8).unwrap(), &[1]).unwrap())
        .expect("sending a standard frame");
    raw.write_frame(&CanErrorFrame::new_error(0x004, &[0, 0x04]).expect("error frame"))
        .expect("sending an error frame on vcan0");
    let wanted = [common::frame(id(1000), &[7]), common::frame(id(1063), &[8])];
    for f in &wanted {
        send(f);
    }
    for f in &wanted {
        assert_eq!(bus.recv_timeout(common::ARRIVES).unwrap(), Some(*f));
    }
    assert_eq!(bus.try_recv().unwrap(), None);
    let stats = bus.stats();
    assert_eq!((stats.rx_frames, stats.error_frames), (2, 1), "{stats:?}");
}

#[test]
fn vcan_missing_interface_is_no_such_device() {
    let _one = exclusive();
    let e = SocketCanBus::open("valhilnodev0").unwrap_err();
    assert!(
        matches!(e, valhil_drivers::can::CanError::NoSuchDevice { ref iface } if iface == "valhilnodev0"),
        "{e:?}"
    );
}
