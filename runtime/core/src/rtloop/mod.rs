//! The fixed-rate loop: ticks on absolute deadlines `start + k * period` (integer
//! nanoseconds, `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`), so it never drifts: a
//! 1 kHz loop runs 60 000 ticks a minute however long each tick takes, as long as it fits.
//!
//! - [`FixedRateLoop::builder`] → [`FixedRateLoopBuilder`]: rate, [`MissPolicy`],
//!   [`RtConfig`], statistics window, health interval, stop flag.
//! - [`FixedRateLoop::run`] calls a closure per [`Tick`] until it returns
//!   [`ControlFlow::Break`] or the stop flag is set; [`FixedRateLoop::run_with_health`] also
//!   hands out a [`LoopHealth`] every health interval (1 s by default), to publish as a sample.
//! - The loop core is generic over [`Clock`]; [`MonotonicClock`] is the real one, and tests
//!   drive the schedule with a fake clock.
//! - [`TriggeredLoop`] is the other schedule: a tick when the input arrives, with a deadline
//!   (`run.schedule = "triggered"`).
//!
//! A tick *misses its deadline* when its closure ends after the next tick's deadline; what
//! happens then is the [`MissPolicy`]. Statistics are kept in rings allocated at build time:
//! a tick allocates nothing.
//!
//! ```
//! use std::ops::ControlFlow;
//! use valhil_core::rtloop::{FixedRateLoop, MissPolicy, RtConfig};
//!
//! let mut lp = FixedRateLoop::builder()
//!     .rate_hz(1000.0)
//!     .miss_policy(MissPolicy::Skip)
//!     .realtime(RtConfig::default())
//!     .build()?;
//! let report = lp.run(|tick| {
//!     assert_eq!(tick.deadline_ns, tick.start_ns + tick.index * 1_000_000);
//!     if tick.seq + 1 == 20 { ControlFlow::Break(()) } else { ControlFlow::Continue(()) }
//! })?;
//! assert_eq!(report.health.ticks, 20);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod clock;
mod rt;
mod stats;
mod triggered;

use std::ops::ControlFlow;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use serde::{Deserialize, Serialize};

/// Re-exported from [`crate::stats`], where the order statistics live.
pub use crate::stats::{nearest_rank, summarize};
pub use clock::{Clock, MonotonicClock, monotonic_now_ns, monotonic_sleep_until};
pub use rt::{
    KernelRt, RtApplied, RtConfig, RtError, RtFailure, RtFailureKind, RtStep, cpus_of_mask,
    current_affinity, current_scheduler, current_timer_slack_ns, sched_policy_name,
};
pub use stats::{LoopHealth, LoopStats};
pub use triggered::{TriggeredLoop, TriggeredLoopBuilder, Wake};

/// What the loop does when a tick's execution ends after the next tick's deadline.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MissPolicy {
    /// Count the miss and catch up: run the next tick at once, still at its own deadline on
    /// the grid, and so on until the loop is back on time. No tick is dropped.
    #[default]
    Count,
    /// Count the miss, drop the grid slots that have already passed (counted in
    /// [`LoopHealth::skipped`] and [`Tick::skipped`]) and run the first slot of the same grid
    /// whose deadline is at or after the moment the late tick ended.
    Skip,
    /// Stop: [`FixedRateLoop::run`] returns [`LoopError::DeadlineMissed`].
    Fault,
}

/// One tick, as handed to the tick closure. Times are on the loop's [`Clock`] (ns).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Tick {
    /// Grid slot: this tick's deadline is `start_ns + index * period_ns`. Skipped slots are
    /// never run, so under [`MissPolicy::Skip`] it can jump.
    pub index: u64,
    /// Ticks run before this one in this run (equals `index` unless slots were skipped).
    pub seq: u64,
    /// The scheduled deadline.
    pub deadline_ns: u64,
    /// When the loop woke for this tick (just before the closure was called).
    pub wake_ns: u64,
    /// Grid slots skipped just before this tick ([`MissPolicy::Skip`]).
    pub skipped: u64,
    /// The loop period.
    pub period_ns: u64,
    /// The grid origin: the deadline of slot 0.
    pub start_ns: u64,
}

