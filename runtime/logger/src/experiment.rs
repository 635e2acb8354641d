//! Recording the paper's experiments (`valhil experiment … --rrd PATH`).
//!
//! `valhil` never links Rerun (it is also the real-time nodes' binary), so `valhil experiment
//! --rrd` hands its arguments to `valhil-logger experiment`, which runs the very same
//! experiments ([`valhil_lab::command::run_experiment`]) with an [`ExperimentRecorder`].
//!
//! Every flight lands under its own entity path, per experiment, airframe and mass
//! ([`FlightId::entity_path`]), on one `sim_time` timeline (simulated seconds from the
//! flight's start), so VAL and standard overlay in one plot as in the paper's figures 7 to 12:
//!
//! | entity | what |
//! |---|---|
//! | `experiment/<exp>/<airframe>/<mass>kg/position_m/{x,y,z}` | position (figs 7, 8, 9, 11) |
//! | `…/setpoint_m/{x,y,z}` | the reference |
//! | `…/attitude_rad/{roll,pitch,yaw}` | attitude (figs 10, 12) |
//! | `…/attitude_setpoint_rad/{roll,pitch,yaw}` | what the outer loops asked |
//! | `…/rotor_speed_rad_s/m1..m4`, `…/rotor_command_rad_s/m1..m4` | rotors, measured and commanded |
//! | `…/arm_m/1..4`, `…/arm_command_m/1..4` | arms, measured and commanded |
//! | `…/saturation/{motor,arm}`, `…/phase` | 1 when saturated; mission phase |
//! | `world/<exp>/<airframe>/<mass>kg/trajectory` | the path flown (3D, static) |
//! | `world/<exp>/<airframe>/<mass>kg/vehicle`, `…/vehicle/arms` | pose and arms over `sim_time` |
//! | `world/path` | the mission's path at the flight altitude |
//!
//! Arm-selection flights add their variant (`…/2.00kg/dl0.25/roll`).

use std::path::PathBuf;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use rerun::{RecordingStream, TimeColumn};
use serde::Serialize;
use valhil_lab::flight_record::{FlightId, FlightRecorder, FlightStep};

use crate::{LoggerError, arm_strips, keep_rows, open_sinks, quaternion_zyx};

/// The timeline of experiment recordings: simulated time since each flight's start.
pub const SIM_TIME: &str = "sim_time";

/// Pose and arms are kept at most this often (s of simulated time).
const POSE_PERIOD_S: f64 = 0.1;

/// Records experiment flights into one Rerun recording.
pub struct ExperimentRecorder {
    rec: RecordingStream,
    rrd: Option<PathBuf>,
    period_s: f64,
    flights: AtomicU64,
    rows: AtomicU64,
    /// Each recorded flight's entity path, for the blueprint sent at the end.
    roots: Mutex<Vec<String>>,
    first_error: Mutex<Option<LoggerError>>,
}

/// What an [`ExperimentRecorder`] wrote.
#[derive(Debug, Clone, Serialize)]
pub struct ExperimentReport {
    /// The file, when one was written.
    pub rrd: Option<PathBuf>,
    /// Flights recorded.
    pub flights: u64,
    /// Sampled steps recorded, all flights.
    pub steps: u64,
}

