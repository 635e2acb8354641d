//! Field-by-field little-endian encoding of the journaled samples.
//!
//! A sample's memory image holds padding bytes whose values are not defined, so a journal
//! stores each field in declaration order, little-endian, without padding: every bit of every
//! field, and nothing else. [`Fields::visit`] names each scalar for the replay's comparison.

use valhil_drivers::can::{CanFrame, TimestampedFrame};

use crate::ipc::samples::{
    ActuatorCommand, ActuatorFeedback, EscHealth, FaultCommand, OperatorCommand, ParamChange,
    PlantTruth, SetpointSample, StateEstimate, TicHealth,
};
use crate::nodes::actuators::tic::TicSnapshot;
use crate::rtloop::Tick;

/// One scalar of a sample, as the comparison sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scalar {
    /// An unsigned integer field (flags, counters, times).
    Int(u64),
    /// A floating-point field.
    Float(f64),
}

impl Scalar {
    /// The scalar's bits (a float's `to_bits`): what "bit-for-bit" compares.
    pub fn bits(self) -> u64 {
        match self {
            Scalar::Int(v) => v,
            Scalar::Float(v) => v.to_bits(),
        }
    }

    /// The scalar as a number, for differences.
    pub fn value(self) -> f64 {
        match self {
            Scalar::Int(v) => v as f64,
            Scalar::Float(v) => v,
        }
    }
}

impl std::fmt::Display for Scalar {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Scalar::Int(v) => write!(f, "{v}"),
            Scalar::Float(v) => write!(f, "{v:?} (bits {:#018x})", v.to_bits()),
        }
    }
}

/// A reader over a record's bytes; `None` when it runs short.
pub struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    /// A reader at the start of `bytes`.
    pub fn new(bytes: &'a [u8]) -> Self {
        Self { bytes, pos: 0 }
    }

    /// The next `n` bytes.
    pub fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let end = self.pos.checked_add(n)?;
        let s = self.bytes.get(self.pos..end)?;
        self.pos = end;
        Some(s)
    }

    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.bytes.len() - self.pos
    }

    /// Bytes read so far.
    pub fn position(&self) -> usize {
        self.pos
    }
}

