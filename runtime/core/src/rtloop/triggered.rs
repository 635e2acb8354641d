//! The triggered loop: a tick when the input arrives, with a deadline.
//!
//! Where [`super::FixedRateLoop`] wakes on a timer and reads the newest input (each hop of a
//! chain of such loops waits up to a period), a [`TriggeredLoop`] blocks in a wait that the
//! producer of its input ends (an iceoryx2 event, a frame on the bus: whatever the caller's
//! `wait` closure blocks on) and ticks at once. PX4 runs its estimator and controllers the
//! same way (uORB work-queue items scheduled on publication).
//!
//! A triggered loop still has a deadline: when no trigger comes within the timeout of its last
//! tick, it ticks anyway and counts a deadline miss, so whatever the tick checks (staleness, a
//! watchdog) keeps being checked with a dead producer.
//!
//! In the [`Tick`] it hands out, `deadline_ns` is the trigger's stamp (the producer's time
//! of the input that woke the loop), so [`Tick::jitter_ns`] and the `jitter` figures of its
//! [`LoopHealth`] are the *trigger-to-start latency*; on a deadline tick `deadline_ns` is the
//! deadline itself. `period_ns` is the timeout, `index` equals `seq`, `skipped` is 0.
//!
//! ```
//! use std::ops::ControlFlow;
//! use std::time::Duration;
//! use valhil_core::rtloop::{TriggeredLoop, Wake, monotonic_now_ns};
//!
//! let (tx, rx) = std::sync::mpsc::channel::<u64>();
//! std::thread::spawn(move || {
//!     for _ in 0..5 {
//!         let _ = tx.send(monotonic_now_ns()); // the trigger: its stamp
//!     }
//! });
//! let mut lp = TriggeredLoop::builder().timeout(Duration::from_secs(5)).build()?;
//! let mut triggered = 0;
//! let report = lp.run(
//!     |timeout| match rx.recv_timeout(timeout) {
//!         Ok(stamp) => Wake::Fired(stamp),
//!         Err(_) => Wake::Nothing,
//!     },
//!     |tick| {
//!         triggered += 1;
//!         if tick.seq == 4 { ControlFlow::Break(()) } else { ControlFlow::Continue(()) }
//!     },
//! )?;
//! assert_eq!((triggered, report.health.deadline_misses), (5, 0));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::ops::ControlFlow;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use super::{
    BuildError, Clock, DEFAULT_HEALTH_INTERVAL, DEFAULT_STOP_POLL, DEFAULT_WINDOW, LoopError,
    LoopHealth, LoopStats, MonotonicClock, RtApplied, RtConfig, RunReport, StopCause, Tick,
    duration_ns,
};

/// What one call of a triggered loop's wait found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// The trigger fired; the stamp of the input that fired it (ns, on the loop's clock).
    Fired(u64),
    /// Nothing (the wait timed out, or woke for something that is no trigger): the loop waits
    /// again for what is left until its deadline.
    Nothing,
}

/// Builds a [`TriggeredLoop`]; see [`TriggeredLoop::builder`].
#[derive(Debug, Clone)]
pub struct TriggeredLoopBuilder<C = MonotonicClock> {
    timeout: Option<Duration>,
    rt: RtConfig,
    window: usize,
    health_interval: Duration,
    exec_budget: Option<Duration>,
    stop: Option<Arc<AtomicBool>>,
    stop_poll: Duration,
    clock: C,
}

impl<C: Clock> TriggeredLoopBuilder<C> {
    /// The deadline: with no trigger this long after the last tick's start, the loop ticks
    /// anyway and counts a deadline miss. Required.
    pub fn timeout(mut self, timeout: Duration) -> Self {
        self.timeout = Some(timeout);
        self
    }

    /// Real-time setup applied on the thread that runs the loop (default off).
    pub fn realtime(mut self, rt: RtConfig) -> Self {
        self.rt = rt;
        self
    }

