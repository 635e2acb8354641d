//! Classical CAN frames with 29-bit identifiers, and the small [`CanBus`] trait that every
//! transport implements (socketcan, the iceoryx2 shared-memory bus, in-process loopback).
//!
//! The trait is deliberately tiny, in the spirit of embedded-hal: a real bus, vcan and a test
//! double are interchangeable behind it.
//!
//! # Backends
//!
//! | spec              | backend                                   | scope                     |
//! |-------------------|-------------------------------------------|---------------------------|
//! | `vcan0`, `can0`…  | [`socketcan_bus::SocketCanBus`] (kernel)  | any SocketCAN interface   |
//! | `shm:<name>`      | [`shm::ShmBus`] (iceoryx2 shared memory)  | processes on one machine  |
//! | `loopback:<name>` | [`loopback::LoopbackBus`] (in-process)    | threads of one process    |
//!
//! [`open_bus`] turns one of those strings into a `Box<dyn CanBus + Send>`; [`BusOptions`]
//! holds the knobs (service prefix, queue sizes). The shm bus is the default on machines whose
//! kernel has no SocketCAN (`CONFIG_CAN` unset).
//!
//! [`candump`] reads and writes candump log lines. The benchmarks of the bus and the codec
//! (`valhil bench can`) live in `valhil-bench` (`valhil_bench::can`).
//!
//! # Testing against vcan
//!
//! The socketcan round-trip tests need a `vcan0` interface and a kernel with CAN support. They
//! live in `drivers/tests/vcan.rs`, carry `vcan` in their names, and are compiled only with the
//! cargo feature `vcan-tests`:
//!
//! ```text
//! cargo test -p valhil-drivers --features vcan-tests --test vcan
//! ```
//!
//! Without the feature that test binary contains no tests at all (`running 0 tests`), so a
//! skipped run is visible rather than a vacuous pass. With the feature they fail with a clear
//! message when `vcan0` is absent. A plain `cargo test` still checks, on a kernel without CAN,
//! that opening `vcan0` reports [`CanError::NoKernelCan`].

#![warn(missing_docs)]

use std::time::{Duration, Instant};

use iceoryx2::prelude::ZeroCopySend;

pub mod candump;
pub mod faulty;
pub mod loopback;
pub mod shm;
pub mod socketcan_bus;
mod spec;

pub use spec::{BusOptions, BusSpec, BusSpecError, open_bus};

/// Largest identifier of a 29-bit (extended) CAN frame.
pub const EXTENDED_ID_MAX: u32 = 0x1FFF_FFFF;

/// A classical CAN frame (at most 8 data bytes) with a 29-bit extended identifier.
///
/// ```
/// use valhil_drivers::can::CanFrame;
/// let f = CanFrame::new(0x1234, &[1, 2, 3]).unwrap();
/// assert_eq!(f.id(), 0x1234);
/// assert_eq!(f.data(), &[1, 2, 3]);
/// ```
///
/// The layout is `#[repr(C)]` and [`ZeroCopySend`], so the frame can travel in iceoryx2 shared
/// memory unchanged (see [`shm::ShmSample`]).
#[derive(Clone, Copy, PartialEq, Eq, Debug, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::can::CanFrame")]
pub struct CanFrame {
    id: u32,
    len: u8,
    data: [u8; 8],
}

/// Why a [`CanFrame`] could not be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// The identifier does not fit in 29 bits.
    #[error("CAN id {0:#x} does not fit in 29 bits")]
    IdTooLarge(u32),
    /// More than 8 data bytes were given.
    #[error("CAN frame payload of {0} bytes exceeds 8")]
    TooLong(usize),
}

impl CanFrame {
    /// Builds a frame; fails when `id` exceeds 29 bits or `data` exceeds 8 bytes.
    pub fn new(id: u32, data: &[u8]) -> Result<Self, FrameError> {
        if id > EXTENDED_ID_MAX {
            return Err(FrameError::IdTooLarge(id));
        }
        if data.len() > 8 {
            return Err(FrameError::TooLong(data.len()));
        }
        let mut buf = [0u8; 8];
        buf[..data.len()].copy_from_slice(data);
        Ok(Self {
            id,
            len: data.len() as u8,
            data: buf,
        })
    }

    /// The 29-bit identifier.
    pub fn id(&self) -> u32 {
        self.id
    }

    /// The data bytes (0 to 8).
    pub fn data(&self) -> &[u8] {
        &self.data[..usize::from(self.len.min(8))]
    }

    /// Data length code (number of data bytes).
    pub fn len(&self) -> usize {
        usize::from(self.len.min(8))
    }

