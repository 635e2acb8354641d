//! Journals of a node's ticks, for deterministic replay (`valhil replay`).
//!
//! Every node of a run is journaled: the plant, the sensors, control and the actuators. A
//! journal is one file per node incarnation
//! (`<node>-<incarnation>.journal` in the run folder), compact binary, little-endian:
//!
//! | bytes | field |
//! |---|---|
//! | 8 | magic `VALHILJ\0` |
//! | 2 | format version ([`FORMAT_VERSION`]) |
//! | 2 | flags: bit 0 closed by its writer, bit 1 records were dropped (ring overflow) |
//! | 4 | header length (bytes, CRC included) |
//! | 8 | records written |
//! | 8 | records dropped on overflow |
//! | 8 | incarnation of the node |
//! | 8 | the node's start time (`CLOCK_MONOTONIC` ns; 0 until the journal is closed) |
//! | 8 | the last record's tick (its `wake_ns`; 0 until the journal is closed) |
//! | 8 | the run's start the plant counts its faults from (`CLOCK_MONOTONIC` ns; 0: none) |
//! | 1 + 8 | the actuators' command secret: a presence byte, then the secret |
//! | 2 + n | valhil version (UTF-8) |
//! | 2 + n | node name |
//! | 4 + n | the resolved config as TOML text |
//! | 4 | CRC-32 (IEEE) of the header bytes before it |
//!
//! The first 16 bytes keep this layout in every format version, so that any version's
//! reader can name the version it found. The header is written when the journal opens
//! (flags 0) and rewritten when it closes, so a journal whose writer never closed it (the
//! process was killed) or that dropped records says so: it is *incomplete*, never silently
//! short. Then one record per tick:
//!
//! | bytes | field |
//! |---|---|
//! | 4 | payload length n |
//! | n | payload: a [`ControlRecord`], an [`ActuatorsRecord`], a [`SensorsRecord`] or a [`PlantRecord`] |
//! | 4 | CRC-32 of the length and the payload |
//!
//! A control record's payload is the [`Tick`] (7 × u64: index, seq, deadline (scheduled)
//! and wake (actual) time, skipped, period, start), then the `state` input (a presence byte,
//! 0 or 1, then the sample when present), the `feedback` input (likewise), the `param` input (a
//! live parameter change, likewise; since format version 3) and the output (a presence byte,
//! then the command and the setpoint). The actuators', the sensors' and the plant's records add
//! what their devices gave them during the tick ([`DeviceTape`]: the CAN frames received, the Tic boards'
//! snapshot) and what they sent ([`records`]). Samples are stored field by field in
//! declaration order without padding ([`codec`]), so a record holds every bit of every field.
//!
//! Recording never blocks the loop: [`JournalWriter::push`] encodes the record into one of a
//! pool of preallocated buffers and hands it to a writer thread over a lock-free queue
//! ([`crossbeam::queue::ArrayQueue`]), which frames and writes it and gives the buffer back;
//! when no buffer is free the record is dropped and counted.
//!
//! The actuators' command secret is in the header because their replay checks the same
//! commands the same way. It is per run, and a process of the same user could read it from the
//! supervisor's environment anyway; it protects nothing once the run has ended.
//!
//! ```
//! use valhil_core::config::Config;
//! use valhil_core::journal::{ControlRecord, Journal, JournalHeader, JournalWriter};
//! use valhil_core::rtloop::Tick;
//!
//! let dir = std::env::temp_dir().join(format!("valhil-journal-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir)?;
//! let path = dir.join("control-1.journal");
//! let header = JournalHeader::new("control", 1, &Config::default())?;
//! let w = JournalWriter::create(&path, header, 64)?;
//! w.push(ControlRecord { tick: Tick { index: 0, seq: 0, deadline_ns: 5, wake_ns: 6, skipped: 0,
//!        period_ns: 1_000_000, start_ns: 5 }, ..ControlRecord::default() });
//! let stats = w.close()?;
//! assert_eq!((stats.records, stats.dropped), (1, 0));
//! let j = Journal::open(&path)?;
//! assert!(j.header.is_complete());
//! assert_eq!(j.records.len(), 1);
//! assert_eq!(j.records[0].tick.wake_ns, 6);
//! # std::fs::remove_dir_all(&dir)?;
//! # Ok::<(), anyhow::Error>(())
//! ```