    /// Ticks the percentiles in [`LoopHealth`] are taken over (default [`DEFAULT_WINDOW`]).
    pub fn stats_window(mut self, ticks: usize) -> Self {
        self.window = ticks;
        self
    }

    /// How often [`TriggeredLoop::run_with_health`] hands out a [`LoopHealth`] (default 1 s).
    pub fn health_interval(mut self, interval: Duration) -> Self {
        self.health_interval = interval;
        self
    }

    /// Execution time above which a tick counts as an overrun (default: the timeout).
    pub fn exec_budget(mut self, budget: Duration) -> Self {
        self.exec_budget = Some(budget);
        self
    }

    /// Share an existing stop flag instead of a new one.
    pub fn stop_flag(mut self, flag: Arc<AtomicBool>) -> Self {
        self.stop = Some(flag);
        self
    }

    /// Longest single wait between two looks at the stop flag (default 10 ms).
    pub fn stop_poll(mut self, poll: Duration) -> Self {
        self.stop_poll = poll;
        self
    }

    /// Use another clock (tests use a fake one).
    pub fn clock<C2: Clock>(self, clock: C2) -> TriggeredLoopBuilder<C2> {
        TriggeredLoopBuilder {
            timeout: self.timeout,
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
    pub fn build(self) -> Result<TriggeredLoop<C>, BuildError> {
        let timeout = self.timeout.ok_or(BuildError::NoRate)?;
        let timeout_ns = match duration_ns(timeout) {
            Some(ns) if ns > 0 => ns,
            _ => return Err(BuildError::InvalidPeriod { period: timeout }),
        };
        if self.window == 0 {
            return Err(BuildError::EmptyWindow);
        }
        self.rt.validate()?;
        Ok(TriggeredLoop {
            timeout_ns,
            rt: self.rt,
            stats: LoopStats::new(self.window),
            health_interval_ns: duration_ns(self.health_interval).unwrap_or(u64::MAX).max(1),
            budget_ns: self
                .exec_budget
                .map_or(timeout_ns, |b| duration_ns(b).unwrap_or(u64::MAX)),
            stop: self
                .stop
                .unwrap_or_else(|| Arc::new(AtomicBool::new(false))),
            stop_poll_ns: duration_ns(self.stop_poll).unwrap_or(u64::MAX).max(1),
            clock: self.clock,
        })
    }
}

/// A loop that ticks when its trigger fires, and at the latest one timeout after its last
/// tick; see the [module docs](self).
#[derive(Debug)]
pub struct TriggeredLoop<C = MonotonicClock> {
    timeout_ns: u64,
    rt: RtConfig,
    stats: LoopStats,
    health_interval_ns: u64,
    budget_ns: u64,
    stop: Arc<AtomicBool>,
    stop_poll_ns: u64,
    clock: C,
}

impl TriggeredLoop<MonotonicClock> {
    /// A builder on the real clock, with no real-time setup, a 1000-tick window and a 1 s
    /// health interval. Set a [`timeout`](TriggeredLoopBuilder::timeout) before
    /// [`build`](TriggeredLoopBuilder::build).
    ///
    /// ```
    /// use std::time::Duration;
    /// use valhil_core::rtloop::{BuildError, TriggeredLoop};
    /// let lp = TriggeredLoop::builder().timeout(Duration::from_millis(20)).build().unwrap();
    /// assert_eq!(lp.timeout_ns(), 20_000_000);
    /// assert_eq!(TriggeredLoop::builder().build().unwrap_err(), BuildError::NoRate);
    /// ```
    pub fn builder() -> TriggeredLoopBuilder<MonotonicClock> {
        TriggeredLoopBuilder {
            timeout: None,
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

impl<C: Clock> TriggeredLoop<C> {
    /// The timeout (ns).
    pub fn timeout_ns(&self) -> u64 {
        self.timeout_ns
    }

    /// The stop flag: set it (from any thread) to end the loop within one stop-poll
    /// interval.
    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.stop)
    }

    /// Runs until `tick` returns [`ControlFlow::Break`] or the stop flag is set: `wait` is
    /// called with at most what is left until the deadline (and at most the stop-poll
    /// interval) until it reports [`Wake::Fired`] or the deadline passes; then `tick` runs.
    pub fn run<W, F>(&mut self, wait: W, tick: F) -> Result<RunReport, LoopError>
    where
        W: FnMut(Duration) -> Wake,
        F: FnMut(&Tick) -> ControlFlow<()>,
    {
        self.run_with_health(wait, tick, |_| {})
    }

    /// As [`run`](Self::run), and calls `on_health` every health interval (after a tick).
    pub fn run_with_health<W, F, H>(
        &mut self,
        mut wait: W,
        mut tick: F,
        mut on_health: H,
    ) -> Result<RunReport, LoopError>
    where
        W: FnMut(Duration) -> Wake,
        F: FnMut(&Tick) -> ControlFlow<()>,
        H: FnMut(&LoopHealth),
    {
        let realtime: RtApplied = self.rt.apply()?;
        self.stats.reset();
        let timeout = self.timeout_ns;
        let start = self.clock.now_ns();
        let mut last_wake = start;
        let mut next_health = start.saturating_add(self.health_interval_ns);
        let stopped_by = 'run: loop {
            let deadline = last_wake.saturating_add(timeout);
            let fired = loop {
                if self.stop.load(Ordering::Acquire) {
                    break 'run StopCause::StopFlag;
                }
                let now = self.clock.now_ns();
                if now >= deadline {
                    break None;
                }
                let slice = (deadline - now).min(self.stop_poll_ns);
                if let Wake::Fired(stamp) = wait(Duration::from_nanos(slice)) {
                    break Some(stamp);
                }
            };
            let wake = self.clock.now_ns();
            let t = Tick {
                index: self.stats.ticks,
                seq: self.stats.ticks,
                deadline_ns: fired.unwrap_or(deadline),
                wake_ns: wake,
                skipped: 0,
                period_ns: timeout,
                start_ns: start,
            };
            let flow = tick(&t);
            let end = self.clock.now_ns();
            let exec = end.saturating_sub(wake);
            self.stats.record(wake, t.jitter_ns(), exec);
            if fired.is_none() {
                self.stats.deadline_misses += 1;
            }
            if exec > self.budget_ns {
                self.stats.overruns += 1;
            }
            last_wake = wake;
            if flow.is_break() {
                break StopCause::Closure;
            }
            if end >= next_health {
                on_health(&self.stats.health(timeout));
                next_health = end.saturating_add(self.health_interval_ns);
            }
        };
        Ok(RunReport {
            health: self.stats.health(timeout),
            stopped_by,
            realtime,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;
    use std::rc::Rc;

    /// A clock that moves only when told (shared with the wait closure).
    #[derive(Clone, Default)]
    struct Fake(Rc<Cell<u64>>);
    impl Clock for Fake {
        fn now_ns(&self) -> u64 {
            self.0.get()
        }
        fn sleep_until(&self, deadline_ns: u64) {
            self.0.set(self.0.get().max(deadline_ns));
        }
    }

    fn looped(timeout_ms: u64, clock: &Fake) -> TriggeredLoop<Fake> {
        TriggeredLoop::builder()
            .timeout(Duration::from_millis(timeout_ms))
            .stop_poll(Duration::from_secs(3600))
            .clock(clock.clone())
            .build()
            .unwrap()
    }

    /// Triggers at given times: each tick starts when its trigger fires, `deadline_ns` is the
    /// trigger's stamp (so jitter is trigger-to-start latency), and none counts as a miss.
    #[test]
    fn each_trigger_starts_one_tick_with_its_stamp() {
        let clock = Fake::default();
        let mut lp = looped(20, &clock);
        // Triggers 5 ms apart, each noticed 30 us after its stamp.
        let mut next = 0u64;
        let c = clock.clone();
        let mut ticks = Vec::new();
        let report = lp
            .run(
                |_timeout| {
                    next += 5_000_000;
                    c.0.set(next + 30_000);
                    Wake::Fired(next)
                },
                |t| {
                    ticks.push(*t);
                    if t.seq == 9 {
                        ControlFlow::Break(())
                    } else {
                        ControlFlow::Continue(())
                    }
                },
            )
            .unwrap();
        assert_eq!(ticks.len(), 10);
        for (i, t) in ticks.iter().enumerate() {
            assert_eq!(t.deadline_ns, 5_000_000 * (i as u64 + 1));
            assert_eq!(t.jitter_ns(), 30_000);
            assert_eq!((t.index, t.seq, t.skipped), (i as u64, i as u64, 0));
        }
        assert_eq!(report.health.deadline_misses, 0);
        assert_eq!(report.health.jitter_median_ns, 30_000);
        assert_eq!(report.health.period_ns, 20_000_000);
    }

    /// With no trigger, the loop ticks once per timeout, each tick a miss whose deadline is
    /// one timeout after the last tick's start; the waits are bounded by the deadline.
    #[test]
    fn without_a_trigger_it_ticks_on_its_deadline_and_counts_misses() {
        let clock = Fake::default();
        let mut lp = looped(20, &clock);
        let c = clock.clone();
        let mut longest_wait = Duration::ZERO;
        let mut deadlines = Vec::new();
        let report = lp
            .run(
                |timeout| {
                    longest_wait = longest_wait.max(timeout);
                    c.0.set(c.0.get() + u64::try_from(timeout.as_nanos()).unwrap());
                    Wake::Nothing
                },
                |t| {
                    deadlines.push(t.deadline_ns);
                    if t.seq == 4 {
                        ControlFlow::Break(())
                    } else {
                        ControlFlow::Continue(())
                    }
                },
            )
            .unwrap();
        assert_eq!(
            deadlines,
            [20, 40, 60, 80, 100].map(|ms| ms * 1_000_000).to_vec()
        );
        assert_eq!(report.health.deadline_misses, 5);
        assert_eq!(longest_wait, Duration::from_millis(20));
    }

    /// A wait that wakes for nothing (a frame that is no trigger) is called again with what is
    /// left of the timeout, and a trigger after two such wakes still starts the tick.
    #[test]
    fn spurious_wakes_wait_again_for_the_rest_of_the_timeout() {
        let clock = Fake::default();
        let mut lp = looped(20, &clock);
        let c = clock.clone();
        let mut calls = Vec::new();
        let mut n = 0;
        let report = lp
            .run(
                |timeout| {
                    calls.push(timeout);
                    n += 1;
                    c.0.set(c.0.get() + 3_000_000);
                    if n % 3 == 0 {
                        Wake::Fired(c.0.get())
                    } else {
                        Wake::Nothing
                    }
                },
                |t| {
                    if t.seq == 1 {
                        ControlFlow::Break(())
                    } else {
                        ControlFlow::Continue(())
                    }
                },
            )
            .unwrap();
        assert_eq!(
            &calls[..3],
            &[20, 17, 14].map(Duration::from_millis),
            "{calls:?}"
        );
        assert_eq!(report.health.ticks, 2);
        assert_eq!(report.health.deadline_misses, 0);
    }

    #[test]
    fn the_stop_flag_ends_the_wait() {
        let clock = Fake::default();
        let mut lp = looped(20, &clock);
        let stop = lp.stop_flag();
        let mut waits = 0;
        let report = lp
            .run(
                |_| {
                    waits += 1;
                    stop.store(true, Ordering::Release);
                    Wake::Nothing
                },
                |_| ControlFlow::Continue(()),
            )
            .unwrap();
        assert_eq!((waits, report.stopped_by), (1, StopCause::StopFlag));
        assert_eq!(report.health.ticks, 0);
    }

    #[test]
    fn a_zero_timeout_is_refused() {
        let e = TriggeredLoop::builder()
            .timeout(Duration::ZERO)
            .build()
            .unwrap_err();
        assert!(matches!(e, BuildError::InvalidPeriod { .. }), "{e}");
    }
}
