//! What ties a node to the `valhil run` that started it: the supervisor's death stops the node,
//! and only the control node the supervisor started may command the actuators.
//!
//! `valhil run` starts each node with environment variables that say it is supervised
//! ([`SUPERVISOR_PID_ENV`]) and, for control and the actuators, how commands are authenticated.
//! Nodes started otherwise (systemd units, a shell) have none of them and run as before: they
//! do not watch a parent, and their actuators accept every command.
//!
//! - **Supervisor death.** A supervised node asks the kernel for `SIGTERM` when its parent dies
//!   (`PR_SET_PDEATHSIG`; the supervisor also sets it before `exec`), checks at once that its
//!   parent is still the supervisor (the supervisor may have died before the request), and
//!   watches `getppid()` every [`PARENT_POLL`] as a second line. Any of the three sets the
//!   node's stop flag: its loop ends as on Ctrl-C, and the actuators send zero rotor commands
//!   and neutral arms before they exit.
//! - **Command authentication.** The supervisor draws a secret per run and hands it to the
//!   actuators only ([`COMMAND_SECRET_ENV`]). Each control node it starts gets an incarnation
//!   number (1, 2, ... per restart) and the token [`incarnation_token`] of it
//!   ([`CONTROL_INCARNATION_ENV`], [`CONTROL_TOKEN_ENV`]), and stamps both into every
//!   [`ActuatorCommand`]. The actuators ([`CommandGuard`]) pass a command only when its token
//!   matches its incarnation and the incarnation is not older than the newest seen, so a
//!   restarted control node is accepted without telling the actuators anything, and a control
//!   node started by hand beside the run (`valhil node control --prefix P`) is refused,
//!   counted and logged. This guards against mistakes (a second control node, an old one
//!   coming back), not against a hostile process of the same user, which can read the
//!   supervisor's environment.

use std::hash::{DefaultHasher, Hash, Hasher};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result};

use crate::ipc::samples::ActuatorCommand;

/// Set by `valhil run` on every node it starts: the supervisor's pid.
pub const SUPERVISOR_PID_ENV: &str = "VALHIL_SUPERVISOR_PID";
/// Set by `valhil run` on the actuators node only: the run's command secret (decimal `u64`).
pub const COMMAND_SECRET_ENV: &str = "VALHIL_COMMAND_SECRET";
/// Set by `valhil run` on the control node only: its incarnation (1 for the first start).
pub const CONTROL_INCARNATION_ENV: &str = "VALHIL_CONTROL_INCARNATION";
/// Set by `valhil run` on the control node only: the token of its incarnation.
pub const CONTROL_TOKEN_ENV: &str = "VALHIL_CONTROL_TOKEN";
/// How often a supervised node checks that its parent is still the supervisor.
pub const PARENT_POLL: Duration = Duration::from_millis(50);

/// The token of control incarnation `incarnation` under the run's `secret` (SipHash of both;
/// every process of a run is the same `valhil` binary, so all agree on it).
pub fn incarnation_token(secret: u64, incarnation: u64) -> u64 {
    let mut h = DefaultHasher::new();
    (b"valhil-control", secret, incarnation).hash(&mut h);
    // 0 is what an unauthenticated publisher sends: never a valid token.
    h.finish().max(1)
}

/// A fresh secret for a run: 8 bytes of `/dev/urandom`, or, failing that, a hash of the time
/// and the pid.
pub fn new_secret() -> u64 {
    use std::io::Read;
    let mut b = [0u8; 8];
    if std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut b))
        .is_ok()
    {
        return u64::from_ne_bytes(b);
    }
    let mut h = DefaultHasher::new();
    (std::time::SystemTime::now(), std::process::id()).hash(&mut h);
    h.finish()
}

fn env_u64(name: &str) -> Result<Option<u64>> {
    match std::env::var(name) {
        Ok(v) => v
            .parse::<u64>()
            .map(Some)
            .with_context(|| format!("environment variable {name}={v:?}: not an unsigned integer")),
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(e) => Err(e).with_context(|| format!("environment variable {name}")),
    }
}

/// When this process was started by `valhil run` ([`SUPERVISOR_PID_ENV`]): has the kernel send
/// it `SIGTERM` when the supervisor dies, fails when the supervisor is already gone, and starts a
/// thread that sets `stop` as soon as the parent is no longer the supervisor. Returns the
/// supervisor's pid, or `None` for an unsupervised node (nothing is done).
pub fn watch_supervisor(stop: Arc<AtomicBool>) -> Result<Option<i32>> {
    let Some(pid) = env_u64(SUPERVISOR_PID_ENV)? else {
        return Ok(None);
    };
    let pid = i32::try_from(pid)
        .with_context(|| format!("environment variable {SUPERVISOR_PID_ENV}={pid}: not a pid"))?;
    // SAFETY: prctl(2) with PR_SET_PDEATHSIG and a signal number has no memory effects.
    let r = unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong) };
    anyhow::ensure!(
        r == 0,
        "prctl(PR_SET_PDEATHSIG): {}",
        std::io::Error::last_os_error()
    );
    // SAFETY: getppid(2) cannot fail and has no memory effects.
    let parent = unsafe { libc::getppid() };
    anyhow::ensure!(
        parent == pid,
        "started by the supervisor pid {pid} ({SUPERVISOR_PID_ENV}), which is gone (parent now {parent}): not starting"
    );
    std::thread::Builder::new()
        .name("valhil-parent-watch".into())
        .spawn(move || {
            while !stop.load(Ordering::SeqCst) {
                // SAFETY: as above.
                let now = unsafe { libc::getppid() };
                if now != pid {
                    eprintln!("valhil node: the supervisor (pid {pid}) is gone: stopping");
                    stop.store(true, Ordering::SeqCst);
                    break;
                }
                std::thread::sleep(PARENT_POLL);
            }
        })
        .context("starting the supervisor watch thread")?;
    Ok(Some(pid))
}

