//! `valhil bench ipc`: one-way latency of a [`StateEstimate`]-sized sample between two
//! processes, for four transports measured in the same run:
//!
//! - `raw iceoryx2`: the bare iceoryx2 publish-subscribe API (`ipc` flavour, default service
//!   settings, `loan_uninit` → `write_payload` → `send`, `receive`);
//! - `raw, valhil settings`: the same bare API on a service opened with the settings of
//!   valhil's streams ([`stream_settings`] of `state`; the one-sample subscriber buffer of a
//!   [`ServiceSet::newest_subscriber`] and the publisher loans the valhil series has): with
//!   the two series around it, it tells what the settings cost from what valhil's layer costs;
//! - `valhil`: the [`services`](valhil_core::ipc::services) layer the nodes use: a
//!   [`SamplePublisher::publish`] of a [`StateEstimate`] on the `state` stream of one run
//!   prefix, read with [`SampleSubscriber::latest`], and the echo back on `state` of a second
//!   prefix;
//! - `udp loopback`: a datagram of the same size over `127.0.0.1` (the only address used);
//! - `crossbeam (threads)`: a bounded crossbeam channel between two threads of this process,
//!   as the in-process reference.
//!
//! # Method
//!
//! Ping-pong: this process sends a sample, the peer echoes it back, and **one-way latency is
//! half the round trip** (which assumes both directions cost the same). Both sides
//! **busy-poll** their receive (no wake-up cost is measured; a real loop reads at its own tick
//! anyway). The series are **interleaved** in [`BenchIpcConfig::blocks`] blocks: each block
//! runs every transport once, in an order rotated by one per block, each preceded by
//! unmeasured warm-up round trips (the peer is woken from a blocking wait at the start of each
//! of its blocks, so its thread is idle while the crossbeam threads spin). On a loaded or
//! small machine the figures measure the scheduler as much as the transport: treat them as
//! indicative; no test asserts on them.
//!
//! The valhil series reads with a [`ServiceSet::newest_subscriber`], as the control and
//! actuators loops do: its [`SampleSubscriber::latest`] takes the one sample the queue holds,
//! where a buffered subscriber's must drain the queue and then see it empty, one more
//! shared-memory `receive()` per hop on the critical path (the layer then measured 1.16 to
//! 1.19 times the same settings bare). What is left of the layer is the per-publisher
//! sequence check and the copy out of shared memory; the settings (room for eight
//! subscribers of up to 512 samples, and the history the data-path streams no longer keep)
//! cost the rest.
//!
//! # The peer process
//!
//! The peer is the same program re-run with [`PEER_ENV`] set. A program that offers the bench
//! must call [`serve_bench_peer_if_requested`] first thing in `main`:
//!
//! ```no_run
//! use valhil_bench::ipc::{BenchIpcConfig, bench_ipc, serve_bench_peer_if_requested};
//!
//! fn main() -> anyhow::Result<()> {
//!     if let Some(result) = serve_bench_peer_if_requested() {
//!         return Ok(result?); // this process was the peer; exit
//!     }
//!     // … later, for `valhil bench ipc`:
//!     let report = bench_ipc(&BenchIpcConfig::default())?;
//!     println!("{}", report.render());
//!     Ok(())
//! }
//! ```
//!
//! [`bench_ipc_with_peer`] takes the peer command explicitly (tests use the test binary).

use std::fmt::Write as _;
use std::io;
use std::net::{Ipv4Addr, SocketAddr, UdpSocket};
use std::process::{Child, Command, Stdio};
use std::thread;
use std::time::{Duration, Instant};

use crossbeam::channel;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use serde::{Deserialize, Serialize};

use valhil_core::ipc::samples::{StateEstimate, now_ns};
use valhil_core::ipc::services::{
    Flavour, MAX_LOANED_SAMPLES, SamplePublisher, SampleSubscriber, ServiceError, ServiceSet,
    Stream, domain_config, service_name, stream_settings,
};
use valhil_core::stats::Summary;

/// Environment variable that turns a process into the bench peer (its value is the peer's
/// instructions, JSON).
pub const PEER_ENV: &str = "VALHIL_IPC_BENCH_PEER";

