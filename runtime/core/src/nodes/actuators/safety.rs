//! Arming, the command watchdog and failsafe: the actuator node's safety state machine.
//!
//! - Actuators never send a non-zero rotor command unless armed.
//! - Arming is explicit (`valhil arm`, or `auto_arm = true` with a simulated plant on a virtual
//!   bus), and only when the [`pre_arm_check`] passes: every ESC reporting, a fresh state
//!   estimate computed from a fresh AHRS solution, every Tic board (VAL) ready and unfaulted,
//!   a total mass the rotors can lift.
//! - Only a command stamped at or after the arming instant passes ([`Safety::passes`]): arming
//!   never releases an older command, whatever its age.
//! - Rotor speeds sent are clamped to `0..=w_max` ([`Safety::with_max_rotor_speed`]).
//! - If no fresh command arrives within the watchdog timeout, or a device faults (a lost ESC,
//!   a Tic error), the node enters failsafe: rotors to zero, arms to neutral. It stays there,
//!   with the reason recorded, until it is re-armed.
//!
//! Pure logic: time comes in as monotonic nanoseconds, so every transition is testable.

use serde::Serialize;

/// Why the actuators are in failsafe.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FailsafeReason {
    /// No fresh actuator command within the watchdog timeout.
    CommandTimeout,
    /// An ESC's status is older than its timeout.
    EscLost {
        /// Motor 1..4.
        motor: u8,
    },
    /// A Tic board reported an error or stopped answering.
    TicFault {
        /// Arm 1..4.
        arm: u8,
    },
    /// Asked for by an operator (`valhil disarm` while flying counts as this).
    Operator,
}

impl FailsafeReason {
    /// A stable snake_case name (`command_timeout`, `esc_lost`, `tic_fault`, `operator`): the
    /// failsafe event says it in parentheses, and scenarios expect it
    /// (`expect.failsafe = "esc_lost"`).
    pub fn name(self) -> &'static str {
        match self {
            FailsafeReason::CommandTimeout => "command_timeout",
            FailsafeReason::EscLost { .. } => "esc_lost",
            FailsafeReason::TicFault { .. } => "tic_fault",
            FailsafeReason::Operator => "operator",
        }
    }

    /// A stable numeric code, for samples and logs.
    pub fn code(self) -> u32 {
        match self {
            FailsafeReason::CommandTimeout => 1,
            FailsafeReason::EscLost { motor } => 100 + u32::from(motor),
            FailsafeReason::TicFault { arm } => 200 + u32::from(arm),
            FailsafeReason::Operator => 300,
        }
    }
}

impl std::fmt::Display for FailsafeReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FailsafeReason::CommandTimeout => {
                write!(f, "no fresh actuator command within the watchdog timeout")
            }
            FailsafeReason::EscLost { motor } => {
                write!(f, "ESC of motor {motor} lost (status too old)")
            }
            FailsafeReason::TicFault { arm } => write!(f, "Tic board of arm {arm} faulted"),
            FailsafeReason::Operator => write!(f, "operator request"),
        }
    }
}

/// Where the state machine is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case", tag = "state")]
pub enum SafetyState {
    /// Not armed: rotors held at zero.
    Disarmed,
    /// Armed: commands pass through.
    Armed,
    /// Failsafe since `since_ns`, for `reason`; only re-arming leaves it.
    Failsafe {
        /// Why.
        reason: FailsafeReason,
        /// When it began (monotonic ns).
        since_ns: u64,
    },
}

/// A transition worth logging.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SafetyEvent {
    /// Became armed.
    Armed,
    /// Became disarmed.
    Disarmed,
    /// Entered failsafe.
    Failsafe(FailsafeReason),
}

