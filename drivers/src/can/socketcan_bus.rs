//! Kernel SocketCAN backend (crate `socketcan` 4): any CAN interface (`vcan0`, `can0`,
//! `slcan0`) through a raw `CAN_RAW` socket.
//!
//! - Only extended (29-bit) data frames are delivered: the socket's kernel filter drops 11-bit
//!   and remote frames, and, opened with acceptance filters ([`SocketCanBus::open_filtered`],
//!   [`crate::can::BusOptions::filters`]), the frames that pass none of them. Sockets on one interface see each other's frames (the kernel's default
//!   local loopback) but never their own, like a wire.
//! - The socket is non-blocking: [`CanBus::try_recv`] returns at once, [`CanBus::recv_timeout`]
//!   waits in `poll(2)`; [`CanBus::send`] never blocks either, so a full transmit queue
//!   (`ENOBUFS`) is reported as an error the caller may retry.
//! - All error classes are enabled in the error mask; error frames are counted in
//!   [`BusStats::error_frames`] and never returned as data.
//! - Receive timestamps are the kernel's (`SO_TIMESTAMPNS`: when the frame entered the
//!   socket layer, before it waited in the socket's queue), turned from the wall clock the
//!   kernel stamps with into `CLOCK_MONOTONIC` ([`KernelClock`]). So a frame's age includes its
//!   wait for a reader: the end-to-end latency of a run starts where the frame arrived, not
//!   where the sensors node got round to it. A frame that comes without the control message
//!   is stamped when it is read and counted ([`SocketCanBus::read_stamped_frames`]).
//!   Tested in the vcan VM suite only (`drivers/tests/vcan.rs`): this machine's kernel has no
//!   CAN.
//! - Kernel receive-queue drops are not counted in [`BusStats::overruns`] (that would need
//!   `SO_RXQ_OVFL` control messages).
//!
//! Opening tells a kernel without CAN ([`CanError::NoKernelCan`], `socket(AF_CAN)` fails with
//! `EAFNOSUPPORT`) apart from a missing interface ([`CanError::NoSuchDevice`]), in that order:
//! on a kernel without CAN no interface can exist, and saying so is the useful answer.
//!
//! ```
//! use valhil_drivers::can::{CanError, socketcan_bus::{SocketCanBus, kernel_has_can}};
//! if !kernel_has_can() {
//!     let e = SocketCanBus::open("vcan0").unwrap_err();
//!     assert!(matches!(e, CanError::NoKernelCan { ref iface } if iface == "vcan0"));
//! }
//! ```

use std::ffi::CString;
use std::io;
use std::os::fd::AsRawFd;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use socketcan::{
    CanDataFrame, CanFilter, CanFrame as KernelFrame, CanSocket, EmbeddedFrame, ExtendedId, Id,
    Socket, SocketOptions,
};

use super::{
    AcceptanceFilter, BusStats, CanBus, CanError, CanFrame, TimestampedFrame, monotonic_ns,
};

/// True when the running kernel supports SocketCAN (a `CAN_RAW` socket can be created).
pub fn kernel_has_can() -> bool {
    probe_can_socket().is_ok()
}

fn probe_can_socket() -> io::Result<()> {
    // SAFETY: plain socket(2) call; the descriptor is closed right away.
    let fd = unsafe {
        libc::socket(
            libc::AF_CAN,
            libc::SOCK_RAW | libc::SOCK_CLOEXEC,
            libc::CAN_RAW,
        )
    };
    if fd < 0 {
        return Err(io::Error::last_os_error());
    }
    // SAFETY: `fd` is a descriptor we own and no longer use.
    unsafe { libc::close(fd) };
    Ok(())
}

fn is_no_kernel_can(e: &io::Error) -> bool {
    matches!(
        e.raw_os_error(),
        Some(libc::EAFNOSUPPORT) | Some(libc::EPROTONOSUPPORT)
    )
}

fn is_no_device(e: &io::Error) -> bool {
    matches!(e.raw_os_error(), Some(libc::ENODEV) | Some(libc::ENXIO))
}

/// A SocketCAN interface opened as a [`CanBus`].
#[derive(Debug)]
pub struct SocketCanBus {
    iface: String,
    socket: CanSocket,
    stats: BusStats,
    last_send_ns: Option<u64>,
    clock: KernelClock,
    /// The newest receive stamp handed out: stamps never go back (queue order).
    last_rx_ns: u64,
    /// Frames that came without the kernel's stamp, stamped when read.
    read_stamped: u64,
}

/// The oldest a kernel receive stamp may make a frame, against the moment it is read: a
/// frame older than this is taken as a wall-clock step between the offset's refreshes (the
/// kernel stamps on `CLOCK_REALTIME`), and given this age.
pub const MAX_QUEUE_AGE_NS: u64 = 1_000_000_000;

