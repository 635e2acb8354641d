//! [`EscDriverConfig`]: the typed configuration of the controller-side ESC driver.

use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, key, node_id, positive};
use crate::dronecan::MAX_ESCS;
use valhil_controllers::MOTOR_COUNT;

/// Which DroneCAN command the driver sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CommandKind {
    /// `uavcan.equipment.esc.RPMCommand`: closed-loop speed setpoints in RPM.
    #[default]
    Rpm,
    /// `uavcan.equipment.esc.RawCommand`: setpoints in `[-8192, 8191]`, scaled so that
    /// [`EscDriverConfig::raw_max_speed_rad_s`] is 8191.
    Raw,
}

/// Configuration of an [`super::EscDriver`]; every array is in motor order (M1..M4).
///
/// ```
/// use valhil_drivers::esc::{CommandKind, EscDriverConfig};
/// let c: EscDriverConfig = toml::from_str(r#"
///     command = "raw"
///     motor_esc_index = [1, 0, 3, 2]
///     status_node_ids = [42]          # one 4-in-1 ESC board
/// "#).unwrap();
/// assert_eq!(c.command, CommandKind::Raw);
/// assert_eq!(c.node_id, 100);          // defaults for the rest
/// c.validate("esc").unwrap();
/// assert!(toml::from_str::<EscDriverConfig>("comand = \"raw\"").is_err()); // typo
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EscDriverConfig {
    /// The driver's own node ID (1..=127); default 100.
    pub node_id: u8,
    /// Command type; default `rpm`.
    pub command: CommandKind,
    /// Highest command rate (Hz); the caller may tick faster, the driver rate-limits.
    /// Default 400.
    pub command_rate_hz: f64,
    /// ESC index (position in the command array, `esc.Status.esc_index`) of each motor;
    /// distinct, below 20. Default `[0, 1, 2, 3]`.
    pub motor_esc_index: [u8; MOTOR_COUNT],
    /// Node ID that publishes each motor's `esc.Status`: four IDs (one node per ESC, default
    /// `[1, 2, 3, 4]`) or a single ID (a 4-in-1 board reporting all four).
    pub status_node_ids: Vec<u8>,
    /// An ESC whose last status is older than this is lost (ms); default 170: eight and a
    /// half status periods at 50 Hz, so a lost ESC is noticed 150 to 170 ms after its last
    /// status, seven statuses lost in a row still leave 10 ms of margin, and at 5 % frame loss
    /// (a three-frame `esc.Status` lost 14 % of the time) the eight in a row that trip it come
    /// about once in 38 hours per ESC. The earlier 100 ms was exactly five periods: four
    /// statuses lost in a row (about once a minute per ESC at 5 % loss) left a 100 ms gap that
    /// the least scheduling delay turned into a failsafe.
    pub status_timeout_ms: f64,
    /// Rotor speed that maps to the raw setpoint 8191 (rad/s), for `command = "raw"`;
    /// default 500 (the plant's `omega_max_rad_s`).
    pub raw_max_speed_rad_s: f64,
}

impl Default for EscDriverConfig {
    fn default() -> Self {
        Self {
            node_id: 100,
            command: CommandKind::Rpm,
            command_rate_hz: 400.0,
            motor_esc_index: [0, 1, 2, 3],
            status_node_ids: vec![1, 2, 3, 4],
            status_timeout_ms: 170.0,
            raw_max_speed_rad_s: 500.0,
        }
    }
}

impl EscDriverConfig {
    /// Checks every key; the error names it under `prefix` (e.g. `esc`).
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        node_id(key(prefix, "node_id"), self.node_id)?;
        positive(key(prefix, "command_rate_hz"), self.command_rate_hz)?;
        for (m, &i) in self.motor_esc_index.iter().enumerate() {
            let k = format!("{}[{m}]", key(prefix, "motor_esc_index"));
            if usize::from(i) >= MAX_ESCS {
                return Err(ConfigError::new(
                    k,
                    format!("ESC index {i} exceeds {}", MAX_ESCS - 1),
                ));
            }
            if self.motor_esc_index[..m].contains(&i) {
                return Err(ConfigError::new(
                    k,
                    format!("ESC index {i} is used by two motors"),
                ));
            }
        }
        let k = key(prefix, "status_node_ids");
        match self.status_node_ids.len() {
            1 | 4 => {}
            n => {
                return Err(ConfigError::new(
                    k,
                    format!("needs 4 node IDs (one per ESC) or 1 (a 4-in-1 ESC), got {n}"),
                ));
            }
        }
        for (m, &id) in self.status_node_ids.iter().enumerate() {
            let id = node_id(format!("{k}[{m}]"), id)?;
            if id.get() == self.node_id {
                return Err(ConfigError::new(
                    format!("{k}[{m}]"),
                    format!("node ID {} is the driver's own node_id", id.get()),
                ));
            }
        }
        positive(key(prefix, "status_timeout_ms"), self.status_timeout_ms)?;
        positive(key(prefix, "raw_max_speed_rad_s"), self.raw_max_speed_rad_s)?;
        Ok(())
    }

    /// The node that reports motor `m`'s ESC (index 0..=3); call after
    /// [`validate`](Self::validate).
    pub fn status_node_of_motor(&self, m: usize) -> Option<u8> {
        match self.status_node_ids.as_slice() {
            [one] => Some(*one),
            ids => ids.get(m).copied(),
        }
    }

    /// Length of the command array: up to the highest mapped ESC index.
    pub fn command_len(&self) -> usize {
        self.motor_esc_index
            .iter()
            .map(|&i| usize::from(i) + 1)
            .max()
            .unwrap_or(4)
            .min(MAX_ESCS)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate() {
        EscDriverConfig::default().validate("esc").unwrap();
        assert_eq!(EscDriverConfig::default().command_len(), 4);
    }

    #[test]
    fn errors_name_the_key() {
        let bad = |f: fn(&mut EscDriverConfig)| {
            let mut c = EscDriverConfig::default();
            f(&mut c);
            c.validate("esc").unwrap_err().key
        };
        assert_eq!(bad(|c| c.node_id = 0), "esc.node_id");
        assert_eq!(bad(|c| c.command_rate_hz = 0.0), "esc.command_rate_hz");
        assert_eq!(
            bad(|c| c.motor_esc_index = [0, 1, 1, 3]),
            "esc.motor_esc_index[2]"
        );
        assert_eq!(
            bad(|c| c.motor_esc_index = [0, 1, 2, 20]),
            "esc.motor_esc_index[3]"
        );
        assert_eq!(
            bad(|c| c.status_node_ids = vec![1, 2]),
            "esc.status_node_ids"
        );
        assert_eq!(
            bad(|c| c.status_node_ids = vec![1, 2, 3, 128]),
            "esc.status_node_ids[3]"
        );
        assert_eq!(
            bad(|c| c.status_node_ids = vec![100]),
            "esc.status_node_ids[0]"
        );
        assert_eq!(
            bad(|c| c.status_timeout_ms = f64::NAN),
            "esc.status_timeout_ms"
        );
        assert_eq!(
            bad(|c| c.raw_max_speed_rad_s = -1.0),
            "esc.raw_max_speed_rad_s"
        );
    }

    #[test]
    fn four_in_one_and_command_length() {
        let c = EscDriverConfig {
            status_node_ids: vec![9],
            motor_esc_index: [4, 0, 1, 2],
            ..Default::default()
        };
        c.validate("").unwrap();
        assert_eq!(c.status_node_of_motor(3), Some(9));
        assert_eq!(c.command_len(), 5);
    }
}
