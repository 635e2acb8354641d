//! [`ConfigError`]: the error every typed configuration of this crate's devices returns from
//! its `validate()`, naming the offending key as it is spelled in the TOML file, and the
//! validation helpers those configurations share.
//!
//! `ConfigError` is [`valhil_controllers::ConfigError`], re-exported: one configuration error
//! for the controllers and the drivers (drivers depend on controllers and plant, never the
//! other way; see that type's docs for why it lives there).
//!
//! ```
//! use valhil_drivers::config::ConfigError;
//! let e = ConfigError::new("esc.command_rate_hz", "must be finite and > 0, got 0");
//! assert_eq!(e.to_string(), "config key `esc.command_rate_hz`: must be finite and > 0, got 0");
//! // The same type as the controllers'.
//! let _: valhil_controllers::ConfigError = e;
//! ```

#![warn(missing_docs)]

pub use valhil_controllers::ConfigError;

/// `prefix.name`, or `name` when `prefix` is empty.
pub(crate) fn key(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}

/// Finite and strictly positive.
pub(crate) fn positive(key: String, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(
            key,
            format!("must be finite and > 0, got {v}"),
        ))
    }
}

/// Finite and not negative.
pub(crate) fn non_negative(key: String, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(
            key,
            format!("must be finite and >= 0, got {v}"),
        ))
    }
}

/// A DroneCAN node ID of a node that transmits (1..=127).
pub(crate) fn node_id(key: String, v: u8) -> Result<crate::dronecan::NodeId, ConfigError> {
    if v == 0 {
        return Err(ConfigError::new(
            key,
            "node ID 0 is reserved for anonymous nodes; use 1..=127",
        ));
    }
    crate::dronecan::NodeId::new(v)
        .map_err(|_| ConfigError::new(key, format!("node ID {v} exceeds 127")))
}

/// Period in nanoseconds of a positive rate (validated beforehand), at least 1 ns.
pub(crate) fn period_ns(rate_hz: f64) -> u64 {
    ((1e9 / rate_hz).round() as u64).max(1)
}

/// Milliseconds to nanoseconds, saturating.
pub(crate) fn ms_to_ns(ms: f64) -> u64 {
    let ns = (ms * 1e6).round();
    if ns >= u64::MAX as f64 {
        u64::MAX
    } else {
        ns.max(0.0) as u64
    }
}

/// Slot-based schedule of a periodic transmission: due at the first call, then every
/// `period_ns`; a caller that fell behind by more than one period restarts the schedule
/// instead of sending a burst.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Schedule {
    period_ns: u64,
    next_ns: Option<u64>,
}

impl Schedule {
    pub(crate) fn new(period_ns: u64) -> Self {
        Self {
            period_ns: period_ns.max(1),
            next_ns: None,
        }
    }

    /// True (and the schedule advances) when a transmission is due at `now_ns`, allowing it
    /// `early_ns` before its slot.
    pub(crate) fn due(&mut self, now_ns: u64, early_ns: u64) -> bool {
        match self.next_ns {
            None => {
                self.next_ns = Some(now_ns.saturating_add(self.period_ns));
                true
            }
            Some(next) if now_ns.saturating_add(early_ns) >= next => {
                let mut following = next.saturating_add(self.period_ns);
                if following <= now_ns {
                    following = now_ns.saturating_add(self.period_ns);
                }
                self.next_ns = Some(following);
                true
            }
            Some(_) => false,
        }
    }

    /// Forgets the schedule: the next call to [`Schedule::due`] is due.
    pub(crate) fn reset(&mut self) {
        self.next_ns = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_keeps_the_average_rate() {
        // 400 Hz asked for by a 1 kHz caller: 400 sends per second, not 333.
        let mut s = Schedule::new(2_500_000);
        let sent = (0..1000u64)
            .filter(|ms| s.due(ms * 1_000_000, 2_500_000 / 4))
            .count();
        assert_eq!(sent, 400);
    }

    #[test]
    fn schedule_restarts_after_a_gap() {
        let mut s = Schedule::new(10);
        assert!(s.due(0, 0));
        assert!(!s.due(9, 0));
        assert!(s.due(10, 0));
        // A long gap: one send, no burst.
        assert!(s.due(1000, 0));
        assert!(!s.due(1000, 0));
        assert!(!s.due(1009, 0));
        assert!(s.due(1010, 0));
        s.reset();
        assert!(s.due(1011, 0));
    }

    #[test]
    fn node_ids_and_conversions() {
        assert!(node_id("k".into(), 0).is_err());
        assert!(node_id("k".into(), 128).is_err());
        assert_eq!(node_id("k".into(), 127).unwrap().get(), 127);
        assert_eq!(period_ns(400.0), 2_500_000);
        assert_eq!(ms_to_ns(100.0), 100_000_000);
        assert_eq!(ms_to_ns(f64::INFINITY), u64::MAX);
        assert_eq!(key("", "a"), "a");
        assert_eq!(key("esc", "a"), "esc.a");
        assert!(positive("k".into(), f64::NAN).is_err());
        assert!(non_negative("k".into(), 0.0).is_ok());
    }
}