/// Turns the kernel's receive stamps (`CLOCK_REALTIME`, what `SO_TIMESTAMPNS` reports) into
/// `CLOCK_MONOTONIC`, the clock every bus stamps with: `CLOCK_REALTIME - CLOCK_MONOTONIC`,
/// read back to back (the tightest of three readings) and read again every second so that a
/// step of the wall clock (NTP, `date -s`) is followed. Written by hand: no maintained crate
/// converts between the two clocks.
#[derive(Debug, Clone, Copy)]
pub struct KernelClock {
    offset_ns: i128,
    measured_at_ns: u64,
}

impl KernelClock {
    /// How often the offset is read again.
    pub const REFRESH_NS: u64 = 1_000_000_000;

    /// The offset read now.
    pub fn now() -> Self {
        let mut best: Option<(u64, i128, u64)> = None;
        for _ in 0..3 {
            let m1 = monotonic_ns();
            let r = realtime_ns();
            let m2 = monotonic_ns();
            let spread = m2.saturating_sub(m1);
            if best.is_none_or(|(s, _, _)| spread < s) {
                best = Some((spread, r - (i128::from(m1) + i128::from(spread / 2)), m2));
            }
        }
        let (_, offset_ns, measured_at_ns) = best.unwrap_or((0, 0, monotonic_ns()));
        Self {
            offset_ns,
            measured_at_ns,
        }
    }

    /// The `CLOCK_MONOTONIC` instant of wall-clock time `t`, clamped to
    /// `[read_ns - MAX_QUEUE_AGE_NS, read_ns]` (a frame cannot arrive after it was read).
    ///
    /// ```
    /// use std::time::{Duration, SystemTime};
    /// use valhil_drivers::can::{monotonic_ns, socketcan_bus::KernelClock};
    /// let clock = KernelClock::now();
    /// // Stamped by the kernel 2 ms before now, on the wall clock; read after that.
    /// let t = SystemTime::now() - Duration::from_millis(2);
    /// let read_ns = monotonic_ns();
    /// let mono = clock.to_monotonic_ns(t, read_ns);
    /// assert!(mono < read_ns && read_ns - mono <= 1_000_000_000);
    /// // A stamp from the future (a clock step) is the read time.
    /// let later = SystemTime::now() + Duration::from_secs(60);
    /// assert_eq!(clock.to_monotonic_ns(later, read_ns), read_ns);
    /// ```
    pub fn to_monotonic_ns(&self, t: SystemTime, read_ns: u64) -> u64 {
        let wall_ns = match t.duration_since(UNIX_EPOCH) {
            Ok(d) => d.as_nanos() as i128,
            Err(_) => 0,
        };
        let mono = wall_ns - self.offset_ns;
        let lo = i128::from(read_ns.saturating_sub(MAX_QUEUE_AGE_NS));
        mono.clamp(lo, i128::from(read_ns)) as u64
    }

    /// Reads the offset again when it is over [`Self::REFRESH_NS`] old at `now_ns`.
    pub fn refresh(&mut self, now_ns: u64) {
        if now_ns.saturating_sub(self.measured_at_ns) >= Self::REFRESH_NS {
            *self = Self::now();
        }
    }
}

/// `CLOCK_REALTIME` in nanoseconds since the Unix epoch.
fn realtime_ns() -> i128 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i128)
}

/// The kernel filters of a socket with acceptance `filters`: each also requires an extended
/// data frame (EFF set, RTR clear), and with none, extended data frames pass.
fn kernel_filters(filters: &[AcceptanceFilter]) -> Vec<CanFilter> {
    let frame_kind = libc::CAN_EFF_FLAG | libc::CAN_RTR_FLAG;
    if filters.is_empty() {
        return vec![CanFilter::new(libc::CAN_EFF_FLAG, frame_kind)];
    }
    filters
        .iter()
        .map(|f| CanFilter::new(libc::CAN_EFF_FLAG | f.id(), frame_kind | f.mask()))
        .collect()
}

impl SocketCanBus {
    /// Opens interface `iface` (non-blocking, extended data frames only, all error frames on).
    pub fn open(iface: &str) -> Result<Self, CanError> {
        Self::open_filtered(iface, &[])
    }