/// The median ratio valhil / raw iceoryx2 the service layer aims at.
pub const TARGET_VALHIL_OVER_RAW: f64 = 1.1;

/// The p99 ratio valhil / raw iceoryx2 the service layer aims at.
pub const TARGET_VALHIL_OVER_RAW_P99: f64 = 1.3;

const PAYLOAD_BYTES: usize = std::mem::size_of::<StateEstimate>();
const MSG_READY: u8 = 0xA0;
const MSG_STOP: u8 = 0xA1;

/// How long to measure.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct BenchIpcConfig {
    /// Measured round trips per transport (split evenly over the blocks, rounded up).
    pub rounds: usize,
    /// Unmeasured round trips per transport and block.
    pub warmup: usize,
    /// Interleaving blocks.
    pub blocks: usize,
    /// Longest wait for any single reply.
    pub timeout: Duration,
}

impl Default for BenchIpcConfig {
    fn default() -> Self {
        Self {
            rounds: 10_000,
            warmup: 100,
            blocks: 10,
            timeout: Duration::from_secs(10),
        }
    }
}

/// The transports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Transport {
    /// Bare iceoryx2.
    RawIceoryx2,
    /// Bare iceoryx2 on a service with valhil's stream settings.
    RawValhilSettings,
    /// valhil's sample path.
    Valhil,
    /// UDP over loopback.
    Udp,
    /// crossbeam channel between threads.
    Crossbeam,
}

impl Transport {
    /// Every transport, in report order.
    pub const ALL: [Transport; 5] = [
        Self::RawIceoryx2,
        Self::RawValhilSettings,
        Self::Valhil,
        Self::Udp,
        Self::Crossbeam,
    ];

    /// Display name.
    pub fn label(self) -> &'static str {
        match self {
            Self::RawIceoryx2 => "raw iceoryx2",
            Self::RawValhilSettings => "raw, valhil settings",
            Self::Valhil => "valhil",
            Self::Udp => "udp loopback",
            Self::Crossbeam => "crossbeam (threads)",
        }
    }

    fn code(self) -> u8 {
        match self {
            Self::RawIceoryx2 => 1,
            Self::Valhil => 2,
            Self::Udp => 3,
            Self::Crossbeam => 4,
            Self::RawValhilSettings => 5,
        }
    }

    fn from_code(c: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.code() == c)
    }
}

/// Order statistics of one series: one-way latency (half round trip), nanoseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct SeriesStats {
    /// Transport.
    pub transport: Transport,
    /// Measurements.
    pub samples: usize,
    /// Smallest.
    pub min_ns: u64,
    /// Median.
    pub median_ns: u64,
    /// 99th percentile (nearest rank).
    pub p99_ns: u64,
    /// Largest.
    pub max_ns: u64,
}

impl SeriesStats {
    /// Statistics of `samples` ([`Summary::of`]); `None` when empty.
    ///
    /// ```
    /// use valhil_bench::ipc::{SeriesStats, Transport};
    /// let s = SeriesStats::from_samples(Transport::Udp, (1..=100).collect()).unwrap();
    /// assert_eq!((s.min_ns, s.median_ns, s.p99_ns, s.max_ns), (1, 50, 99, 100));
    /// ```
    pub fn from_samples(transport: Transport, mut samples: Vec<u64>) -> Option<Self> {
        let s = Summary::of(&mut samples)?;
        Some(Self {
            transport,
            samples: s.samples,
            min_ns: s.min,
            median_ns: s.median,
            p99_ns: s.p99,
            max_ns: s.max,
        })
    }
}

/// What `valhil bench ipc` measured.
#[derive(Debug, Clone, Serialize)]
pub struct IpcBenchReport {
    /// The settings.
    pub config: BenchIpcConfig,
    /// Payload size of every transport (bytes).
    pub payload_bytes: usize,
    /// One series per transport, in [`Transport::ALL`] order.
    pub series: Vec<SeriesStats>,
    /// valhil median / raw iceoryx2 median (target ≤ [`TARGET_VALHIL_OVER_RAW`]).
    pub valhil_over_raw_median: f64,
    /// valhil p99 / raw iceoryx2 p99 (target ≤ [`TARGET_VALHIL_OVER_RAW_P99`]).
    pub valhil_over_raw_p99: f64,
    /// Raw iceoryx2 with valhil's settings, median / raw iceoryx2 median: what the settings
    /// cost.
    pub settings_over_raw_median: f64,
    /// valhil median / raw iceoryx2 with valhil's settings median: what valhil's layer costs.
    pub valhil_over_settings_median: f64,
    /// UDP median / valhil median.
    pub udp_over_valhil_median: f64,
    /// How the figures were taken.
    pub method: String,
}