    /// True when the frame carries no data bytes.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Bits this frame occupies on the wire, for bus-load estimates: an extended data frame
    /// is 67 bits of overhead plus 8 per data byte, plus worst-case stuff bits.
    pub fn wire_bits(&self) -> u32 {
        let payload = 8 * self.len() as u32;
        let stuffable = 54 + payload; // bits subject to stuffing (SOF to CRC)
        67 + payload + (stuffable - 1) / 4
    }
}

/// An acceptance filter, as a CAN controller or SocketCAN's `CAN_RAW_FILTER` applies it: a
/// frame passes when the bits of its identifier that `mask` selects equal those of `id`.
/// A participant opened with filters ([`BusOptions::filters`]) receives only the frames that
/// pass at least one of them; with none it receives every frame.
///
/// Where a frame is dropped depends on the backend, and that is the point of filtering: the
/// kernel drops it for a `socketcan` socket and the loopback hub before it queues it, so a
/// participant blocked in a receive is not woken for it; the `shm` bus drops it when the
/// participant drains its subscriber (every frame still wakes every participant there: the
/// bus has one wake-up event for all frames) and counts it in [`BusStats::filtered`].
///
/// ```
/// use valhil_drivers::can::{AcceptanceFilter, passes};
/// let f = AcceptanceFilter::new(0x0003_E800, 0x00FF_FF80); // DroneCAN message type 1000
/// assert!(f.matches(0x1003_E87A)); // priority 16, message 1000, node 122
/// assert!(!f.matches(0x1004_277A)); // message 1063
/// assert!(!f.matches(0x1003_E8FA)); // the service bit set
/// assert!(passes(&[], 0x1004_277A)); // no filter: everything passes
/// assert!(passes(&[f, AcceptanceFilter::new(0x0004_2700, 0x00FF_FF80)], 0x1004_277A));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AcceptanceFilter {
    id: u32,
    mask: u32,
}

impl AcceptanceFilter {
    /// A filter passing the identifiers whose `mask` bits equal `id`'s (both cut to 29 bits).
    pub fn new(id: u32, mask: u32) -> Self {
        let mask = mask & EXTENDED_ID_MAX;
        Self {
            id: id & mask,
            mask,
        }
    }

    /// The identifier bits to match (only those under [`Self::mask`]).
    pub fn id(&self) -> u32 {
        self.id
    }

    /// The identifier bits compared.
    pub fn mask(&self) -> u32 {
        self.mask
    }

    /// True when a frame with identifier `id` passes this filter.
    pub fn matches(&self, id: u32) -> bool {
        id & self.mask == self.id
    }
}

/// True when a frame with identifier `id` passes `filters`: any one of them, or none given.
pub fn passes(filters: &[AcceptanceFilter], id: u32) -> bool {
    filters.is_empty() || filters.iter().any(|f| f.matches(id))
}

/// Errors a transport reports. Each names the interface and what failed.
#[derive(Debug, thiserror::Error)]
pub enum CanError {
    /// The interface does not exist (e.g. `vcan0` was never created).
    #[error("CAN interface {iface}: no such device (create it, e.g. deploy/setup-vcan.sh)")]
    NoSuchDevice {
        /// Interface name.
        iface: String,
    },
    /// The kernel has no CAN support at all (CONFIG_CAN unset).
    #[error(
        "CAN interface {iface}: address family not supported: this kernel has no SocketCAN; use a shm:<name> bus or the vcan VM harness"
    )]
    NoKernelCan {
        /// Interface name.
        iface: String,
    },
    /// Any other I/O failure.
    #[error("CAN interface {iface}: {what}: {source}")]
    Io {
        /// Interface name.
        iface: String,
        /// What was being done.
        what: &'static str,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A transport-specific failure (e.g. the shared-memory service).
    #[error("CAN bus {bus}: {what}")]
    Transport {
        /// Bus name.
        bus: String,
        /// What failed.
        what: String,
    },
}

/// Counters every backend keeps.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BusStats {
    /// Frames sent.
    pub tx_frames: u64,
    /// Frames received.
    pub rx_frames: u64,
    /// Error frames seen (socketcan) or malformed frames dropped.
    pub error_frames: u64,
    /// Send or receive errors.
    pub errors: u64,
    /// Frames lost because a receive buffer overflowed.
    pub overruns: u64,
    /// Frames the participant's acceptance filters dropped, where the backend sees them (the
    /// `shm` bus; the kernel drops them for `socketcan` and the loopback hub before they
    /// reach the participant, so 0 there): see [`AcceptanceFilter`].
    pub filtered: u64,
}