/// Why an arming request is refused ([`pre_arm_check`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "reason")]
pub enum ArmRefusal {
    /// An ESC's status is missing or older than its timeout.
    EscLost {
        /// Motor 1..4.
        motor: u8,
    },
    /// No state estimate, or the newest is older than the limit.
    StateStale {
        /// Age of the newest estimate (ms); `None` when none has arrived.
        age_ms: Option<f64>,
        /// The limit (ms).
        limit_ms: f64,
    },
    /// The newest state estimate is fresh, but the AHRS solution it was computed from
    /// (its `source_timestamp_ns`) is older than `run.sensor_reader.ahrs_timeout_ms`: the
    /// control node would command nothing on it, and the watchdog would fail safe at once.
    AttitudeStale {
        /// Age of that AHRS solution (ms).
        age_ms: f64,
        /// The limit (ms).
        limit_ms: f64,
    },
    /// A Tic board reports an error or stopped answering.
    TicFaulted {
        /// Arm 1..4.
        arm: u8,
    },
    /// A Tic board has not reported the normal operation state (energized, out of safe start)
    /// yet.
    TicNotReady {
        /// Arm 1..4.
        arm: u8,
        /// The Tic operation state it last reported (10 is normal; 0 before any report).
        operation_state: u8,
    },
    /// The rotors cannot lift the total mass even at `w_max` (eq 13).
    TooHeavy {
        /// Vehicle plus payload (kg).
        mass_kg: f64,
        /// What four rotors lift at `w_max` (kg).
        max_kg: f64,
        /// `w_max` (rad/s).
        w_max_rad_s: f64,
    },
}

impl ArmRefusal {
    /// A stable numeric code per kind, for the event log.
    pub fn code(&self) -> u32 {
        match self {
            ArmRefusal::EscLost { motor } => 100 + u32::from(*motor),
            ArmRefusal::StateStale { .. } => 400,
            ArmRefusal::AttitudeStale { .. } => 401,
            ArmRefusal::TicFaulted { arm } => 200 + u32::from(*arm),
            ArmRefusal::TicNotReady { arm, .. } => 210 + u32::from(*arm),
            ArmRefusal::TooHeavy { .. } => 500,
        }
    }
}

impl std::fmt::Display for ArmRefusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ArmRefusal::EscLost { motor } => write!(f, "ESC of motor {motor} lost (no status)"),
            ArmRefusal::StateStale {
                age_ms: Some(a),
                limit_ms,
            } => write!(
                f,
                "state estimate stale ({a:.0} ms old, limit {limit_ms:.0} ms)"
            ),
            ArmRefusal::StateStale { age_ms: None, .. } => {
                write!(f, "state estimate stale (none received)")
            }
            ArmRefusal::AttitudeStale { age_ms, limit_ms } => write!(
                f,
                "attitude stale (the state's AHRS solution is {age_ms:.0} ms old, limit {limit_ms:.0} ms)"
            ),
            ArmRefusal::TicFaulted { arm } => write!(f, "Tic board of arm {arm} faulted"),
            ArmRefusal::TicNotReady {
                arm,
                operation_state,
            } => write!(
                f,
                "Tic board of arm {arm} not ready (operation state {operation_state})"
            ),
            ArmRefusal::TooHeavy {
                mass_kg,
                max_kg,
                w_max_rad_s,
            } => write!(
                f,
                "{mass_kg:.2} kg is above the {max_kg:.3} kg the rotors lift at w_max {w_max_rad_s:.0} rad/s"
            ),
        }
    }
}

/// What the pre-arm check looks at, gathered by the actuator node at the request's tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PreArm {
    /// Each ESC's status is fresh.
    pub esc_alive: [bool; 4],
    /// Age of the newest state estimate (ns); `None` when none has arrived.
    pub state_age_ns: Option<u64>,
    /// A state estimate older than this is stale (ns).
    pub state_limit_ns: u64,
    /// Age of the AHRS solution the newest state estimate was computed from (ns); `None`
    /// when no estimate has arrived or it carries no provenance (`source_timestamp_ns` 0).
    pub attitude_age_ns: Option<u64>,
    /// An AHRS solution older than this is stale (ns): `run.sensor_reader.ahrs_timeout_ms`.
    pub attitude_limit_ns: u64,
    /// Per Tic board (VAL only; `None` for the standard airframe): faulted, and the last
    /// operation state it reported.
    pub tics: Option<[(bool, u8); 4]>,
    /// Vehicle plus payload (kg).
    pub mass_kg: f64,
    /// What four rotors lift at `w_max` (kg): `4 k_f w_max^2 / g` (eq 13).
    pub max_liftable_kg: f64,
    /// `w_max` (rad/s), for the message.
    pub w_max_rad_s: f64,
}

/// The Tic operation state "normal": energized, out of safe start, obeying commands.
pub const TIC_OPERATION_NORMAL: u8 = 10;

