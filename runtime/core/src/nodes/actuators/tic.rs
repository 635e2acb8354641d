//! The actuators' Tic boards: a thread of their own at 100 Hz, so serial waits never stall
//! the actuators loop. The loop sees them through [`TicLink`]: a snapshot of what the boards
//! last reported, and the targets it sets.

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::{Context, Result};
use valhil_drivers::tic::driver::{TicDriver, TicDriverConfig};
use valhil_drivers::tic::transport::{SharedPort, open_serial};

use crate::config::Config;
use crate::nodes::tic_thread_priority;
use crate::rtloop::{FixedRateLoop, KernelRt, MissPolicy, RtConfig};

/// What the Tic boards last reported, as the actuators loop sees it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TicSnapshot {
    /// The targets the loop set last (m).
    pub targets_m: [f64; 4],
    /// The arm lengths the boards report (m).
    pub measured_m: [f64; 4],
    /// Each board's operation state (10: normal).
    pub operation_state: [u8; 4],
    /// Each board's error status bits.
    pub error_bits: [u32; 4],
    /// Consecutive failed exchanges per board.
    pub failures: [u32; 4],
    /// A board reports an error or stopped answering ([`TIC_FAILURES_FOR_FAULT`]).
    pub faulted: [bool; 4],
}

/// The actuators loop's link to the Tic boards; [`TicThread`] in a process, a test double in
/// a test.
pub trait TicLink {
    /// What the boards last reported.
    fn snapshot(&self) -> TicSnapshot;
    /// Sets the arm targets (m) the boards are to move to.
    fn set_targets_m(&mut self, targets_m: [f64; 4]);
    /// A message the link has for the event log (the Tic thread's real-time setup), once.
    fn take_report(&mut self) -> Option<String> {
        None
    }
    /// Stops the link (the arms go to neutral) and reports how it ended.
    fn shutdown(&mut self) -> Result<()> {
        Ok(())
    }
}

/// Consecutive failed Tic exchanges that count as a fault.
pub const TIC_FAILURES_FOR_FAULT: u32 = 5;

/// A set target also resets the Tic's command timeout (1 s by default), so each board's target
/// is sent when it changes and at least this often (ns).
const TIC_RESEND_NS: u64 = 200_000_000;

/// When to send each board its target: when it changed, and when it was last sent
/// [`TIC_RESEND_NS`] ago or longer. Timed on the loop clock, not counted in grid slots: under
/// [`MissPolicy::Skip`] a late loop skips slots, and a resend keyed on every 20th slot could be
/// skipped for longer than the command timeout (it was, under the VM's emulated CPU: the
/// boards timed out, entered safe start, and the failsafe stopped the flight).
#[derive(Debug, Clone, Copy)]
struct TargetResend {
    sent_m: [f64; 4],
    sent_ns: [Option<u64>; 4],
}

impl TargetResend {
    fn new() -> Self {
        Self {
            sent_m: [f64::NAN; 4],
            sent_ns: [None; 4],
        }
    }

    /// Whether board `i` should be sent `target_m` at `now_ns`.
    fn due(&self, i: usize, target_m: f64, now_ns: u64) -> bool {
        target_m.is_finite()
            && (self.sent_ns[i].is_none_or(|t| now_ns.saturating_sub(t) >= TIC_RESEND_NS)
                || (target_m - self.sent_m[i]).abs() > 1e-5)
    }

    /// Board `i` was sent `target_m` at `now_ns`.
    fn sent(&mut self, i: usize, target_m: f64, now_ns: u64) {
        self.sent_m[i] = target_m;
        self.sent_ns[i] = Some(now_ns);
    }
}

/// Sets up the Tic boards: a driver per board, energized, out of safe start, with the
/// stepper limits set, and a status read answered (a few tries, as a loaded machine can miss
/// one response). The error names the arm.
fn tic_init(
    ports: Vec<SharedPort<serialport::TTYPort>>,
    configs: Vec<TicDriverConfig>,
    max_speed_m_s: f64,
    max_accel_m_s2: f64,
) -> Result<Vec<TicDriver<SharedPort<serialport::TTYPort>>>> {
    let mut drivers = Vec::new();
    for (i, (port, c)) in ports.into_iter().zip(configs).enumerate() {
        let arm = i + 1;
        let fail =
            |e: valhil_drivers::tic::TicError| anyhow::anyhow!("Tic board of arm {arm}: {e}");
        let mut d = TicDriver::new(port, c).map_err(fail)?;
        d.energize_and_exit_safe_start().map_err(fail)?;
        if max_speed_m_s.is_finite() {
            d.set_max_speed_m_s(max_speed_m_s)
                .map_err(fail)
                .context("config key plant.stepper.max_speed_m_s")?;
        }
        if max_accel_m_s2.is_finite() {
            d.set_max_accel_m_s2(max_accel_m_s2)
                .map_err(fail)
                .context("config key plant.stepper.max_accel_m_s2")?;
            d.set_max_decel_m_s2(max_accel_m_s2)
                .map_err(fail)
                .context("config key plant.stepper.max_accel_m_s2")?;
        }
        let mut answered = d.read_status().map(|_| ());
        for _ in 1..TIC_FAILURES_FOR_FAULT {
            if answered.is_ok() {
                break;
            }
            answered = d.read_status().map(|_| ());
        }
        answered
            .map_err(fail)
            .context("the board does not answer")?;
        drivers.push(d);
    }
    Ok(drivers)
}