pub mod closed;
pub mod codec;
pub mod crc;
pub mod records;
pub mod replay;

pub use records::{ActuatorsRecord, DeviceTape, PlantRecord, SensorsRecord, SerialTape};

use std::fs::File;
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam::queue::ArrayQueue;

use crate::config::Config;
use crate::ipc::samples::{
    ActuatorCommand, ActuatorFeedback, ParamChange, SetpointSample, StateEstimate,
};
use crate::nodes::NodeName;
use crate::nodes::control::{ControlInput, ControlOutput};
use crate::rtloop::Tick;
use codec::{Fields, Reader};

/// The journal's magic bytes.
pub const MAGIC: [u8; 8] = *b"VALHILJ\0";
/// The format version this valhil writes and reads.
pub const FORMAT_VERSION: u16 = 5;
/// Header flag: the writer closed the journal.
pub const FLAG_CLOSED: u16 = 1;
/// Header flag: records were dropped because the ring was full.
pub const FLAG_DROPPED: u16 = 2;
/// The valhil version journals record.
pub const VALHIL_VERSION: &str = env!("CARGO_PKG_VERSION");
/// The largest record payload a reader accepts (bytes); a control record is under 700, an
/// actuators record about 1200 (more when many frames arrived in its tick).
pub const MAX_RECORD_BYTES: u32 = 1024 * 1024;
/// The ring of a journal: 4 s of ticks at 1 kHz.
pub const DEFAULT_RING_RECORDS: usize = 4096;
/// The capacity each of the ring's buffers is allocated with (bytes): a record that needs
/// more grows its buffer once, on the loop thread.
pub const DEFAULT_RECORD_BYTES: usize = 2048;

/// The environment variable in which `valhil run` names the run folder to its nodes, for
/// their journals.
pub const RUN_DIR_ENV: &str = "VALHIL_RUN_DIR";
/// The environment variable in which `valhil run` gives a node its incarnation (1, 2, ... per
/// restart), for its journal's name.
pub const INCARNATION_ENV: &str = "VALHIL_NODE_INCARNATION";

/// The fixed part of the header: magic, version, flags, length, records, dropped, incarnation,
/// start, end, run start, secret.
const FIXED_HEADER: usize = 8 + 2 + 2 + 4 + 8 + 8 + 8 + 8 + 8 + 8 + 9;

/// What can be wrong with a journal; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Not a journal, or a header that does not hold together.
    #[error("{path}: {what}")]
    BadHeader {
        /// The file.
        path: PathBuf,
        /// What is wrong, with the offset.
        what: String,
    },
    /// Written by a format version this valhil does not read.
    #[error(
        "{path}: journal format version {found} (written by valhil {writer}); this valhil {ours} reads format version {FORMAT_VERSION}"
    )]
    Version {
        /// The file.
        path: PathBuf,
        /// The version found.
        found: u16,
        /// The valhil version that wrote it, if the header could be read.
        writer: String,
        /// This valhil's version.
        ours: &'static str,
    },
    /// A record that is cut short, fails its CRC or does not decode.
    #[error("{path}: record {index} at byte offset {offset}: {what}")]
    BadRecord {
        /// The file.
        path: PathBuf,
        /// The record's number (0-based).
        index: u64,
        /// Its byte offset in the file.
        offset: u64,
        /// What is wrong.
        what: String,
    },
    /// The journal is marked incomplete, or holds another number of records than it says.
    #[error("{path}: incomplete journal: {what}")]
    Incomplete {
        /// The file.
        path: PathBuf,
        /// Why.
        what: String,
    },
}

