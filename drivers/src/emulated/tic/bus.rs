//! Several emulated Tics on one serial line, and the pseudo-terminal runner that serves them.
//!
//! **Shared-line behaviour.** Every board sees every byte and runs its own parser (a
//! [`Decoder`] filtered on its device number), exactly like Tics wired to one TX line:
//! - a Pololu-protocol packet is executed only by the board with that device number;
//! - a compact-protocol command is executed by *every* board (the compact protocol carries no
//!   address). A compact block read therefore makes every board answer at once; with the
//!   wired-AND (or AND gate) Pololu recommends for shared RX lines, the controller receives
//!   the bitwise AND of the answers. The bus reproduces that and counts it in
//!   [`BusStats::collisions`]: use the Pololu protocol to read from a shared line.
//! - garbage is seen by every board (each raises its serial error), while a broken Pololu
//!   packet only affects the board it addressed.

use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use super::board::{EmulatedTic, EmulatedTicConfig};
use crate::tic::decoder::{DecodeEvent, Decoder};
use crate::tic::transport::BytePort;

/// Line-level counts of a [`TicBus`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BusStats {
    /// Bytes received from the controller.
    pub bytes_in: u64,
    /// Response bytes sent back.
    pub bytes_out: u64,
    /// Block reads answered by more than one board at once (compact reads on a shared line).
    pub collisions: u64,
    /// Response bytes that could not be written (nobody reading the line).
    pub dropped_out: u64,
}

/// Up to 128 emulated boards sharing one serial line.
///
/// ```
/// use valhil_drivers::emulated::tic::TicBus;
/// use valhil_drivers::emulated::tic::EmulatedTicConfig;
/// use valhil_drivers::tic::protocol::{Command, Protocol, var};
/// let mut bus = TicBus::with_devices(4, EmulatedTicConfig::default());
/// let req = Command::get_variable(var::OPERATION_STATE).to_bytes(Protocol::Pololu(2)).unwrap();
/// assert_eq!(bus.receive(&req), vec![4]); // soft error: safe start
/// ```
#[derive(Debug)]
pub struct TicBus {
    boards: Vec<(Decoder, EmulatedTic)>,
    stats: BusStats,
}

impl TicBus {
    /// A bus with the given boards (their device numbers should be distinct).
    pub fn new(configs: Vec<EmulatedTicConfig>) -> Self {
        let boards = configs
            .into_iter()
            .map(|c| (Decoder::new(Some(c.device_number)), EmulatedTic::new(c)))
            .collect();
        Self {
            boards,
            stats: BusStats::default(),
        }
    }

    /// `n` boards (at most 128) with device numbers `0..n`, otherwise configured as `base`.
    pub fn with_devices(n: usize, base: EmulatedTicConfig) -> Self {
        let configs = (0..n.min(128))
            .map(|i| EmulatedTicConfig {
                device_number: i as u8,
                ..base.clone()
            })
            .collect();
        Self::new(configs)
    }

    /// Line counts so far.
    pub fn stats(&self) -> BusStats {
        self.stats
    }

    /// Number of boards.
    pub fn len(&self) -> usize {
        self.boards.len()
    }

    /// True without boards.
    pub fn is_empty(&self) -> bool {
        self.boards.is_empty()
    }

    /// The board with this device number.
    pub fn board(&self, device_number: u8) -> Option<&EmulatedTic> {
        self.boards
            .iter()
            .map(|(_, t)| t)
            .find(|t| t.device_number() == device_number)
    }

    /// The board with this device number, mutably (e.g. to advance it alone).
    pub fn board_mut(&mut self, device_number: u8) -> Option<&mut EmulatedTic> {
        self.boards
            .iter_mut()
            .map(|(_, t)| t)
            .find(|t| t.device_number() == device_number)
    }

    /// Starts or clears the fault of the board with this device number (see
    /// [`EmulatedTic::set_fault`]); false when there is no such board.
    pub fn set_fault(&mut self, device_number: u8, fault: Option<super::TicFault>) -> bool {
        match self.board_mut(device_number) {
            Some(board) => {
                board.set_fault(fault);
                true
            }
            None => false,
        }
    }

    /// All boards.
    pub fn boards(&self) -> impl Iterator<Item = &EmulatedTic> {
        self.boards.iter().map(|(_, t)| t)
    }

    /// The parser of the board with this device number.
    pub fn decoder(&self, device_number: u8) -> Option<&Decoder> {
        self.boards
            .iter()
            .find(|(_, t)| t.device_number() == device_number)
            .map(|(d, _)| d)
    }

    /// Advances every board by `dt`.
    pub fn advance(&mut self, dt: Duration) {
        for (_, t) in &mut self.boards {
            t.advance(dt);
        }
    }

    /// Advances every board to `now_ns` since power-up.
    pub fn advance_to_ns(&mut self, now_ns: u64) {
        for (_, t) in &mut self.boards {
            t.advance_to_ns(now_ns);
        }
    }

    /// Feeds bytes from the controller; returns the bytes the line carries back.
    pub fn receive(&mut self, bytes: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        self.stats.bytes_in += bytes.len() as u64;
        for &b in bytes {
            let mut answer: Option<Vec<u8>> = None;
            let mut answers = 0u32;
            for (decoder, tic) in &mut self.boards {
                decoder.feed(&[b], |event| match event {
                    DecodeEvent::Frame(frame) => {
                        if let Some(resp) = tic.handle(&frame.command) {
                            answers += 1;
                            answer = Some(match answer.take() {
                                None => resp,
                                Some(prev) => prev.iter().zip(&resp).map(|(a, b)| a & b).collect(),
                            });
                        }
                    }
                    DecodeEvent::Error { error, .. } => tic.serial_format_error(&error),
                });
            }
            if answers > 1 {
                self.stats.collisions += 1;
            }
            if let Some(a) = answer {
                out.extend_from_slice(&a);
            }
        }
        self.stats.bytes_out += out.len() as u64;
        out
    }
}