/// A value the journal stores field by field.
pub trait Fields: Sized {
    /// Encoded size (bytes).
    const SIZE: usize;
    /// Appends the encoding.
    fn put(&self, out: &mut Vec<u8>);
    /// Reads one value; `None` when the bytes run short.
    fn get(r: &mut Reader<'_>) -> Option<Self>;
    /// Calls `f` with each scalar and its name under `name`.
    fn visit(&self, name: &str, f: &mut dyn FnMut(&str, Scalar));
}

macro_rules! int_fields {
    ($($t:ty),*) => {$(
        impl Fields for $t {
            const SIZE: usize = std::mem::size_of::<$t>();
            fn put(&self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
            fn get(r: &mut Reader<'_>) -> Option<Self> {
                Some(<$t>::from_le_bytes(r.take(Self::SIZE)?.try_into().ok()?))
            }
            fn visit(&self, name: &str, f: &mut dyn FnMut(&str, Scalar)) {
                f(name, Scalar::Int(u64::from(*self)));
            }
        }
    )*};
}
int_fields!(u8, u16, u32, u64);

impl Fields for i32 {
    const SIZE: usize = 4;
    fn put(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
    fn get(r: &mut Reader<'_>) -> Option<Self> {
        Some(i32::from_le_bytes(r.take(4)?.try_into().ok()?))
    }
    fn visit(&self, name: &str, f: &mut dyn FnMut(&str, Scalar)) {
        f(name, Scalar::Int(u64::from(*self as u32)));
    }
}

impl Fields for bool {
    const SIZE: usize = 1;
    fn put(&self, out: &mut Vec<u8>) {
        out.push(u8::from(*self));
    }
    /// `None` for any byte but 0 or 1.
    fn get(r: &mut Reader<'_>) -> Option<Self> {
        match r.take(1)?[0] {
            0 => Some(false),
            1 => Some(true),
            _ => None,
        }
    }
    fn visit(&self, name: &str, f: &mut dyn FnMut(&str, Scalar)) {
        f(name, Scalar::Int(u64::from(*self)));
    }
}

/// A CAN frame: its 29-bit id, its length and its 8 data bytes (unused ones zero), the data
/// compared as one little-endian integer.
impl Fields for CanFrame {
    const SIZE: usize = 4 + 1 + 8;
    fn put(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.id().to_le_bytes());
        out.push(self.len() as u8);
        let mut d = [0u8; 8];
        d[..self.len()].copy_from_slice(self.data());
        out.extend_from_slice(&d);
    }
    /// `None` for an id or a length no frame can have.
    fn get(r: &mut Reader<'_>) -> Option<Self> {
        let id = u32::get(r)?;
        let len = usize::from(u8::get(r)?);
        let d = r.take(8)?;
        CanFrame::new(id, d.get(..len)?).ok()
    }
    fn visit(&self, name: &str, f: &mut dyn FnMut(&str, Scalar)) {
        let mut d = [0u8; 8];
        d[..self.len()].copy_from_slice(self.data());
        f(&format!("{name}.id"), Scalar::Int(u64::from(self.id())));
        f(&format!("{name}.len"), Scalar::Int(self.len() as u64));
        f(&format!("{name}.data"), Scalar::Int(u64::from_le_bytes(d)));
    }
}

impl Fields for TimestampedFrame {
    const SIZE: usize = CanFrame::SIZE + 8;
    fn put(&self, out: &mut Vec<u8>) {
        self.frame.put(out);
        self.timestamp_ns.put(out);
    }
    fn get(r: &mut Reader<'_>) -> Option<Self> {
        Some(Self {
            frame: CanFrame::get(r)?,
            timestamp_ns: u64::get(r)?,
        })
    }
    fn visit(&self, name: &str, f: &mut dyn FnMut(&str, Scalar)) {
        self.frame.visit(name, f);
        f(
            &format!("{name}.timestamp_ns"),
            Scalar::Int(self.timestamp_ns),
        );
    }
}

/// Appends `v` as a count (u32) and its items.
pub fn put_vec<T: Fields>(v: &[T], out: &mut Vec<u8>) {
    out.extend_from_slice(&(v.len().min(u32::MAX as usize) as u32).to_le_bytes());
    for x in v.iter().take(u32::MAX as usize) {
        x.put(out);
    }
}

/// Reads what [`put_vec`] wrote; the message names `what` and says what is wrong. A count
/// that the bytes left cannot hold is refused before anything is allocated.
pub fn get_vec<T: Fields>(r: &mut Reader<'_>, what: &str) -> Result<Vec<T>, String> {
    let at = r.position();
    let n =
        u32::get(r).ok_or_else(|| format!("{what}: the record ends before its count"))? as usize;
    if n.saturating_mul(T::SIZE) > r.remaining() {
        return Err(format!(
            "{what}: count {n} at payload offset {at} needs {} bytes, {} are left",
            n.saturating_mul(T::SIZE),
            r.remaining()
        ));
    }
    (0..n)
        .map(|i| T::get(r).ok_or_else(|| format!("{what}[{i}] does not decode")))
        .collect()
}

impl Fields for f64 {
    const SIZE: usize = 8;
    fn put(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_bits().to_le_bytes());
    }
    fn get(r: &mut Reader<'_>) -> Option<Self> {
        Some(f64::from_bits(u64::from_le_bytes(
            r.take(8)?.try_into().ok()?,
        )))
    }
    fn visit(&self, name: &str, f: &mut dyn FnMut(&str, Scalar)) {
        f(name, Scalar::Float(*self));
    }
}

impl<T: Fields + Copy + Default, const N: usize> Fields for [T; N] {
    const SIZE: usize = T::SIZE * N;
    fn put(&self, out: &mut Vec<u8>) {
        for v in self {
            v.put(out);
        }
    }
    fn get(r: &mut Reader<'_>) -> Option<Self> {
        let mut a = [T::default(); N];
        for v in &mut a {
            *v = T::get(r)?;
        }
        Some(a)
    }
    fn visit(&self, name: &str, f: &mut dyn FnMut(&str, Scalar)) {
        for (i, v) in self.iter().enumerate() {
            v.visit(&format!("{name}[{i}]"), f);
        }
    }
}

/// Implements [`Fields`] for a struct from the list of all its fields (a test checks that
/// the list is complete: the encoded size covers the struct's fields).
macro_rules! struct_fields {
    ($t:ty { $($f:ident: $ft:ty),* $(,)? }) => {
        impl Fields for $t {
            const SIZE: usize = 0 $(+ <$ft as Fields>::SIZE)*;
            fn put(&self, out: &mut Vec<u8>) {
                $(self.$f.put(out);)*
            }
            fn get(r: &mut Reader<'_>) -> Option<Self> {
                Some(Self { $($f: <$ft>::get(r)?),* })
            }
            fn visit(&self, name: &str, f: &mut dyn FnMut(&str, Scalar)) {
                $(self.$f.visit(&if name.is_empty() {
                    stringify!($f).to_string()
                } else {
                    format!("{name}.{}", stringify!($f))
                }, f);)*
            }
        }
    };
}

struct_fields!(Tick {
    index: u64,
    seq: u64,
    deadline_ns: u64,
    wake_ns: u64,
    skipped: u64,
    period_ns: u64,
    start_ns: u64,
});
struct_fields!(StateEstimate {
    timestamp_ns: u64,
    sequence: u64,
    position_m: [f64; 3],
    velocity_m_s: [f64; 3],
    attitude_rad: [f64; 3],
    rates_rad_s: [f64; 3],
    source_timestamp_ns: u64,
    source_sequence: u64,
});
struct_fields!(EscHealth {
    rpm: f64,
    voltage_v: f64,
    current_a: f64,
    temperature_k: f64,
    error_count: u32,
    lost: u8,
});
struct_fields!(TicHealth {
    operation_state: u8,
    lost: u8,
    error_bits: u32,
});
struct_fields!(ActuatorFeedback {
    timestamp_ns: u64,
    sequence: u64,
    rotor_speed_rad_s: [f64; 4],
    arm_m: [f64; 4],
    esc: [EscHealth; 4],
    tic: [TicHealth; 4],
    failsafe: u8,
    failsafe_reason: u32,
    armed: u8,
    failsafe_count: u32,
    foreign_commands: u64,
    esc_command_sent_ns: u64,
    esc_command_source_ns: u64,
    esc_command_sequence: u64,
});
struct_fields!(ActuatorCommand {
    timestamp_ns: u64,
    sequence: u64,
    rotor_speed_rad_s: [f64; 4],
    arm_m: [f64; 4],
    state_sequence: u64,
    state_timestamp_ns: u64,
    armed: u8,
    motor_saturated: [u8; 4],
    arm_saturated: [u8; 4],
    thrust_saturated: u8,
    torque_saturated: [u8; 3],
    incarnation: u64,
    incarnation_token: u64,
    source_timestamp_ns: u64,
});
struct_fields!(ParamChange {
    timestamp_ns: u64,
    sequence: u64,
    value: f64,
    len: u8,
    key: [u8; crate::params::PARAM_KEY_LEN],
});
struct_fields!(OperatorCommand {
    timestamp_ns: u64,
    sequence: u64,
    command: u8,
});
struct_fields!(FaultCommand {
    timestamp_ns: u64,
    sequence: u64,
    action: u8,
    len: u16,
    text: [u8; crate::ipc::inject::INJECT_TEXT_LEN],
});
struct_fields!(PlantTruth {
    timestamp_ns: u64,
    sequence: u64,
    sim_time_s: f64,
    position_m: [f64; 3],
    velocity_m_s: [f64; 3],
    attitude_rad: [f64; 3],
    rates_rad_s: [f64; 3],
    rotor_speed_rad_s: [f64; 4],
    arm_m: [f64; 4],
    inputs: [f64; 4],
    on_ground: u8,
    airborne_once: u8,
    crashed: u8,
});
struct_fields!(TicSnapshot {
    targets_m: [f64; 4],
    measured_m: [f64; 4],
    operation_state: [u8; 4],
    error_bits: [u32; 4],
    failures: [u32; 4],
    faulted: [bool; 4],
});
struct_fields!(SetpointSample {
    timestamp_ns: u64,
    sequence: u64,
    position_m: [f64; 3],
    velocity_m_s: [f64; 3],
    yaw_rad: f64,
    phase: u8,
    reached_altitude: u8,
});

#[cfg(test)]
mod tests {
    use super::*;

