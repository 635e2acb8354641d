//! Cost of the DroneCAN codec on the ESC loop's messages (for `valhil bench can`): one
//! operation is encoding a message into its frames and decoding those frames back with a
//! [`Decoder`] (reassembly, transfer CRC for multi-frame transfers, DSDL decoding).
//!
//! ```
//! use valhil_bench::can::codec::bench_codec;
//! let r = bench_codec(1000);
//! assert_eq!(r.iterations, 1000);
//! assert!(r.raw_command_ns_per_op > 0.0);
//! println!("{r}");
//! ```
//!
//! Build with `--release` for meaningful numbers (the dev profile optimises our crates at
//! level 1 only).

use std::fmt;
use std::hint::black_box;
use std::time::Instant;

use valhil_drivers::dronecan::{
    Decoder, EscStatus, KnownMessage, Message, NodeId, Priority, RawCommand, ReassemblerConfig,
    RpmCommand, TransferIdCounter, encode_message,
};

/// Iterations [`bench_codec`] callers use by default.
pub const DEFAULT_ITERATIONS: usize = 200_000;

/// Encode + decode time per message, in nanoseconds per operation.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CodecBench {
    /// Operations measured per message type.
    pub iterations: usize,
    /// `esc.RawCommand` with 4 setpoints (1 frame).
    pub raw_command_ns_per_op: f64,
    /// `esc.RPMCommand` with 4 setpoints (2 frames).
    pub rpm_command_ns_per_op: f64,
    /// `esc.Status` (3 frames).
    pub esc_status_ns_per_op: f64,
}

impl fmt::Display for CodecBench {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "DroneCAN encode + decode ({} iterations each):",
            self.iterations
        )?;
        writeln!(
            f,
            "  esc.RawCommand (4 ESCs, 1 frame)   {:8.1} ns/op",
            self.raw_command_ns_per_op
        )?;
        writeln!(
            f,
            "  esc.RPMCommand (4 ESCs, 2 frames)  {:8.1} ns/op",
            self.rpm_command_ns_per_op
        )?;
        write!(
            f,
            "  esc.Status     (3 frames)          {:8.1} ns/op",
            self.esc_status_ns_per_op
        )
    }
}

fn measure<M: Message + Clone>(
    iterations: usize,
    make: impl Fn(usize) -> M,
    check: impl Fn(&KnownMessage) -> bool,
) -> f64 {
    let node = match NodeId::new(100) {
        Ok(n) => n,
        Err(_) => return f64::NAN,
    };
    let mut tids = TransferIdCounter::new();
    let mut decoder = Decoder::new(ReassemblerConfig::default());
    let mut ok = 0usize;
    let n = iterations.max(1);
    let start = Instant::now();
    for i in 0..n {
        let msg = make(i);
        let tid = tids.next(M::DATA_TYPE_ID);
        let frames = encode_message(black_box(&msg), node, Priority::HIGH, tid);
        for f in &frames {
            if let Ok(Some(r)) = decoder.push(black_box(f), i as u64) {
                ok += usize::from(check(black_box(&r.message)));
            }
        }
    }
    let elapsed = start.elapsed();
    debug_assert_eq!(ok, n);
    black_box(ok);
    elapsed.as_nanos() as f64 / n as f64
}

/// Measures encode + decode of `esc.RawCommand`, `esc.RPMCommand` and `esc.Status`,
/// `iterations` times each (the values change every iteration so nothing is hoisted).
pub fn bench_codec(iterations: usize) -> CodecBench {
    let raw = measure(
        iterations,
        |i| {
            let v = (i % 8000) as i16;
            RawCommand::from_slice(&[v, v + 1, v + 2, v + 3]).unwrap_or_default()
        },
        |m| matches!(m, KnownMessage::RawCommand(_)),
    );
    let rpm = measure(
        iterations,
        |i| {
            let v = (i % 100_000) as i32;
            RpmCommand::from_slice(&[v, v + 1, v + 2, v + 3]).unwrap_or_default()
        },
        |m| matches!(m, KnownMessage::RpmCommand(_)),
    );
    let status = measure(
        iterations,
        |i| EscStatus {
            error_count: i as u32,
            voltage_v: 16.0,
            current_a: 2.5,
            temperature_k: 300.0,
            rpm: (i % 100_000) as i32,
            power_rating_pct: 40,
            esc_index: (i % 4) as u8,
        },
        |m| matches!(m, KnownMessage::EscStatus(_)),
    );
    CodecBench {
        iterations: iterations.max(1),
        raw_command_ns_per_op: raw,
        rpm_command_ns_per_op: rpm,
        esc_status_ns_per_op: status,
    }
}
