//! Controller side of the AHRS and GNSS: [`SensorReader`] turns `ahrs.Solution` and
//! `gnss.Fix2` from the bus back into the plant's state variables.
//!
//! The frame conventions ([`frames`]) and the geodetic conversions ([`geodetic`]) are the
//! ones [`crate::emulated::sensors`] uses, inverted:
//!
//! - attitude: the quaternion (normalized) gives `R_ned_frd`, `R_enu_flu = T R_ned_frd F`,
//!   and the ZYX Euler angles of that (roll and yaw in `(-π, π]`, pitch in `[-π/2, π/2]`);
//! - Euler rates: `W(φ, θ)⁻¹ F ω_frd` with the decoded attitude (exact kinematics; singular
//!   at ±90° pitch);
//! - specific force: `F a_frd`;
//! - position: the geodetic fix through the exact local tangent plane at
//!   [`SensorReaderConfig::home`] (height above the ellipsoid), ENU;
//! - velocity: `ned_velocity` (NED at the vehicle) rotated into the home ENU axes.
//!
//! What limits the round trip is the wire: `float16` attitude, rates and acceleration (11
//! significant bits: a relative error up to 2⁻¹¹ per component), latitude and longitude in
//! 1e-8° (about 1.1 mm), heights in mm, velocities in `float32`.
//!
//! Each source has a freshness timeout; [`SensorReader::is_fresh`] wants both. Messages are
//! stamped with the `now_ns` of the call that read them, and keep the sender's timestamp.
//! Malformed frames are counted ([`SensorReader::malformed_frames`]), invalid messages
//! (non-finite values, a zero quaternion) and fixes worse than 3D are counted and ignored.

#![warn(missing_docs)]

pub mod frames;
pub mod geodetic;

use serde::{Deserialize, Serialize};

use crate::can::{AcceptanceFilter, CanBus, CanError, CanFrame};
use crate::config::{ConfigError, key, ms_to_ns, positive};
use crate::dronecan::{
    AhrsSolution, CanId, Decoder, ErrorReason, Fix2, FixStatus, KnownMessage, Message, NodeId,
    ReassemblerConfig, RxStats,
};
use frames::{
    enu_flu_from_ned_frd, euler_from_rotation, euler_rates_from_body_rates, frd_to_flu,
    rotation_from_quaternion,
};
use geodetic::{Geodetic, LocalTangentPlane};

/// Most frames one [`SensorReader::poll`] reads.
pub const MAX_FRAMES_PER_POLL: usize = 1024;

/// Configuration of a [`SensorReader`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorReaderConfig {
    /// Origin of the ENU frame the estimate is given in (must match the plant's).
    pub home: Geodetic,
    /// Accept `ahrs.Solution` only from this node (any node when absent); default 20.
    pub ahrs_node_id: Option<u8>,
    /// Accept `gnss.Fix2` only from this node (any node when absent); default 21.
    pub gnss_node_id: Option<u8>,
    /// The attitude is stale after this long without an `ahrs.Solution` (ms); default 50.
    pub ahrs_timeout_ms: f64,
    /// The position is stale after this long without a 3D fix (ms); default 200.
    pub gnss_timeout_ms: f64,
}

impl Default for SensorReaderConfig {
    fn default() -> Self {
        Self {
            home: Geodetic::default(),
            ahrs_node_id: Some(20),
            gnss_node_id: Some(21),
            ahrs_timeout_ms: 50.0,
            gnss_timeout_ms: 200.0,
        }
    }
}

impl SensorReaderConfig {
    /// Checks every key; the error names it under `prefix`.
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        let k = |n: &str| key(prefix, n);
        self.home.validate(&k("home"))?;
        for (name, id) in [
            ("ahrs_node_id", self.ahrs_node_id),
            ("gnss_node_id", self.gnss_node_id),
        ] {
            if let Some(id) = id {
                crate::config::node_id(k(name), id)?;
            }
        }
        positive(k("ahrs_timeout_ms"), self.ahrs_timeout_ms)?;
        positive(k("gnss_timeout_ms"), self.gnss_timeout_ms)?;
        Ok(())
    }
}

/// Where and when one source's last message came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SourceStamp {
    /// Sending node.
    pub node_id: u8,
    /// The message's own timestamp (µs; 0 when the sender did not know the time).
    pub timestamp_us: u64,
    /// `now_ns` of the call that read it.
    pub received_ns: u64,
    /// The bus stamp ([`crate::can::TimestampedFrame::timestamp_ns`]) of the frame that
    /// completed the transfer: its send time on the `shm` bus, the kernel's receive stamp on
    /// SocketCAN. Where the end-to-end latency of a HIL run starts.
    pub frame_ns: u64,
}

/// The last GNSS solution's quality.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GnssQuality {
    /// Fix status.
    pub status: FixStatus,
    /// Satellites used.
    pub sats_used: u8,
}