/// A received frame with the time it was stamped, in `CLOCK_MONOTONIC` nanoseconds.
///
/// Which instant the stamp marks depends on the backend: the sender's send time for `shm` and
/// `loopback` (carried with the frame), the kernel's receive stamp for `socketcan` (when the
/// frame entered the socket layer, `SO_TIMESTAMPNS`, in `CLOCK_MONOTONIC`). Use [`candump::monotonic_to_unix_us`] to turn it into wall-clock time for a log.
#[derive(Clone, Copy, PartialEq, Eq, Debug, Default)]
pub struct TimestampedFrame {
    /// The frame.
    pub frame: CanFrame,
    /// `CLOCK_MONOTONIC` time in nanoseconds.
    pub timestamp_ns: u64,
}

/// Current `CLOCK_MONOTONIC` time in nanoseconds (the clock every backend stamps frames with;
/// it is shared by all processes of one machine).
///
/// ```
/// let a = valhil_drivers::can::monotonic_ns();
/// let b = valhil_drivers::can::monotonic_ns();
/// assert!(b >= a);
/// ```
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    debug_assert_eq!(rc, 0);
    (ts.tv_sec as u64) * 1_000_000_000 + ts.tv_nsec as u64
}

/// A CAN transport: send and receive classical frames with 29-bit identifiers.
///
/// A backend provides five methods: [`send`](CanBus::send), a non-blocking
/// [`try_recv_timestamped`](CanBus::try_recv_timestamped) that stamps the frame the way the
/// backend knows best (see [`TimestampedFrame`]), [`wait_readable`](CanBus::wait_readable),
/// [`stats`](CanBus::stats) and [`name`](CanBus::name). The receive calls callers use are
/// provided on top of those: [`try_recv`](CanBus::try_recv) never blocks;
/// [`recv_timeout`](CanBus::recv_timeout) and [`recv_timestamped`](CanBus::recv_timestamped)
/// block at most `timeout`, alternating `try_recv_timestamped` and `wait_readable` until a
/// frame arrives or the deadline passes.
///
/// ```
/// use std::time::{Duration, Instant};
/// use valhil_drivers::can::{CanBus, CanFrame, loopback::LoopbackBus};
///
/// let hub = LoopbackBus::new("doc", 16);
/// let (mut a, mut b) = (hub.participant(), hub.participant());
/// a.send(&CanFrame::new(0x1F12_3456, &[1, 2]).unwrap()).unwrap();
/// let got = b.recv_timeout(Duration::from_secs(1)).unwrap().unwrap();
/// assert_eq!(got.id(), 0x1F12_3456);
/// assert_eq!(a.try_recv().unwrap(), None); // own frames are not echoed
/// ```
pub trait CanBus {
    /// Sends one frame.
    fn send(&mut self, frame: &CanFrame) -> Result<(), CanError>;
    /// Receives one frame with its timestamp if one is waiting, without blocking.
    fn try_recv_timestamped(&mut self) -> Result<Option<TimestampedFrame>, CanError>;
    /// Blocks until a frame may be waiting or `timeout` has passed, whichever comes first.
    ///
    /// Returning early without a frame (a signal, a wake-up for a frame this participant
    /// drops) is allowed: the provided receive calls poll again and wait for what is left of
    /// their timeout.
    fn wait_readable(&mut self, timeout: Duration) -> Result<(), CanError>;
    /// The backend's counters.
    fn stats(&self) -> BusStats;
    /// A human-readable name of the bus (`vcan0`, `shm:bench`, `loopback`).
    fn name(&self) -> &str;

    /// `CLOCK_MONOTONIC` time (ns) at which the last frame this participant sent left it:
    /// the stamp the `shm` and `loopback` backends put on the frame, the moment the write to
    /// the socket returned for `socketcan`. `None` before the first send, or for a backend
    /// that does not know (the default). This is where end-to-end latency ends: the ESC
    /// command frame's send time (see the actuators node).
    fn last_send_ns(&self) -> Option<u64> {
        None
    }

    /// Receives one frame if one is waiting, without blocking.
    fn try_recv(&mut self) -> Result<Option<CanFrame>, CanError> {
        Ok(self.try_recv_timestamped()?.map(|f| f.frame))
    }

    /// Receives one frame, waiting at most `timeout`; `Ok(None)` on timeout.
    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, CanError> {
        Ok(self.recv_timestamped(timeout)?.map(|f| f.frame))
    }