    /// Like [`Self::open`], receiving only the extended data frames that pass one of
    /// `filters` (all of them with none): the kernel applies them (`CAN_RAW_FILTER`), so a
    /// frame that passes none never wakes the reader. Error frames are not data and are not
    /// filtered. Tested in the vcan VM suite (`vcan_acceptance_filters_are_the_kernels`).
    pub fn open_filtered(iface: &str, filters: &[AcceptanceFilter]) -> Result<Self, CanError> {
        let io_err = |what, source| CanError::Io {
            iface: iface.to_string(),
            what,
            source,
        };
        if let Err(e) = probe_can_socket() {
            return Err(if is_no_kernel_can(&e) {
                CanError::NoKernelCan {
                    iface: iface.to_string(),
                }
            } else {
                io_err("creating a CAN_RAW socket", e)
            });
        }
        let c_name = CString::new(iface).map_err(|_| CanError::NoSuchDevice {
            iface: iface.to_string(),
        })?;
        // SAFETY: `c_name` is a valid NUL-terminated string.
        let index = unsafe { libc::if_nametoindex(c_name.as_ptr()) };
        if index == 0 {
            let e = io::Error::last_os_error();
            // if_nametoindex reports an unknown name as ENODEV (some libcs leave errno alone).
            return Err(if is_no_device(&e) || e.raw_os_error() == Some(0) {
                CanError::NoSuchDevice {
                    iface: iface.to_string(),
                }
            } else {
                io_err("looking up the interface index", e)
            });
        }
        let socket = CanSocket::open_iface(index).map_err(|e| {
            if is_no_kernel_can(&e) {
                CanError::NoKernelCan {
                    iface: iface.to_string(),
                }
            } else if is_no_device(&e) {
                CanError::NoSuchDevice {
                    iface: iface.to_string(),
                }
            } else {
                io_err("binding a CAN_RAW socket", e)
            }
        })?;
        socket
            .set_nonblocking(true)
            .map_err(|e| io_err("making the socket non-blocking", e))?;
        socket
            .set_error_filter_accept_all()
            .map_err(|e| io_err("enabling error frames", e))?;
        socket
            .set_recv_timestamp(true)
            .map_err(|e| io_err("enabling receive timestamps (SO_TIMESTAMPNS)", e))?;
        // Pass extended data frames only: EFF set, RTR clear; and of those, the ones that pass
        // one of the acceptance filters (the kernel ORs a socket's filters).
        let kernel_filters = kernel_filters(filters);
        socket
            .set_filters(&kernel_filters)
            .map_err(|e| io_err("setting the receive filter", e))?;
        Ok(Self {
            iface: iface.to_string(),
            socket,
            stats: BusStats::default(),
            last_send_ns: None,
            clock: KernelClock::now(),
            last_rx_ns: 0,
            read_stamped: 0,
        })
    }

    /// Frames received without the kernel's receive stamp, stamped when they were read
    /// instead (0 on a kernel that delivers `SO_TIMESTAMPNS`, as every Linux since 2.6.22).
    pub fn read_stamped_frames(&self) -> u64 {
        self.read_stamped
    }

    /// The interface name.
    pub fn iface(&self) -> &str {
        &self.iface
    }

    fn io_error(&mut self, what: &'static str, source: io::Error) -> CanError {
        self.stats.errors += 1;
        CanError::Io {
            iface: self.iface.clone(),
            what,
            source,
        }
    }

    /// Reads frames until a data frame or an empty socket; error frames are counted.
    fn read_nonblocking(&mut self) -> Result<Option<TimestampedFrame>, CanError> {
        loop {
            let (frame, stamps) = match self.socket.read_frame_with_timestamps() {
                Ok(f) => f,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => return Ok(None),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(self.io_error("reading a frame", e)),
            };
            let read_ns = monotonic_ns();
            self.clock.refresh(read_ns);
            let arrived_ns = match stamps.socket {
                Some(t) => self.clock.to_monotonic_ns(t, read_ns),
                None => {
                    self.read_stamped += 1;
                    read_ns
                }
            };
            // Queue order: a later frame never gets an earlier stamp (the offset's
            // refresh may move by a few nanoseconds).
            let timestamp_ns = arrived_ns.max(self.last_rx_ns.min(read_ns));
            self.last_rx_ns = timestamp_ns;
            match frame {
                KernelFrame::Data(data) => match (data.id(), CanFrame::new(0, data.data())) {
                    (Id::Extended(id), Ok(f)) => {
                        self.stats.rx_frames += 1;
                        let frame = CanFrame {
                            id: id.as_raw(),
                            ..f
                        };
                        return Ok(Some(TimestampedFrame {
                            frame,
                            timestamp_ns,
                        }));
                    }
                    // The kernel filter passes extended frames only; anything else is dropped.
                    _ => self.stats.error_frames += 1,
                },
                KernelFrame::Error(_) => self.stats.error_frames += 1,
                KernelFrame::Remote(_) => self.stats.error_frames += 1,
            }
        }
    }