impl Tick {
    /// Wake jitter: `wake_ns - deadline_ns` (ns).
    pub fn jitter_ns(&self) -> i64 {
        self.wake_ns.wrapping_sub(self.deadline_ns) as i64
    }
}

/// Why [`FixedRateLoop::run`] returned normally.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum StopCause {
    /// The tick closure returned [`ControlFlow::Break`].
    Closure,
    /// The stop flag was set.
    StopFlag,
}

/// What a run did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunReport {
    /// Health at the end of the run.
    pub health: LoopHealth,
    /// Why it stopped.
    pub stopped_by: StopCause,
    /// The real-time setup applied on the loop thread, and its warnings.
    pub realtime: RtApplied,
}

/// An invalid loop configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BuildError {
    /// Neither a rate nor a period was given.
    #[error("the loop needs a rate (rate_hz) or a period")]
    NoRate,
    /// The rate is not a positive finite number or gives a period outside 1 ns..=u64::MAX ns.
    #[error("invalid loop rate {rate_hz} Hz: it must be positive, finite and at most 1 GHz")]
    InvalidRate {
        /// The requested rate.
        rate_hz: f64,
    },
    /// The period is zero or does not fit in u64 nanoseconds.
    #[error("invalid loop period {period:?}: it must be between 1 ns and u64::MAX ns")]
    InvalidPeriod {
        /// The requested period.
        period: Duration,
    },
    /// The statistics window is empty.
    #[error("the statistics window must hold at least one tick")]
    EmptyWindow,
    /// The real-time request is malformed.
    #[error(transparent)]
    Realtime(#[from] RtError),
}

/// Why [`FixedRateLoop::run`] failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LoopError {
    /// Under [`MissPolicy::Fault`], tick `tick` ended `late_ns` after the next deadline.
    #[error(
        "deadline missed: tick {tick} ended {late_ns} ns after the next deadline \
         ({deadline_ns} ns; period {period_ns} ns)"
    )]
    DeadlineMissed {
        /// Grid slot of the tick that overran.
        tick: u64,
        /// The deadline it overran (that of slot `tick + 1`).
        deadline_ns: u64,
        /// By how much.
        late_ns: u64,
        /// The loop period.
        period_ns: u64,
    },
    /// The real-time setup failed under [`RtConfig::strict`].
    #[error(transparent)]
    Realtime(#[from] RtError),
}

/// Builds a [`FixedRateLoop`]; see [`FixedRateLoop::builder`].
#[derive(Debug, Clone)]
pub struct FixedRateLoopBuilder<C = MonotonicClock> {
    rate_hz: Option<f64>,
    period: Option<Duration>,
    policy: MissPolicy,
    rt: RtConfig,
    window: usize,
    health_interval: Duration,
    exec_budget: Option<Duration>,
    stop: Option<Arc<AtomicBool>>,
    stop_poll: Duration,
    clock: C,
}

/// Default statistics window (ticks).
pub const DEFAULT_WINDOW: usize = 1000;
/// Default health interval.
pub const DEFAULT_HEALTH_INTERVAL: Duration = Duration::from_secs(1);
/// Default longest single sleep between two looks at the stop flag.
pub const DEFAULT_STOP_POLL: Duration = Duration::from_millis(10);

fn duration_ns(d: Duration) -> Option<u64> {
    u64::try_from(d.as_nanos()).ok()
}