    /// Like [`CanBus::recv_timeout`], with the frame's timestamp (see [`TimestampedFrame`]).
    ///
    /// Polls once even with a zero `timeout`. A `timeout` too large for the clock waits
    /// without a deadline, in slices of an hour.
    fn recv_timestamped(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<TimestampedFrame>, CanError> {
        let deadline = Instant::now().checked_add(timeout);
        loop {
            if let Some(f) = self.try_recv_timestamped()? {
                return Ok(Some(f));
            }
            let wait = match deadline {
                Some(deadline) => {
                    let now = Instant::now();
                    if now >= deadline {
                        return Ok(None);
                    }
                    deadline - now
                }
                None => Duration::from_secs(3600),
            };
            self.wait_readable(wait)?;
        }
    }
}

/// A boxed bus (as returned by [`open_bus`]) is itself a bus: it forwards the methods a
/// backend provides, and the receive calls are built on them as for any bus.
impl<B: CanBus + ?Sized> CanBus for Box<B> {
    fn send(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        (**self).send(frame)
    }
    fn try_recv_timestamped(&mut self) -> Result<Option<TimestampedFrame>, CanError> {
        (**self).try_recv_timestamped()
    }
    fn wait_readable(&mut self, timeout: Duration) -> Result<(), CanError> {
        (**self).wait_readable(timeout)
    }
    fn stats(&self) -> BusStats {
        (**self).stats()
    }
    fn name(&self) -> &str {
        (**self).name()
    }
    fn last_send_ns(&self) -> Option<u64> {
        (**self).last_send_ns()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_rejects_bad_input() {
        assert!(matches!(
            CanFrame::new(0x2000_0000, &[]),
            Err(FrameError::IdTooLarge(_))
        ));
        assert!(matches!(
            CanFrame::new(1, &[0; 9]),
            Err(FrameError::TooLong(9))
        ));
    }

    /// A backend with only the required methods: frames "arrive" when `wait_readable` is
    /// called, one per call, from `arrivals`; `waits` counts those calls.
    struct Scripted {
        queue: std::collections::VecDeque<TimestampedFrame>,
        arrivals: Vec<TimestampedFrame>,
        waits: usize,
    }

    impl Scripted {
        fn new(queued: &[u64], arrivals: &[u64]) -> Self {
            let stamped = |ts: &u64| TimestampedFrame {
                frame: CanFrame::new(*ts as u32, &[]).unwrap(),
                timestamp_ns: *ts,
            };
            Self {
                queue: queued.iter().map(stamped).collect(),
                arrivals: arrivals.iter().rev().map(stamped).collect(),
                waits: 0,
            }
        }
    }

    impl CanBus for Scripted {
        fn send(&mut self, _: &CanFrame) -> Result<(), CanError> {
            Ok(())
        }
        fn try_recv_timestamped(&mut self) -> Result<Option<TimestampedFrame>, CanError> {
            Ok(self.queue.pop_front())
        }
        fn wait_readable(&mut self, _: Duration) -> Result<(), CanError> {
            self.waits += 1;
            self.queue.extend(self.arrivals.pop());
            Ok(())
        }
        fn stats(&self) -> BusStats {
            BusStats::default()
        }
        fn name(&self) -> &str {
            "scripted"
        }
    }

    #[test]
    fn provided_receive_calls_keep_the_backend_stamp_and_wait_only_when_empty() {
        let mut bus = Scripted::new(&[7], &[11]);
        // A waiting frame is returned with the backend's stamp, without waiting.
        let got = bus.recv_timestamped(Duration::from_secs(3600)).unwrap();
        assert_eq!(got.map(|f| f.timestamp_ns), Some(7));
        assert_eq!(bus.waits, 0);
        // try_recv never waits.
        assert_eq!(bus.try_recv().unwrap(), None);
        assert_eq!(bus.waits, 0);
        // recv_timeout waits, then polls again and finds the frame that arrived.
        let got = bus.recv_timeout(Duration::from_secs(3600)).unwrap();
        assert_eq!(got.map(|f| f.id()), Some(11));
        assert_eq!(bus.waits, 1);
        // Nothing more arrives: a zero timeout polls once and returns without waiting.
        assert_eq!(bus.recv_timeout(Duration::ZERO).unwrap(), None);
        assert_eq!(bus.waits, 1);
    }

    #[test]
    fn provided_receive_calls_work_through_a_box() {
        let mut bus: Box<dyn CanBus> = Box::new(Scripted::new(&[], &[5]));
        let got = bus.recv_timestamped(Duration::from_secs(3600)).unwrap();
        assert_eq!(got.map(|f| f.timestamp_ns), Some(5));
        assert_eq!(bus.name(), "scripted");
    }

    #[test]
    fn wire_bits_grow_with_payload() {
        let empty = CanFrame::new(1, &[]).unwrap();
        let full = CanFrame::new(1, &[0; 8]).unwrap();
        assert_eq!(full.wire_bits() - empty.wire_bits(), 64 + 16);
    }
}