impl ExperimentRecorder {
    /// A recording to `rrd` and/or a viewer at `connect`, sampling every flight at `rate_hz`
    /// (per simulated second), with the mission's path drawn at `altitude_m`.
    pub fn new(
        rrd: Option<PathBuf>,
        connect: Option<&str>,
        rate_hz: f64,
        waypoints_m: &[[f64; 2]],
        altitude_m: f64,
    ) -> Result<Self, LoggerError> {
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            return Err(LoggerError::Recording(format!(
                "--rrd-rate-hz {rate_hz}: must be positive"
            )));
        }
        let rec = open_sinks(rrd.as_deref(), connect, "experiment")?;
        rec.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())
            .map_err(LoggerError::rec)?;
        crate::log_path(&rec, waypoints_m, altitude_m)?;
        Ok(Self {
            rec,
            rrd,
            period_s: 1.0 / rate_hz,
            flights: AtomicU64::new(0),
            rows: AtomicU64::new(0),
            roots: Mutex::new(Vec::new()),
            first_error: Mutex::new(None),
        })
    }

    fn send_flight(&self, id: &FlightId, steps: &[FlightStep]) -> Result<(), LoggerError> {
        if steps.is_empty() {
            return Ok(());
        }
        let root = id.entity_path();
        let times: Vec<i64> = steps.iter().map(|s| nanos(s.time_s)).collect();
        let mut column = Vec::with_capacity(steps.len());
        for (name, get) in channels() {
            column.clear();
            column.extend(steps.iter().map(get));
            let keep = keep_rows(&column);
            let time = TimeColumn::new_duration_nanos(SIM_TIME, keep.iter().map(|&r| times[r]));
            let scalars = rerun::Scalars::new(keep.iter().map(|&r| column[r]))
                .columns_of_unit_batches()
                .map_err(LoggerError::rec)?;
            self.rec
                .send_columns(format!("{root}/{name}"), [time], scalars)
                .map_err(LoggerError::rec)?;
        }

        // The 3D scene: the whole trajectory (static), and pose and arms over sim_time.
        let world = format!("world/{}", root.trim_start_matches("experiment/"));
        let color = match id.airframe {
            valhil_plant::params::Airframe::Val => rerun::Color::from_rgb(40, 160, 250),
            valhil_plant::params::Airframe::Standard => rerun::Color::from_rgb(250, 110, 40),
        };
        let every = ((POSE_PERIOD_S / self.period_s).round() as usize).max(1);
        let posed: Vec<&FlightStep> = steps.iter().step_by(every).collect();
        self.rec
            .log_static(
                format!("{world}/trajectory"),
                &rerun::LineStrips3D::new([posed
                    .iter()
                    .map(|s| s.position_m.map(|v| v as f32))
                    .collect::<Vec<_>>()])
                .with_colors([color])
                .with_labels([format!("{} {:.2} kg", id.airframe.name(), id.mass_kg)]),
            )
            .map_err(LoggerError::rec)?;
        let time = || {
            TimeColumn::new_duration_nanos(
                SIM_TIME,
                posed.iter().map(|s| nanos(s.time_s)).collect::<Vec<_>>(),
            )
        };
        let pose = rerun::Transform3D::update_fields()
            .with_many_translation(posed.iter().map(|s| s.position_m.map(|v| v as f32)))
            .with_many_quaternion(
                posed
                    .iter()
                    .map(|s| rerun::Quaternion::from_xyzw(quaternion_zyx(s.attitude_rad))),
            )
            .columns_of_unit_batches()
            .map_err(LoggerError::rec)?;
        self.rec
            .send_columns(format!("{world}/vehicle"), [time()], pose)
            .map_err(LoggerError::rec)?;
        let strips: Vec<[[f32; 3]; 2]> = posed.iter().flat_map(|s| arm_strips(s.arm_m)).collect();
        let arms = rerun::LineStrips3D::update_fields()
            .with_strips(strips)
            .columns(std::iter::repeat_n(4, posed.len()))
            .map_err(LoggerError::rec)?;
        self.rec
            .send_columns(format!("{world}/vehicle/arms"), [time()], arms)
            .map_err(LoggerError::rec)?;
        self.rec
            .log_static(
                format!("{world}/vehicle/arms"),
                &rerun::LineStrips3D::update_fields()
                    .with_radii([0.015])
                    .with_colors([color]),
            )
            .map_err(LoggerError::rec)?;
        if let Ok(mut roots) = self.roots.lock() {
            roots.push(root);
        }
        self.flights.fetch_add(1, Ordering::Relaxed);
        self.rows.fetch_add(steps.len() as u64, Ordering::Relaxed);
        Ok(())
    }

    /// Sends the layout (now that every flight is known), flushes the recording and
    /// reports; the first error any flight met, if one did.
    pub fn finish(self) -> Result<ExperimentReport, LoggerError> {
        if let Some(e) = self.first_error.lock().ok().and_then(|mut e| e.take()) {
            return Err(e);
        }
        let mut roots = self.roots.lock().map(|r| r.clone()).unwrap_or_default();
        roots.sort();
        experiment_blueprint(&roots)
            .send(&self.rec, rerun::blueprint::BlueprintActivation::default())
            .map_err(LoggerError::rec)?;
        self.rec
            .flush_with_timeout(Duration::from_secs(30))
            .map_err(LoggerError::rec)?;
        Ok(ExperimentReport {
            rrd: self.rrd.clone(),
            flights: self.flights.load(Ordering::Relaxed),
            steps: self.rows.load(Ordering::Relaxed),
        })
    }
}