#[allow(clippy::too_many_arguments)]
fn tic_thread(
    ports: Vec<SharedPort<serialport::TTYPort>>,
    configs: Vec<TicDriverConfig>,
    max_speed_m_s: f64,
    max_accel_m_s2: f64,
    shared: Arc<Mutex<TicSnapshot>>,
    stop: Arc<AtomicBool>,
    rt: RtConfig,
    rt_report: std::sync::mpsc::Sender<String>,
    neutral_m: f64,
    started: std::sync::mpsc::SyncSender<std::result::Result<(), String>>,
) -> Result<()> {
    // It inherited the actuators loop's scheduling; set its own (see `tic_thread_priority`).
    if rt.sched_fifo_priority.is_some()
        && let Err(e) = rt
            .apply()
            .context("config key `run.realtime.actuators` (the Tic thread)")
    {
        let _ = started.send(Err(format!("{e:#}")));
        return Err(e);
    }
    let _ = rt_report.send(KernelRt::of_this_thread().describe());
    // The set-up's outcome goes to the actuators node before its loop starts: a board that
    // cannot be set up is a start failure of the node, never a silently dead thread.
    let mut drivers = match tic_init(ports, configs, max_speed_m_s, max_accel_m_s2) {
        Ok(d) => {
            let _ = started.send(Ok(()));
            d
        }
        Err(e) => {
            let _ = started.send(Err(format!("{e:#}")));
            return Err(e);
        }
    };
    let mut lp = FixedRateLoop::builder()
        .rate_hz(100.0)
        .miss_policy(MissPolicy::Skip)
        .stop_flag(stop)
        .build()?;
    let mut resend = TargetResend::new();
    lp.run(|tick| {
        let targets = shared.lock().map(|s| s.targets_m).unwrap_or([f64::NAN; 4]);
        for (i, d) in drivers.iter_mut().enumerate().take(4) {
            if resend.due(i, targets[i], tick.wake_ns) && d.set_target_arm_m(targets[i]).is_ok() {
                resend.sent(i, targets[i], tick.wake_ns);
            }
        }
        // Read one board per tick, so each board is read at 25 Hz: its position three
        // times out of four, its status the fourth.
        let n = drivers.len().max(1) as u64;
        let i = (tick.index % n) as usize;
        let status_round = (tick.index / n).is_multiple_of(4);
        if let Some(d) = drivers.get_mut(i) {
            let ok = if status_round {
                d.read_status().map(|st| {
                    if let Ok(mut s) = shared.lock() {
                        s.operation_state[i] = st.operation_state.to_u8();
                        s.error_bits[i] = st.error_status.0;
                        if st.error_status.0 != 0 && !s.faulted[i] {
                            eprintln!(
                                "[actuators] Error: Tic board of arm {}: error status {} (errors occurred: {})",
                                i + 1,
                                st.error_status.names().join(", "),
                                st.errors_occurred.names().join(", ")
                            );
                        }
                        s.faulted[i] = st.error_status.0 != 0;
                    }
                })
            } else {
                d.read_arm_m().map(|m| {
                    if let Ok(mut s) = shared.lock() {
                        s.measured_m[i] = m;
                    }
                })
            };
            if let Ok(mut s) = shared.lock() {
                match ok {
                    Ok(()) => s.failures[i] = 0,
                    Err(e) => {
                        s.failures[i] += 1;
                        if s.failures[i] >= TIC_FAILURES_FOR_FAULT && !s.faulted[i] {
                            eprintln!(
                                "[actuators] Error: Tic board of arm {}: {} failed exchanges in a row, the last: {e}",
                                i + 1,
                                s.failures[i]
                            );
                            s.faulted[i] = true;
                        }
                    }
                }
            }
        }
        ControlFlow::Continue(())
    })?;
    // Stopped (Ctrl-C, SIGTERM, the supervisor gone): leave the arms at neutral.
    for d in &mut drivers {
        let _ = d.set_target_arm_m(neutral_m);
    }
    Ok(())
}

/// The Tic boards of a process: a thread that sets them up, then sends the targets and reads
/// the boards at 100 Hz; or, for the standard airframe, no thread (the arms stay at neutral).
pub struct TicThread {
    shared: Arc<Mutex<TicSnapshot>>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<Result<()>>>,
    report: Option<std::sync::mpsc::Receiver<String>>,
}