impl<C: Clock> FixedRateLoopBuilder<C> {
    /// The loop rate. The period is `round(1e9 / rate_hz)` integer nanoseconds (exact for
    /// rates that divide 1 GHz, such as 1000.0). Overrides [`period`](Self::period).
    pub fn rate_hz(mut self, rate_hz: f64) -> Self {
        self.rate_hz = Some(rate_hz);
        self.period = None;
        self
    }

    /// The loop period (truncated to whole nanoseconds). Overrides [`rate_hz`](Self::rate_hz).
    pub fn period(mut self, period: Duration) -> Self {
        self.period = Some(period);
        self.rate_hz = None;
        self
    }

    /// What to do on a deadline miss (default [`MissPolicy::Count`]).
    pub fn miss_policy(mut self, policy: MissPolicy) -> Self {
        self.policy = policy;
        self
    }

    /// Real-time setup applied on the thread that calls [`FixedRateLoop::run`] (default off).
    pub fn realtime(mut self, rt: RtConfig) -> Self {
        self.rt = rt;
        self
    }

    /// Ticks the percentiles in [`LoopHealth`] are taken over (default [`DEFAULT_WINDOW`]).
    pub fn stats_window(mut self, ticks: usize) -> Self {
        self.window = ticks;
        self
    }

    /// How often [`FixedRateLoop::run_with_health`] hands out a [`LoopHealth`] (default 1 s).
    pub fn health_interval(mut self, interval: Duration) -> Self {
        self.health_interval = interval;
        self
    }

    /// Execution time above which a tick counts as an overrun (default: the period).
    pub fn exec_budget(mut self, budget: Duration) -> Self {
        self.exec_budget = Some(budget);
        self
    }

    /// Share an existing stop flag (e.g. one a signal handler sets) instead of a new one.
    pub fn stop_flag(mut self, flag: Arc<AtomicBool>) -> Self {
        self.stop = Some(flag);
        self
    }

    /// Longest single sleep between two looks at the stop flag (default 10 ms), so that a
    /// slow loop still stops promptly. Periods up to this long sleep in one call.
    pub fn stop_poll(mut self, poll: Duration) -> Self {
        self.stop_poll = poll;
        self
    }

    /// Use another clock (tests use a fake one).
    pub fn clock<C2: Clock>(self, clock: C2) -> FixedRateLoopBuilder<C2> {
        FixedRateLoopBuilder {
            rate_hz: self.rate_hz,
            period: self.period,
            policy: self.policy,
            rt: self.rt,
            window: self.window,
            health_interval: self.health_interval,
            exec_budget: self.exec_budget,
            stop: self.stop,
            stop_poll: self.stop_poll,
            clock,
        }
    }

    /// Checks the configuration and allocates the statistics rings.
    pub fn build(self) -> Result<FixedRateLoop<C>, BuildError> {
        let period_ns = match (self.rate_hz, self.period) {
            (Some(rate_hz), _) => {
                let p = 1e9 / rate_hz;
                if !(rate_hz.is_finite() && rate_hz > 0.0 && p.is_finite() && p >= 0.5) {
                    return Err(BuildError::InvalidRate { rate_hz });
                }
                if p.round() >= u64::MAX as f64 {
                    return Err(BuildError::InvalidRate { rate_hz });
                }
                p.round() as u64
            }
            (None, Some(period)) => match duration_ns(period) {
                Some(ns) if ns > 0 => ns,
                _ => return Err(BuildError::InvalidPeriod { period }),
            },
            (None, None) => return Err(BuildError::NoRate),
        };
        if self.window == 0 {
            return Err(BuildError::EmptyWindow);
        }
        self.rt.validate()?;
        let budget_ns = match self.exec_budget {
            Some(b) => duration_ns(b).unwrap_or(u64::MAX),
            None => period_ns,
        };
        Ok(FixedRateLoop {
            period_ns,
            policy: self.policy,
            rt: self.rt,
            stats: LoopStats::new(self.window),
            health_interval_ns: duration_ns(self.health_interval).unwrap_or(u64::MAX).max(1),
            budget_ns,
            stop: self
                .stop
                .unwrap_or_else(|| Arc::new(AtomicBool::new(false))),
            stop_poll_ns: duration_ns(self.stop_poll).unwrap_or(u64::MAX).max(1),
            clock: self.clock,
        })
    }
}

