//! Optional real-time setup of the loop thread: `SCHED_FIFO`, CPU affinity, `mlockall`.
//!
//! Everything is off by default. Each requested step that the OS refuses becomes an
//! [`RtFailure`]: a warning the caller prints when [`RtConfig::strict`] is false, or the
//! error that stops the loop from starting when it is true. A malformed request (a priority
//! outside the OS's `SCHED_FIFO` range, a CPU index past `CPU_SETSIZE`) is always an error,
//! whatever `strict` says: it is a mistake in the configuration, not a missing privilege.

use std::fmt;

use serde::{Deserialize, Serialize};

/// Real-time settings for the thread that runs a loop. Off by default.
///
/// Scheduling policy and affinity are per thread on Linux: [`RtConfig::apply`] changes the
/// *calling* thread, and [`FixedRateLoop::run`](super::FixedRateLoop::run) applies it on the
/// thread that runs the loop. `mlockall` is process-wide.
///
/// ```
/// use valhil_core::rtloop::RtConfig;
/// let rt: RtConfig = toml::from_str("sched_fifo_priority = 80\ncpu_affinity = [1]\n").unwrap();
/// assert_eq!(rt.sched_fifo_priority, Some(80));
/// assert!(!rt.mlockall && !rt.strict);
/// assert!(toml::from_str::<RtConfig>("priority = 80\n").is_err());
/// ```
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RtConfig {
    /// Run the loop thread under `SCHED_FIFO` at this priority (Linux: 1..=99). `None`: keep
    /// the default scheduler.
    pub sched_fifo_priority: Option<u8>,
    /// Pin the loop thread to these CPUs (indices as in `/proc/cpuinfo`). Empty: no pinning.
    pub cpu_affinity: Vec<usize>,
    /// Set the loop thread's timer slack (`prctl(PR_SET_TIMERSLACK)`, ns; at least 1, as 0
    /// would mean "reset to the default"). Linux lets a normal thread's timed sleeps end up
    /// to 50 µs late by default so that wake-ups coalesce; `SCHED_FIFO` threads get no slack
    /// anyway. `None`: keep the default.
    pub timer_slack_ns: Option<u64>,
    /// Lock all current and future pages of the process in memory
    /// (`mlockall(MCL_CURRENT | MCL_FUTURE)`).
    pub mlockall: bool,
    /// Refuse to start when any requested step fails, instead of warning and running without it.
    pub strict: bool,
}

/// One real-time setup step.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub enum RtStep {
    /// `sched_setscheduler(SCHED_FIFO, priority)` on the calling thread.
    SchedFifo {
        /// The requested priority.
        priority: u8,
    },
    /// `sched_setaffinity` of the calling thread to these CPUs.
    CpuAffinity {
        /// The requested CPUs.
        cpus: Vec<usize>,
    },
    /// `prctl(PR_SET_TIMERSLACK, ns)` on the calling thread.
    TimerSlack {
        /// The requested slack (ns).
        ns: u64,
    },
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
    Mlockall,
}

impl fmt::Display for RtStep {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RtStep::SchedFifo { priority } => write!(f, "SCHED_FIFO priority {priority}"),
            RtStep::CpuAffinity { cpus } => write!(f, "CPU affinity {cpus:?}"),
            RtStep::TimerSlack { ns } => write!(f, "timer slack {ns} ns"),
            RtStep::Mlockall => write!(f, "mlockall(MCL_CURRENT|MCL_FUTURE)"),
        }
    }
}

/// Why the OS refused a step, from its `errno`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum RtFailureKind {
    /// `EPERM`: the process lacks the privilege (`CAP_SYS_NICE` / an `rtprio` limit for
    /// `SCHED_FIFO`, `CAP_IPC_LOCK` / `RLIMIT_MEMLOCK` for `mlockall`), or a cgroup forbids it.
    PermissionDenied,
    /// `EINVAL`: e.g. none of the requested CPUs is online or allowed to this process.
    Invalid,
    /// `ENOMEM` / `EAGAIN`: not enough lockable memory for `mlockall`.
    OutOfMemory,
    /// Any other `errno`.
    Other,
}

/// A real-time step the OS refused: a warning, or the error under [`RtConfig::strict`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct RtFailure {
    /// The step that failed.
    pub step: RtStep,
    /// The `errno` the OS returned.
    pub errno: i32,
    /// `errno` sorted into what it means here.
    pub kind: RtFailureKind,
}

