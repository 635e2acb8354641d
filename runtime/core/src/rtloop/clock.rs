//! The loop's view of time: a monotonic clock in integer nanoseconds and an absolute sleep.
//!
//! The loop core is generic over [`Clock`], so its scheduling is unit-tested with a fake clock
//! that jumps exactly where it is told; [`MonotonicClock`] is the real one.

/// Monotonic time in nanoseconds and a sleep until an absolute time on the same clock.
pub trait Clock {
    /// Now, in nanoseconds since an arbitrary fixed origin. Never decreases.
    fn now_ns(&self) -> u64;
    /// Returns at or after `deadline_ns` (on [`now_ns`](Self::now_ns)'s scale); returns at
    /// once when it has passed. Must not return early because of a signal.
    fn sleep_until(&self, deadline_ns: u64);
}

/// `CLOCK_MONOTONIC`, read with `clock_gettime` and slept on with
/// `clock_nanosleep(TIMER_ABSTIME)`, retried to the same deadline on `EINTR`.
///
/// ```
/// use valhil_core::rtloop::{Clock, MonotonicClock};
/// let c = MonotonicClock;
/// let t0 = c.now_ns();
/// c.sleep_until(t0 + 100_000);
/// assert!(c.now_ns() >= t0 + 100_000);
/// ```
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

/// `CLOCK_MONOTONIC` now, in nanoseconds.
pub fn monotonic_now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    // Monotonic time is non-negative.
    (ts.tv_sec as u64) * 1_000_000_000 + ts.tv_nsec as u64
}

/// `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)` to `deadline_ns`, retried on `EINTR` to
/// the same deadline. Any other error (none is possible for a valid timespec) returns at once.
pub fn monotonic_sleep_until(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is valid for the call; the remainder pointer may be null with
        // TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        // clock_nanosleep returns the error number rather than setting errno.
        if rc != libc::EINTR {
            return;
        }
    }
}

impl Clock for MonotonicClock {
    #[inline]
    fn now_ns(&self) -> u64 {
        monotonic_now_ns()
    }

    #[inline]
    fn sleep_until(&self, deadline_ns: u64) {
        monotonic_sleep_until(deadline_ns);
    }
}

impl<C: Clock + ?Sized> Clock for &C {
    fn now_ns(&self) -> u64 {
        (**self).now_ns()
    }
    fn sleep_until(&self, deadline_ns: u64) {
        (**self).sleep_until(deadline_ns);
    }
}