/// Checks, in this order, the ESCs, the state estimate, the AHRS solution behind it, the Tic
/// boards and the mass; the first failure is the refusal.
///
/// ```
/// use valhil_core::nodes::actuators::safety::{ArmRefusal, PreArm, pre_arm_check};
/// let ok = PreArm {
///     esc_alive: [true; 4], state_age_ns: Some(5_000_000), state_limit_ns: 100_000_000,
///     attitude_age_ns: Some(8_000_000), attitude_limit_ns: 50_000_000,
///     tics: Some([(false, 10); 4]), mass_kg: 3.37, max_liftable_kg: 3.374, w_max_rad_s: 500.0,
/// };
/// assert_eq!(pre_arm_check(&ok), Ok(()));
/// let blind = PreArm { attitude_age_ns: Some(60_000_000), ..ok };
/// assert!(matches!(pre_arm_check(&blind), Err(ArmRefusal::AttitudeStale { .. })));
/// let heavy = PreArm { mass_kg: 4.0, ..ok };
/// assert!(matches!(pre_arm_check(&heavy), Err(ArmRefusal::TooHeavy { .. })));
/// ```
pub fn pre_arm_check(p: &PreArm) -> Result<(), ArmRefusal> {
    if let Some(m) = p.esc_alive.iter().position(|a| !a) {
        return Err(ArmRefusal::EscLost { motor: m as u8 + 1 });
    }
    let limit_ms = p.state_limit_ns as f64 / 1e6;
    match p.state_age_ns {
        None => {
            return Err(ArmRefusal::StateStale {
                age_ms: None,
                limit_ms,
            });
        }
        Some(a) if a > p.state_limit_ns => {
            return Err(ArmRefusal::StateStale {
                age_ms: Some(a as f64 / 1e6),
                limit_ms,
            });
        }
        Some(_) => {}
    }
    if let Some(a) = p.attitude_age_ns
        && a > p.attitude_limit_ns
    {
        return Err(ArmRefusal::AttitudeStale {
            age_ms: a as f64 / 1e6,
            limit_ms: p.attitude_limit_ns as f64 / 1e6,
        });
    }
    if let Some(tics) = &p.tics {
        for (i, &(faulted, state)) in tics.iter().enumerate() {
            let arm = i as u8 + 1;
            if faulted {
                return Err(ArmRefusal::TicFaulted { arm });
            }
            if state != TIC_OPERATION_NORMAL {
                return Err(ArmRefusal::TicNotReady {
                    arm,
                    operation_state: state,
                });
            }
        }
    }
    let lifts =
        p.mass_kg.is_finite() && p.max_liftable_kg.is_finite() && p.mass_kg <= p.max_liftable_kg;
    if !lifts {
        return Err(ArmRefusal::TooHeavy {
            mass_kg: p.mass_kg,
            max_kg: p.max_liftable_kg,
            w_max_rad_s: p.w_max_rad_s,
        });
    }
    Ok(())
}

/// What the actuators should do this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Output {
    /// Rotor speeds to send (rad/s): the command when armed, else zero.
    pub rotor_speed_rad_s: [f64; 4],
    /// Arm lengths to send (m): the command when armed, else neutral.
    pub arm_m: [f64; 4],
    /// True when the command passed through.
    pub armed: bool,
}

/// The safety state machine.
///
/// ```
/// use valhil_core::nodes::actuators::safety::{Safety, SafetyState};
/// let mut s = Safety::new(50_000_000, 0.25); // 50 ms watchdog, neutral arm 0.25 m
/// s.arm(0);
/// s.command_received(1_000_000);
/// let out = s.output(2_000_000, &[400.0; 4], &[0.26; 4]);
/// assert!(out.armed && out.rotor_speed_rad_s == [400.0; 4]);
/// // No command for more than 50 ms: failsafe, rotors to zero, arms to neutral.
/// let out = s.output(60_000_000, &[400.0; 4], &[0.26; 4]);
/// assert_eq!(out.rotor_speed_rad_s, [0.0; 4]);
/// assert!(matches!(s.state(), SafetyState::Failsafe { .. }));
/// ```
#[derive(Debug, Clone)]
pub struct Safety {
    watchdog_ns: u64,
    neutral_arm_m: f64,
    max_rotor_speed_rad_s: f64,
    armed_at_ns: u64,
    state: SafetyState,
    last_command_ns: Option<u64>,
    failsafes: u32,
    events: Vec<SafetyEvent>,
}