impl RtFailure {
    /// Maps an `errno` from `step` to a failure. This is the one place that decides what an
    /// `errno` means, so it is public and tested directly (this machine runs as root and
    /// cannot be made to see `EPERM` on demand).
    ///
    /// ```
    /// use valhil_core::rtloop::{RtFailure, RtFailureKind, RtStep};
    /// let f = RtFailure::from_errno(RtStep::SchedFifo { priority: 80 }, libc::EPERM);
    /// assert_eq!(f.kind, RtFailureKind::PermissionDenied);
    /// assert!(f.to_string().contains("SCHED_FIFO priority 80"));
    /// ```
    pub fn from_errno(step: RtStep, errno: i32) -> Self {
        let kind = match errno {
            libc::EPERM => RtFailureKind::PermissionDenied,
            libc::EINVAL => RtFailureKind::Invalid,
            libc::ENOMEM | libc::EAGAIN => RtFailureKind::OutOfMemory,
            _ => RtFailureKind::Other,
        };
        Self { step, errno, kind }
    }

    fn hint(&self) -> &'static str {
        match (&self.kind, &self.step) {
            (RtFailureKind::PermissionDenied, RtStep::SchedFifo { .. }) => {
                "needs CAP_SYS_NICE or an rtprio limit (limits.conf), and RT bandwidth in its cgroup"
            }
            (RtFailureKind::PermissionDenied, RtStep::Mlockall) => {
                "needs CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK"
            }
            (RtFailureKind::PermissionDenied, RtStep::CpuAffinity { .. }) => {
                "the process may not change its affinity (cgroup cpuset?)"
            }
            (RtFailureKind::PermissionDenied, RtStep::TimerSlack { .. }) => {
                "the process may not change its timer slack"
            }
            (RtFailureKind::Invalid, RtStep::CpuAffinity { .. }) => {
                "none of these CPUs is online or in this process's cpuset"
            }
            (RtFailureKind::Invalid, _) => "the OS rejected the arguments",
            (RtFailureKind::OutOfMemory, _) => "not enough lockable memory (RLIMIT_MEMLOCK)",
            (RtFailureKind::Other, _) => "unexpected error",
        }
    }
}

impl fmt::Display for RtFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let err = std::io::Error::from_raw_os_error(self.errno);
        write!(f, "{} failed: {err}; {}", self.step, self.hint())
    }
}

/// An error from the real-time setup.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RtError {
    /// The priority is outside the OS's `SCHED_FIFO` range.
    #[error("SCHED_FIFO priority {priority} is out of range {min}..={max}")]
    PriorityOutOfRange {
        /// The requested priority.
        priority: u8,
        /// `sched_get_priority_min(SCHED_FIFO)`.
        min: i32,
        /// `sched_get_priority_max(SCHED_FIFO)`.
        max: i32,
    },
    /// A timer slack of 0 (which `prctl` would read as "reset to the default").
    #[error("timer slack must be at least 1 ns (0 would reset it to the default)")]
    ZeroTimerSlack,
    /// A CPU index does not fit in a `cpu_set_t`.
    #[error(
        "CPU {cpu} is out of range: a cpu_set_t holds CPUs 0..{}",
        libc::CPU_SETSIZE
    )]
    CpuOutOfRange {
        /// The requested CPU.
        cpu: usize,
    },
    /// Under [`RtConfig::strict`], a step the OS refused.
    #[error("real-time setup refused (strict): {0}")]
    Refused(RtFailure),
}

/// What [`RtConfig::apply`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct RtApplied {
    /// Steps that took effect.
    pub applied: Vec<RtStep>,
    /// Steps the OS refused (only when not strict): print these.
    pub warnings: Vec<RtFailure>,
}

fn errno() -> i32 {
    std::io::Error::last_os_error().raw_os_error().unwrap_or(0)
}

impl RtConfig {
    /// True when nothing is requested.
    pub fn is_off(&self) -> bool {
        self.sched_fifo_priority.is_none()
            && self.cpu_affinity.is_empty()
            && self.timer_slack_ns.is_none()
            && !self.mlockall
    }