/// The state as the sensors report it, in the plant's frames (ENU world, FLU body, ZYX Euler).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StateEstimate {
    /// Position relative to home, ENU (m).
    pub position_m: [f64; 3],
    /// Velocity, ENU (m/s).
    pub velocity_m_s: [f64; 3],
    /// Roll, pitch, yaw (rad).
    pub euler_rad: [f64; 3],
    /// Roll, pitch, yaw rates (rad/s).
    pub euler_rate_rad_s: [f64; 3],
    /// Body angular velocity, FLU (rad/s), as decoded.
    pub body_rate_rad_s: [f64; 3],
    /// Specific force, FLU (m/s²).
    pub specific_force_body_m_s2: [f64; 3],
    /// Geodetic position of the last fix.
    pub geodetic: Option<Geodetic>,
    /// Last `ahrs.Solution` (attitude, rates, specific force).
    pub ahrs: Option<SourceStamp>,
    /// Last accepted `gnss.Fix2` (position, velocity).
    pub gnss: Option<SourceStamp>,
    /// Quality of the last `gnss.Fix2` seen (accepted or not).
    pub gnss_quality: Option<GnssQuality>,
}

/// Freshness of each source.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Freshness {
    /// Attitude within `ahrs_timeout_ms`.
    pub ahrs: bool,
    /// Position within `gnss_timeout_ms`.
    pub gnss: bool,
}

/// Event counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SensorReaderCounters {
    /// `ahrs.Solution` messages accepted.
    pub ahrs_accepted: u64,
    /// `gnss.Fix2` messages accepted.
    pub gnss_accepted: u64,
    /// Messages with non-finite values or a degenerate quaternion, ignored.
    pub invalid: u64,
    /// `gnss.Fix2` with a fix worse than 3D, ignored.
    pub no_fix: u64,
    /// Sensor messages from a node other than the configured one, ignored.
    pub wrong_source: u64,
}

/// Why the reader failed.
#[derive(Debug, thiserror::Error)]
pub enum SensorReaderError {
    /// The configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The bus failed.
    #[error(transparent)]
    Can(#[from] CanError),
}

/// Decodes `ahrs.Solution` and `gnss.Fix2` into a [`StateEstimate`]; see the
/// [module docs](self) and the example of [`crate::emulated::sensors`].
#[derive(Debug, Clone)]
pub struct SensorReader {
    config: SensorReaderConfig,
    ltp: LocalTangentPlane,
    ahrs_timeout_ns: u64,
    gnss_timeout_ns: u64,
    decoder: Decoder,
    estimate: StateEstimate,
    counters: SensorReaderCounters,
}

impl SensorReader {
    /// The acceptance filters of a bus participant that feeds only a reader: they pass
    /// `ahrs.Solution` and `gnss.Fix2` from any node (so frames from an unexpected node are
    /// still seen and counted as [`SensorReaderCounters::wrong_source`]) and nothing else, so ESC
    /// traffic never reaches the reader. On SocketCAN the kernel applies them, and the other
    /// frames no longer wake the reading process (see [`crate::can::AcceptanceFilter`]).
    ///
    /// ```
    /// use valhil_drivers::can::passes;
    /// use valhil_drivers::dronecan::{CanId, NodeId, Priority};
    /// use valhil_drivers::sensors::SensorReader;
    /// let id = |t| CanId::message(Priority::new(16).unwrap(), t, NodeId::new(5).unwrap()).to_raw();
    /// let f = SensorReader::bus_filters();
    /// assert!(passes(&f, id(1000)) && passes(&f, id(1063)));
    /// assert!(!passes(&f, id(1030)) && !passes(&f, id(1034))); // esc.RawCommand, esc.Status
    /// ```
    pub fn bus_filters() -> [AcceptanceFilter; 2] {
        [
            CanId::message_filter(AhrsSolution::DATA_TYPE_ID),
            CanId::message_filter(Fix2::DATA_TYPE_ID),
        ]
    }

