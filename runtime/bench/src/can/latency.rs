//! Latency of the shm CAN bus between two processes, next to raw iceoryx2 in the same run (for
//! `valhil bench can`).
//!
//! The measurement is a ping-pong: this process sends a frame, a peer process echoes it, and
//! half the round-trip time counts as the one-way latency (which assumes both directions cost
//! the same). Three series run back to back against one peer:
//!
//! - `shm bus, blocking`: both sides wait in [`CanBus::recv_timeout`] (iceoryx2 listener
//!   wake-ups), the way the runtime uses the bus;
//! - `shm bus, polling`: both sides spin on [`CanBus::try_recv`];
//! - `raw iceoryx2, polling`: both sides spin on a bare iceoryx2 publisher/subscriber pair
//!   carrying the same [`ShmSample`], without the bus logic or event notifications.
//!
//! The peer is a process the caller starts: `peer` must run a program that calls
//! [`serve_peer_if_requested`] first thing in `main` (the bench sets [`PEER_ENV`] on it), for
//! example the program itself:
//!
//! ```no_run
//! use std::process::Command;
//! use valhil_bench::can::latency as bench;
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! if let Some(result) = bench::serve_peer_if_requested() {
//!     return Ok(result?);
//! }
//! let report = bench::shm_one_way_latency(
//!     Command::new(std::env::current_exe()?),
//!     &bench::BenchConfig::default(),
//! )?;
//! println!("{report}");
//! # Ok(())
//! # }
//! ```
//!
//! Polling series on a loaded machine measure the scheduler as much as the transport; treat
//! the numbers as indicative.

use std::fmt;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use valhil_core::stats::Summary;
use valhil_drivers::can::shm::{ShmBus, ShmSample, service_name};
use valhil_drivers::can::{BusOptions, CanBus, CanError, CanFrame, EXTENDED_ID_MAX, monotonic_ns};

/// Environment variable that turns a process into the bench peer; its value is the service
/// prefix to use.
pub const PEER_ENV: &str = "VALHIL_CAN_BENCH_PEER";

const BUS_NAME: &str = "bench";
const ID_READY: u32 = 0x1FFF_0001;
const ID_STOP: u32 = 0x1FFF_0002;
const ID_RAW_START: u32 = 0x1FFF_0003;
const ID_PING_BLOCKING: u32 = 0x100;
const ID_PING_POLLING: u32 = 0x101;
const ID_PONG: u32 = 0x200;
const RAW_END: u64 = u64::MAX;
const PEER_TIMEOUT: Duration = Duration::from_secs(30);

/// How long to measure.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BenchConfig {
    /// Measured round trips per series.
    pub rounds: usize,
    /// Unmeasured round trips before each series.
    pub warmup: usize,
    /// Longest wait for any single reply before giving up.
    pub timeout: Duration,
}

impl Default for BenchConfig {
    fn default() -> Self {
        Self {
            rounds: 2000,
            warmup: 200,
            timeout: Duration::from_secs(10),
        }
    }
}

/// Order statistics of one series, in nanoseconds of one-way latency.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct LatencyStats {
    /// Number of measurements.
    pub samples: usize,
    /// Smallest.
    pub min_ns: u64,
    /// Median.
    pub median_ns: u64,
    /// 90th percentile.
    pub p90_ns: u64,
    /// 99th percentile.
    pub p99_ns: u64,
    /// Largest.
    pub max_ns: u64,
}

impl LatencyStats {
    /// Statistics of `samples` (nearest-rank percentiles, [`Summary::of`]); `None` when empty.
    ///
    /// ```
    /// use valhil_bench::can::latency::LatencyStats;
    /// let s = LatencyStats::from_samples((1..=100).collect()).unwrap();
    /// assert_eq!((s.min_ns, s.median_ns, s.p90_ns, s.p99_ns, s.max_ns), (1, 50, 90, 99, 100));
    /// assert!(LatencyStats::from_samples(Vec::new()).is_none());
    /// ```
    pub fn from_samples(mut samples: Vec<u64>) -> Option<Self> {
        let s = Summary::of(&mut samples)?;
        Some(Self {
            samples: s.samples,
            min_ns: s.min,
            median_ns: s.median,
            p90_ns: s.p90,
            p99_ns: s.p99,
            max_ns: s.max,
        })
    }
}