/// A [`TicBus`] served on the master side of a pseudo-terminal; clients open
/// [`slave_path`](Self::slave_path) as if it were the USB-serial adapter of the real line.
///
/// Deterministic use: call [`poll`](Self::poll) with the emulated time; threaded use:
/// [`run`](Self::run) with a clock until a stop flag is raised.
#[derive(Debug)]
pub struct TicPtyEmulator {
    bus: TicBus,
    master: serialport::TTYPort,
    // Kept open so the master never sees a hang-up while no client has the slave open.
    _slave: serialport::TTYPort,
    path: PathBuf,
    buf: Vec<u8>,
    /// What the last [`service`](Self::service) read and answered, when recording.
    record_io: bool,
    last_rx: Vec<u8>,
    last_tx: Vec<u8>,
}

impl TicPtyEmulator {
    /// Opens a pty pair for `bus`.
    pub fn new(bus: TicBus) -> io::Result<Self> {
        let (master, slave) = serialport::TTYPort::pair().map_err(io::Error::from)?;
        let name = serialport::SerialPort::name(&slave)
            .ok_or_else(|| io::Error::other("pty pair has no slave path"))?;
        Ok(Self {
            bus,
            master,
            _slave: slave,
            path: PathBuf::from(name),
            buf: vec![0; 4096],
            record_io: false,
            last_rx: Vec::new(),
            last_tx: Vec::new(),
        })
    }

    /// Keeps (`true`) what each [`service`](Self::service) reads and answers, for
    /// [`last_io`](Self::last_io): a journaling plant records its pty traffic so that its
    /// replay can feed the same bytes to a [`TicBus`] of its own.
    pub fn record_io(&mut self, on: bool) {
        self.record_io = on;
    }

    /// The bytes the last [`service`](Self::service) read and the answers the boards gave
    /// (written, or dropped when the write timed out), when recording; empty otherwise.
    pub fn last_io(&self) -> (&[u8], &[u8]) {
        (&self.last_rx, &self.last_tx)
    }

    /// The device path clients open.
    pub fn slave_path(&self) -> &Path {
        &self.path
    }

    /// The boards.
    pub fn bus(&self) -> &TicBus {
        &self.bus
    }

    /// The boards, mutably.
    pub fn bus_mut(&mut self) -> &mut TicBus {
        &mut self.bus
    }

    /// Serves what is waiting, at emulated time `now_ns`: advances the boards to `now_ns`,
    /// executes the commands received, writes the answers. Returns the bytes received.
    pub fn poll(&mut self, now_ns: u64) -> io::Result<usize> {
        self.service(Duration::ZERO, || now_ns)
    }

    /// Waits up to `wait` for input, reads everything waiting, *then* samples `clock` (so a
    /// command is never executed at a time earlier than the clock value its sender saw),
    /// advances the boards, executes, answers. Returns the bytes received.
    pub fn service(&mut self, wait: Duration, clock: impl FnOnce() -> u64) -> io::Result<usize> {
        let mut input = Vec::new();
        let mut timeout = wait;
        loop {
            let n = self.master.read_timeout(&mut self.buf, timeout)?;
            if n == 0 {
                break;
            }
            input.extend_from_slice(&self.buf[..n]);
            timeout = Duration::ZERO;
        }
        self.bus.advance_to_ns(clock());
        if self.record_io {
            self.last_rx.clear();
            self.last_rx.extend_from_slice(&input);
            self.last_tx.clear();
        }
        if input.is_empty() {
            return Ok(0);
        }
        let out = self.bus.receive(&input);
        if self.record_io {
            self.last_tx.extend_from_slice(&out);
        }
        if !out.is_empty() {
            serialport::SerialPort::set_timeout(&mut self.master, Duration::from_millis(100))
                .map_err(io::Error::from)?;
            if let Err(e) = io::Write::write_all(&mut self.master, &out) {
                if e.kind() == io::ErrorKind::TimedOut {
                    self.bus.stats.dropped_out += out.len() as u64;
                } else {
                    return Err(e);
                }
            }
        }
        Ok(input.len())
    }

    /// Serves until `stop` is set, with `clock` giving the emulated time in ns (e.g. wall time
    /// since start). Input is awaited at most 1 ms at a time, so motion keeps advancing.
    pub fn run(&mut self, stop: &AtomicBool, mut clock: impl FnMut() -> u64) -> io::Result<()> {
        while !stop.load(Ordering::Acquire) {
            self.service(Duration::from_millis(1), &mut clock)?;
        }
        Ok(())
    }
}

/// Runs `devices` emulated Tics (device numbers `0..devices`, Tic default settings) on a new
/// pty in the calling thread, on wall-clock time, until `stop` is set. `on_ready` receives the
/// pty path once the line is being served. This is the body of `valhil emulate tic`.
///
/// ```no_run
/// use std::sync::atomic::AtomicBool;
/// let stop = AtomicBool::new(false);
/// valhil_drivers::emulated::tic::run_tic_emulator(4, |path| println!("{}", path.display()), &stop)
///     .expect("emulator failed");
/// ```
pub fn run_tic_emulator(
    devices: usize,
    on_ready: impl FnOnce(&Path),
    stop: &AtomicBool,
) -> io::Result<()> {
    let mut emu = TicPtyEmulator::new(TicBus::with_devices(devices, EmulatedTicConfig::default()))?;
    on_ready(emu.slave_path());
    let start = Instant::now();
    emu.run(stop, || {
        u64::try_from(start.elapsed().as_nanos()).unwrap_or(u64::MAX)
    })
}
