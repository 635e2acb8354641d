//! `valhil bench loop`: the wake jitter of valhil's [`FixedRateLoop`] against a bare
//! `clock_nanosleep` loop written plainly below, in the same run.
//!
//! **Scheme: interleaved blocks on one thread.** The two loops run alternately in short
//! blocks (1 s each by default) on one dedicated thread, in ABBA order (valhil, bare, bare,
//! valhil, ...) so that neither always goes first. Both therefore see the same CPU, caches,
//! scheduler settings and, block by block, the same background load. Two threads pinned to
//! different cores were rejected: on a 2-core machine shared with builds, each core has its
//! own interference, so the comparison would measure the cores rather than the loops (and
//! each loop thread would disturb the other through shared caches and the timer interrupt).
//!
//! Jitter for both is measured the same way, by the bench: a `clock_gettime` reading taken
//! where user code would start (right after the sleep in the bare loop, first thing in the
//! tick closure in valhil's) minus the scheduled deadline. So valhil's figure includes its
//! own per-tick overhead between wake and closure.
//!
//! The rate is measured two ways from those readings, each relative to the requested rate:
//! - *endpoints*: `(ticks - 1) / (last - first)` summed over blocks: the plain definition,
//!   but a 1-s block whose first or last tick was preempted for 1 ms reads 0.1 % off, so on
//!   a loaded machine this measures the endpoints' jitter, not drift;
//! - *trend*: the drift of the jitter itself, `(median of the last quarter of a block - median
//!   of its first quarter) / (distance between them in ticks)`, the median over blocks. A
//!   loop that drifts (one that sleeps a relative period, say) shows its drift here; a
//!   preempted tick does not. The measured period is the nominal one plus that drift.
//!
//! The bench prints figures only; no test asserts a time.

use std::fmt::Write as _;
use std::ops::ControlFlow;

use serde::Serialize;

use valhil_core::rtloop::{
    BuildError, FixedRateLoop, LoopError, LoopHealth, RtApplied, RtConfig, RtError,
    monotonic_now_ns,
};
use valhil_core::stats::{lower_median_f64, percentile, summarize};

/// How to run [`bench_loop`] beyond rate and duration.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopBenchOptions {
    /// Length of one block of one loop (s).
    pub block_s: f64,
    /// Real-time setup applied to the bench thread, for both loops alike.
    pub rt: RtConfig,
    /// Ticks each loop runs, unmeasured, before the first block.
    pub warmup_ticks: u64,
}

impl Default for LoopBenchOptions {
    fn default() -> Self {
        Self {
            block_s: 1.0,
            rt: RtConfig::default(),
            warmup_ticks: 200,
        }
    }
}

/// Jitter and rate figures of one loop.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct JitterFigures {
    /// Ticks measured.
    pub ticks: u64,
    /// Smallest wake jitter (ns).
    pub min_ns: i64,
    /// Median wake jitter (ns, nearest rank).
    pub median_ns: i64,
    /// 99th-percentile wake jitter (ns, nearest rank).
    pub p99_ns: i64,
    /// Largest wake jitter (ns).
    pub max_ns: i64,
    /// Ticks per second over the blocks.
    pub measured_rate_hz: f64,
    /// `(measured / requested - 1) * 100`.
    pub rate_error_pct: f64,
    /// Ticks per second from the jitter trend (see the [module docs](self)).
    pub trend_rate_hz: f64,
    /// `(trend / requested - 1) * 100`.
    pub trend_rate_error_pct: f64,
    /// Wakes later than the next tick's deadline.
    pub deadline_misses: u64,
}

