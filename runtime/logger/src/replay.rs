//! Recording a replay (`valhil replay … --rrd PATH`).
//!
//! `valhil` never links Rerun, so `valhil replay --rrd` hands its arguments to
//! `valhil-logger replay`, which replays the very same journals
//! ([`valhil_core::journal::replay::replay_journal`], keeping the outputs of every tick) and
//! writes each output field recorded and replayed side by side, so that a `--set` change shows
//! as two lines that part where the change acts:
//!
//! | entity | what |
//! |---|---|
//! | `replay/<node>-<incarnation>/<field>/recorded` | the field as the run published it (`command/rotor_speed_rad_s/2`) |
//! | `replay/<node>-<incarnation>/<field>/replayed` | the field as the replay computed it |
//!
//! on the `replay_time` timeline (time since the journal's first tick). Every floating-point
//! field is written, and every other field that differs anywhere; a tick at which a side
//! published nothing has no row. Open loop: the inputs stay as recorded.

use std::path::PathBuf;
use std::time::Duration;

use rerun::TimeColumn;
use serde::Serialize;
use valhil_core::journal::replay::{Overlay, replay_journal};
use valhil_lab::command::ReplayArgs;

use crate::{LoggerError, keep_rows, open_sinks};

/// The timeline of replay recordings: time since each journal's first tick.
pub const REPLAY_TIME: &str = "replay_time";

/// What `valhil-logger replay` wrote.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayRecording {
    /// The file.
    pub rrd: PathBuf,
    /// Journals replayed.
    pub journals: u64,
    /// Series written (two per field: recorded and replayed).
    pub series: u64,
}

/// The entity path of `field` (`command.rotor_speed_rad_s[2]` -> `command/rotor_speed_rad_s/2`).
///
/// ```
/// assert_eq!(
///     valhil_logger::replay::field_entity("command.rotor_speed_rad_s[2]"),
///     "command/rotor_speed_rad_s/2"
/// );
/// assert_eq!(valhil_logger::replay::field_entity("tx[0].id"), "tx/0/id");
/// ```
pub fn field_entity(field: &str) -> String {
    field
        .replace('[', "/")
        .replace(']', "")
        .replace('.', "/")
        .replace("//", "/")
}

fn send(rec: &rerun::RecordingStream, root: &str, overlay: &Overlay) -> Result<u64, LoggerError> {
    let times: Vec<i64> = overlay
        .t_s
        .iter()
        .map(|t| (t * 1e9).round() as i64)
        .collect();
    let mut n = 0;
    for s in &overlay.series {
        let entity = field_entity(&s.field);
        for (side, values) in [("recorded", &s.recorded), ("replayed", &s.replayed)] {
            let rows: Vec<usize> = keep_rows(values)
                .into_iter()
                .filter(|&r| !values[r].is_nan())
                .collect();
            if rows.is_empty() {
                continue;
            }
            let time = TimeColumn::new_duration_nanos(REPLAY_TIME, rows.iter().map(|&r| times[r]));
            let scalars = rerun::Scalars::new(rows.iter().map(|&r| values[r]))
                .columns_of_unit_batches()
                .map_err(LoggerError::rec)?;
            rec.send_columns(format!("{root}/{entity}/{side}"), [time], scalars)
                .map_err(LoggerError::rec)?;
            n += 1;
        }
    }
    Ok(n)
}

/// `valhil-logger replay`: replays `a`'s journals and writes their overlay to `a.rrd`.
pub fn record_replay(a: &ReplayArgs) -> anyhow::Result<ReplayRecording> {
    use anyhow::Context;
    let rrd = a
        .rrd
        .clone()
        .context("valhil-logger replay writes a file: give --rrd PATH")?;
    let rec = open_sinks(Some(&rrd), None, "replay")?;
    let opts = a.options(true);
    let (mut journals, mut series) = (0, 0);
    for path in a.files()? {
        let o = replay_journal(&path, &opts)?;
        let Some(overlay) = &o.overlay else {
            continue;
        };
        let root = format!("replay/{}-{}", o.header.node, o.header.incarnation);
        series += send(&rec, &root, overlay)?;
        journals += 1;
    }
    rec.flush_with_timeout(Duration::from_secs(30))
        .map_err(LoggerError::rec)?;
    Ok(ReplayRecording {
        rrd,
        journals,
        series,
    })
}