/// A loop that calls a closure at a fixed rate on absolute deadlines; see the
/// [module docs](self).
#[derive(Debug)]
pub struct FixedRateLoop<C = MonotonicClock> {
    period_ns: u64,
    policy: MissPolicy,
    rt: RtConfig,
    stats: LoopStats,
    health_interval_ns: u64,
    budget_ns: u64,
    stop: Arc<AtomicBool>,
    stop_poll_ns: u64,
    clock: C,
}

impl FixedRateLoop<MonotonicClock> {
    /// A builder on the real clock, with policy [`MissPolicy::Count`], no real-time setup, a
    /// 1000-tick window and a 1 s health interval. Set a rate or a period before
    /// [`build`](FixedRateLoopBuilder::build).
    ///
    /// ```
    /// use valhil_core::rtloop::{BuildError, FixedRateLoop};
    /// let lp = FixedRateLoop::builder().rate_hz(1000.0).build().unwrap();
    /// assert_eq!(lp.period_ns(), 1_000_000);
    /// assert_eq!(FixedRateLoop::builder().build().unwrap_err(), BuildError::NoRate);
    /// ```
    pub fn builder() -> FixedRateLoopBuilder<MonotonicClock> {
        FixedRateLoopBuilder {
            rate_hz: None,
            period: None,
            policy: MissPolicy::Count,
            rt: RtConfig::default(),
            window: DEFAULT_WINDOW,
            health_interval: DEFAULT_HEALTH_INTERVAL,
            exec_budget: None,
            stop: None,
            stop_poll: DEFAULT_STOP_POLL,
            clock: MonotonicClock,
        }
    }
}

impl<C: Clock> FixedRateLoop<C> {
    /// The period (ns).
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// The miss policy.
    pub fn miss_policy(&self) -> MissPolicy {
        self.policy
    }

