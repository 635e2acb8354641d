//! The supervisor's CAN watcher: one thread on its own bus participant that counts every
//! frame (for the bus load) and writes the run's traffic in can-utils' candump log format
//! (`runs/<stamp>-<airframe>.candump`, replayable with `canplayer`).
//!
//! The thread blocks in [`CanBus::recv_timestamped`], so frames are stamped as the backend
//! knows best (the sender's send time on `shm`, the read time on SocketCAN) rather than when a
//! polling loop came by. The file is buffered and flushed every second, so a killed run leaves
//! a log complete up to its last second. A frame the bus lost (a full receive buffer) is
//! counted by the backend ([`crate::run::RunSummary::can_overruns`]); a line that cannot be
//! written is counted, the first error kept, and the watcher goes on counting.
//!
//! ```
//! use valhil_drivers::can::{CanBus, CanFrame, loopback::LoopbackBus};
//! use valhil_runtime::canlog::CanWatcher;
//!
//! let hub = LoopbackBus::new("doc-canlog", 64);
//! let mut node = hub.participant();
//! let dir = std::env::temp_dir().join(format!("canlog-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir).unwrap();
//! let log = dir.join("run.candump");
//! let w = CanWatcher::start(Box::new(hub.participant()), "vcan0", Some(&log)).unwrap();
//! for i in 0..10u8 {
//!     node.send(&CanFrame::new(0x1000 + u32::from(i), &[i]).unwrap()).unwrap();
//! }
//! while w.frames() < 10 {
//!     std::thread::yield_now();
//! }
//! let report = w.stop();
//! assert_eq!(report.frames, 10);
//! let text = std::fs::read_to_string(&log).unwrap();
//! let lines = valhil_drivers::can::candump::read_log(text.as_bytes()).unwrap();
//! assert_eq!(lines.len(), 10);
//! assert_eq!(lines[3].iface, "vcan0");
//! assert_eq!(lines[3].frame.data(), &[3]);
//! # std::fs::remove_dir_all(&dir).ok();
//! ```

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use valhil_drivers::can::CanBus;
use valhil_drivers::can::candump::{LogLine, monotonic_to_unix_us, write_line};

/// What the watcher saw.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CanWatchReport {
    /// Frames received.
    pub frames: u64,
    /// Their bits on the wire (for the bus load).
    pub bits: u64,
    /// Frames the bus lost before the watcher read them (receive buffer overruns).
    pub overruns: u64,
    /// Lines written to the candump log.
    pub logged: u64,
    /// Lines that could not be written.
    pub log_errors: u64,
    /// The first write or receive error, if any.
    pub first_error: Option<String>,
    /// The log file, when one was written.
    pub log: Option<PathBuf>,
}

/// A running watcher; [`CanWatcher::stop`] ends it and reports.
pub struct CanWatcher {
    stop: Arc<AtomicBool>,
    frames: Arc<AtomicU64>,
    esc_commands: Arc<AtomicU64>,
    thread: Option<JoinHandle<CanWatchReport>>,
}

/// The interface name a candump line carries for a bus spec: the SocketCAN interface
/// (`vcan0`, `can0`), or the name after the scheme for other backends (`shm:valhil` gives
/// `valhil`), cut to the 15 characters a Linux interface name can have.
///
/// ```
/// use valhil_runtime::canlog::candump_iface;
/// assert_eq!(candump_iface("vcan0"), "vcan0");
/// assert_eq!(candump_iface("socketcan:can1"), "can1");
/// assert_eq!(candump_iface("shm:valhil"), "valhil");
/// ```
pub fn candump_iface(spec: &str) -> String {
    let name: String = spec
        .rsplit(':')
        .next()
        .unwrap_or(spec)
        .chars()
        .filter(|c| !c.is_whitespace())
        .take(15)
        .collect();
    if name.is_empty() { "can".into() } else { name }
}

/// Whether a 29-bit id is a DroneCAN message frame of `esc.RawCommand` (1030) or
/// `esc.RPMCommand` (1031).
///
/// ```
/// // RPMCommand from node 100 at priority 8: type id in bits 8..23, bit 7 clear.
/// let id = (8 << 24) | (1031 << 8) | 100;
/// assert!(valhil_runtime::canlog::is_esc_command(id));
/// assert!(!valhil_runtime::canlog::is_esc_command((8 << 24) | (341 << 8) | 100));
/// ```
pub fn is_esc_command(id: u32) -> bool {
    id & 0x80 == 0 && matches!((id >> 8) & 0xFFFF, 1030 | 1031)
}

