//! The fixed-rate loop: schedule, miss policies, stop flag and statistics on a fake clock
//! (exact, deterministic), one short real run, and the real-time setup. No test asserts a
//! time.

use std::cell::RefCell;
use std::ops::ControlFlow;
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use valhil_core::rtloop::{
    BuildError, Clock, FixedRateLoop, LoopError, LoopHealth, LoopStats, MissPolicy, MonotonicClock,
    RtConfig, RtError, RtFailure, RtFailureKind, RtStep, StopCause, Tick, current_affinity,
    current_scheduler, current_timer_slack_ns, monotonic_now_ns, monotonic_sleep_until,
    nearest_rank,
};

const MS: u64 = 1_000_000;

/// A clock that only moves when told: `sleep_until` jumps to the target plus a scripted
/// wake latency; the tick closure advances it to simulate work.
#[derive(Clone, Default)]
struct FakeClock(Rc<RefCell<FakeState>>);

#[derive(Default)]
struct FakeState {
    now: u64,
    /// Every `sleep_until` target, in order.
    sleeps: Vec<u64>,
    /// Wake latency for the n-th sleep (cycled); empty: none.
    latency: Vec<u64>,
    /// Called with the number of sleeps so far, after each sleep.
    on_sleep: Option<Box<dyn FnMut(usize)>>,
}

impl FakeClock {
    fn at(now: u64) -> Self {
        let c = Self::default();
        c.0.borrow_mut().now = now;
        c
    }
    fn with_latency(self, latency: Vec<u64>) -> Self {
        self.0.borrow_mut().latency = latency;
        self
    }
    fn advance(&self, ns: u64) {
        self.0.borrow_mut().now += ns;
    }
    fn sleeps(&self) -> Vec<u64> {
        self.0.borrow().sleeps.clone()
    }
}

impl Clock for FakeClock {
    fn now_ns(&self) -> u64 {
        self.0.borrow().now
    }
    fn sleep_until(&self, deadline_ns: u64) {
        let mut s = self.0.borrow_mut();
        let n = s.sleeps.len();
        let lat = if s.latency.is_empty() {
            0
        } else {
            s.latency[n % s.latency.len()]
        };
        s.now = s.now.max(deadline_ns) + lat;
        s.sleeps.push(deadline_ns);
        let count = s.sleeps.len();
        if let Some(mut hook) = s.on_sleep.take() {
            drop(s);
            hook(count);
            self.0.borrow_mut().on_sleep = Some(hook);
        }
    }
}

fn fake_loop(clock: &FakeClock, policy: MissPolicy) -> FixedRateLoop<FakeClock> {
    FixedRateLoop::builder()
        .rate_hz(1000.0)
        .miss_policy(policy)
        .clock(clock.clone())
        .build()
        .expect("valid loop")
}