/// A journal's header (see the module documentation for its layout).
#[derive(Debug, Clone, PartialEq)]
pub struct JournalHeader {
    /// Format version.
    pub format_version: u16,
    /// [`FLAG_CLOSED`], [`FLAG_DROPPED`].
    pub flags: u16,
    /// Records written (0 until the journal is closed).
    pub records: u64,
    /// Records dropped on ring overflow.
    pub dropped: u64,
    /// The node's incarnation (1, 2, ... per restart; 0 when not started by `valhil run`).
    pub incarnation: u64,
    /// When the node started (`CLOCK_MONOTONIC` ns, the time [`crate::nodes::Node::start`]
    /// was given); 0 until the journal is closed, or when its writer never learnt it.
    pub start_ns: u64,
    /// The last record's tick time (`wake_ns`); 0 until the journal is closed.
    pub end_ns: u64,
    /// The run's start the plant counts its `[[faults]]` from (`CLOCK_MONOTONIC` ns); 0 for
    /// the other nodes, and for a plant not started by `valhil run`.
    pub run_start_ns: u64,
    /// The secret of the actuators' command guard ([`crate::supervision::CommandGuard`]);
    /// `None` for the other nodes, and for actuators not started by `valhil run`.
    pub command_secret: Option<u64>,
    /// The valhil version that wrote it.
    pub valhil_version: String,
    /// The node's name (`control`).
    pub node: String,
    /// The resolved config the node ran, as TOML.
    pub config_toml: String,
}

impl JournalHeader {
    /// The header of a new journal of `node`'s incarnation `incarnation` running `cfg`.
    pub fn new(node: &str, incarnation: u64, cfg: &Config) -> Result<Self, toml::ser::Error> {
        Ok(Self {
            format_version: FORMAT_VERSION,
            flags: 0,
            records: 0,
            dropped: 0,
            incarnation,
            start_ns: 0,
            end_ns: 0,
            run_start_ns: 0,
            command_secret: None,
            valhil_version: VALHIL_VERSION.to_string(),
            node: node.to_string(),
            config_toml: toml::to_string_pretty(cfg)?,
        })
    }

    /// Reads the header of the journal `path` alone, not its records (to learn which node
    /// wrote it, how many records it holds and over what time).
    pub fn read(path: &Path) -> Result<Self, JournalError> {
        use std::io::Read;
        let io = |source| JournalError::Io {
            path: path.to_path_buf(),
            source,
        };
        let mut f = File::open(path).map_err(io)?;
        let mut bytes = Vec::with_capacity(4096);
        (&mut f).take(16).read_to_end(&mut bytes).map_err(io)?;
        if bytes.len() == 16 {
            let len = u32::from_le_bytes(bytes[12..16].try_into().unwrap_or_default());
            // A length past the file is named by decode; read no more than a header can be.
            let want = u64::from(len).min(u64::from(MAX_RECORD_BYTES) * 16);
            (&mut f)
                .take(want.saturating_sub(16))
                .read_to_end(&mut bytes)
                .map_err(io)?;
        }
        Self::decode(path, &bytes).map(|(h, _)| h)
    }

    /// The time the journal covers, from the node's start to its last record (s); 0 when
    /// the writer never closed it.
    pub fn span_s(&self) -> f64 {
        self.end_ns.saturating_sub(self.start_ns) as f64 * 1e-9
    }

    /// Closed by its writer with no record dropped.
    pub fn is_complete(&self) -> bool {
        self.flags & FLAG_CLOSED != 0 && self.flags & FLAG_DROPPED == 0 && self.dropped == 0
    }