/// The incarnation and token a supervised control node stamps into its commands; `(0, 0)`
/// when it was not started by `valhil run`.
pub fn control_identity_from_env() -> Result<(u64, u64)> {
    match (
        env_u64(CONTROL_INCARNATION_ENV)?,
        env_u64(CONTROL_TOKEN_ENV)?,
    ) {
        (Some(i), Some(t)) => Ok((i, t)),
        (None, None) => Ok((0, 0)),
        _ => {
            anyhow::bail!("{CONTROL_INCARNATION_ENV} and {CONTROL_TOKEN_ENV} must be set together")
        }
    }
}

/// The actuators' check of where a command comes from (see the [module docs](self)).
#[derive(Debug, Clone)]
pub struct CommandGuard {
    secret: Option<u64>,
    newest_incarnation: u64,
    refused: u64,
    last_refused_sequence: Option<u64>,
    reported: u64,
}

impl CommandGuard {
    /// A guard that checks tokens under `secret`; `None` passes every command (a node not
    /// started by `valhil run`).
    pub fn new(secret: Option<u64>) -> Self {
        Self {
            secret,
            newest_incarnation: 0,
            refused: 0,
            last_refused_sequence: None,
            reported: 0,
        }
    }

    /// The guard of this process: the secret from [`COMMAND_SECRET_ENV`], if set.
    pub fn from_env() -> Result<Self> {
        Ok(Self::new(env_u64(COMMAND_SECRET_ENV)?))
    }

    /// The secret commands are checked under (journaled, so that a replay checks them alike).
    pub fn secret(&self) -> Option<u64> {
        self.secret
    }

    /// Whether commands are checked at all.
    pub fn checks(&self) -> bool {
        self.secret.is_some()
    }

    /// True when `c` may reach the actuators; a refused command is counted once per sequence
    /// number.
    pub fn admits(&mut self, c: &ActuatorCommand) -> bool {
        let Some(secret) = self.secret else {
            return true;
        };
        let ok = c.incarnation >= self.newest_incarnation
            && c.incarnation > 0
            && c.incarnation_token == incarnation_token(secret, c.incarnation);
        if ok {
            self.newest_incarnation = c.incarnation;
        } else if self.last_refused_sequence != Some(c.sequence) {
            self.last_refused_sequence = Some(c.sequence);
            self.refused += 1;
        }
        ok
    }

    /// Commands refused so far.
    pub fn refused(&self) -> u64 {
        self.refused
    }

    /// The number of refused commands when there are refusals not yet reported, and marks
    /// them reported (the caller logs an event).
    pub fn take_unreported(&mut self) -> Option<u64> {
        (self.refused > self.reported).then(|| {
            self.reported = self.refused;
            self.refused
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd(seq: u64, incarnation: u64, token: u64) -> ActuatorCommand {
        ActuatorCommand {
            sequence: seq,
            incarnation,
            incarnation_token: token,
            ..ActuatorCommand::default()
        }
    }

    #[test]
    fn only_the_supervisors_incarnations_pass() {
        let s = 0x1234_5678_9abc_def0;
        let mut g = CommandGuard::new(Some(s));
        assert!(g.admits(&cmd(1, 1, incarnation_token(s, 1))));
        // A foreign publisher: no token, a guessed one, another run's secret.
        assert!(!g.admits(&cmd(1, 0, 0)));
        assert!(!g.admits(&cmd(2, 1, 12345)));
        assert!(!g.admits(&cmd(3, 2, incarnation_token(s ^ 1, 2))));
        assert_eq!(g.refused(), 3);
        assert_eq!(g.take_unreported(), Some(3));
        assert_eq!(g.take_unreported(), None);
        // The same refused sample seen twice counts once.
        assert!(!g.admits(&cmd(3, 2, 0)));
        assert_eq!(g.refused(), 3);
        // A restarted control node is accepted, and the old incarnation no longer.
        assert!(g.admits(&cmd(1, 2, incarnation_token(s, 2))));
        assert!(!g.admits(&cmd(9, 1, incarnation_token(s, 1))));
        assert_eq!(g.take_unreported(), Some(4));
    }

    #[test]
    fn an_unsupervised_guard_passes_everything() {
        let mut g = CommandGuard::new(None);
        assert!(!g.checks());
        assert!(g.admits(&cmd(1, 0, 0)));
        assert_eq!(g.refused(), 0);
    }
}
