//! Loop statistics: wake jitter and execution time over a sliding window of the last N ticks
//! (fixed-size rings allocated once), totals since the start, and the [`LoopHealth`] sample.
//! The order statistics come from [`crate::stats`].

use serde::Serialize;

use crate::stats::summarize;

/// The loop's health: plain numbers only (`#[repr(C)]`), so the runtime can publish it as a
/// sample as it is.
///
/// Jitter is wake time minus scheduled deadline; execution time is the tick closure's
/// duration. `*_min/median/p99/max_ns` are over the last [`window`](Self::window) ticks
/// (nearest-rank percentiles: the median of an even count is the lower middle value);
/// `*_max_all_ns` and the counters are since the loop started.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct LoopHealth {
    /// The loop period (ns).
    pub period_ns: u64,
    /// Ticks run per second since the start: `(ticks - 1) / (last wake - first wake)`; 0
    /// before the second tick.
    pub measured_rate_hz: f64,
    /// Smallest wake jitter in the window (ns).
    pub jitter_min_ns: i64,
    /// Median wake jitter in the window (ns).
    pub jitter_median_ns: i64,
    /// 99th-percentile wake jitter in the window (ns).
    pub jitter_p99_ns: i64,
    /// Largest wake jitter in the window (ns).
    pub jitter_max_ns: i64,
    /// Largest wake jitter since the start (ns).
    pub jitter_max_all_ns: i64,
    /// Shortest execution time in the window (ns).
    pub exec_min_ns: u64,
    /// Median execution time in the window (ns).
    pub exec_median_ns: u64,
    /// 99th-percentile execution time in the window (ns).
    pub exec_p99_ns: u64,
    /// Longest execution time in the window (ns).
    pub exec_max_ns: u64,
    /// Longest execution time since the start (ns).
    pub exec_max_all_ns: u64,
    /// Ticks whose execution ended after the next tick's deadline. Under
    /// [`MissPolicy::Count`](super::MissPolicy::Count) the catch-up ticks after a long
    /// overrun count too while they still end past their next deadline.
    pub deadline_misses: u64,
    /// Ticks whose execution time alone exceeded the execution budget (the period unless
    /// set otherwise).
    pub overruns: u64,
    /// Grid slots skipped under [`MissPolicy::Skip`](super::MissPolicy::Skip).
    pub skipped: u64,
    /// Ticks run since the start.
    pub ticks: u64,
    /// Ticks in the window the percentiles are taken over.
    pub window: u64,
}

/// Rings of the last `capacity` jitter and execution samples, and the counters since start.
#[derive(Debug, Clone)]
pub struct LoopStats {
    jitter: Vec<i64>,
    exec: Vec<u64>,
    scratch_i: Vec<i64>,
    scratch_u: Vec<u64>,
    capacity: usize,
    next: usize,
    /// Ticks run since the start.
    pub ticks: u64,
    /// See [`LoopHealth::deadline_misses`].
    pub deadline_misses: u64,
    /// See [`LoopHealth::overruns`].
    pub overruns: u64,
    /// See [`LoopHealth::skipped`].
    pub skipped: u64,
    /// See [`LoopHealth::jitter_max_all_ns`].
    pub jitter_max_all_ns: i64,
    /// See [`LoopHealth::exec_max_all_ns`].
    pub exec_max_all_ns: u64,
    first_wake_ns: u64,
    last_wake_ns: u64,
}

impl LoopStats {
    /// Empty statistics over a window of `capacity` ticks (at least 1). This is the only
    /// allocation: recording a tick does not allocate.
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Self {
            jitter: Vec::with_capacity(capacity),
            exec: Vec::with_capacity(capacity),
            scratch_i: Vec::with_capacity(capacity),
            scratch_u: Vec::with_capacity(capacity),
            capacity,
            next: 0,
            ticks: 0,
            deadline_misses: 0,
            overruns: 0,
            skipped: 0,
            jitter_max_all_ns: i64::MIN,
            exec_max_all_ns: 0,
            first_wake_ns: 0,
            last_wake_ns: 0,
        }
    }

    /// Forgets everything, keeping the allocations.
    pub fn reset(&mut self) {
        self.jitter.clear();
        self.exec.clear();
        self.next = 0;
        self.ticks = 0;
        self.deadline_misses = 0;
        self.overruns = 0;
        self.skipped = 0;
        self.jitter_max_all_ns = i64::MIN;
        self.exec_max_all_ns = 0;
        self.first_wake_ns = 0;
        self.last_wake_ns = 0;
    }

    /// Records one tick: woke at `wake_ns`, `jitter_ns` after its deadline, and ran for
    /// `exec_ns`.
    #[inline]
    pub fn record(&mut self, wake_ns: u64, jitter_ns: i64, exec_ns: u64) {
        if self.jitter.len() < self.capacity {
            self.jitter.push(jitter_ns);
            self.exec.push(exec_ns);
        } else {
            self.jitter[self.next] = jitter_ns;
            self.exec[self.next] = exec_ns;
        }
        self.next = (self.next + 1) % self.capacity;
        if self.ticks == 0 {
            self.first_wake_ns = wake_ns;
        }
        self.last_wake_ns = wake_ns;
        self.ticks += 1;
        self.jitter_max_all_ns = self.jitter_max_all_ns.max(jitter_ns);
        self.exec_max_all_ns = self.exec_max_all_ns.max(exec_ns);
    }

    /// Ticks per second between the first and the last wake; 0 before two ticks.
    pub fn measured_rate_hz(&self) -> f64 {
        let span = self.last_wake_ns.saturating_sub(self.first_wake_ns);
        if self.ticks < 2 || span == 0 {
            0.0
        } else {
            (self.ticks - 1) as f64 * 1e9 / span as f64
        }
    }

    /// The health sample for a loop of period `period_ns`. Sorts copies of the window in
    /// preallocated scratch buffers: no allocation.
    pub fn health(&mut self, period_ns: u64) -> LoopHealth {
        self.scratch_i.clear();
        self.scratch_i.extend_from_slice(&self.jitter);
        self.scratch_u.clear();
        self.scratch_u.extend_from_slice(&self.exec);
        let [
            jitter_min_ns,
            jitter_median_ns,
            jitter_p99_ns,
            jitter_max_ns,
        ] = summarize(&mut self.scratch_i);
        let [exec_min_ns, exec_median_ns, exec_p99_ns, exec_max_ns] =
            summarize(&mut self.scratch_u);
        LoopHealth {
            period_ns,
            measured_rate_hz: self.measured_rate_hz(),
            jitter_min_ns,
            jitter_median_ns,
            jitter_p99_ns,
            jitter_max_ns,
            jitter_max_all_ns: if self.ticks == 0 {
                0
            } else {
                self.jitter_max_all_ns
            },
            exec_min_ns,
            exec_median_ns,
            exec_p99_ns,
            exec_max_ns,
            exec_max_all_ns: self.exec_max_all_ns,
            deadline_misses: self.deadline_misses,
            overruns: self.overruns,
            skipped: self.skipped,
            ticks: self.ticks,
            window: self.jitter.len() as u64,
        }
    }
}