impl Safety {
    /// Disarmed, with a watchdog of `watchdog_ns` and arms returning to `neutral_arm_m`.
    pub fn new(watchdog_ns: u64, neutral_arm_m: f64) -> Self {
        Self {
            watchdog_ns,
            neutral_arm_m,
            max_rotor_speed_rad_s: f64::INFINITY,
            armed_at_ns: u64::MAX,
            state: SafetyState::Disarmed,
            last_command_ns: None,
            failsafes: 0,
            events: Vec::new(),
        }
    }

    /// Clamps the rotor speeds sent to at most `w_max_rad_s` (the plant's `omega_max_rad_s`);
    /// unlimited by default. A non-finite or negative limit is ignored (the default stays).
    pub fn with_max_rotor_speed(mut self, w_max_rad_s: f64) -> Self {
        if w_max_rad_s.is_finite() && w_max_rad_s >= 0.0 {
            self.max_rotor_speed_rad_s = w_max_rad_s;
        }
        self
    }

    /// The command watchdog's timeout (ns).
    pub fn watchdog_ns(&self) -> u64 {
        self.watchdog_ns
    }

    /// Sets the command watchdog's timeout (a live change, `run.watchdog_timeout_s`): it acts
    /// from the next [`Self::output`], measured from the last command as before, so a shorter
    /// timeout than the time since that command trips at once.
    pub fn set_watchdog_ns(&mut self, watchdog_ns: u64) {
        self.watchdog_ns = watchdog_ns;
    }

    /// Whether a command stamped `stamped_ns` (its producer's monotonic time) may pass: only
    /// while armed, and only when stamped at or after the arming instant. An older command,
    /// the last one a dead controller left in the service, never reaches the ESCs.
    pub fn passes(&self, stamped_ns: u64) -> bool {
        self.state == SafetyState::Armed && stamped_ns >= self.armed_at_ns
    }

    /// The current state.
    pub fn state(&self) -> SafetyState {
        self.state
    }

    /// How many times failsafe was entered.
    pub fn failsafes(&self) -> u32 {
        self.failsafes
    }

    /// Takes the transitions since the last call, oldest first.
    pub fn take_events(&mut self) -> Vec<SafetyEvent> {
        std::mem::take(&mut self.events)
    }

    /// Arms (also the way out of failsafe). The watchdog starts afresh: a command stamped
    /// from now on must arrive within the timeout (see [`passes`](Self::passes)). Check
    /// [`pre_arm_check`] first.
    pub fn arm(&mut self, now_ns: u64) {
        if self.state != SafetyState::Armed {
            self.state = SafetyState::Armed;
            self.armed_at_ns = now_ns;
            self.last_command_ns = Some(now_ns);
            self.events.push(SafetyEvent::Armed);
        }
    }

    /// Disarms (from armed or failsafe).
    pub fn disarm(&mut self) {
        if self.state != SafetyState::Disarmed {
            self.state = SafetyState::Disarmed;
            self.events.push(SafetyEvent::Disarmed);
        }
    }

    /// A fresh command arrived at `now_ns`.
    pub fn command_received(&mut self, now_ns: u64) {
        self.last_command_ns = Some(now_ns);
    }

    /// A device fault: enters failsafe if armed.
    pub fn fault(&mut self, now_ns: u64, reason: FailsafeReason) {
        if self.state == SafetyState::Armed {
            self.enter_failsafe(now_ns, reason);
        }
    }

    fn enter_failsafe(&mut self, now_ns: u64, reason: FailsafeReason) {
        self.state = SafetyState::Failsafe {
            reason,
            since_ns: now_ns,
        };
        self.failsafes += 1;
        self.events.push(SafetyEvent::Failsafe(reason));
    }