    /// The field lists are complete: each struct's fields, as the compiler lays them out, take
    /// no more bytes than the encoding plus the padding the layout needs (a field left out of
    /// a list would also fail to compile in `get`, which builds the struct from the list).
    #[test]
    fn encodings_cover_the_structs() {
        fn check<T: Fields>(align: usize) {
            let size = std::mem::size_of::<T>();
            assert!(T::SIZE <= size, "{}", std::any::type_name::<T>());
            assert!(size - T::SIZE < 8 * align, "{}", std::any::type_name::<T>());
        }
        check::<StateEstimate>(1);
        check::<ActuatorFeedback>(4);
        check::<ActuatorCommand>(1);
        check::<SetpointSample>(1);
        check::<ParamChange>(1);
        check::<OperatorCommand>(1);
        check::<TicSnapshot>(1);
        check::<FaultCommand>(1);
        check::<PlantTruth>(1);
        assert_eq!(StateEstimate::SIZE, std::mem::size_of::<StateEstimate>());
    }

    /// Encoding and decoding give the same bits back, NaN payloads included.
    #[test]
    fn round_trip_is_bit_exact() {
        let mut c = ActuatorCommand {
            rotor_speed_rad_s: [1.5, -0.0, f64::from_bits(0x7ff8_0000_dead_beef), 4.0],
            torque_saturated: [1, 0, 7],
            incarnation: 3,
            ..ActuatorCommand::default()
        };
        c.arm_m[2] = 0.25;
        let mut out = Vec::new();
        c.put(&mut out);
        assert_eq!(out.len(), ActuatorCommand::SIZE);
        let back = ActuatorCommand::get(&mut Reader::new(&out)).unwrap();
        let (mut a, mut b) = (Vec::new(), Vec::new());
        c.visit("", &mut |n, s| a.push((n.to_string(), s.bits())));
        back.visit("", &mut |n, s| b.push((n.to_string(), s.bits())));
        assert_eq!(a, b);
        assert!(a.iter().any(|(n, _)| n == "torque_saturated[2]"));
        assert!(ActuatorCommand::get(&mut Reader::new(&out[..10])).is_none());
    }
}