    /// The encoded header, CRC included.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(FIXED_HEADER + 64 + self.config_toml.len());
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&self.format_version.to_le_bytes());
        out.extend_from_slice(&self.flags.to_le_bytes());
        out.extend_from_slice(&0u32.to_le_bytes()); // length, set below
        out.extend_from_slice(&self.records.to_le_bytes());
        out.extend_from_slice(&self.dropped.to_le_bytes());
        out.extend_from_slice(&self.incarnation.to_le_bytes());
        out.extend_from_slice(&self.start_ns.to_le_bytes());
        out.extend_from_slice(&self.end_ns.to_le_bytes());
        out.extend_from_slice(&self.run_start_ns.to_le_bytes());
        out.push(u8::from(self.command_secret.is_some()));
        out.extend_from_slice(&self.command_secret.unwrap_or(0).to_le_bytes());
        for s in [&self.valhil_version, &self.node] {
            let b = &s.as_bytes()[..s.len().min(u16::MAX as usize)];
            out.extend_from_slice(&(b.len() as u16).to_le_bytes());
            out.extend_from_slice(b);
        }
        let c = self.config_toml.as_bytes();
        out.extend_from_slice(&(c.len() as u32).to_le_bytes());
        out.extend_from_slice(c);
        let len = (out.len() + 4) as u32;
        out[12..16].copy_from_slice(&len.to_le_bytes());
        let crc = crc::crc32(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        out
    }

    /// Decodes the header at the start of `bytes` (the file `path`); returns it and its
    /// length.
    pub fn decode(path: &Path, bytes: &[u8]) -> Result<(Self, usize), JournalError> {
        let bad = |what: String| JournalError::BadHeader {
            path: path.to_path_buf(),
            what,
        };
        if bytes.len() < 16 {
            return Err(bad(format!(
                "{} bytes: too short to be a valhil journal (the header alone takes at least {} bytes)",
                bytes.len(),
                FIXED_HEADER + 14
            )));
        }
        if bytes[..8] != MAGIC {
            return Err(bad(format!(
                "not a valhil journal: the first 8 bytes are {:02x?}, not the magic `VALHILJ\\0`",
                &bytes[..8]
            )));
        }
        let u16_at = |o: usize| u16::from_le_bytes([bytes[o], bytes[o + 1]]);
        let version = u16_at(8);
        let flags = u16_at(10);
        let len = u32::from_le_bytes(bytes[12..16].try_into().unwrap_or_default()) as usize;
        let fixed = match version {
            0..=3 => FIXED_HEADER - 33,
            4 => FIXED_HEADER - 8,
            _ => FIXED_HEADER,
        };
        if len < fixed + 14 || len > bytes.len() {
            return Err(bad(format!(
                "header length {len} (bytes 12..16) is impossible for a file of {} bytes",
                bytes.len()
            )));
        }
        let stored = u32::from_le_bytes(bytes[len - 4..len].try_into().unwrap_or_default());
        let computed = crc::crc32(&bytes[..len - 4]);
        if stored != computed {
            return Err(bad(format!(
                "header CRC mismatch: stored {stored:#010x} at byte offset {}, computed {computed:#010x} over bytes 0..{}",
                len - 4,
                len - 4
            )));
        }
        let mut r = Reader::new(&bytes[16..len - 4]);
        let short = || bad("the header's fields run past its length".to_string());
        let records = u64::get(&mut r).ok_or_else(short)?;
        let dropped = u64::get(&mut r).ok_or_else(short)?;
        let incarnation = u64::get(&mut r).ok_or_else(short)?;
        // Older versions have fewer fields before the texts: read on to the writer's version,
        // to name it.
        let mut times = [0u64; 3];
        let mut command_secret = None;
        if version >= 4 {
            let n = if version == 4 { 2 } else { 3 };
            for t in times.iter_mut().take(n) {
                *t = u64::get(&mut r).ok_or_else(short)?;
            }
            let present = u8::get(&mut r).ok_or_else(short)?;
            let secret = u64::get(&mut r).ok_or_else(short)?;
            command_secret = (present != 0).then_some(secret);
        }
        let [start_ns, end_ns, run_start_ns] = times;
        let mut text = |wide: bool| -> Result<String, JournalError> {
            let n = if wide {
                u32::get(&mut r).ok_or_else(short)? as usize
            } else {
                usize::from(u16::from_le_bytes(
                    r.take(2).ok_or_else(short)?.try_into().unwrap_or_default(),
                ))
            };
            let b = r.take(n).ok_or_else(short)?;
            String::from_utf8(b.to_vec()).map_err(|e| bad(format!("header text: {e}")))
        };
        let valhil_version = text(false)?;
        if version != FORMAT_VERSION {
            return Err(JournalError::Version {
                path: path.to_path_buf(),
                found: version,
                writer: valhil_version,
                ours: VALHIL_VERSION,
            });
        }
        let node = text(false)?;
        let config_toml = text(true)?;
        Ok((
            Self {
                format_version: version,
                flags,
                records,
                dropped,
                incarnation,
                start_ns,
                end_ns,
                run_start_ns,
                command_secret,
                valhil_version,
                node,
                config_toml,
            },
            len,
        ))
    }
}

/// One tick of the control node: the tick, what it read and what it published.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlRecord {
    /// The tick (scheduled `deadline_ns`, actual `wake_ns`).
    pub tick: Tick,
    /// The inputs it read.
    pub input: ControlInput,
    /// What it published.
    pub output: Option<ControlOutput>,
}