    /// Checks the watchdog at `now_ns` and gives what to send.
    pub fn output(
        &mut self,
        now_ns: u64,
        rotor_speed_rad_s: &[f64; 4],
        arm_m: &[f64; 4],
    ) -> Output {
        if self.state == SafetyState::Armed {
            let stale = self
                .last_command_ns
                .is_none_or(|t| now_ns.saturating_sub(t) > self.watchdog_ns);
            if stale {
                self.enter_failsafe(now_ns, FailsafeReason::CommandTimeout);
            }
        }
        match self.state {
            SafetyState::Armed => Output {
                rotor_speed_rad_s: rotor_speed_rad_s.map(|w| {
                    if w.is_finite() {
                        w.clamp(0.0, self.max_rotor_speed_rad_s)
                    } else {
                        0.0
                    }
                }),
                arm_m: arm_m.map(|l| if l.is_finite() { l } else { self.neutral_arm_m }),
                armed: true,
            },
            _ => Output {
                rotor_speed_rad_s: [0.0; 4],
                arm_m: [self.neutral_arm_m; 4],
                armed: false,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn never_spins_unless_armed() {
        let mut s = Safety::new(50 * MS, 0.25);
        s.command_received(0);
        let out = s.output(MS, &[300.0; 4], &[0.3; 4]);
        assert_eq!(out.rotor_speed_rad_s, [0.0; 4]);
        assert_eq!(out.arm_m, [0.25; 4]);
        assert!(!out.armed);
    }

    #[test]
    fn watchdog_trips_and_stays_until_rearmed() {
        let mut s = Safety::new(50 * MS, 0.25);
        s.arm(0);
        for t in (0..=50).step_by(10) {
            s.command_received(t * MS);
            assert!(s.output(t * MS, &[1.0; 4], &[0.25; 4]).armed);
        }
        assert!(
            s.output(100 * MS, &[1.0; 4], &[0.25; 4]).armed,
            "exactly at the timeout is still fresh"
        );
        assert!(!s.output(100 * MS + 1, &[1.0; 4], &[0.25; 4]).armed);
        assert_eq!(
            s.state(),
            SafetyState::Failsafe {
                reason: FailsafeReason::CommandTimeout,
                since_ns: 100 * MS + 1
            }
        );
        // Fresh commands do not leave failsafe by themselves.
        s.command_received(101 * MS);
        assert!(!s.output(101 * MS, &[1.0; 4], &[0.25; 4]).armed);
        s.arm(102 * MS);
        s.command_received(103 * MS);
        assert!(s.output(103 * MS, &[1.0; 4], &[0.25; 4]).armed);
        assert_eq!(s.failsafes(), 1);
        assert_eq!(
            s.take_events(),
            vec![
                SafetyEvent::Armed,
                SafetyEvent::Failsafe(FailsafeReason::CommandTimeout),
                SafetyEvent::Armed
            ]
        );
    }

    #[test]
    fn device_faults_trip_failsafe_only_when_armed() {
        let mut s = Safety::new(50 * MS, 0.25);
        s.fault(0, FailsafeReason::EscLost { motor: 2 });
        assert_eq!(s.state(), SafetyState::Disarmed);
        s.arm(0);
        s.fault(MS, FailsafeReason::TicFault { arm: 3 });
        assert!(matches!(
            s.state(),
            SafetyState::Failsafe {
                reason: FailsafeReason::TicFault { arm: 3 },
                ..
            }
        ));
        assert_eq!(FailsafeReason::TicFault { arm: 3 }.code(), 203);
    }

    #[test]
    fn non_finite_commands_are_made_safe() {
        let mut s = Safety::new(50 * MS, 0.25);
        s.arm(0);
        s.command_received(0);
        let out = s.output(
            0,
            &[f64::NAN, -5.0, f64::INFINITY, 10.0],
            &[f64::NAN, 0.2, 0.3, 0.25],
        );
        assert_eq!(out.rotor_speed_rad_s, [0.0, 0.0, 0.0, 10.0]);
        assert_eq!(out.arm_m, [0.25, 0.2, 0.3, 0.25]);
    }

    /// Rotor speeds above `w_max` are clamped to it, as negative ones to zero.
    #[test]
    fn rotor_speeds_are_clamped_to_w_max() {
        let mut s = Safety::new(50 * MS, 0.25).with_max_rotor_speed(500.0);
        s.arm(0);
        s.command_received(0);
        let out = s.output(0, &[800.0, 500.0, 499.0, -1.0], &[0.25; 4]);
        assert_eq!(out.rotor_speed_rad_s, [500.0, 500.0, 499.0, 0.0]);
        // A nonsense limit leaves the default (no upper clamp).
        let mut u = Safety::new(50 * MS, 0.25).with_max_rotor_speed(f64::NAN);
        u.arm(0);
        assert_eq!(
            u.output(0, &[800.0; 4], &[0.25; 4]).rotor_speed_rad_s,
            [800.0; 4]
        );
    }

    /// Arming never releases a command stamped before it: the last command a dead controller
    /// left behind is refused however recent, a newer one passes; nothing passes disarmed.
    #[test]
    fn only_commands_stamped_after_arming_pass() {
        let mut s = Safety::new(50 * MS, 0.25);
        assert!(!s.passes(10 * MS), "disarmed: nothing passes");
        s.arm(100 * MS);
        assert!(!s.passes(99 * MS));
        assert!(!s.passes(0));
        assert!(s.passes(100 * MS) && s.passes(101 * MS));
        s.disarm();
        assert!(!s.passes(200 * MS));
        // Re-arming moves the line: a command from the first flight no longer passes.
        s.arm(300 * MS);
        assert!(!s.passes(200 * MS) && s.passes(300 * MS));
    }

    fn ready() -> PreArm {
        PreArm {
            esc_alive: [true; 4],
            state_age_ns: Some(5 * MS),
            state_limit_ns: 100 * MS,
            attitude_age_ns: Some(8 * MS),
            attitude_limit_ns: 50 * MS,
            tics: Some([(false, TIC_OPERATION_NORMAL); 4]),
            mass_kg: 3.37,
            max_liftable_kg: 3.374,
            w_max_rad_s: 500.0,
        }
    }

    #[test]
    fn pre_arm_refuses_each_unsafe_condition_with_its_reason() {
        assert_eq!(pre_arm_check(&ready()), Ok(()));
        let mut p = ready();
        p.esc_alive[2] = false;
        assert_eq!(pre_arm_check(&p), Err(ArmRefusal::EscLost { motor: 3 }));
        let p = PreArm {
            state_age_ns: None,
            ..ready()
        };
        let e = pre_arm_check(&p).unwrap_err();
        assert!(e.to_string().contains("state estimate stale"), "{e}");
        let p = PreArm {
            state_age_ns: Some(150 * MS),
            ..ready()
        };
        assert!(
            pre_arm_check(&p)
                .unwrap_err()
                .to_string()
                .contains("150 ms")
        );
        // A fresh estimate of an old AHRS solution; one without provenance is judged by its
        // publish age alone.
        let p = PreArm {
            attitude_age_ns: Some(60 * MS),
            ..ready()
        };
        let e = pre_arm_check(&p).unwrap_err();
        assert_eq!(e.code(), 401);
        assert!(e.to_string().contains("AHRS solution is 60 ms old"), "{e}");
        let p = PreArm {
            attitude_age_ns: None,
            ..ready()
        };
        assert_eq!(pre_arm_check(&p), Ok(()));
        let mut t = [(false, TIC_OPERATION_NORMAL); 4];
        t[1].0 = true;
        let p = PreArm {
            tics: Some(t),
            ..ready()
        };
        assert_eq!(pre_arm_check(&p), Err(ArmRefusal::TicFaulted { arm: 2 }));
        let mut t = [(false, TIC_OPERATION_NORMAL); 4];
        t[3].1 = 0;
        let p = PreArm {
            tics: Some(t),
            ..ready()
        };
        assert_eq!(
            pre_arm_check(&p),
            Err(ArmRefusal::TicNotReady {
                arm: 4,
                operation_state: 0
            })
        );
        // The standard airframe has no Tic boards to check.
        let p = PreArm {
            tics: None,
            ..ready()
        };
        assert_eq!(pre_arm_check(&p), Ok(()));
        let p = PreArm {
            mass_kg: 4.0,
            ..ready()
        };
        let e = pre_arm_check(&p).unwrap_err();
        assert!(
            e.to_string().contains("4.00 kg") && e.to_string().contains("3.374 kg"),
            "{e}"
        );
        let p = PreArm {
            mass_kg: f64::NAN,
            ..ready()
        };
        assert!(pre_arm_check(&p).is_err(), "an unknown mass is refused");
    }
}