    /// Checks the request without changing anything: priority within the OS's `SCHED_FIFO`
    /// range, CPUs within `CPU_SETSIZE`, timer slack not 0.
    pub fn validate(&self) -> Result<(), RtError> {
        if let Some(priority) = self.sched_fifo_priority {
            // SAFETY: plain syscalls without pointers.
            let (min, max) = unsafe {
                (
                    libc::sched_get_priority_min(libc::SCHED_FIFO),
                    libc::sched_get_priority_max(libc::SCHED_FIFO),
                )
            };
            if i32::from(priority) < min || i32::from(priority) > max {
                return Err(RtError::PriorityOutOfRange { priority, min, max });
            }
        }
        if self.timer_slack_ns == Some(0) {
            return Err(RtError::ZeroTimerSlack);
        }
        let setsize = usize::try_from(libc::CPU_SETSIZE).unwrap_or(1024);
        if let Some(&cpu) = self.cpu_affinity.iter().find(|&&c| c >= setsize) {
            return Err(RtError::CpuOutOfRange { cpu });
        }
        Ok(())
    }

    /// Applies the request to the calling thread (affinity, `SCHED_FIFO`, timer slack, then
    /// the process-wide `mlockall`). A step the OS refuses is a warning in the result, each also
    /// printed to stderr, or, when [`strict`](Self::strict), the error (steps already applied
    /// stay applied).
    ///
    /// ```
    /// use valhil_core::rtloop::RtConfig;
    /// let off = RtConfig::default().apply().unwrap();
    /// assert!(off.applied.is_empty() && off.warnings.is_empty());
    /// let bad = RtConfig { sched_fifo_priority: Some(0), ..RtConfig::default() };
    /// assert!(bad.apply().unwrap_err().to_string().contains("out of range"));
    /// ```
    pub fn apply(&self) -> Result<RtApplied, RtError> {
        self.validate()?;
        let mut out = RtApplied::default();
        let mut outcome = |step: RtStep, rc: Result<(), i32>| -> Result<(), RtError> {
            match rc {
                Ok(()) => {
                    out.applied.push(step);
                    Ok(())
                }
                Err(e) => {
                    let failure = RtFailure::from_errno(step, e);
                    if self.strict {
                        Err(RtError::Refused(failure))
                    } else {
                        eprintln!("valhil: warning: {failure}; running without it");
                        out.warnings.push(failure);
                        Ok(())
                    }
                }
            }
        };
        if !self.cpu_affinity.is_empty() {
            outcome(
                RtStep::CpuAffinity {
                    cpus: self.cpu_affinity.clone(),
                },
                set_affinity(&self.cpu_affinity),
            )?;
        }
        if let Some(priority) = self.sched_fifo_priority {
            outcome(RtStep::SchedFifo { priority }, set_fifo(priority))?;
        }
        if let Some(ns) = self.timer_slack_ns {
            outcome(RtStep::TimerSlack { ns }, set_timer_slack(ns))?;
        }
        if self.mlockall {
            // SAFETY: plain syscall without pointers.
            let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
            outcome(
                RtStep::Mlockall,
                if rc == 0 { Ok(()) } else { Err(errno()) },
            )?;
        }
        Ok(out)
    }
}

fn set_affinity(cpus: &[usize]) -> Result<(), i32> {
    // SAFETY: cpu_set_t is plain data; CPU_ZERO/CPU_SET only write inside it, and the indices
    // were checked against CPU_SETSIZE by `validate`.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_ZERO(&mut set);
        for &cpu in cpus {
            libc::CPU_SET(cpu, &mut set);
        }
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0 {
            Ok(())
        } else {
            Err(errno())
        }
    }
}

fn set_fifo(priority: u8) -> Result<(), i32> {
    let param = libc::sched_param {
        sched_priority: i32::from(priority),
    };
    // SAFETY: `param` outlives the call; pid 0 is the calling thread.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc == 0 { Ok(()) } else { Err(errno()) }
}

fn set_timer_slack(ns: u64) -> Result<(), i32> {
    let ns = libc::c_ulong::try_from(ns).map_err(|_| libc::EINVAL)?;
    // SAFETY: PR_SET_TIMERSLACK takes its value by value.
    let rc = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, ns, 0, 0, 0) };
    if rc == 0 { Ok(()) } else { Err(errno()) }
}

/// The calling thread's timer slack (`prctl(PR_GET_TIMERSLACK)`, ns).
pub fn current_timer_slack_ns() -> std::io::Result<u64> {
    // SAFETY: PR_GET_TIMERSLACK takes no pointer.
    let rc = unsafe { libc::prctl(libc::PR_GET_TIMERSLACK, 0, 0, 0, 0) };
    if rc < 0 {
        Err(std::io::Error::last_os_error())
    } else {
        Ok(rc as u64)
    }
}