impl FlightRecorder for ExperimentRecorder {
    fn sample_period_s(&self) -> Option<f64> {
        Some(self.period_s)
    }

    fn record(&self, id: &FlightId, steps: &[FlightStep]) {
        if let Err(e) = self.send_flight(id, steps)
            && let Ok(mut first) = self.first_error.lock()
        {
            first.get_or_insert(e);
        }
    }
}

fn nanos(t_s: f64) -> i64 {
    (t_s * 1e9).round() as i64
}

/// Reads one scalar off a step.
type Getter = Box<dyn Fn(&FlightStep) -> f64>;

/// Every scalar of a step, with its path below the flight's entity.
fn channels() -> Vec<(String, Getter)> {
    let mut v: Vec<(String, Getter)> = Vec::new();
    for (i, axis) in ["x", "y", "z"].into_iter().enumerate() {
        v.push((
            format!("position_m/{axis}"),
            Box::new(move |s| s.position_m[i]),
        ));
        v.push((
            format!("setpoint_m/{axis}"),
            Box::new(move |s| s.setpoint_m[i]),
        ));
    }
    for (i, axis) in ["roll", "pitch", "yaw"].into_iter().enumerate() {
        v.push((
            format!("attitude_rad/{axis}"),
            Box::new(move |s| s.attitude_rad[i]),
        ));
        v.push((
            format!("attitude_setpoint_rad/{axis}"),
            Box::new(move |s| s.attitude_setpoint_rad[i]),
        ));
    }
    for i in 0..4 {
        v.push((
            format!("rotor_speed_rad_s/m{}", i + 1),
            Box::new(move |s| s.rotor_speed_rad_s[i]),
        ));
        v.push((
            format!("rotor_command_rad_s/m{}", i + 1),
            Box::new(move |s| s.rotor_command_rad_s[i]),
        ));
        v.push((format!("arm_m/{}", i + 1), Box::new(move |s| s.arm_m[i])));
        v.push((
            format!("arm_command_m/{}", i + 1),
            Box::new(move |s| s.arm_command_m[i]),
        ));
    }
    v.push((
        "saturation/motor".into(),
        Box::new(|s| f64::from(u8::from(s.motor_saturated))),
    ));
    v.push((
        "saturation/arm".into(),
        Box::new(|s| f64::from(u8::from(s.arm_saturated))),
    ));
    v.push(("phase".into(), Box::new(|s| f64::from(s.phase))));
    v
}

/// The layout of an experiment recording of the flights under `roots`: the 3D scene, then
/// the paper's figures 8 to 12 as tabs (altitude, x, pitch, y, roll), plus rotors, arms and
/// saturation; every flight overlays in each. (Rerun's entity filters take `/**` only at the
/// end, so each plot names every flight's scalar.)
///
/// ```
/// let roots = ["experiment/payload_tracking/val/3.37kg".to_string()];
/// let _ = valhil_logger::experiment::experiment_blueprint(&roots);
/// ```
pub fn experiment_blueprint(roots: &[String]) -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{Blueprint, Horizontal, Spatial3DView, Tabs, TimeSeriesView};
    let series = |name: &str, leaves: &[&str]| {
        TimeSeriesView::new(name).with_origin("/").with_contents(
            roots
                .iter()
                .flat_map(|r| leaves.iter().map(move |l| format!("+ {r}/{l}")))
                .collect::<Vec<_>>(),
        )
    };
    Blueprint::new(Horizontal::new([
        Spatial3DView::new("trajectories (fig 7)")
            .with_origin("world")
            .into(),
        Tabs::new([
            series("altitude (fig 8)", &["position_m/z", "setpoint_m/z"]).into(),
            series("x (fig 9)", &["position_m/x", "setpoint_m/x"]).into(),
            series("pitch (fig 10)", &["attitude_rad/pitch"]).into(),
            series("y (fig 11)", &["position_m/y", "setpoint_m/y"]).into(),
            series("roll (fig 12)", &["attitude_rad/roll"]).into(),
            series("yaw", &["attitude_rad/yaw"]).into(),
            series("rotors", &["rotor_speed_rad_s/**"]).into(),
            series("arms", &["arm_m/**"]).into(),
            series("saturation", &["saturation/**"]).into(),
        ])
        .into(),
    ]))
}