impl fmt::Display for LatencyStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let us = |ns: u64| ns as f64 / 1000.0;
        write!(
            f,
            "n={} min {:.1} µs, median {:.1} µs, p90 {:.1} µs, p99 {:.1} µs, max {:.1} µs",
            self.samples,
            us(self.min_ns),
            us(self.median_ns),
            us(self.p90_ns),
            us(self.p99_ns),
            us(self.max_ns)
        )
    }
}

/// The three series of one run (see the [module docs](self)).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct LatencyReport {
    /// shm bus with blocking receives.
    pub shm_blocking: LatencyStats,
    /// shm bus with spinning receives.
    pub shm_polling: LatencyStats,
    /// Bare iceoryx2 publish-subscribe with spinning receives.
    pub raw_iceoryx2: LatencyStats,
}

impl fmt::Display for LatencyReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "one-way latency (half round trip) to another process:")?;
        writeln!(f, "  shm bus, blocking      {}", self.shm_blocking)?;
        writeln!(f, "  shm bus, polling       {}", self.shm_polling)?;
        write!(f, "  raw iceoryx2, polling  {}", self.raw_iceoryx2)
    }
}

/// Why the bench failed.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// The shm bus failed.
    #[error(transparent)]
    Can(#[from] CanError),
    /// Setting up or using the raw iceoryx2 ports failed.
    #[error("raw iceoryx2 service {service}: {what}")]
    Iceoryx {
        /// Service name.
        service: String,
        /// What failed.
        what: String,
    },
    /// The peer process could not be started or waited for.
    #[error("bench peer process: {0}")]
    Spawn(#[source] std::io::Error),
    /// The peer did not answer in time.
    #[error("bench: no {0} within the timeout")]
    Timeout(&'static str),
    /// The peer exited unsuccessfully.
    #[error("bench peer process failed: {0}")]
    PeerFailed(String),
}

type RawService = ipc::Service;

struct RawPorts {
    publisher: Publisher<RawService, ShmSample, ()>,
    subscriber: Subscriber<RawService, ShmSample, ()>,
    // Ports first: fields drop in declaration order.
    _services: [iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        RawService,
        ShmSample,
        (),
    >; 2],
    _node: Node<RawService>,
}

fn raw_ports(prefix: &str, publish: &str, subscribe: &str) -> Result<RawPorts, BenchError> {
    let err = |service: &str, what: String| BenchError::Iceoryx {
        service: service.to_string(),
        what,
    };
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<RawService>()
        .map_err(|e| err(prefix, format!("creating the node: {e}")))?;
    let open = |name: &str| {
        let full = service_name(prefix, name);
        let sn = ServiceName::new(&full).map_err(|e| err(&full, e.to_string()))?;
        node.service_builder(&sn)
            .publish_subscribe::<ShmSample>()
            .open_or_create()
            .map_err(|e| err(&full, format!("opening: {e}")))
    };
    let pub_service = open(publish)?;
    let sub_service = open(subscribe)?;
    let subscriber = sub_service
        .subscriber_builder()
        .create()
        .map_err(|e| err(subscribe, format!("creating the subscriber: {e}")))?;
    let publisher = pub_service
        .publisher_builder()
        .create()
        .map_err(|e| err(publish, format!("creating the publisher: {e}")))?;
    Ok(RawPorts {
        publisher,
        subscriber,
        _services: [pub_service, sub_service],
        _node: node,
    })
}

impl RawPorts {
    fn send(&self, sequence: u64) -> Result<(), BenchError> {
        let sample = ShmSample {
            sequence,
            timestamp_ns: monotonic_ns(),
            ..ShmSample::default()
        };
        self.publisher
            .send_copy(sample)
            .map(|_| ())
            .map_err(|e| BenchError::Iceoryx {
                service: "raw".into(),
                what: format!("sending: {e}"),
            })
    }

    /// Spins until a sample arrives or `timeout` passes.
    fn spin_receive(&self, timeout: Duration) -> Result<Option<ShmSample>, BenchError> {
        let start = Instant::now();
        loop {
            for _ in 0..1024 {
                match self.subscriber.receive() {
                    Ok(Some(s)) => return Ok(Some(*s.payload())),
                    Ok(None) => std::hint::spin_loop(),
                    Err(e) => {
                        return Err(BenchError::Iceoryx {
                            service: "raw".into(),
                            what: format!("receiving: {e}"),
                        });
                    }
                }
            }
            if start.elapsed() >= timeout {
                return Ok(None);
            }
        }
    }
}

fn spin_recv(bus: &mut ShmBus, timeout: Duration) -> Result<Option<CanFrame>, CanError> {
    let start = Instant::now();
    loop {
        for _ in 0..256 {
            if let Some(f) = bus.try_recv()? {
                return Ok(Some(f));
            }
            std::hint::spin_loop();
        }
        if start.elapsed() >= timeout {
            return Ok(None);
        }
    }
}

fn seq_frame(id: u32, seq: u64) -> CanFrame {
    // Identifiers used here are all within 29 bits.
    CanFrame::new(id & EXTENDED_ID_MAX, &seq.to_le_bytes()).unwrap_or_default()
}

fn frame_seq(f: &CanFrame) -> Option<u64> {
    Some(u64::from_le_bytes(f.data().try_into().ok()?))
}

/// Runs the three ping-pong series against the peer started by `peer` (see the
/// [module docs](self)) and returns their one-way latency statistics.
pub fn shm_one_way_latency(
    mut peer: Command,
    cfg: &BenchConfig,
) -> Result<LatencyReport, BenchError> {
    let prefix = format!("valhil-bench-{}-{}/can", std::process::id(), monotonic_ns());
    let opts = BusOptions::new()
        .service_prefix(&prefix)
        .max_participants(2);
    // Everything this side listens on exists before the peer starts, so the peer's first
    // frame cannot be missed.
    let mut bus = ShmBus::open(BUS_NAME, &opts)?;
    let raw = raw_ports(&prefix, "raw-ping", "raw-pong")?;

    let mut child = peer
        .env(PEER_ENV, &prefix)
        .stdin(Stdio::null())
        .spawn()
        .map_err(BenchError::Spawn)?;
    let result = measure(&mut bus, &raw, cfg);
    // Ask the peer to leave; if measuring failed it may not be listening, so end it outright.
    let _ = bus.send(&seq_frame(ID_STOP, 0));
    if result.is_err() {
        let _ = child.kill();
    }
    let status = child.wait().map_err(BenchError::Spawn)?;
    let report = result?;
    if !status.success() {
        return Err(BenchError::PeerFailed(status.to_string()));
    }
    Ok(report)
}

fn measure(
    bus: &mut ShmBus,
    raw: &RawPorts,
    cfg: &BenchConfig,
) -> Result<LatencyReport, BenchError> {
    match bus.recv_timeout(cfg.timeout)? {
        Some(f) if f.id() == ID_READY => {}
        _ => return Err(BenchError::Timeout("ready frame from the peer")),
    }
    let total = cfg.warmup + cfg.rounds;
    let series = |polling: bool, bus: &mut ShmBus| -> Result<Vec<u64>, BenchError> {
        let mut out = Vec::with_capacity(cfg.rounds);
        let id = if polling {
            ID_PING_POLLING
        } else {
            ID_PING_BLOCKING
        };
        for seq in 0..total as u64 {
            let t0 = monotonic_ns();
            bus.send(&seq_frame(id, seq))?;
            loop {
                let got = if polling {
                    spin_recv(bus, cfg.timeout)?
                } else {
                    bus.recv_timeout(cfg.timeout)?
                };
                match got {
                    Some(f) if f.id() == ID_PONG && frame_seq(&f) == Some(seq) => break,
                    Some(_) => continue,
                    None => return Err(BenchError::Timeout("pong on the shm bus")),
                }
            }
            if seq >= cfg.warmup as u64 {
                out.push((monotonic_ns() - t0) / 2);
            }
        }
        Ok(out)
    };
    let blocking = series(false, bus)?;
    let polling = series(true, bus)?;

    bus.send(&seq_frame(ID_RAW_START, 0))?;
    let mut raw_times = Vec::with_capacity(cfg.rounds);
    for seq in 0..total as u64 {
        let t0 = monotonic_ns();
        raw.send(seq)?;
        loop {
            match raw.spin_receive(cfg.timeout)? {
                Some(s) if s.sequence == seq => break,
                Some(_) => continue,
                None => return Err(BenchError::Timeout("pong on raw iceoryx2")),
            }
        }
        if seq >= cfg.warmup as u64 {
            raw_times.push((monotonic_ns() - t0) / 2);
        }
    }
    raw.send(RAW_END)?;

    let stats = |v: Vec<u64>| LatencyStats::from_samples(v).ok_or(BenchError::Timeout("samples"));
    Ok(LatencyReport {
        shm_blocking: stats(blocking)?,
        shm_polling: stats(polling)?,
        raw_iceoryx2: stats(raw_times)?,
    })
}

/// Bench peer entry point: when [`PEER_ENV`] is set, serves as the echoing peer of
/// [`shm_one_way_latency`] until told to stop and returns `Some(result)` (the caller should
/// then exit); otherwise returns `None` at once.
pub fn serve_peer_if_requested() -> Option<Result<(), BenchError>> {
    let prefix = std::env::var(PEER_ENV).ok()?;
    Some(serve_peer(&prefix))
}

fn serve_peer(prefix: &str) -> Result<(), BenchError> {
    let opts = BusOptions::new().service_prefix(prefix).max_participants(2);
    let mut bus = ShmBus::open(BUS_NAME, &opts)?;
    let raw = raw_ports(prefix, "raw-pong", "raw-ping")?;
    bus.send(&seq_frame(ID_READY, 0))?;
    let mut polling = false;
    loop {
        let got = if polling {
            spin_recv(&mut bus, PEER_TIMEOUT)?
        } else {
            bus.recv_timeout(PEER_TIMEOUT)?
        };
        let Some(f) = got else {
            return Err(BenchError::Timeout("frame from the bench driver"));
        };
        match f.id() {
            ID_PING_BLOCKING | ID_PING_POLLING => {
                polling = f.id() == ID_PING_POLLING;
                bus.send(&CanFrame::new(ID_PONG, f.data()).unwrap_or_default())?;
            }
            ID_RAW_START => loop {
                match raw.spin_receive(PEER_TIMEOUT)? {
                    Some(s) if s.sequence == RAW_END => break,
                    Some(s) => raw.send(s.sequence)?,
                    None => return Err(BenchError::Timeout("raw ping")),
                }
            },
            ID_STOP => return Ok(()),
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_use_nearest_rank() {
        let s = LatencyStats::from_samples(vec![5, 1, 3]).unwrap();
        assert_eq!((s.min_ns, s.median_ns, s.p99_ns, s.max_ns), (1, 3, 5, 5));
        assert_eq!(s.samples, 3);
        assert!(s.to_string().contains("median 0.0 µs"));
    }

    #[test]
    fn sequence_frames_round_trip() {
        let f = seq_frame(ID_PONG, 0xDEAD_BEEF_0102);
        assert_eq!(frame_seq(&f), Some(0xDEAD_BEEF_0102));
        assert_eq!(frame_seq(&CanFrame::new(1, &[1]).unwrap()), None);
    }
}