    /// A reader; fails when the configuration is invalid.
    pub fn new(config: SensorReaderConfig) -> Result<Self, SensorReaderError> {
        config.validate("reader")?;
        Ok(Self {
            ltp: LocalTangentPlane::new(config.home),
            ahrs_timeout_ns: ms_to_ns(config.ahrs_timeout_ms),
            gnss_timeout_ns: ms_to_ns(config.gnss_timeout_ms),
            decoder: Decoder::new(ReassemblerConfig::default()),
            estimate: StateEstimate::default(),
            counters: SensorReaderCounters::default(),
            config,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SensorReaderConfig {
        &self.config
    }

    /// Reads every pending frame (at most [`MAX_FRAMES_PER_POLL`]); returns how many.
    pub fn poll<B: CanBus + ?Sized>(
        &mut self,
        bus: &mut B,
        now_ns: u64,
    ) -> Result<usize, SensorReaderError> {
        let mut n = 0;
        while n < MAX_FRAMES_PER_POLL {
            let Some(f) = bus.try_recv_timestamped()? else {
                break;
            };
            n += 1;
            self.handle_frame_at(&f.frame, now_ns, f.timestamp_ns);
        }
        self.decoder.expire(now_ns);
        Ok(n)
    }

    /// Takes one frame received at `now_ns`, stamped `now_ns` too. Never panics.
    pub fn handle_frame(&mut self, frame: &CanFrame, now_ns: u64) {
        self.handle_frame_at(frame, now_ns, now_ns);
    }

    /// Takes one frame read at `now_ns` whose bus stamp is `frame_ns` (kept as the source's
    /// [`SourceStamp::frame_ns`] when it completes a message). Never panics.
    pub fn handle_frame_at(&mut self, frame: &CanFrame, now_ns: u64, frame_ns: u64) {
        let Ok(Some(received)) = self.decoder.push(frame, now_ns) else {
            return;
        };
        let Some(source) = received.id.source().map(NodeId::get) else {
            return;
        };
        match &received.message {
            KnownMessage::AhrsSolution(s) => {
                if self.config.ahrs_node_id.is_some_and(|id| id != source) {
                    self.counters.wrong_source += 1;
                } else if self.apply_ahrs(s, source, now_ns, frame_ns) {
                    self.counters.ahrs_accepted += 1;
                } else {
                    self.counters.invalid += 1;
                }
            }
            KnownMessage::Fix2(f) => {
                if self.config.gnss_node_id.is_some_and(|id| id != source) {
                    self.counters.wrong_source += 1;
                    return;
                }
                self.estimate.gnss_quality = Some(GnssQuality {
                    status: f.status,
                    sats_used: f.sats_used,
                });
                if f.status != FixStatus::Fix3d {
                    self.counters.no_fix += 1;
                } else if self.apply_fix(f, source, now_ns, frame_ns) {
                    self.counters.gnss_accepted += 1;
                } else {
                    self.counters.invalid += 1;
                }
            }
            _ => {}
        }
    }

    fn apply_ahrs(&mut self, s: &AhrsSolution, source: u8, now_ns: u64, frame_ns: u64) -> bool {
        let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
        if !(finite(&s.orientation_xyzw)
            && finite(&s.angular_velocity_rad_s)
            && finite(&s.linear_acceleration_m_s2))
        {
            return false;
        }
        let Some(r_ned_frd) = rotation_from_quaternion(s.orientation_xyzw.map(f64::from)) else {
            return false;
        };
        let euler = euler_from_rotation(&enu_flu_from_ned_frd(&r_ned_frd));
        let body = frd_to_flu(s.angular_velocity_rad_s.map(f64::from));
        let e = &mut self.estimate;
        e.euler_rad = euler;
        e.body_rate_rad_s = body;
        e.euler_rate_rad_s = euler_rates_from_body_rates(euler, body);
        e.specific_force_body_m_s2 = frd_to_flu(s.linear_acceleration_m_s2.map(f64::from));
        e.ahrs = Some(SourceStamp {
            node_id: source,
            timestamp_us: s.timestamp.usec,
            received_ns: now_ns,
            frame_ns,
        });
        true
    }

    fn apply_fix(&mut self, f: &Fix2, source: u8, now_ns: u64, frame_ns: u64) -> bool {
        if !f.ned_velocity_m_s.iter().all(|v| v.is_finite()) {
            return false;
        }
        let geo = Geodetic {
            latitude_deg: f.latitude_deg(),
            longitude_deg: f.longitude_deg(),
            height_m: f.height_ellipsoid_m(),
        };
        if geo.validate("").is_err() {
            return false;
        }
        let e = &mut self.estimate;
        e.position_m = self.ltp.to_local(&geo);
        e.velocity_m_s = self
            .ltp
            .ned_vector_at_to_enu(f.ned_velocity_m_s.map(f64::from), &geo);
        e.geodetic = Some(geo);
        e.gnss = Some(SourceStamp {
            node_id: source,
            timestamp_us: f.timestamp.usec,
            received_ns: now_ns,
            frame_ns,
        });
        true
    }

    /// The current estimate.
    pub fn estimate(&self) -> &StateEstimate {
        &self.estimate
    }

    /// Freshness of each source at `now_ns`.
    pub fn freshness(&self, now_ns: u64) -> Freshness {
        let fresh = |s: Option<SourceStamp>, timeout| {
            s.is_some_and(|s| now_ns.saturating_sub(s.received_ns) <= timeout)
        };
        Freshness {
            ahrs: fresh(self.estimate.ahrs, self.ahrs_timeout_ns),
            gnss: fresh(self.estimate.gnss, self.gnss_timeout_ns),
        }
    }

    /// True when both the attitude and the position are fresh at `now_ns`.
    pub fn is_fresh(&self, now_ns: u64) -> bool {
        let f = self.freshness(now_ns);
        f.ahrs && f.gnss
    }

    /// Event counters.
    pub fn counters(&self) -> &SensorReaderCounters {
        &self.counters
    }

    /// Receive counters of the DroneCAN decoder.
    pub fn rx_stats(&self) -> &RxStats {
        self.decoder.stats()
    }

    /// Frames dropped as malformed (every decoder error except unknown data types).
    pub fn malformed_frames(&self) -> u64 {
        let s = self.decoder.stats();
        s.total_errors() - s.count(ErrorReason::UnknownDataType)
    }
}