impl CanWatcher {
    /// Starts watching `bus`; writes a candump log to `log` (lines name `iface`) if given.
    pub fn start(
        mut bus: Box<dyn CanBus + Send>,
        iface: &str,
        log: Option<&Path>,
    ) -> std::io::Result<Self> {
        let mut out = match log {
            Some(p) => {
                if let Some(dir) = p.parent()
                    && !dir.as_os_str().is_empty()
                {
                    std::fs::create_dir_all(dir)?;
                }
                Some(BufWriter::new(File::create(p)?))
            }
            None => None,
        };
        let stop = Arc::new(AtomicBool::new(false));
        let frames = Arc::new(AtomicU64::new(0));
        let esc_commands = Arc::new(AtomicU64::new(0));
        let (stop_t, frames_t, esc_t) = (stop.clone(), frames.clone(), esc_commands.clone());
        // One line, rewritten for every frame: no allocation per frame.
        let mut line = LogLine {
            timestamp_us: 0,
            iface: iface.to_string(),
            frame: valhil_drivers::can::CanFrame::default(),
        };
        let log = log.map(Path::to_path_buf);
        let thread = std::thread::Builder::new()
            .name("can-watch".into())
            .spawn(move || {
                let mut r = CanWatchReport {
                    log,
                    ..CanWatchReport::default()
                };
                let mut last_flush = Instant::now();
                // After a stop, what is queued is still read, for at most this long (a
                // device that never stops sending must not hold the watcher).
                let mut drain_until: Option<Instant> = None;
                let note = |r: &mut CanWatchReport, e: String| {
                    r.first_error.get_or_insert(e);
                };
                loop {
                    let stopping = stop_t.load(Ordering::SeqCst);
                    if stopping {
                        let until = *drain_until
                            .get_or_insert_with(|| Instant::now() + Duration::from_millis(200));
                        if Instant::now() >= until {
                            break;
                        }
                    }
                    if last_flush.elapsed() >= Duration::from_secs(1) {
                        last_flush = Instant::now();
                        if let Some(Err(e)) = out.as_mut().map(Write::flush) {
                            note(&mut r, format!("flushing the candump log: {e}"));
                        }
                    }
                    match bus.recv_timestamped(Duration::from_millis(20)) {
                        Ok(Some(f)) => {
                            r.frames += 1;
                            r.bits += u64::from(f.frame.wire_bits());
                            frames_t.store(r.frames, Ordering::Relaxed);
                            if is_esc_command(f.frame.id()) {
                                esc_t.fetch_add(1, Ordering::Relaxed);
                            }
                            if let Some(w) = out.as_mut() {
                                line.timestamp_us = monotonic_to_unix_us(f.timestamp_ns);
                                line.frame = f.frame;
                                match write_line(w, &line) {
                                    Ok(()) => r.logged += 1,
                                    Err(e) => {
                                        r.log_errors += 1;
                                        note(&mut r, format!("writing the candump log: {e}"));
                                    }
                                }
                            }
                            continue;
                        }
                        Ok(None) => {}
                        Err(e) => note(&mut r, format!("receiving: {e}")),
                    }
                    if stopping {
                        break;
                    }
                }
                if let Some(Err(e)) = out.as_mut().map(Write::flush) {
                    note(&mut r, format!("flushing the candump log: {e}"));
                }
                r.overruns = bus.stats().overruns;
                r
            })?;
        Ok(Self {
            stop,
            frames,
            esc_commands,
            thread: Some(thread),
        })
    }

    /// Frames received so far.
    pub fn frames(&self) -> u64 {
        self.frames.load(Ordering::Relaxed)
    }

    /// DroneCAN ESC commands (RawCommand, RPMCommand) received so far: before this run's
    /// actuators start, they come from another controller on the same bus.
    pub fn esc_commands(&self) -> u64 {
        self.esc_commands.load(Ordering::Relaxed)
    }

    /// Stops the thread (after it has read what is queued) and reports.
    pub fn stop(mut self) -> CanWatchReport {
        self.stop.store(true, Ordering::SeqCst);
        self.thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or_else(|| CanWatchReport {
                first_error: Some("the CAN watcher thread panicked".into()),
                ..CanWatchReport::default()
            })
    }
}

impl Drop for CanWatcher {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