/// The CPUs the calling thread may run on (`sched_getaffinity`), ascending.
pub fn current_affinity() -> std::io::Result<Vec<usize>> {
    // SAFETY: cpu_set_t is plain data, filled by the kernel; CPU_ISSET reads inside it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return Err(std::io::Error::last_os_error());
        }
        let n = usize::try_from(libc::CPU_SETSIZE).unwrap_or(1024);
        Ok((0..n).filter(|&c| libc::CPU_ISSET(c, &set)).collect())
    }
}

/// The calling thread's scheduling policy and priority (`sched_getscheduler`,
/// `sched_getparam`), e.g. `(libc::SCHED_FIFO, 80)`.
pub fn current_scheduler() -> std::io::Result<(i32, i32)> {
    // SAFETY: `param` is written by the kernel; pid 0 is the calling thread.
    unsafe {
        let policy = libc::sched_getscheduler(0);
        if policy < 0 {
            return Err(std::io::Error::last_os_error());
        }
        let mut param = libc::sched_param { sched_priority: 0 };
        if libc::sched_getparam(0, &mut param) != 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok((policy, param.sched_priority))
    }
}

/// The real-time state of the calling thread (and its process's memory lock) as the kernel
/// reports it: what a node says it runs under, whatever was asked for.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct KernelRt {
    /// `sched_getscheduler` of the thread (`libc::SCHED_OTHER`, `libc::SCHED_FIFO`, ...; -1
    /// when the query failed).
    pub policy: i32,
    /// `sched_getparam` priority of the thread (0 under `SCHED_OTHER`).
    pub priority: i32,
    /// `sched_getaffinity` of the thread, ascending.
    pub cpus: Vec<usize>,
    /// Memory locked in the process (`VmLck` of `/proc/self/status`, kB); `None` when it
    /// could not be read.
    pub locked_kb: Option<u64>,
}

impl KernelRt {
    /// Reads it for the calling thread.
    pub fn of_this_thread() -> Self {
        let (policy, priority) = current_scheduler().unwrap_or((-1, 0));
        let locked_kb = std::fs::read_to_string("/proc/self/status")
            .ok()
            .and_then(|s| {
                s.lines()
                    .find_map(|l| l.strip_prefix("VmLck:"))
                    .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            });
        Self {
            policy,
            priority,
            cpus: current_affinity().unwrap_or_default(),
            locked_kb,
        }
    }

    /// Whether the process's memory is locked (`VmLck` non-zero, as after `mlockall`).
    pub fn mlocked(&self) -> bool {
        self.locked_kb.is_some_and(|kb| kb > 0)
    }

    /// The CPUs 0..=63 as a bit mask (bit i for CPU i), as carried in a health sample.
    pub fn affinity_mask(&self) -> u64 {
        self.cpus
            .iter()
            .filter(|&&c| c < 64)
            .fold(0u64, |m, &c| m | (1u64 << c))
    }

    /// E.g. `SCHED_FIFO 10, CPUs [0, 1], mlockall off`.
    pub fn describe(&self) -> String {
        let prio = if self.policy == libc::SCHED_FIFO || self.policy == libc::SCHED_RR {
            format!(" {}", self.priority)
        } else {
            String::new()
        };
        format!(
            "{}{prio}, CPUs {:?}, mlockall {}",
            sched_policy_name(self.policy),
            self.cpus,
            if self.mlocked() { "on" } else { "off" }
        )
    }
}

/// The name of a scheduling policy as `sched_getscheduler` returns it (`SCHED_FIFO`, ...).
pub fn sched_policy_name(policy: i32) -> &'static str {
    match policy {
        libc::SCHED_OTHER => "SCHED_OTHER",
        libc::SCHED_FIFO => "SCHED_FIFO",
        libc::SCHED_RR => "SCHED_RR",
        libc::SCHED_BATCH => "SCHED_BATCH",
        libc::SCHED_IDLE => "SCHED_IDLE",
        6 => "SCHED_DEADLINE",
        _ => "unknown",
    }
}

/// The CPUs of a [`KernelRt::affinity_mask`], ascending.
pub fn cpus_of_mask(mask: u64) -> Vec<usize> {
    (0..64).filter(|&c| mask & (1u64 << c) != 0).collect()
}