    /// The stop flag: set it (from any thread) to end [`run`](Self::run) within one tick or
    /// one stop-poll interval, whichever is shorter. `run` does not clear it: while it is set,
    /// `run` returns at once.
    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.stop)
    }

    /// The clock.
    pub fn clock(&self) -> &C {
        &self.clock
    }

    /// Health as of the last tick of the current or last run (sorts the window in
    /// preallocated scratch buffers).
    pub fn health(&mut self) -> LoopHealth {
        self.stats.health(self.period_ns)
    }

    /// Runs `tick` once per period until it returns [`ControlFlow::Break`] or the stop flag
    /// is set. First applies the [`RtConfig`] on the calling thread. The grid origin (slot 0)
    /// is one period after the call. Statistics start afresh each run.
    ///
    /// ```
    /// use std::ops::ControlFlow;
    /// use std::sync::atomic::Ordering;
    /// use valhil_core::rtloop::{FixedRateLoop, StopCause};
    ///
    /// let mut lp = FixedRateLoop::builder().rate_hz(2000.0).build()?;
    /// let stop = lp.stop_flag();
    /// let report = lp.run(|tick| {
    ///     if tick.seq == 9 {
    ///         stop.store(true, Ordering::Relaxed); // as another thread would
    ///     }
    ///     ControlFlow::Continue(())
    /// })?;
    /// assert_eq!((report.health.ticks, report.stopped_by), (10, StopCause::StopFlag));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn run<F>(&mut self, tick: F) -> Result<RunReport, LoopError>
    where
        F: FnMut(&Tick) -> ControlFlow<()>,
    {
        self.run_with_health(tick, |_| {})
    }

    /// As [`run`](Self::run), and calls `on_health` on the loop thread every health interval
    /// (after a tick, in its slack), e.g. to publish the [`LoopHealth`] as a sample.
    ///
    /// ```
    /// use std::ops::ControlFlow;
    /// use std::time::Duration;
    /// use valhil_core::rtloop::FixedRateLoop;
    ///
    /// let mut lp = FixedRateLoop::builder()
    ///     .rate_hz(1000.0)
    ///     .health_interval(Duration::from_millis(10))
    ///     .build()?;
    /// let mut samples = Vec::new();
    /// lp.run_with_health(
    ///     |t| if t.seq == 49 { ControlFlow::Break(()) } else { ControlFlow::Continue(()) },
    ///     |h| samples.push(*h),
    /// )?;
    /// assert!(!samples.is_empty() && samples.iter().all(|h| h.period_ns == 1_000_000));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn run_with_health<F, H>(
        &mut self,
        mut tick: F,
        mut on_health: H,
    ) -> Result<RunReport, LoopError>
    where
        F: FnMut(&Tick) -> ControlFlow<()>,
        H: FnMut(&LoopHealth),
    {
        let realtime = self.rt.apply()?;
        self.stats.reset();
        let period = self.period_ns;
        let mut now = self.clock.now_ns();
        let start = now.saturating_add(period);
        let mut next_health = start.saturating_add(self.health_interval_ns);
        let mut k: u64 = 0;
        let mut skipped: u64 = 0;
        let stopped_by = loop {
            let deadline = start.saturating_add(k.saturating_mul(period));
            if !self.wait_until(deadline, now) {
                break StopCause::StopFlag;
            }
            let wake = self.clock.now_ns();
            let t = Tick {
                index: k,
                seq: self.stats.ticks,
                deadline_ns: deadline,
                wake_ns: wake,
                skipped,
                period_ns: period,
                start_ns: start,
            };
            let flow = tick(&t);
            let end = self.clock.now_ns();
            now = end;
            let exec = end.saturating_sub(wake);
            self.stats.record(wake, t.jitter_ns(), exec);
            if exec > self.budget_ns {
                self.stats.overruns += 1;
            }
            skipped = 0;
            let next = deadline.saturating_add(period);
            let missed = end > next;
            if missed {
                self.stats.deadline_misses += 1;
            }
            if flow.is_break() {
                break StopCause::Closure;
            }
            if missed {
                match self.policy {
                    MissPolicy::Count => k += 1,
                    MissPolicy::Skip => {
                        // The first slot at or after `end` (past slot k + 1, as `end`
                        // is after its deadline).
                        let j = (end - start).div_ceil(period);
                        skipped = j - (k + 1);
                        self.stats.skipped += skipped;
                        k = j;
                    }
                    MissPolicy::Fault => {
                        return Err(LoopError::DeadlineMissed {
                            tick: k,
                            deadline_ns: next,
                            late_ns: end - next,
                            period_ns: period,
                        });
                    }
                }
            } else {
                k += 1;
            }
            if end >= next_health {
                on_health(&self.stats.health(period));
                next_health = next_health.saturating_add(self.health_interval_ns);
                if next_health <= end {
                    next_health = end.saturating_add(self.health_interval_ns);
                }
            }
        };
        Ok(RunReport {
            health: self.stats.health(period),
            stopped_by,
            realtime,
        })
    }

    /// Sleeps until `deadline` in slices of at most the stop-poll interval, looking at the
    /// stop flag before each. `now` is a recent clock reading. False when stopped.
    fn wait_until(&self, deadline: u64, mut now: u64) -> bool {
        loop {
            if self.stop.load(Ordering::Acquire) {
                return false;
            }
            if now >= deadline {
                return true;
            }
            if deadline - now <= self.stop_poll_ns {
                self.clock.sleep_until(deadline);
                return true;
            }
            self.clock.sleep_until(now + self.stop_poll_ns);
            now = self.clock.now_ns();
        }
    }
}