impl IpcBenchReport {
    /// The series of `t`.
    pub fn get(&self, t: Transport) -> Option<&SeriesStats> {
        self.series.iter().find(|s| s.transport == t)
    }

    /// A table for the terminal.
    pub fn render(&self) -> String {
        let us = |ns: u64| ns as f64 / 1000.0;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "one-way latency between processes, {} B sample, {} round trips per transport",
            self.payload_bytes, self.config.rounds
        );
        let _ = writeln!(s, "({})", self.method);
        let _ = writeln!(
            s,
            "  {:<20} {:>9} {:>9} {:>9} {:>9}",
            "transport", "min µs", "median µs", "p99 µs", "max µs"
        );
        for x in &self.series {
            let _ = writeln!(
                s,
                "  {:<20} {:>9.2} {:>9.2} {:>9.2} {:>9.2}",
                x.transport.label(),
                us(x.min_ns),
                us(x.median_ns),
                us(x.p99_ns),
                us(x.max_ns)
            );
        }
        let verdict = |ratio: f64, target: f64| if ratio <= target { "within" } else { "ABOVE" };
        let _ = writeln!(
            s,
            "  valhil / raw: median {:.2} ({} the {TARGET_VALHIL_OVER_RAW} target), p99 {:.2} ({} the {TARGET_VALHIL_OVER_RAW_P99} target)",
            self.valhil_over_raw_median,
            verdict(self.valhil_over_raw_median, TARGET_VALHIL_OVER_RAW),
            self.valhil_over_raw_p99,
            verdict(self.valhil_over_raw_p99, TARGET_VALHIL_OVER_RAW_P99),
        );
        let _ = writeln!(
            s,
            "  of which the settings (raw, valhil settings / raw): median {:.2}; the layer \
             (valhil / raw, valhil settings): median {:.2}",
            self.settings_over_raw_median, self.valhil_over_settings_median
        );
        let _ = writeln!(
            s,
            "  udp / valhil: median {:.2}",
            self.udp_over_valhil_median
        );
        s
    }
}