impl Default for ControlRecord {
    fn default() -> Self {
        Self {
            tick: Tick {
                index: 0,
                seq: 0,
                deadline_ns: 0,
                wake_ns: 0,
                skipped: 0,
                period_ns: 0,
                start_ns: 0,
            },
            input: ControlInput::default(),
            output: None,
        }
    }
}

/// Appends `v` as a presence byte (0 or 1) and, when present, the value.
pub fn put_opt<T: Fields>(v: &Option<T>, out: &mut Vec<u8>) {
    match v {
        Some(s) => {
            out.push(1);
            s.put(out);
        }
        None => out.push(0),
    }
}

/// Reads what [`put_opt`] wrote; the message names `what` and says what is wrong.
pub fn get_opt<T: Fields>(r: &mut Reader<'_>, what: &str) -> Result<Option<T>, String> {
    let at = r.position();
    match r.take(1).map(|b| b[0]) {
        Some(0) => Ok(None),
        Some(1) => T::get(r)
            .map(Some)
            .ok_or_else(|| format!("{what} runs past the record's end")),
        Some(b) => Err(format!(
            "{what}: presence byte {b} at payload offset {at} (0 or 1 expected)"
        )),
        None => Err(format!("{what}: the record ends before it")),
    }
}

/// A journal's record type: one tick of one node.
pub trait Record: Sized {
    /// The node whose ticks these are (the journal header's `node`).
    const NODE: NodeName;
    /// Appends the record's payload.
    fn encode(&self, out: &mut Vec<u8>);
    /// Decodes a payload; the message says what is wrong.
    fn decode(payload: &[u8]) -> Result<Self, String>;
    /// The record's tick.
    fn tick(&self) -> &Tick;
}

impl Record for ControlRecord {
    const NODE: NodeName = NodeName::Control;
    fn encode(&self, out: &mut Vec<u8>) {
        ControlRecord::encode(self, out);
    }
    fn decode(payload: &[u8]) -> Result<Self, String> {
        ControlRecord::decode(payload)
    }
    fn tick(&self) -> &Tick {
        &self.tick
    }
}

impl ControlRecord {
    /// Appends the record's payload.
    pub fn encode(&self, out: &mut Vec<u8>) {
        self.tick.put(out);
        put_opt(&self.input.state, out);
        put_opt(&self.input.feedback, out);
        put_opt(&self.input.param, out);
        match &self.output {
            Some(o) => {
                out.push(1);
                o.command.put(out);
                o.setpoint.put(out);
            }
            None => out.push(0),
        }
    }

    /// Decodes a payload; the message says what is wrong.
    pub fn decode(payload: &[u8]) -> Result<Self, String> {
        let mut r = Reader::new(payload);
        let tick = Tick::get(&mut r).ok_or("the tick runs past the record's end")?;
        let state = get_opt::<StateEstimate>(&mut r, "input `state`")?;
        let feedback = get_opt::<ActuatorFeedback>(&mut r, "input `feedback`")?;
        let param = get_opt::<ParamChange>(&mut r, "input `param`")?;
        let output = match get_opt::<ActuatorCommand>(&mut r, "output `command`")? {
            Some(command) => {
                let setpoint = SetpointSample::get(&mut r)
                    .ok_or("output `setpoint` runs past the record's end")?;
                Some(ControlOutput { command, setpoint })
            }
            None => None,
        };
        records::no_leftover(&r)?;
        Ok(Self {
            tick,
            input: ControlInput {
                state,
                feedback,
                param,
            },
            output,
        })
    }
}

/// Appends one framed record (length, payload, CRC) to `out`.
pub fn frame_record<R: Record>(rec: &R, out: &mut Vec<u8>) {
    let mut payload = Vec::new();
    rec.encode(&mut payload);
    frame_payload(&payload, out);
}

/// Appends one framed payload (length, payload, CRC) to `out`.
fn frame_payload(payload: &[u8], out: &mut Vec<u8>) {
    let start = out.len();
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(payload);
    let crc = crc::crc32(&out[start..]);
    out.extend_from_slice(&crc.to_le_bytes());
}