impl TicThread {
    /// No boards: the snapshot reports the arms at `neutral_m`.
    pub fn idle(neutral_m: f64) -> Self {
        Self {
            shared: Arc::new(Mutex::new(TicSnapshot {
                targets_m: [neutral_m; 4],
                measured_m: [neutral_m; 4],
                ..TicSnapshot::default()
            })),
            stop: Arc::new(AtomicBool::new(false)),
            handle: None,
            report: None,
        }
    }

    /// Opens `port_paths` (one shared line or one per arm, `run.tic.ports` resolved), starts the
    /// thread with the priority of [`tic_thread_priority`] and waits, bounded, until every
    /// board is set up; an error names what failed.
    pub fn spawn(cfg: &Config, port_paths: &[String], neutral_m: f64) -> Result<Self> {
        let tic = &cfg.run.tic;
        let mut link = Self::idle(neutral_m);
        let mut opened = Vec::new();
        for p in port_paths {
            let port = open_serial(p, tic.baud)
                .with_context(|| format!("opening Tic port {p} (config key run.tic.ports)"))?;
            opened.push(SharedPort::new(port));
        }
        anyhow::ensure!(
            matches!(opened.len(), 1 | 4),
            "config key run.tic.ports: give one port or four, got {}",
            opened.len()
        );
        let ports: Vec<SharedPort<serialport::TTYPort>> = (0..4)
            .map(|i| opened[if opened.len() == 4 { i } else { 0 }].clone())
            .collect();
        let configs = cfg.run.tic_driver_configs(&cfg.plant);
        let (sh, st) = (link.shared.clone(), link.stop.clone());
        let (vmax, amax) = (
            cfg.plant.stepper.max_speed_m_s,
            cfg.plant.stepper.max_accel_m_s2,
        );
        let tic_rt = RtConfig {
            sched_fifo_priority: tic_thread_priority(&cfg.run.realtime.actuators),
            strict: cfg.run.realtime.actuators.strict,
            ..RtConfig::default()
        };
        let (rt_tx, rt_rx) = std::sync::mpsc::channel::<String>();
        let (started_tx, started_rx) = std::sync::mpsc::sync_channel(1);
        let handle = std::thread::spawn(move || {
            tic_thread(
                ports, configs, vmax, amax, sh, st, tic_rt, rt_tx, neutral_m, started_tx,
            )
        });
        link.report = Some(rt_rx);
        // Wait for the boards before the loop starts. Bounded: each exchange of the set-up
        // waits at most run.tic.response_timeout_ms (<= 10 s by its range).
        let per_board_ms = tic
            .response_timeout_ms
            .saturating_mul(u64::from(TIC_FAILURES_FOR_FAULT) + 1);
        let wait = Duration::from_millis(per_board_ms.saturating_mul(4)) + Duration::from_secs(5);
        match started_rx.recv_timeout(wait) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                let _ = handle.join();
                anyhow::bail!("the Tic boards failed to start: {e}");
            }
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                let _ = handle.join();
                anyhow::bail!("the Tic boards failed to start: the Tic thread panicked");
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                // Dropping `link` sets its stop flag: the thread ends when its exchange does.
                anyhow::bail!(
                    "the Tic boards failed to start: no outcome within {} s",
                    wait.as_secs()
                );
            }
        }
        link.handle = Some(handle);
        Ok(link)
    }
}

impl TicLink for TicThread {
    fn snapshot(&self) -> TicSnapshot {
        self.shared.lock().map(|s| *s).unwrap_or_default()
    }

    fn set_targets_m(&mut self, targets_m: [f64; 4]) {
        if let Ok(mut s) = self.shared.lock() {
            s.targets_m = targets_m;
        }
    }

    fn take_report(&mut self) -> Option<String> {
        self.report.as_ref()?.try_recv().ok()
    }

    fn shutdown(&mut self) -> Result<()> {
        self.stop.store(true, Ordering::SeqCst);
        match self.handle.take().map(JoinHandle::join) {
            None => Ok(()),
            Some(Ok(r)) => r,
            Some(Err(_)) => anyhow::bail!("the Tic thread panicked"),
        }
    }
}

impl Drop for TicThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A late 100 Hz loop that skips slots so that it never runs a multiple of 20 still sends
    /// an unchanged target at least every `TIC_RESEND_NS`, well inside the Tic's 1 s command
    /// timeout; a changed target goes out at once; a NaN target never.
    #[test]
    fn tic_targets_are_resent_on_time_not_on_slots() {
        let period_ns = 10_000_000;
        let mut r = TargetResend::new();
        let mut sends = Vec::new();
        // Slots 1, 4, 7, ...: every third slot, none a multiple of 20 before slot 40.
        for index in (1..40u64).step_by(3) {
            let now = index * period_ns;
            if r.due(0, 0.2, now) {
                r.sent(0, 0.2, now);
                sends.push(index);
            }
        }
        assert_eq!(sends, [1, 22]);
        let now = 40 * period_ns;
        assert!(!r.due(0, 0.2, now));
        assert!(r.due(0, 0.21, now));
        assert!(!r.due(1, f64::NAN, now));
        assert!(r.due(1, 0.2, now));
    }
}