/// Why the bench failed.
#[derive(Debug, thiserror::Error)]
pub enum BenchIpcError {
    /// The valhil service layer failed.
    #[error(transparent)]
    Service(#[from] ServiceError),
    /// The raw iceoryx2 ports failed.
    #[error("raw iceoryx2 service {service:?}: {what}")]
    Raw {
        /// Service name.
        service: String,
        /// What failed.
        what: String,
    },
    /// A UDP socket on 127.0.0.1 failed.
    #[error("bench UDP socket on 127.0.0.1: {0}")]
    Udp(#[source] io::Error),
    /// The peer process could not be started or waited for.
    #[error("bench peer process: {0}")]
    Spawn(#[source] io::Error),
    /// No reply in time.
    #[error("bench: no {0} within the timeout")]
    Timeout(String),
    /// The peer exited unsuccessfully.
    #[error("bench peer process failed: {0}")]
    PeerFailed(String),
    /// The peer's instructions in [`PEER_ENV`] are unreadable.
    #[error("bench peer instructions in {PEER_ENV}: {0}")]
    BadSpec(String),
    /// Nothing to measure (zero rounds).
    #[error("bench: no rounds to measure")]
    NoRounds,
}

/// What the peer is told through [`PEER_ENV`].
#[derive(Debug, Serialize, Deserialize)]
struct PeerSpec {
    /// Run prefix the driver publishes on (ping).
    ping_prefix: String,
    /// Run prefix the peer publishes on (pong).
    pong_prefix: String,
    /// The driver's control socket port on 127.0.0.1.
    control_port: u16,
    timeout_ms: u64,
}

/// Bare iceoryx2 ports: with default service settings, or with valhil's.
struct RawPorts {
    publisher: Publisher<Flavour, StateEstimate, ()>,
    subscriber: Subscriber<Flavour, StateEstimate, ()>,
    services: [String; 2],
    _factories: [PortFactory<Flavour, StateEstimate, ()>; 2],
    _node: Node<Flavour>,
}

/// The bare ports on `publish` and `subscribe`; `valhil_settings`: the services, the
/// subscriber's buffer and the publisher's loans as valhil's `state` stream has them.
fn raw_ports(
    domain: &str,
    publish: &str,
    subscribe: &str,
    valhil_settings: bool,
) -> Result<RawPorts, BenchIpcError> {
    let err = |service: &str, what: String| BenchIpcError::Raw {
        service: service.to_string(),
        what,
    };
    let config = domain_config(domain)?;
    let node = NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Flavour>()
        .map_err(|e| err(publish, format!("creating the node: {e}")))?;
    let open = |name: &str| {
        let sn = ServiceName::new(name).map_err(|e| err(name, format!("{e:?}")))?;
        let builder = node
            .service_builder(&sn)
            .publish_subscribe::<StateEstimate>();
        let builder = if valhil_settings {
            stream_settings(builder, Stream::State)
        } else {
            builder
        };
        builder
            .open_or_create()
            .map_err(|e| err(name, format!("opening: {e}")))
    };
    let pub_service = open(publish)?;
    let sub_service = open(subscribe)?;
    let subscriber = sub_service.subscriber_builder();
    let subscriber = if valhil_settings {
        subscriber.buffer_size(1)
    } else {
        subscriber
    };
    let subscriber = subscriber
        .create()
        .map_err(|e| err(subscribe, format!("creating the subscriber: {e}")))?;
    let publisher = pub_service.publisher_builder();
    let publisher = if valhil_settings {
        publisher.max_loaned_samples(MAX_LOANED_SAMPLES)
    } else {
        publisher
    };
    let publisher = publisher
        .create()
        .map_err(|e| err(publish, format!("creating the publisher: {e}")))?;
    Ok(RawPorts {
        publisher,
        subscriber,
        services: [publish.to_string(), subscribe.to_string()],
        _factories: [pub_service, sub_service],
        _node: node,
    })
}

impl RawPorts {
    fn send(&self, s: StateEstimate) -> Result<(), BenchIpcError> {
        let err = |what: String| BenchIpcError::Raw {
            service: self.services[0].clone(),
            what,
        };
        let loan = self
            .publisher
            .loan_uninit()
            .map_err(|e| err(format!("loaning: {e}")))?;
        loan.write_payload(s)
            .send()
            .map(|_| ())
            .map_err(|e| err(format!("sending: {e}")))
    }

    fn try_receive(&self) -> Result<Option<StateEstimate>, BenchIpcError> {
        match self.subscriber.receive() {
            Ok(Some(s)) => Ok(Some(*s.payload())),
            Ok(None) => Ok(None),
            Err(e) => Err(BenchIpcError::Raw {
                service: self.services[1].clone(),
                what: format!("receiving: {e}"),
            }),
        }
    }
}

/// Spins on `poll` until it yields or `timeout` passes.
fn spin<T>(
    timeout: Duration,
    what: &str,
    mut poll: impl FnMut() -> Result<Option<T>, BenchIpcError>,
) -> Result<T, BenchIpcError> {
    let start = Instant::now();
    loop {
        for _ in 0..256 {
            if let Some(v) = poll()? {
                return Ok(v);
            }
            std::hint::spin_loop();
        }
        if start.elapsed() >= timeout {
            return Err(BenchIpcError::Timeout(what.to_string()));
        }
    }
}

fn udp_try_recv_from(
    sock: &UdpSocket,
    buf: &mut [u8],
) -> Result<Option<(usize, SocketAddr)>, BenchIpcError> {
    match sock.recv_from(buf) {
        Ok(v) => Ok(Some(v)),
        Err(e) if e.kind() == io::ErrorKind::WouldBlock => Ok(None),
        Err(e) => Err(BenchIpcError::Udp(e)),
    }
}

fn loopback_socket() -> Result<UdpSocket, BenchIpcError> {
    UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).map_err(BenchIpcError::Udp)
}

fn ping_sample(seq: u64) -> StateEstimate {
    StateEstimate {
        timestamp_ns: now_ns(),
        sequence: seq,
        position_m: [1.0, 2.0, 3.0],
        ..StateEstimate::default()
    }
}

fn echo_gone() -> BenchIpcError {
    BenchIpcError::Timeout("answer from the crossbeam echo thread".into())
}

/// The driver's side of every transport.
struct Driver {
    raw: RawPorts,
    raw_settings: RawPorts,
    valhil_out: SamplePublisher<StateEstimate>,
    valhil_in: SampleSubscriber<StateEstimate>,
    udp: UdpSocket,
    control: UdpSocket,
    peer_control: Option<SocketAddr>,
    xb_start: channel::Sender<usize>,
    xb_ping: channel::Sender<StateEstimate>,
    xb_pong: channel::Receiver<StateEstimate>,
    timeout: Duration,
    next_seq: u64,
}

impl Driver {
    /// One round trip on `t`; returns the one-way latency (half the round trip, ns).
    fn round_trip(&mut self, t: Transport) -> Result<u64, BenchIpcError> {
        let seq = self.next_seq;
        self.next_seq += 1;
        let timeout = self.timeout;
        let t0 = now_ns();
        match t {
            Transport::RawIceoryx2 | Transport::RawValhilSettings => {
                let raw = if t == Transport::RawIceoryx2 {
                    &self.raw
                } else {
                    &self.raw_settings
                };
                raw.send(ping_sample(seq))?;
                spin(timeout, "raw iceoryx2 pong", || {
                    Ok(raw.try_receive()?.filter(|s| s.sequence == seq))
                })?;
            }
            Transport::Valhil => {
                self.valhil_out.publish(&ping_sample(seq))?;
                let sub = &mut self.valhil_in;
                spin(timeout, "valhil pong", || {
                    Ok(sub.latest()?.filter(|s| s.sequence == seq))
                })?;
            }
            Transport::Udp => {
                let mut buf = [0u8; PAYLOAD_BYTES];
                buf[..8].copy_from_slice(&seq.to_le_bytes());
                self.udp.send(&buf).map_err(BenchIpcError::Udp)?;
                let udp = &self.udp;
                spin(timeout, "udp pong", || {
                    let mut back = [0u8; PAYLOAD_BYTES];
                    Ok(udp_try_recv_from(udp, &mut back)?
                        .filter(|&(n, _)| n >= 8 && back[..8] == seq.to_le_bytes()))
                })?;
            }
            Transport::Crossbeam => {
                self.xb_ping
                    .send(ping_sample(seq))
                    .map_err(|_| echo_gone())?;
                let rx = &self.xb_pong;
                spin(timeout, "crossbeam pong", || match rx.try_recv() {
                    Ok(s) => Ok(Some(s).filter(|s| s.sequence == seq)),
                    Err(channel::TryRecvError::Empty) => Ok(None),
                    Err(channel::TryRecvError::Disconnected) => Err(echo_gone()),
                })?;
            }
        }
        Ok((now_ns() - t0) / 2)
    }

    /// Tells the side that echoes `t` that `n` round trips follow.
    fn start_block(&self, t: Transport, n: usize) -> Result<(), BenchIpcError> {
        if t == Transport::Crossbeam {
            return self.xb_start.send(n).map_err(|_| echo_gone());
        }
        let peer = self
            .peer_control
            .ok_or_else(|| BenchIpcError::Timeout("ready message from the peer".into()))?;
        let mut msg = [0u8; 9];
        msg[0] = t.code();
        msg[1..].copy_from_slice(&(n as u64).to_le_bytes());
        self.control
            .send_to(&msg, peer)
            .map_err(BenchIpcError::Udp)?;
        Ok(())
    }
}

/// The crossbeam echo thread: waits (blocking) for a block, then spins through it.
fn crossbeam_echo(
    start: channel::Receiver<usize>,
    ping: channel::Receiver<StateEstimate>,
    pong: channel::Sender<StateEstimate>,
    timeout: Duration,
) {
    while let Ok(n) = start.recv() {
        for _ in 0..n {
            let got = spin(timeout, "crossbeam ping", || match ping.try_recv() {
                Ok(s) => Ok(Some(s)),
                Err(channel::TryRecvError::Empty) => Ok(None),
                Err(channel::TryRecvError::Disconnected) => Err(echo_gone()),
            });
            match got {
                Ok(s) if pong.send(s).is_ok() => {}
                _ => return,
            }
        }
    }
}

/// Runs the bench against a peer that is this executable re-run with [`PEER_ENV`] (see the
/// [module docs](self); `main` must call [`serve_bench_peer_if_requested`] first).
pub fn bench_ipc(cfg: &BenchIpcConfig) -> Result<IpcBenchReport, BenchIpcError> {
    let exe = std::env::current_exe().map_err(BenchIpcError::Spawn)?;
    bench_ipc_with_peer(Command::new(exe), cfg)
}

fn raw_name(prefix: &str, name: &str) -> String {
    format!("{}-{name}", service_name(prefix, Stream::State))
}

/// Runs the bench against the peer `peer` starts: a program that calls
/// [`serve_bench_peer_if_requested`] first thing ([`PEER_ENV`] is set on it here; its stdin
/// and stdout are null, its stderr is inherited).
pub fn bench_ipc_with_peer(
    mut peer: Command,
    cfg: &BenchIpcConfig,
) -> Result<IpcBenchReport, BenchIpcError> {
    let blocks = cfg.blocks.max(1);
    let per_block = cfg.rounds.div_ceil(blocks);
    if per_block == 0 {
        return Err(BenchIpcError::NoRounds);
    }
    let tag = format!("bench{}-{}", std::process::id(), now_ns() % 1_000_000_007);
    let ping_prefix = format!("{tag}a");
    let pong_prefix = format!("{tag}b");

    // Everything this side receives on exists before the peer starts.
    let ping_set = ServiceSet::builder()
        .prefix(&ping_prefix)
        .node_name("bench-driver")
        .build()?;
    let pong_set = ServiceSet::builder()
        .prefix(&pong_prefix)
        .node_name("bench-driver")
        .build()?;
    let raw = raw_ports(
        &ping_prefix,
        &raw_name(&ping_prefix, "raw-ping"),
        &raw_name(&ping_prefix, "raw-pong"),
        false,
    )?;
    let raw_settings = raw_ports(
        &ping_prefix,
        &raw_name(&ping_prefix, "rawset-ping"),
        &raw_name(&ping_prefix, "rawset-pong"),
        true,
    )?;
    let valhil_in = pong_set.newest_subscriber::<StateEstimate>(Stream::State)?;
    let valhil_out = ping_set.publisher::<StateEstimate>(Stream::State)?;
    let udp = loopback_socket()?;
    let control = loopback_socket()?;
    control
        .set_read_timeout(Some(cfg.timeout))
        .map_err(BenchIpcError::Udp)?;
    let spec = PeerSpec {
        ping_prefix,
        pong_prefix,
        control_port: control.local_addr().map_err(BenchIpcError::Udp)?.port(),
        timeout_ms: cfg.timeout.as_millis().try_into().unwrap_or(u64::MAX),
    };
    let spec_json =
        serde_json::to_string(&spec).map_err(|e| BenchIpcError::BadSpec(e.to_string()))?;

    let (xb_start, xb_start_rx) = channel::unbounded();
    let (xb_ping, xb_ping_rx) = channel::bounded(1);
    let (xb_pong_tx, xb_pong) = channel::bounded(1);
    let timeout = cfg.timeout;
    let echo = thread::spawn(move || crossbeam_echo(xb_start_rx, xb_ping_rx, xb_pong_tx, timeout));

    let mut driver = Driver {
        raw,
        raw_settings,
        valhil_out,
        valhil_in,
        udp,
        control,
        peer_control: None,
        xb_start,
        xb_ping,
        xb_pong,
        timeout: cfg.timeout,
        next_seq: 0,
    };

    let spawned = peer
        .env(PEER_ENV, &spec_json)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .map_err(BenchIpcError::Spawn);
    let (result, status) = match spawned {
        Ok(mut child) => {
            let result = measure(&mut driver, cfg, per_block);
            let status = finish_peer(&driver, &mut child, result.is_ok());
            (result, status)
        }
        Err(e) => (Err(e), Ok(None)),
    };
    // Dropping the senders ends the echo thread; ports go before their sets.
    drop(driver);
    let _ = echo.join();
    drop((ping_set, pong_set));
    let series = result?;
    if let Some(status) = status?
        && !status.success()
    {
        return Err(BenchIpcError::PeerFailed(status.to_string()));
    }

    let median = |t: Transport| series.iter().find(|s| s.transport == t).copied();
    let (Some(raw), Some(settings), Some(valhil), Some(udp)) = (
        median(Transport::RawIceoryx2),
        median(Transport::RawValhilSettings),
        median(Transport::Valhil),
        median(Transport::Udp),
    ) else {
        return Err(BenchIpcError::NoRounds);
    };
    let ratio = |a: u64, b: u64| a as f64 / b.max(1) as f64;
    Ok(IpcBenchReport {
        config: cfg.clone(),
        payload_bytes: PAYLOAD_BYTES,
        valhil_over_raw_median: ratio(valhil.median_ns, raw.median_ns),
        valhil_over_raw_p99: ratio(valhil.p99_ns, raw.p99_ns),
        settings_over_raw_median: ratio(settings.median_ns, raw.median_ns),
        valhil_over_settings_median: ratio(valhil.median_ns, settings.median_ns),
        udp_over_valhil_median: ratio(udp.median_ns, valhil.median_ns),
        series,
        method: format!(
            "ping-pong between two processes (crossbeam: two threads), one-way = half the round \
             trip, busy-polled receives, {blocks} interleaved blocks of {per_block} measured + \
             {} warm-up round trips per transport",
            cfg.warmup
        ),
    })
}

/// Asks the peer to stop (or kills it when the measurement failed) and waits for it.
fn finish_peer(
    driver: &Driver,
    child: &mut Child,
    ok: bool,
) -> Result<Option<std::process::ExitStatus>, BenchIpcError> {
    if let Some(peer) = driver.peer_control {
        let _ = driver.control.send_to(&[MSG_STOP], peer);
    }
    if !ok {
        // It may be spinning on a ping that will never come.
        let _ = child.kill();
        let _ = child.wait();
        return Ok(None);
    }
    child.wait().map(Some).map_err(BenchIpcError::Spawn)
}

fn measure(
    d: &mut Driver,
    cfg: &BenchIpcConfig,
    per_block: usize,
) -> Result<Vec<SeriesStats>, BenchIpcError> {
    // Ready: the peer's control address and its data port.
    let mut msg = [0u8; 16];
    let (n, from) = d
        .control
        .recv_from(&mut msg)
        .map_err(|_| BenchIpcError::Timeout("ready message from the peer".into()))?;
    if n != 3 || msg[0] != MSG_READY {
        return Err(BenchIpcError::Timeout("ready message from the peer".into()));
    }
    d.peer_control = Some(from);
    let data_port = u16::from_le_bytes([msg[1], msg[2]]);
    d.udp
        .connect((Ipv4Addr::LOCALHOST, data_port))
        .map_err(BenchIpcError::Udp)?;
    d.udp.set_nonblocking(true).map_err(BenchIpcError::Udp)?;

    let blocks = cfg.blocks.max(1);
    let n = Transport::ALL.len();
    let mut times: Vec<Vec<u64>> = vec![Vec::with_capacity(per_block * blocks); n];
    for block in 0..blocks {
        for k in 0..n {
            let idx = (block + k) % n;
            let t = Transport::ALL[idx];
            d.start_block(t, cfg.warmup + per_block)?;
            for i in 0..cfg.warmup + per_block {
                let one_way = d.round_trip(t)?;
                if i >= cfg.warmup {
                    times[idx].push(one_way);
                }
            }
        }
    }
    Transport::ALL
        .into_iter()
        .zip(times)
        .map(|(t, v)| SeriesStats::from_samples(t, v).ok_or(BenchIpcError::NoRounds))
        .collect()
}

/// Bench peer entry point: when [`PEER_ENV`] is set, serves as the echoing peer of
/// [`bench_ipc`] until told to stop and returns `Some(result)`: the caller should then exit
/// (with an error status on `Err`). Otherwise returns `None` at once. `main` calls it first
/// thing (see the [module docs](self)).
pub fn serve_bench_peer_if_requested() -> Option<Result<(), BenchIpcError>> {
    let spec = std::env::var(PEER_ENV).ok()?;
    Some(serve_peer(&spec))
}

fn serve_peer(spec: &str) -> Result<(), BenchIpcError> {
    let spec: PeerSpec =
        serde_json::from_str(spec).map_err(|e| BenchIpcError::BadSpec(e.to_string()))?;
    let timeout = Duration::from_millis(spec.timeout_ms);
    let ping_set = ServiceSet::builder()
        .prefix(&spec.ping_prefix)
        .node_name("bench-peer")
        .build()?;
    let pong_set = ServiceSet::builder()
        .prefix(&spec.pong_prefix)
        .node_name("bench-peer")
        .build()?;
    let raw = raw_ports(
        &spec.ping_prefix,
        &raw_name(&spec.ping_prefix, "raw-pong"),
        &raw_name(&spec.ping_prefix, "raw-ping"),
        false,
    )?;
    let raw_settings = raw_ports(
        &spec.ping_prefix,
        &raw_name(&spec.ping_prefix, "rawset-pong"),
        &raw_name(&spec.ping_prefix, "rawset-ping"),
        true,
    )?;
    let mut valhil_in = ping_set.newest_subscriber::<StateEstimate>(Stream::State)?;
    let valhil_out = pong_set.publisher::<StateEstimate>(Stream::State)?;
    let udp = loopback_socket()?;
    let control = loopback_socket()?;
    control
        .set_read_timeout(Some(timeout))
        .map_err(BenchIpcError::Udp)?;
    let driver = SocketAddr::from((Ipv4Addr::LOCALHOST, spec.control_port));
    let port = udp.local_addr().map_err(BenchIpcError::Udp)?.port();
    let mut ready = [MSG_READY, 0, 0];
    ready[1..].copy_from_slice(&port.to_le_bytes());
    control
        .send_to(&ready, driver)
        .map_err(BenchIpcError::Udp)?;
    udp.set_nonblocking(true).map_err(BenchIpcError::Udp)?;

    let mut msg = [0u8; 16];
    loop {
        let n = control
            .recv(&mut msg)
            .map_err(|_| BenchIpcError::Timeout("block request from the bench driver".into()))?;
        if n == 1 && msg[0] == MSG_STOP {
            return Ok(());
        }
        let Some(t) = Transport::from_code(msg[0]).filter(|_| n == 9) else {
            continue;
        };
        let mut count = [0u8; 8];
        count.copy_from_slice(&msg[1..9]);
        for _ in 0..u64::from_le_bytes(count) {
            match t {
                Transport::RawIceoryx2 => {
                    let s = spin(timeout, "raw iceoryx2 ping", || raw.try_receive())?;
                    raw.send(s)?;
                }
                Transport::RawValhilSettings => {
                    let s = spin(timeout, "raw iceoryx2 ping", || raw_settings.try_receive())?;
                    raw_settings.send(s)?;
                }
                Transport::Valhil => {
                    let s = spin(timeout, "valhil ping", || Ok(valhil_in.latest()?))?;
                    valhil_out.publish(&s)?;
                }
                Transport::Udp => {
                    let mut buf = [0u8; PAYLOAD_BYTES];
                    let (n, from) =
                        spin(timeout, "udp ping", || udp_try_recv_from(&udp, &mut buf))?;
                    udp.send_to(&buf[..n], from).map_err(BenchIpcError::Udp)?;
                }
                Transport::Crossbeam => {}
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_use_nearest_rank() {
        let s = SeriesStats::from_samples(Transport::Valhil, vec![5, 1, 3]).unwrap();
        assert_eq!((s.min_ns, s.median_ns, s.p99_ns, s.max_ns), (1, 3, 5, 5));
        assert!(SeriesStats::from_samples(Transport::Valhil, vec![]).is_none());
    }

    #[test]
    fn transport_codes_round_trip() {
        for t in Transport::ALL {
            assert_eq!(Transport::from_code(t.code()), Some(t));
        }
        assert_eq!(Transport::from_code(0), None);
    }

    #[test]
    fn bad_spec_is_reported() {
        let e = serve_peer("not json").unwrap_err();
        assert!(e.to_string().contains(PEER_ENV), "{e}");
    }
}