/// Runs `n` ticks, recording each; `work(tick)` is how long the tick takes (ns).
fn run_ticks(
    lp: &mut FixedRateLoop<FakeClock>,
    n: u64,
    work: impl Fn(&Tick) -> u64,
) -> (Result<valhil_core::rtloop::RunReport, LoopError>, Vec<Tick>) {
    let clock = lp.clock().clone();
    let mut ticks = Vec::new();
    let r = lp.run(|t| {
        ticks.push(*t);
        clock.advance(work(t));
        if t.seq + 1 == n {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    });
    (r, ticks)
}

#[test]
fn deadlines_are_on_the_start_plus_k_period_grid() {
    // Wake latency and execution time vary; a loop that slept relative to its wake time
    // would drift by their sum, one on the grid never does.
    let clock = FakeClock::at(123_456_789).with_latency(vec![0, 7_000, 13, 250_000, 999]);
    let mut lp = FixedRateLoop::builder()
        .rate_hz(300.0)
        .clock(clock.clone())
        .build()
        .expect("valid");
    let period = lp.period_ns();
    assert_eq!(period, 3_333_333);
    let (r, ticks) = run_ticks(&mut lp, 10_000, |t| (t.index % 11) * 100_000);
    let report = r.expect("no miss");
    let start = 123_456_789 + period;
    assert_eq!(ticks.len(), 10_000);
    for (k, t) in ticks.iter().enumerate() {
        let k = k as u64;
        assert_eq!((t.index, t.seq, t.skipped), (k, k, 0));
        assert_eq!(t.start_ns, start);
        assert_eq!(t.deadline_ns, start + k * period);
        assert!(t.wake_ns >= t.deadline_ns);
    }
    // Every sleep targets a grid deadline exactly, one per tick.
    let sleeps = clock.sleeps();
    let grid: Vec<u64> = (0..10_000).map(|k| start + k * period).collect();
    assert_eq!(sleeps, grid);
    assert_eq!(report.health.deadline_misses, 0);
    assert_eq!(report.stopped_by, StopCause::Closure);
}

#[test]
fn rate_1000_hz_has_an_exact_integer_period_and_measures_exactly_1000_hz() {
    let clock = FakeClock::at(5);
    let mut lp = fake_loop(&clock, MissPolicy::Count);
    assert_eq!(lp.period_ns(), MS);
    let (r, _) = run_ticks(&mut lp, 60_001, |_| 1_000);
    let h = r.expect("ok").health;
    assert_eq!(h.ticks, 60_001);
    assert_eq!(h.measured_rate_hz, 1000.0);
}

#[test]
fn skip_realigns_to_the_grid_and_counts_skipped_slots() {
    let clock = FakeClock::at(0);
    let mut lp = fake_loop(&clock, MissPolicy::Skip);
    // Tick 3 wakes at start + 3 ms and runs 3.5 ms: slots 4, 5 and 6 have passed.
    let (r, ticks) = run_ticks(&mut lp, 8, |t| if t.index == 3 { 3_500_000 } else { 0 });
    let h = r.expect("skip does not fail").health;
    let start = ticks[0].start_ns;
    let idx: Vec<u64> = ticks.iter().map(|t| t.index).collect();
    assert_eq!(idx, [0, 1, 2, 3, 7, 8, 9, 10]);
    assert_eq!(ticks[4].skipped, 3);
    assert_eq!(ticks[4].seq, 4);
    assert!(ticks.iter().all(|t| t.deadline_ns == start + t.index * MS));
    assert_eq!((h.skipped, h.deadline_misses, h.ticks), (3, 1, 8));
    // It slept to slot 7, not to 4.
    assert!(clock.sleeps().contains(&(start + 7 * MS)));
    assert!(!clock.sleeps().contains(&(start + 4 * MS)));
}

#[test]
fn skip_ending_exactly_on_a_deadline_runs_that_slot() {
    let clock = FakeClock::at(0);
    let mut lp = fake_loop(&clock, MissPolicy::Skip);
    // Tick 1 wakes at start + 1 ms and ends exactly at start + 3 ms: slot 3 is now, not past.
    let (r, ticks) = run_ticks(&mut lp, 4, |t| if t.index == 1 { 2 * MS } else { 0 });
    let idx: Vec<u64> = ticks.iter().map(|t| t.index).collect();
    assert_eq!(idx, [0, 1, 3, 4]);
    assert_eq!(ticks[2].skipped, 1);
    assert_eq!(ticks[2].wake_ns, ticks[2].deadline_ns);
    assert_eq!(r.expect("ok").health.skipped, 1);
}

#[test]
fn count_catches_up_without_sleeping_and_keeps_every_slot() {
    let clock = FakeClock::at(0);
    let mut lp = fake_loop(&clock, MissPolicy::Count);
    let (r, ticks) = run_ticks(&mut lp, 9, |t| if t.index == 3 { 3_500_000 } else { 0 });
    let h = r.expect("count does not fail").health;
    let start = ticks[0].start_ns;
    let idx: Vec<u64> = ticks.iter().map(|t| t.index).collect();
    assert_eq!(idx, (0..9).collect::<Vec<_>>());
    // Slots 4..=6 run at once when tick 3 ends, each still at its own deadline.
    for t in &ticks[4..=6] {
        assert_eq!(t.deadline_ns, start + t.index * MS);
        assert_eq!(t.wake_ns, start + 6_500_000);
    }
    assert_eq!(ticks[7].wake_ns, start + 7 * MS);
    let sleeps = clock.sleeps();
    for k in 4..=6 {
        assert!(!sleeps.contains(&(start + k * MS)));
    }
    assert!(sleeps.contains(&(start + 7 * MS)));
    // Ticks 3, 4 and 5 each ended after the next deadline; 6 ended before 7's.
    assert_eq!((h.deadline_misses, h.skipped, h.ticks), (3, 0, 9));
    assert_eq!(h.jitter_max_all_ns, 2_500_000);
}

#[test]
fn fault_returns_an_error_naming_the_tick_and_how_late() {
    let clock = FakeClock::at(0);
    let mut lp = fake_loop(&clock, MissPolicy::Fault);
    let (r, ticks) = run_ticks(&mut lp, 100, |t| if t.index == 3 { 3_500_000 } else { 0 });
    let start = ticks[0].start_ns;
    let err = r.expect_err("fault");
    assert_eq!(
        err,
        LoopError::DeadlineMissed {
            tick: 3,
            deadline_ns: start + 4 * MS,
            late_ns: 2_500_000,
            period_ns: MS,
        }
    );
    let msg = err.to_string();
    assert!(
        msg.contains("tick 3") && msg.contains("2500000 ns"),
        "{msg}"
    );
    assert_eq!(ticks.len(), 4);
    assert_eq!(lp.health().deadline_misses, 1);
}

#[test]
fn a_tick_within_its_period_is_not_a_miss_under_fault() {
    let clock = FakeClock::at(0);
    let mut lp = fake_loop(&clock, MissPolicy::Fault);
    // Ends exactly on the next deadline: on time.
    let (r, _) = run_ticks(&mut lp, 50, |_| MS);
    let h = r.expect("no miss").health;
    assert_eq!((h.ticks, h.deadline_misses, h.overruns), (50, 0, 0));
}

#[test]
fn overruns_count_ticks_over_the_execution_budget() {
    let clock = FakeClock::at(0);
    let mut lp = FixedRateLoop::builder()
        .rate_hz(1000.0)
        .exec_budget(Duration::from_micros(300))
        .clock(clock.clone())
        .build()
        .expect("valid");
    let (r, _) = run_ticks(&mut lp, 20, |t| {
        if t.index % 5 == 0 { 400_000 } else { 300_000 }
    });
    let h = r.expect("ok").health;
    assert_eq!((h.overruns, h.deadline_misses), (4, 0));
}

#[test]
fn stop_flag_set_during_a_tick_ends_the_loop_before_the_next() {
    let clock = FakeClock::at(0);
    let mut lp = fake_loop(&clock, MissPolicy::Count);
    let stop = lp.stop_flag();
    let r = lp
        .run(|t| {
            if t.seq == 4 {
                stop.store(true, Ordering::Relaxed);
            }
            assert!(t.seq < 5, "ran past the stop");
            ControlFlow::Continue(())
        })
        .expect("ok");
    assert_eq!((r.stopped_by, r.health.ticks), (StopCause::StopFlag, 5));
    // It did not sleep toward tick 5.
    assert_eq!(clock.sleeps().len(), 5);
}

#[test]
fn a_stop_flag_already_set_runs_no_tick() {
    let clock = FakeClock::at(0);
    let flag = Arc::new(AtomicBool::new(true));
    let mut lp = FixedRateLoop::builder()
        .rate_hz(1000.0)
        .stop_flag(Arc::clone(&flag))
        .clock(clock.clone())
        .build()
        .expect("valid");
    // Breaks after 10 ticks as a safety net, so that an ignored flag fails instead of hanging.
    let r = lp
        .run(|t| {
            if t.seq == 9 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
        .expect("ok");
    assert_eq!((r.stopped_by, r.health.ticks), (StopCause::StopFlag, 0));
    assert!(clock.sleeps().is_empty());
}

#[test]
fn a_long_sleep_is_sliced_so_the_stop_flag_is_seen_promptly() {
    // Period 1 s, stop poll 10 ms: the wait for tick 1 sleeps in 10 ms slices, and a flag set
    // during the third slice ends the loop before tick 1 runs.
    let clock = FakeClock::at(0);
    let mut lp = FixedRateLoop::builder()
        .period(Duration::from_secs(1))
        .stop_poll(Duration::from_millis(10))
        .clock(clock.clone())
        .build()
        .expect("valid");
    let stop = lp.stop_flag();
    let mut ran = 0;
    let r = {
        clock.0.borrow_mut().on_sleep = Some(Box::new(move |n| {
            // Sleeps: 100 slices of 10 ms to reach tick 0, then tick 1's.
            if n == 103 {
                stop.store(true, Ordering::Relaxed);
            }
        }));
        lp.run(|_| {
            ran += 1;
            // Safety net: an ignored flag fails the test instead of hanging it.
            if ran == 5 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
        .expect("ok")
    };
    assert_eq!((r.stopped_by, ran), (StopCause::StopFlag, 1));
    let sleeps = clock.sleeps();
    assert_eq!(sleeps.len(), 103);
    // Each slice is 10 ms after the previous wake; the 100th lands on tick 0's deadline.
    let start = 1_000_000_000;
    assert_eq!(sleeps[99], start);
    assert_eq!(
        &sleeps[100..],
        [start + 10 * MS, start + 20 * MS, start + 30 * MS]
    );
    assert!(sleeps.windows(2).all(|w| w[1] - w[0] <= 10 * MS));
}

#[test]
fn stop_flag_from_another_thread_ends_a_real_loop() {
    let mut lp = FixedRateLoop::builder()
        .rate_hz(1000.0)
        .build()
        .expect("valid");
    let stop = lp.stop_flag();
    let (tx, rx) = std::sync::mpsc::channel::<()>();
    let stopper = std::thread::spawn(move || {
        if rx.recv().is_ok() {
            stop.store(true, Ordering::Release);
        }
    });
    let mut sent = false;
    let r = lp
        .run(|t| {
            if t.seq == 10 && !sent {
                sent = tx.send(()).is_ok();
            }
            // A safety net so that a broken stop fails the test instead of hanging it.
            if t.seq == 60_000 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
        .expect("ok");
    stopper.join().expect("stopper");
    assert_eq!(r.stopped_by, StopCause::StopFlag);
    assert!(r.health.ticks > 10);
}

#[test]
fn window_statistics_are_exact_nearest_rank() {
    let mut s = LoopStats::new(100);
    // 1..=100 in a scrambled order (37 is coprime to 100).
    for i in 0..100u64 {
        let v = (i * 37) % 100 + 1;
        s.record(i * MS, v as i64, 1000 + v);
    }
    let h = s.health(MS);
    assert_eq!(
        (
            h.jitter_min_ns,
            h.jitter_median_ns,
            h.jitter_p99_ns,
            h.jitter_max_ns
        ),
        (1, 50, 99, 100)
    );
    assert_eq!(
        (
            h.exec_min_ns,
            h.exec_median_ns,
            h.exec_p99_ns,
            h.exec_max_ns
        ),
        (1001, 1050, 1099, 1100)
    );
    assert_eq!((h.ticks, h.window), (100, 100));
    assert_eq!(h.measured_rate_hz, 1000.0);

    // The window slides: only the last 10 of 1..=25 count; the all-time max stays.
    let mut s = LoopStats::new(10);
    for v in 1..=25u64 {
        s.record(v, 100 - v as i64, v);
    }
    let h = s.health(1);
    assert_eq!(
        (
            h.exec_min_ns,
            h.exec_median_ns,
            h.exec_p99_ns,
            h.exec_max_ns
        ),
        (16, 20, 25, 25)
    );
    assert_eq!((h.jitter_min_ns, h.jitter_max_ns), (75, 84));
    assert_eq!((h.jitter_max_all_ns, h.exec_max_all_ns), (99, 25));
    assert_eq!((h.ticks, h.window), (25, 10));

    let v: Vec<u32> = (1..=1000).collect();
    assert_eq!(nearest_rank(&v, 0.99), Some(990));
    assert_eq!(nearest_rank(&v, 0.5), Some(500));
    assert_eq!(nearest_rank(&v, 0.0), Some(1));
    // Rank ceil(0.99 * 70) = ceil(69.3) = 70, not the rounded 69.
    assert_eq!(nearest_rank(&v[..70], 0.99), Some(70));
    assert_eq!(nearest_rank(&v[..4], 0.5), Some(2));
    assert_eq!(nearest_rank::<u32>(&[], 0.5), None);
    assert_eq!(
        LoopStats::new(5).health(7),
        LoopHealth {
            period_ns: 7,
            ..LoopHealth::default()
        }
    );
}

#[test]
fn loop_health_reports_exact_jitter_and_exec_from_the_fake_clock() {
    // Wake latencies 0, 10, ..., 990 ns and exec 5 µs + latency: known distributions.
    let clock = FakeClock::at(0).with_latency((0..100).map(|i| i * 10).collect());
    let mut lp = FixedRateLoop::builder()
        .rate_hz(1000.0)
        .stats_window(100)
        .clock(clock.clone())
        .build()
        .expect("valid");
    let (r, _) = run_ticks(&mut lp, 100, |t| 5_000 + t.wake_ns - t.deadline_ns);
    let h = r.expect("ok").health;
    assert_eq!(
        (
            h.jitter_min_ns,
            h.jitter_median_ns,
            h.jitter_p99_ns,
            h.jitter_max_ns
        ),
        (0, 490, 980, 990)
    );
    assert_eq!(
        (
            h.exec_min_ns,
            h.exec_median_ns,
            h.exec_p99_ns,
            h.exec_max_ns
        ),
        (5_000, 5_490, 5_980, 5_990)
    );
    assert_eq!(h.period_ns, MS);
}

#[test]
fn health_is_handed_out_every_interval() {
    let clock = FakeClock::at(0);
    let mut lp = FixedRateLoop::builder()
        .rate_hz(1000.0)
        .health_interval(Duration::from_millis(10))
        .clock(clock.clone())
        .build()
        .expect("valid");
    let mut seen = Vec::new();
    let r = lp
        .run_with_health(
            |t| {
                if t.seq == 99 {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            },
            |h| seen.push(h.ticks),
        )
        .expect("ok");
    // Ticks 10, 20, ..., 90 end at or after start + 10 ms, + 20 ms, ...
    assert_eq!(seen, [11, 21, 31, 41, 51, 61, 71, 81, 91]);
    assert_eq!(r.health.ticks, 100);
}

#[test]
fn a_real_200_tick_run_at_1_khz_reports_200_ticks() {
    let mut lp = FixedRateLoop::builder()
        .rate_hz(1000.0)
        .miss_policy(MissPolicy::Count)
        .build()
        .expect("valid");
    let mut seen = Vec::new();
    let r = lp
        .run(|t| {
            seen.push(*t);
            if t.seq + 1 == 200 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
        .expect("ok");
    assert_eq!((r.health.ticks, r.health.window), (200, 200));
    assert_eq!(r.stopped_by, StopCause::Closure);
    assert_eq!(seen.len(), 200);
    for (k, t) in seen.iter().enumerate() {
        assert_eq!(t.index, k as u64);
        assert_eq!(t.deadline_ns, t.start_ns + k as u64 * MS);
        assert!(t.wake_ns >= t.deadline_ns, "woke early at tick {k}");
    }
}

#[test]
fn invalid_rates_and_windows_are_rejected() {
    for rate in [0.0, -1.0, f64::NAN, f64::INFINITY, 3e9] {
        let e = FixedRateLoop::builder().rate_hz(rate).build().unwrap_err();
        assert!(matches!(e, BuildError::InvalidRate { .. }), "{rate}: {e}");
    }
    let e = FixedRateLoop::builder()
        .period(Duration::ZERO)
        .build()
        .unwrap_err();
    assert!(matches!(e, BuildError::InvalidPeriod { .. }));
    let e = FixedRateLoop::builder()
        .rate_hz(100.0)
        .stats_window(0)
        .build()
        .unwrap_err();
    assert_eq!(e, BuildError::EmptyWindow);
    assert_eq!(
        FixedRateLoop::builder().build().unwrap_err(),
        BuildError::NoRate
    );
}

#[test]
fn rt_config_parses_defaults_off_and_rejects_unknown_keys() {
    let rt: RtConfig = toml::from_str("").expect("empty");
    assert_eq!(rt, RtConfig::default());
    assert!(rt.is_off());
    let rt: RtConfig = toml::from_str(
        "sched_fifo_priority = 80\ncpu_affinity = [0, 1]\ntimer_slack_ns = 1\nmlockall = true\nstrict = true\n",
    )
    .expect("full");
    assert_eq!(
        rt,
        RtConfig {
            sched_fifo_priority: Some(80),
            cpu_affinity: vec![0, 1],
            timer_slack_ns: Some(1),
            mlockall: true,
            strict: true
        }
    );
    let e = toml::from_str::<RtConfig>("sched_fifo_priority = 80\nmlock_all = true\n")
        .expect_err("unknown key");
    assert!(e.to_string().contains("mlock_all"), "{e}");
    assert!(toml::from_str::<RtConfig>("sched_fifo_priority = 300\n").is_err());
    let p: MissPolicy = serde_json::from_str("\"skip\"").expect("policy");
    assert_eq!(p, MissPolicy::Skip);
}

#[test]
fn eperm_maps_to_permission_denied_with_a_hint() {
    let f = RtFailure::from_errno(RtStep::SchedFifo { priority: 80 }, libc::EPERM);
    assert_eq!(f.kind, RtFailureKind::PermissionDenied);
    let msg = f.to_string();
    assert!(msg.contains("SCHED_FIFO priority 80"), "{msg}");
    assert!(msg.contains("CAP_SYS_NICE"), "{msg}");
    assert!(msg.contains("not permitted"), "{msg}");
    let f = RtFailure::from_errno(RtStep::Mlockall, libc::EPERM);
    assert!(f.to_string().contains("CAP_IPC_LOCK"));
    assert_eq!(
        RtFailure::from_errno(RtStep::Mlockall, libc::ENOMEM).kind,
        RtFailureKind::OutOfMemory
    );
    assert_eq!(
        RtFailure::from_errno(RtStep::CpuAffinity { cpus: vec![9] }, libc::EINVAL).kind,
        RtFailureKind::Invalid
    );
    // Under strict it is the error, and the error names the step.
    let e = RtError::Refused(RtFailure::from_errno(
        RtStep::SchedFifo { priority: 80 },
        libc::EPERM,
    ));
    assert!(e.to_string().contains("strict") && e.to_string().contains("SCHED_FIFO"));
}

#[test]
fn out_of_range_priority_and_cpu_are_errors_even_when_not_strict() {
    for p in [0u8, 100, 255] {
        let rt = RtConfig {
            sched_fifo_priority: Some(p),
            ..RtConfig::default()
        };
        let e = rt.apply().expect_err("out of range");
        assert!(
            matches!(e, RtError::PriorityOutOfRange { priority, min: 1, max: 99 } if priority == p),
            "{e}"
        );
        let e = FixedRateLoop::builder()
            .rate_hz(1000.0)
            .realtime(rt)
            .build()
            .unwrap_err();
        assert!(e.to_string().contains("out of range"), "{e}");
    }
    let rt = RtConfig {
        cpu_affinity: vec![0, 5000],
        ..RtConfig::default()
    };
    assert_eq!(rt.apply(), Err(RtError::CpuOutOfRange { cpu: 5000 }));
}

#[test]
fn affinity_to_cpu_0_takes_effect() {
    // Affinity is per thread: do it on a thread of its own.
    std::thread::spawn(|| {
        let rt = RtConfig {
            cpu_affinity: vec![0],
            ..RtConfig::default()
        };
        let applied = rt.apply().expect("apply");
        assert_eq!(applied.applied, [RtStep::CpuAffinity { cpus: vec![0] }]);
        assert!(applied.warnings.is_empty());
        assert_eq!(current_affinity().expect("getaffinity"), [0]);
    })
    .join()
    .expect("thread");
}

#[test]
fn timer_slack_takes_effect_and_zero_is_rejected() {
    std::thread::spawn(|| {
        let before = current_timer_slack_ns().expect("get slack");
        assert_ne!(before, 1);
        let rt = RtConfig {
            timer_slack_ns: Some(1),
            ..RtConfig::default()
        };
        let applied = rt.apply().expect("apply");
        assert_eq!(applied.applied, [RtStep::TimerSlack { ns: 1 }]);
        assert_eq!(current_timer_slack_ns().expect("get slack"), 1);
    })
    .join()
    .expect("thread");
    let zero = RtConfig {
        timer_slack_ns: Some(0),
        ..RtConfig::default()
    };
    assert_eq!(zero.apply(), Err(RtError::ZeroTimerSlack));
}

#[test]
fn mlockall_locks_the_process_memory() {
    let vm_lck_kb = || -> u64 {
        let status = std::fs::read_to_string("/proc/self/status").expect("status");
        status
            .lines()
            .find_map(|l| l.strip_prefix("VmLck:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .expect("VmLck line")
    };
    let rt = RtConfig {
        mlockall: true,
        ..RtConfig::default()
    };
    let applied = rt.apply().expect("not strict");
    if applied.warnings.is_empty() {
        assert_eq!(applied.applied, [RtStep::Mlockall]);
        assert!(vm_lck_kb() > 0);
    } else {
        assert!(applied.applied.is_empty());
    }
    // SAFETY: plain syscall; undoes the lock for the rest of the test process.
    assert_eq!(unsafe { libc::munlockall() }, 0);
}

#[test]
fn an_os_refusal_warns_unless_strict() {
    // CPU 1000 fits a cpu_set_t but is not online: sched_setaffinity says EINVAL.
    let offline = RtConfig {
        cpu_affinity: vec![1000],
        ..RtConfig::default()
    };
    std::thread::spawn(move || {
        let before = current_affinity().expect("getaffinity");
        let mut lp = FixedRateLoop::builder()
            .rate_hz(1000.0)
            .realtime(offline.clone())
            .build()
            .expect("valid request");
        let r = lp
            .run(|t| {
                if t.seq == 2 {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            })
            .expect("not strict: runs anyway");
        assert_eq!(r.health.ticks, 3);
        assert!(r.realtime.applied.is_empty());
        assert_eq!(r.realtime.warnings.len(), 1);
        assert_eq!(r.realtime.warnings[0].kind, RtFailureKind::Invalid);
        assert_eq!(current_affinity().expect("getaffinity"), before);

        let mut lp = FixedRateLoop::builder()
            .rate_hz(1000.0)
            .realtime(RtConfig {
                strict: true,
                ..offline
            })
            .build()
            .expect("valid request");
        let mut ran = false;
        let e = lp
            .run(|_| {
                ran = true;
                ControlFlow::Break(())
            })
            .expect_err("strict refuses to start");
        assert!(!ran);
        assert!(
            matches!(&e, LoopError::Realtime(RtError::Refused(f)) if f.errno == libc::EINVAL),
            "{e}"
        );
        assert!(e.to_string().contains("CPU affinity [1000]"), "{e}");
    })
    .join()
    .expect("thread");
}

#[test]
fn sched_fifo_takes_effect_on_the_loop_thread_or_warns() {
    std::thread::spawn(|| {
        let rt = RtConfig {
            sched_fifo_priority: Some(10),
            ..RtConfig::default()
        };
        let applied = rt.apply().expect("valid");
        let (policy, prio) = current_scheduler().expect("getscheduler");
        if applied.warnings.is_empty() {
            assert_eq!(applied.applied, [RtStep::SchedFifo { priority: 10 }]);
            assert_eq!((policy, prio), (libc::SCHED_FIFO, 10));
        } else {
            // Without the privilege: warned, and nothing changed.
            assert_eq!(applied.warnings[0].kind, RtFailureKind::PermissionDenied);
            assert_ne!(policy, libc::SCHED_FIFO);
        }
    })
    .join()
    .expect("thread");
}

static SIGNALS: AtomicU64 = AtomicU64::new(0);

extern "C" fn count_signal(_: libc::c_int) {
    SIGNALS.fetch_add(1, Ordering::Relaxed);
}

#[test]
fn sleep_until_retries_on_eintr_to_the_same_deadline() {
    // SAFETY: installs a handler that only bumps an atomic; no SA_RESTART, so each signal
    // makes clock_nanosleep return EINTR.
    unsafe {
        let mut sa: libc::sigaction = std::mem::zeroed();
        sa.sa_sigaction = count_signal as *const () as usize;
        libc::sigemptyset(&mut sa.sa_mask);
        assert_eq!(libc::sigaction(libc::SIGUSR1, &sa, std::ptr::null_mut()), 0);
    }
    let done = Arc::new(AtomicBool::new(false));
    let started = Arc::new(AtomicBool::new(false));
    let (d2, s2) = (Arc::clone(&done), Arc::clone(&started));
    let sleeper = std::thread::spawn(move || {
        let deadline = monotonic_now_ns() + 50 * MS;
        s2.store(true, Ordering::Release);
        let before = SIGNALS.load(Ordering::Relaxed);
        MonotonicClock.sleep_until(deadline);
        let woke = monotonic_now_ns();
        d2.store(true, Ordering::Release);
        (deadline, woke, SIGNALS.load(Ordering::Relaxed) - before)
    });
    use std::os::unix::thread::JoinHandleExt;
    let tid = sleeper.as_pthread_t();
    while !started.load(Ordering::Acquire) {
        std::hint::spin_loop();
    }
    while !done.load(Ordering::Acquire) {
        // SAFETY: the thread is alive until `done` is set, and SIGUSR1 has a handler.
        unsafe { libc::pthread_kill(tid, libc::SIGUSR1) };
        std::thread::yield_now();
    }
    let (deadline, woke, signals) = sleeper.join().expect("sleeper");
    assert!(signals > 0, "no signal reached the sleeper");
    assert!(woke >= deadline, "returned {} ns early", deadline - woke);
    // The free function behaves the same (it is what MonotonicClock calls).
    let d = monotonic_now_ns() + 1000;
    monotonic_sleep_until(d);
    assert!(monotonic_now_ns() >= d);
}