/// What a closed journal holds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JournalStats {
    /// The file.
    pub path: PathBuf,
    /// Records written.
    pub records: u64,
    /// Records dropped on overflow (the journal is then marked incomplete).
    pub dropped: u64,
    /// File size (bytes).
    pub bytes: u64,
}

struct Shared {
    /// Encoded payloads for the writer thread, in tick order.
    filled: ArrayQueue<Vec<u8>>,
    /// Buffers the writer gave back, for the loop thread to encode into.
    free: ArrayQueue<Vec<u8>>,
    dropped: AtomicU64,
    start_ns: AtomicU64,
    /// The newest record's tick time.
    end_ns: AtomicU64,
    done: AtomicBool,
}

/// Writes a journal: the loop thread [`push`](Self::push)es records into a pool of
/// preallocated buffers, a writer thread writes them. [`close`](Self::close) (or drop)
/// finishes the file. One writer serves any node's [`Record`]s.
pub struct JournalWriter {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<Result<(File, u64), std::io::Error>>>,
    header: JournalHeader,
    path: PathBuf,
}

/// How long the writer thread waits for records when the ring is empty: a ring holds
/// seconds of ticks, so waking 20 times a second costs the loops least and never overflows.
const WRITER_IDLE: Duration = Duration::from_millis(50);

/// The writer thread's nice value: above the loops' 0, so that on a busy machine the
/// scheduler runs the loops first (the ring holds seconds of ticks to catch up with).
const WRITER_NICE: i32 = 10;

/// Puts the calling thread (the writer) on the normal scheduler at [`WRITER_NICE`]: it is
/// spawned by a loop thread that may run under `SCHED_FIFO` (`[run.realtime.<node>]`), whose
/// policy it would otherwise inherit and compete with the loop at.
fn lower_writer_priority() {
    let p = libc::sched_param { sched_priority: 0 };
    // SAFETY: sched_setscheduler(2) and setpriority(2) on the calling thread (pid 0 / who 0)
    // with a valid sched_param; no memory is shared with the kernel beyond the call.
    unsafe {
        libc::sched_setscheduler(0, libc::SCHED_OTHER, &p);
        libc::setpriority(libc::PRIO_PROCESS, 0, WRITER_NICE);
    }
}

impl JournalWriter {
    /// Creates `path` (truncating it), writes the header and starts the writer thread, with
    /// a ring of `ring_records` records of [`DEFAULT_RECORD_BYTES`] each.
    pub fn create(
        path: &Path,
        header: JournalHeader,
        ring_records: usize,
    ) -> Result<Self, JournalError> {
        Self::create_sized(path, header, ring_records, DEFAULT_RECORD_BYTES)
    }

    /// Like [`create`](Self::create), with buffers of `record_bytes` each.
    pub fn create_sized(
        path: &Path,
        mut header: JournalHeader,
        ring_records: usize,
        record_bytes: usize,
    ) -> Result<Self, JournalError> {
        let io = |source| JournalError::Io {
            path: path.to_path_buf(),
            source,
        };
        header.flags = 0;
        header.records = 0;
        header.dropped = 0;
        let mut file = File::create(path).map_err(io)?;
        file.write_all(&header.encode()).map_err(io)?;
        let n = ring_records.max(1);
        let free = ArrayQueue::new(n);
        for _ in 0..n {
            // Touched now, so that the loop thread never takes the page faults of a fresh
            // buffer (and, under mlockall, the pages are locked here).
            let mut b = vec![0u8; record_bytes];
            b.clear();
            let _ = free.push(b);
        }
        let shared = Arc::new(Shared {
            filled: ArrayQueue::new(n),
            free,
            dropped: AtomicU64::new(0),
            start_ns: AtomicU64::new(0),
            end_ns: AtomicU64::new(0),
            done: AtomicBool::new(false),
        });
        let s = shared.clone();
        let thread = std::thread::Builder::new()
            .name("valhil-journal".into())
            .spawn(move || {
                lower_writer_priority();
                write_records(file, &s)
            })
            .map_err(io)?;
        Ok(Self {
            shared,
            thread: Some(thread),
            header,
            path: path.to_path_buf(),
        })
    }