/// What [`bench_loop`] measured.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LoopBenchReport {
    /// Requested rate (Hz).
    pub rate_hz: f64,
    /// Period both loops used (ns).
    pub period_ns: u64,
    /// Requested total measuring time (s), split evenly between the loops.
    pub duration_s: f64,
    /// Length of one block (s).
    pub block_s: f64,
    /// Blocks each loop ran.
    pub blocks_each: u64,
    /// How the two loops shared the run.
    pub scheme: String,
    /// valhil's [`FixedRateLoop`].
    pub valhil: JitterFigures,
    /// The bare `clock_nanosleep` loop.
    pub bare: JitterFigures,
    /// valhil p99 / bare p99 (target: at most 1.1).
    pub p99_ratio: f64,
    /// Median over block pairs (valhil's block and the bare block next to it in time) of
    /// valhil p99 / bare p99 in the pair. One long preemption decides the pooled p99 of
    /// whichever loop it hit; it moves this median by one pair at most.
    pub p99_ratio_paired_median: f64,
    /// valhil's own health report at the end of its last block.
    pub valhil_self_reported: LoopHealth,
    /// The real-time setup of the bench thread, and its warnings.
    pub realtime: RtApplied,
}

/// Why [`bench_loop`] could not run.
#[derive(Debug, thiserror::Error)]
pub enum LoopBenchError {
    /// Rate, duration or block length unusable.
    #[error("invalid bench parameters: {0}")]
    Invalid(String),
    /// The loop would not build.
    #[error(transparent)]
    Build(#[from] BuildError),
    /// The loop failed.
    #[error(transparent)]
    Loop(#[from] LoopError),
    /// The real-time setup failed (strict).
    #[error(transparent)]
    Realtime(#[from] RtError),
    /// The bench thread could not be started or panicked.
    #[error("bench thread: {0}")]
    Thread(String),
}

/// Timestamps of one block: jitter samples are appended to a shared buffer.
#[derive(Debug, Clone, Copy, Default)]
struct Span {
    intervals: u64,
    span_ns: u64,
}

impl Span {
    fn of(n: u64, first: u64, last: u64) -> Self {
        Self {
            intervals: n.saturating_sub(1),
            span_ns: last.saturating_sub(first),
        }
    }
}

/// The bare loop: absolute `clock_nanosleep` to `start + k * period`, retried on `EINTR`,
/// then one `clock_gettime`. Returns the block's span and its deadline misses.
fn bare_block(period_ns: u64, ticks: u64, jitter: &mut Vec<i64>) -> (Span, u64) {
    fn now() -> u64 {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: valid out-pointer.
        unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
    }
    let start = now() + period_ns;
    let (mut first, mut last, mut misses) = (0, 0, 0);
    for k in 0..ticks {
        let deadline = start + k * period_ns;
        let ts = libc::timespec {
            tv_sec: (deadline / 1_000_000_000) as libc::time_t,
            tv_nsec: (deadline % 1_000_000_000) as libc::c_long,
        };
        // SAFETY: `ts` is valid for the call; null remainder is allowed with TIMER_ABSTIME.
        while unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        } == libc::EINTR
        {}
        let wake = now();
        jitter.push(wake as i64 - deadline as i64);
        if wake > deadline + period_ns {
            misses += 1;
        }
        if k == 0 {
            first = wake;
        }
        last = wake;
    }
    (Span::of(ticks, first, last), misses)
}

/// valhil's loop for one block, measured by the bench at closure entry.
fn valhil_block(
    lp: &mut FixedRateLoop,
    ticks: u64,
    jitter: &mut Vec<i64>,
) -> Result<(Span, LoopHealth), LoopError> {
    let (mut first, mut last) = (0, 0);
    let report = lp.run(|tick| {
        let entry = monotonic_now_ns();
        jitter.push(entry as i64 - tick.deadline_ns as i64);
        if tick.seq == 0 {
            first = entry;
        }
        last = entry;
        if tick.seq + 1 >= ticks {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    })?;
    Ok((Span::of(report.health.ticks, first, last), report.health))
}

/// Drift of the jitter in ns per tick over one block: difference of the medians of its last
/// and first quarters over the distance between them.
fn block_trend(jitter: &[i64]) -> Option<f64> {
    let n = jitter.len();
    let q = n / 4;
    if q == 0 {
        return None;
    }
    // Lower middle (nearest rank), as elsewhere.
    let med = |xs: &[i64]| {
        let mut v = xs.to_vec();
        v.sort_unstable();
        percentile(&v, 50).unwrap_or_default() as f64
    };
    Some((med(&jitter[n - q..]) - med(&jitter[..q])) / (n - q) as f64)
}

fn figures(
    rate_hz: f64,
    period_ns: u64,
    block_ticks: usize,
    jitter: &mut [i64],
    spans: &[Span],
    misses: u64,
) -> JitterFigures {
    let ticks = jitter.len() as u64;
    let mut trends: Vec<f64> = jitter
        .chunks(block_ticks.max(1))
        .filter_map(block_trend)
        .collect();
    let trend = lower_median_f64(&mut trends);
    let trend_rate_hz = trend.map_or(0.0, |d| 1e9 / (period_ns as f64 + d));
    let [min_ns, median_ns, p99_ns, max_ns] = summarize(jitter);
    let intervals: u64 = spans.iter().map(|s| s.intervals).sum();
    let span_ns: u64 = spans.iter().map(|s| s.span_ns).sum();
    let measured_rate_hz = if span_ns == 0 {
        0.0
    } else {
        intervals as f64 * 1e9 / span_ns as f64
    };
    JitterFigures {
        ticks,
        min_ns,
        median_ns,
        p99_ns,
        max_ns,
        measured_rate_hz,
        rate_error_pct: (measured_rate_hz / rate_hz - 1.0) * 100.0,
        trend_rate_hz,
        trend_rate_error_pct: (trend_rate_hz / rate_hz - 1.0) * 100.0,
        deadline_misses: misses,
    }
}

/// Measures valhil's loop against the bare loop at `rate_hz` for `duration_s` of measuring in
/// all (half each, in interleaved blocks; see the [module docs](self)), on a new thread
/// that gets `opts.rt`.
///
/// ```no_run
/// use valhil_bench::jitter::{LoopBenchOptions, bench_loop};
/// let report = bench_loop(1000.0, 20.0, &LoopBenchOptions::default())?;
/// println!("{}", report.render());
/// # Ok::<(), valhil_bench::jitter::LoopBenchError>(())
/// ```
pub fn bench_loop(
    rate_hz: f64,
    duration_s: f64,
    opts: &LoopBenchOptions,
) -> Result<LoopBenchReport, LoopBenchError> {
    if !(duration_s.is_finite() && duration_s > 0.0) {
        return Err(LoopBenchError::Invalid(format!(
            "duration {duration_s} s must be positive"
        )));
    }
    if !(opts.block_s.is_finite() && opts.block_s > 0.0) {
        return Err(LoopBenchError::Invalid(format!(
            "block {} s must be positive",
            opts.block_s
        )));
    }
    // Builds (and so checks the rate) on the caller's thread; RT is applied on the bench
    // thread for both loops, not by the loop itself.
    let mut lp = FixedRateLoop::builder().rate_hz(rate_hz).build()?;
    opts.rt.validate()?;
    let period_ns = lp.period_ns();
    let ticks_per_block = ((opts.block_s * rate_hz).round() as u64).max(2);
    let blocks_each = ((duration_s / (2.0 * opts.block_s)).round() as u64).max(1);
    let samples = usize::try_from(ticks_per_block.saturating_mul(blocks_each))
        .map_err(|_| LoopBenchError::Invalid("too many samples".into()))?;
    let opts = opts.clone();
    let handle = std::thread::Builder::new()
        .name("valhil-bench-loop".into())
        .spawn(move || -> Result<LoopBenchReport, LoopBenchError> {
            let realtime = opts.rt.apply()?;
            let mut discard = Vec::with_capacity(opts.warmup_ticks as usize);
            if opts.warmup_ticks >= 1 {
                valhil_block(&mut lp, opts.warmup_ticks, &mut discard)?;
                discard.clear();
                bare_block(period_ns, opts.warmup_ticks, &mut discard);
            }
            let mut vj = Vec::with_capacity(samples);
            let mut bj = Vec::with_capacity(samples);
            let (mut vspans, mut bspans) = (Vec::new(), Vec::new());
            let (mut vmiss, mut bmiss) = (0, 0);
            let mut last_health = LoopHealth::default();
            for block in 0..blocks_each {
                for turn in 0..2 {
                    // ABBA: valhil first in even blocks, bare first in odd ones.
                    if (block % 2 == 0) == (turn == 0) {
                        let (span, health) = valhil_block(&mut lp, ticks_per_block, &mut vj)?;
                        vspans.push(span);
                        vmiss += health.deadline_misses;
                        last_health = health;
                    } else {
                        let (span, misses) = bare_block(period_ns, ticks_per_block, &mut bj);
                        bspans.push(span);
                        bmiss += misses;
                    }
                }
            }
            let block = ticks_per_block as usize;
            let p99_of = |xs: &[i64]| {
                let mut v = xs.to_vec();
                v.sort_unstable();
                percentile(&v, 99).unwrap_or(0) as f64
            };
            let mut pair_ratios: Vec<f64> = vj
                .chunks(block)
                .zip(bj.chunks(block))
                .map(|(v, b)| p99_of(v) / p99_of(b))
                .filter(|r| r.is_finite())
                .collect();
            let p99_ratio_paired_median = lower_median_f64(&mut pair_ratios).unwrap_or(f64::NAN);
            let valhil = figures(rate_hz, period_ns, block, &mut vj, &vspans, vmiss);
            let bare = figures(rate_hz, period_ns, block, &mut bj, &bspans, bmiss);
            Ok(LoopBenchReport {
                rate_hz,
                period_ns,
                duration_s,
                block_s: opts.block_s,
                blocks_each,
                scheme: format!(
                    "interleaved {}-s blocks on one thread, ABBA order",
                    opts.block_s
                ),
                p99_ratio: if bare.p99_ns > 0 {
                    valhil.p99_ns as f64 / bare.p99_ns as f64
                } else {
                    f64::NAN
                },
                p99_ratio_paired_median,
                valhil,
                bare,
                valhil_self_reported: last_health,
                realtime,
            })
        })
        .map_err(|e| LoopBenchError::Thread(e.to_string()))?;
    handle
        .join()
        .map_err(|_| LoopBenchError::Thread("panicked".into()))?
}

impl LoopBenchReport {
    /// The report as a few lines of text.
    pub fn render(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "loop bench: {} Hz (period {} ns), {} s each, {}",
            self.rate_hz,
            self.period_ns,
            self.blocks_each as f64 * self.block_s,
            self.scheme
        );
        let _ = writeln!(
            s,
            "{:<8} {:>8} {:>10} {:>10} {:>10} {:>10} {:>13} {:>14} {:>14} {:>7}",
            "loop",
            "ticks",
            "min µs",
            "median µs",
            "p99 µs",
            "max µs",
            "rate Hz",
            "err % (ends)",
            "err % (trend)",
            "misses"
        );
        for (name, f) in [("valhil", &self.valhil), ("bare", &self.bare)] {
            let _ = writeln!(
                s,
                "{:<8} {:>8} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>13.5} {:>14.6} {:>14.6} {:>7}",
                name,
                f.ticks,
                f.min_ns as f64 / 1e3,
                f.median_ns as f64 / 1e3,
                f.p99_ns as f64 / 1e3,
                f.max_ns as f64 / 1e3,
                f.measured_rate_hz,
                f.rate_error_pct,
                f.trend_rate_error_pct,
                f.deadline_misses
            );
        }
        let _ = writeln!(
            s,
            "p99 ratio valhil/bare: {:.3} pooled, {:.3} median of block pairs (target <= 1.1); \
             rate error target < 0.01 %",
            self.p99_ratio, self.p99_ratio_paired_median
        );
        let h = &self.valhil_self_reported;
        let _ = writeln!(
            s,
            "valhil self-reported (last {} ticks): jitter p99 {:.1} µs, exec p99 {:.1} µs, rate {:.5} Hz",
            h.window,
            h.jitter_p99_ns as f64 / 1e3,
            h.exec_p99_ns as f64 / 1e3,
            h.measured_rate_hz
        );
        for w in &self.realtime.warnings {
            let _ = writeln!(s, "warning: {w}");
        }
        s
    }
}