    /// Waits in `poll(2)` until the socket is readable or `timeout` passes; true when readable.
    fn poll_readable(&mut self, timeout: Duration) -> Result<bool, CanError> {
        let mut pfd = libc::pollfd {
            fd: self.socket.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        // Round up so that a sub-millisecond remainder does not spin.
        let ms = timeout.as_nanos().div_ceil(1_000_000).min(i32::MAX as u128) as i32;
        // SAFETY: `pfd` is one valid pollfd.
        let rc = unsafe { libc::poll(&mut pfd, 1, ms) };
        if rc < 0 {
            let e = io::Error::last_os_error();
            if e.kind() == io::ErrorKind::Interrupted {
                return Ok(false);
            }
            return Err(self.io_error("waiting for a frame", e));
        }
        Ok(rc > 0)
    }
}

impl CanBus for SocketCanBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        let Some(id) = ExtendedId::new(frame.id()) else {
            return Err(self.io_error(
                "building a frame",
                io::Error::new(io::ErrorKind::InvalidInput, "identifier exceeds 29 bits"),
            ));
        };
        let Some(data) = CanDataFrame::new(id, frame.data()) else {
            return Err(self.io_error(
                "building a frame",
                io::Error::new(io::ErrorKind::InvalidInput, "more than 8 data bytes"),
            ));
        };
        match self.socket.write_frame(&data) {
            Ok(()) => {
                self.stats.tx_frames += 1;
                // When the write returned: the frame is in the kernel's queue (tested in the
                // vcan VM suite only; this machine's kernel has no CAN).
                self.last_send_ns = Some(monotonic_ns());
                Ok(())
            }
            Err(e) => Err(self.io_error("sending a frame", e)),
        }
    }

    /// Reads the socket without blocking; the frame carries the kernel's receive stamp.
    fn try_recv_timestamped(&mut self) -> Result<Option<TimestampedFrame>, CanError> {
        self.read_nonblocking()
    }

    fn wait_readable(&mut self, timeout: Duration) -> Result<(), CanError> {
        self.poll_readable(timeout).map(|_| ())
    }

    fn stats(&self) -> BusStats {
        self.stats
    }

    fn last_send_ns(&self) -> Option<u64> {
        self.last_send_ns
    }

    fn name(&self) -> &str {
        &self.iface
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On this kind of machine (no CONFIG_CAN) opening vcan0 must say "no kernel CAN", not
    /// "no such device"; on a CAN-capable kernel a made-up interface must say "no such device".
    #[test]
    fn open_tells_missing_kernel_can_from_missing_device() {
        if kernel_has_can() {
            let e = SocketCanBus::open("valhilnodev0").unwrap_err();
            assert!(
                matches!(e, CanError::NoSuchDevice { ref iface } if iface == "valhilnodev0"),
                "{e:?}"
            );
            assert!(e.to_string().contains("valhilnodev0"));
        } else {
            let e = SocketCanBus::open("vcan0").unwrap_err();
            assert!(
                matches!(e, CanError::NoKernelCan { ref iface } if iface == "vcan0"),
                "{e:?}"
            );
            let msg = e.to_string();
            assert!(msg.contains("vcan0"), "{msg}");
            assert!(msg.contains("address family not supported"), "{msg}");
        }
    }

    #[test]
    fn the_kernel_clock_maps_the_wall_clock_onto_the_monotonic_one() {
        let clock = KernelClock::now();
        let m1 = monotonic_ns();
        let t = SystemTime::now();
        let m2 = monotonic_ns();
        // Read 10 ms later: no clamp. 1 ms is the allowance for the conversion.
        let mono = clock.to_monotonic_ns(t, m2 + 10_000_000);
        assert!(
            mono + 1_000_000 >= m1 && mono <= m2 + 1_000_000,
            "{m1} {mono} {m2}"
        );
        // 10 s in the queue is taken as a clock step: the age is capped.
        let old = t - Duration::from_secs(10);
        assert_eq!(clock.to_monotonic_ns(old, m2), m2 - MAX_QUEUE_AGE_NS);
        // Before the epoch (a broken wall clock): the cap, not a panic or a wrap.
        assert_eq!(clock.to_monotonic_ns(UNIX_EPOCH, m2), m2 - MAX_QUEUE_AGE_NS);
        assert_eq!(clock.to_monotonic_ns(t, 0), 0);
    }

    #[test]
    fn the_kernel_clock_is_read_again_after_a_second() {
        let stale = KernelClock {
            offset_ns: 0,
            measured_at_ns: 0,
        };
        let mut c = stale;
        c.refresh(KernelClock::REFRESH_NS - 1);
        assert_eq!(c.offset_ns, 0, "refreshed early");
        c.refresh(KernelClock::REFRESH_NS);
        // The real offset is the time since the epoch, minus the time since boot: decades.
        assert!(
            c.offset_ns > 1_000_000_000 * 3600 * 24 * 365,
            "{}",
            c.offset_ns
        );
        assert!(c.measured_at_ns > 0);
    }

    #[test]
    fn bus_is_send() {
        fn assert_send<T: Send>() {}
        assert_send::<SocketCanBus>();
    }
}