    /// The journal's file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Encodes `rec` into a free buffer of the ring and queues it for the writer (no lock, no
    /// I/O, no allocation unless the record outgrows its buffer); when no buffer is free the
    /// record is dropped and counted.
    pub fn push<R: Record>(&self, rec: R) {
        self.push_with(rec.tick(), |out| rec.encode(out));
    }

    /// Like [`push`](Self::push), for the record of `tick` whose payload `encode` writes (a
    /// node's ports encode from borrowed parts, without building the record).
    pub fn push_with(&self, tick: &Tick, encode: impl FnOnce(&mut Vec<u8>)) {
        self.shared.end_ns.store(tick.wake_ns, Ordering::Relaxed);
        let Some(mut buf) = self.shared.free.pop() else {
            self.shared.dropped.fetch_add(1, Ordering::Relaxed);
            return;
        };
        buf.clear();
        encode(&mut buf);
        if let Err(buf) = self.shared.filled.push(buf) {
            // Cannot happen (as many slots as buffers); counted all the same.
            self.shared.dropped.fetch_add(1, Ordering::Relaxed);
            let _ = self.shared.free.push(buf);
        }
    }

    /// Records the node's start time (the time its `start` was given), for the header.
    pub fn set_start_ns(&self, start_ns: u64) {
        self.shared.start_ns.store(start_ns, Ordering::Relaxed);
    }

    /// Records dropped so far.
    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    /// Writes what is left in the ring, rewrites the header (closed; dropped records
    /// counted and flagged) and syncs the file.
    pub fn close(mut self) -> Result<JournalStats, JournalError> {
        self.finish()
    }

    fn finish(&mut self) -> Result<JournalStats, JournalError> {
        let io = |source| JournalError::Io {
            path: self.path.clone(),
            source,
        };
        let Some(thread) = self.thread.take() else {
            return Err(io(std::io::Error::other("journal already closed")));
        };
        self.shared.done.store(true, Ordering::Release);
        thread.thread().unpark();
        let (mut file, records) = thread
            .join()
            .map_err(|_| {
                io(std::io::Error::other(
                    "the journal's writer thread panicked",
                ))
            })?
            .map_err(io)?;
        let dropped = self.dropped();
        let mut h = self.header.clone();
        h.records = records;
        h.dropped = dropped;
        h.start_ns = self.shared.start_ns.load(Ordering::Relaxed);
        h.end_ns = self.shared.end_ns.load(Ordering::Relaxed);
        h.flags = FLAG_CLOSED | if dropped > 0 { FLAG_DROPPED } else { 0 };
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        file.write_all(&h.encode()).map_err(io)?;
        file.sync_all().map_err(io)?;
        let bytes = file.metadata().map_err(io)?.len();
        Ok(JournalStats {
            path: self.path.clone(),
            records,
            dropped,
            bytes,
        })
    }
}

impl Drop for JournalWriter {
    fn drop(&mut self) {
        if self.thread.is_some()
            && let Err(e) = self.finish()
        {
            eprintln!("valhil: closing the journal: {e}");
        }
    }
}

fn write_records(file: File, s: &Shared) -> Result<(File, u64), std::io::Error> {
    let mut w = std::io::BufWriter::with_capacity(1 << 16, file);
    let mut buf = Vec::with_capacity(1024);
    let mut records = 0u64;
    loop {
        let finishing = s.done.load(Ordering::Acquire);
        let mut wrote = false;
        while let Some(payload) = s.filled.pop() {
            buf.clear();
            frame_payload(&payload, &mut buf);
            let _ = s.free.push(payload);
            w.write_all(&buf)?;
            records += 1;
            wrote = true;
        }
        if finishing {
            break;
        }
        if !wrote {
            w.flush()?;
            std::thread::park_timeout(WRITER_IDLE);
        }
    }
    w.flush()?;
    let file = w.into_inner().map_err(|e| e.into_error())?;
    Ok((file, records))
}

/// A journal read back and checked, of any node's [`Record`]s.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeJournal<R> {
    /// The file.
    pub path: PathBuf,
    /// Its header.
    pub header: JournalHeader,
    /// Its records, in order.
    pub records: Vec<R>,
}

/// A control node's journal.
pub type Journal = NodeJournal<ControlRecord>;
/// An actuators node's journal.
pub type ActuatorsJournal = NodeJournal<ActuatorsRecord>;
/// A sensors node's journal.
pub type SensorsJournal = NodeJournal<SensorsRecord>;
/// A plant node's journal.
pub type PlantJournal = NodeJournal<PlantRecord>;

impl<R: Record> NodeJournal<R> {
    /// When the node started: the header's `start_ns`, or, when the writer never closed the
    /// journal, the first tick's loop start.
    pub fn start_ns(&self) -> u64 {
        if self.header.start_ns != 0 {
            self.header.start_ns
        } else {
            self.records.first().map_or(0, |r| r.tick().start_ns)
        }
    }

    /// Reads and checks `path`: refuses an incomplete journal (see [`Journal::parse`]).
    pub fn open(path: &Path) -> Result<Self, JournalError> {
        Self::open_with(path, false)
    }

    /// Reads `path`; with `allow_incomplete`, a journal its writer did not close or that
    /// dropped records is read as far as it holds good records.
    pub fn open_with(path: &Path, allow_incomplete: bool) -> Result<Self, JournalError> {
        let bytes = std::fs::read(path).map_err(|source| JournalError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(path, &bytes, allow_incomplete)
    }

    /// Checks and decodes a journal's bytes (named `path` in errors): the magic, the format
    /// version, the header's CRC, each record's length, CRC and content, the completeness
    /// flags and the header's record count.
    pub fn parse(path: &Path, bytes: &[u8], allow_incomplete: bool) -> Result<Self, JournalError> {
        let (header, mut off) = JournalHeader::decode(path, bytes)?;
        let incomplete = |what: String| JournalError::Incomplete {
            path: path.to_path_buf(),
            what,
        };
        if !allow_incomplete {
            if header.flags & FLAG_CLOSED == 0 {
                return Err(incomplete(
                    "its writer never closed it (the node was killed, or is still running); --allow-incomplete replays the records it holds".into(),
                ));
            }
            if header.flags & FLAG_DROPPED != 0 || header.dropped > 0 {
                return Err(incomplete(format!(
                    "{} records were dropped when the journal's ring overflowed",
                    header.dropped
                )));
            }
        }
        if header.node != R::NODE.name() {
            return Err(JournalError::BadHeader {
                path: path.to_path_buf(),
                what: format!(
                    "a journal of the `{}` node, read as one of the `{}` node",
                    header.node,
                    R::NODE.name()
                ),
            });
        }
        let mut records = Vec::new();
        while off < bytes.len() {
            let index = records.len() as u64;
            let bad = |what: String| JournalError::BadRecord {
                path: path.to_path_buf(),
                index,
                offset: off as u64,
                what,
            };
            let rest = &bytes[off..];
            let truncated = |what: &str| {
                if allow_incomplete && header.flags & FLAG_CLOSED == 0 {
                    None
                } else {
                    Some(bad(format!(
                        "truncated: {what} ({} bytes left in the file)",
                        rest.len()
                    )))
                }
            };
            if rest.len() < 4 {
                match truncated("the record's length is cut short") {
                    Some(e) => return Err(e),
                    None => break,
                }
            }
            let n = u32::from_le_bytes(rest[..4].try_into().unwrap_or_default());
            if n > MAX_RECORD_BYTES {
                return Err(bad(format!(
                    "payload length {n} exceeds the largest record ({MAX_RECORD_BYTES} bytes)"
                )));
            }
            let total = 4 + n as usize + 4;
            if rest.len() < total {
                match truncated(&format!("the record needs {total} bytes")) {
                    Some(e) => return Err(e),
                    None => break,
                }
            }
            let stored = u32::from_le_bytes(rest[total - 4..total].try_into().unwrap_or_default());
            let computed = crc::crc32(&rest[..total - 4]);
            if stored != computed {
                return Err(bad(format!(
                    "CRC mismatch: stored {stored:#010x}, computed {computed:#010x}"
                )));
            }
            let rec = R::decode(&rest[4..total - 4]).map_err(bad)?;
            records.push(rec);
            off += total;
        }
        if header.flags & FLAG_CLOSED != 0 && header.records != records.len() as u64 {
            return Err(incomplete(format!(
                "the header counts {} records, the file holds {}",
                header.records,
                records.len()
            )));
        }
        Ok(Self {
            path: path.to_path_buf(),
            header,
            records,
        })
    }
}
