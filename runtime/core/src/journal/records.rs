//! The records of the nodes that talk to devices: the actuators (ESCs on the bus, Tic boards),
//! the sensors (AHRS and GNSS on the bus) and the plant (its emulated ESCs and sensors on two
//! bus participants, its emulated Tic boards on a pty). Besides the tick, the stream inputs and the
//! stream outputs, such a record holds the tick's [`DeviceTape`]: everything the node's devices
//! gave it (the frames it received, with their stamps; the Tic boards' snapshot; the send time
//! the bus reported) and everything it gave them (the frames it sent, the arm targets). The
//! replay plays the first half back through test doubles of the devices and compares the
//! second half, with the stream outputs, bit for bit.
//!
//! Payload layout, each part as in [`super::codec`] (`vec`: a u32 count, then the items;
//! `opt`: a presence byte, then the value):
//!
//! | record | payload |
//! |---|---|
//! | actuators | tick, `vec` operator commands, `opt` command, `opt` state, `opt` param, tape, feedback |
//! | sensors | tick, tape, `opt` state estimate |
//! | plant | tick, `vec` live fault commands, the ESC participant's tape, the sensor participant's tape, the serial tape, truth |
//!
//! and a tape is: `vec` frames received before the tick (a triggered loop's wait), `vec`
//! frames received in the tick, `opt` last send time, `opt` Tic snapshot, `vec` frames sent,
//! `opt` arm targets (m); a serial tape is the bytes read from the pty, then the bytes written
//! to it (each a `vec`).

use valhil_drivers::can::{CanFrame, TimestampedFrame};

use super::codec::{Fields, Reader, get_vec, put_vec};
use super::{Record, get_opt, put_opt};
use crate::ipc::samples::{
    ActuatorCommand, ActuatorFeedback, FaultCommand, OperatorCommand, ParamChange, PlantTruth,
    StateEstimate,
};
use crate::nodes::NodeName;
use crate::nodes::actuators::ActuatorsInput;
use crate::nodes::actuators::tic::TicSnapshot;
use crate::rtloop::Tick;

/// What a node's devices gave it and what it gave them, in one tick (see the
/// [module docs](self)). Filled by the taped devices of a journaling node
/// ([`crate::nodes::tape`]); the vectors keep their capacity from tick to tick.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DeviceTape {
    /// Frames received after the previous tick and before this one (a triggered sensors
    /// loop reads the bus while it waits), with their stamps.
    pub wait_rx: Vec<TimestampedFrame>,
    /// Frames received during the tick, with their stamps.
    pub rx: Vec<TimestampedFrame>,
    /// What the bus answered the last time the node asked for `last_send_ns` in the tick.
    pub last_send_ns: Option<u64>,
    /// The Tic boards' snapshot the node read in the tick (the actuators).
    pub tics: Option<TicSnapshot>,
    /// Frames the node sent in the tick, in order (an output).
    pub tx: Vec<CanFrame>,
    /// The arm targets the node set in the tick (m; an output).
    pub tic_targets_m: Option<[f64; 4]>,
    /// Between [`begin_tick`](Self::begin_tick) and [`clear`](Self::clear).
    in_tick: bool,
}

impl DeviceTape {
    /// From now on, frames received are the tick's (not the wait's).
    pub fn begin_tick(&mut self) {
        self.in_tick = true;
    }

    /// Empties the tape for the next tick (keeping the vectors' capacity); frames received
    /// from now on are the next wait's.
    pub fn clear(&mut self) {
        self.wait_rx.clear();
        self.rx.clear();
        self.last_send_ns = None;
        self.tics = None;
        self.tx.clear();
        self.tic_targets_m = None;
        self.in_tick = false;
    }

    /// Records a frame received.
    pub fn received(&mut self, f: TimestampedFrame) {
        if self.in_tick {
            self.rx.push(f);
        } else {
            self.wait_rx.push(f);
        }
    }

    /// Appends the tape's encoding.
    pub fn encode(&self, out: &mut Vec<u8>) {
        put_vec(&self.wait_rx, out);
        put_vec(&self.rx, out);
        put_opt(&self.last_send_ns, out);
        put_opt(&self.tics, out);
        put_vec(&self.tx, out);
        put_opt(&self.tic_targets_m, out);
    }

    /// Reads a tape; the message says what is wrong.
    pub fn decode(r: &mut Reader<'_>) -> Result<Self, String> {
        Ok(Self {
            wait_rx: get_vec(r, "frames received before the tick")?,
            rx: get_vec(r, "frames received")?,
            last_send_ns: get_opt(r, "last send time")?,
            tics: get_opt(r, "Tic snapshot")?,
            tx: get_vec(r, "frames sent")?,
            tic_targets_m: get_opt(r, "arm targets")?,
            in_tick: false,
        })
    }

    /// Appends the encoding of the tape's outputs alone (the frames sent and the arm targets):
    /// equal bytes, equal outputs, to the bit (the replay's fast comparison).
    pub fn encode_outputs(&self, out: &mut Vec<u8>) {
        put_vec(&self.tx, out);
        put_opt(&self.tic_targets_m, out);
    }

    /// Calls `f` with each scalar of the tape's outputs (the frames sent and the arm targets),
    /// named under `<prefix>tx` and `<prefix>tic_targets_m`; the count of frames comes first,
    /// so that a different number of frames is the first difference reported.
    pub fn visit_outputs(&self, prefix: &str, f: &mut dyn FnMut(&str, super::codec::Scalar)) {
        use super::codec::Scalar;
        f(
            &format!("{prefix}tx.frames"),
            Scalar::Int(self.tx.len() as u64),
        );
        for (i, fr) in self.tx.iter().enumerate() {
            fr.visit(&format!("{prefix}tx[{i}]"), f);
        }
        f(
            &format!("{prefix}tic_targets_m.set"),
            Scalar::Int(u64::from(self.tic_targets_m.is_some())),
        );
        if let Some(t) = &self.tic_targets_m {
            t.visit(&format!("{prefix}tic_targets_m"), f);
        }
    }
}

/// An error when a record's payload goes on after its last part.
pub(super) fn no_leftover(r: &Reader<'_>) -> Result<(), String> {
    if r.remaining() == 0 {
        Ok(())
    } else {
        Err(format!(
            "{} bytes left over after the output",
            r.remaining()
        ))
    }
}

/// One tick of the actuators node: the tick, what it read from its streams, its tape, and the
/// feedback it published.
#[derive(Debug, Clone, PartialEq)]
pub struct ActuatorsRecord {
    /// The tick.
    pub tick: Tick,
    /// The stream inputs.
    pub input: ActuatorsInput,
    /// The devices' side of the tick.
    pub tape: DeviceTape,
    /// What it published on `feedback`.
    pub output: ActuatorFeedback,
}

impl ActuatorsRecord {
    /// Appends the payload of a record of these parts (what the ports journal, without
    /// building the record).
    pub fn encode_parts(
        tick: &Tick,
        input: &ActuatorsInput,
        tape: &DeviceTape,
        output: &ActuatorFeedback,
        out: &mut Vec<u8>,
    ) {
        tick.put(out);
        put_vec(&input.operator, out);
        put_opt(&input.command, out);
        put_opt(&input.state, out);
        put_opt(&input.param, out);
        tape.encode(out);
        output.put(out);
    }
}

impl Record for ActuatorsRecord {
    const NODE: NodeName = NodeName::Actuators;

    fn encode(&self, out: &mut Vec<u8>) {
        Self::encode_parts(&self.tick, &self.input, &self.tape, &self.output, out);
    }

    fn decode(payload: &[u8]) -> Result<Self, String> {
        let mut r = Reader::new(payload);
        let tick = Tick::get(&mut r).ok_or("the tick runs past the record's end")?;
        let operator = get_vec::<OperatorCommand>(&mut r, "input `operator`")?;
        let command = get_opt::<ActuatorCommand>(&mut r, "input `command`")?;
        let state = get_opt::<StateEstimate>(&mut r, "input `state`")?;
        let param = get_opt::<ParamChange>(&mut r, "input `param`")?;
        let tape = DeviceTape::decode(&mut r)?;
        let output =
            ActuatorFeedback::get(&mut r).ok_or("output `feedback` runs past the record's end")?;
        no_leftover(&r)?;
        Ok(Self {
            tick,
            input: ActuatorsInput {
                operator,
                command,
                state,
                param,
            },
            tape,
            output,
        })
    }

    fn tick(&self) -> &Tick {
        &self.tick
    }
}

/// One tick of the sensors node: the tick, its tape (the AHRS and GNSS frames), and the state
/// estimate it published, if any.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorsRecord {
    /// The tick.
    pub tick: Tick,
    /// The devices' side of the tick.
    pub tape: DeviceTape,
    /// What it published on `state`.
    pub output: Option<StateEstimate>,
}

impl SensorsRecord {
    /// Appends the payload of a record of these parts.
    pub fn encode_parts(
        tick: &Tick,
        tape: &DeviceTape,
        output: &Option<StateEstimate>,
        out: &mut Vec<u8>,
    ) {
        tick.put(out);
        tape.encode(out);
        put_opt(output, out);
    }
}

impl Record for SensorsRecord {
    const NODE: NodeName = NodeName::Sensors;

    fn encode(&self, out: &mut Vec<u8>) {
        Self::encode_parts(&self.tick, &self.tape, &self.output, out);
    }

    fn decode(payload: &[u8]) -> Result<Self, String> {
        let mut r = Reader::new(payload);
        let tick = Tick::get(&mut r).ok_or("the tick runs past the record's end")?;
        let tape = DeviceTape::decode(&mut r)?;
        let output = get_opt::<StateEstimate>(&mut r, "output `state`")?;
        no_leftover(&r)?;
        Ok(Self { tick, tape, output })
    }

    fn tick(&self) -> &Tick {
        &self.tick
    }
}

/// The bytes a node's pty carried in one tick (the plant's emulated Tic boards).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SerialTape {
    /// Bytes read from the pty (the actuators' requests).
    pub rx: Vec<u8>,
    /// Bytes written to it (the boards' replies; an output).
    pub tx: Vec<u8>,
}

impl SerialTape {
    /// Empties the tape for the next tick.
    pub fn clear(&mut self) {
        self.rx.clear();
        self.tx.clear();
    }

    fn encode(&self, out: &mut Vec<u8>) {
        put_vec(&self.rx, out);
        put_vec(&self.tx, out);
    }

    fn decode(r: &mut Reader<'_>) -> Result<Self, String> {
        Ok(Self {
            rx: get_vec(r, "serial bytes read")?,
            tx: get_vec(r, "serial bytes written")?,
        })
    }

    /// Calls `f` with the bytes written: their count, then each (`tic_tx[i]`).
    pub fn visit_outputs(&self, f: &mut dyn FnMut(&str, super::codec::Scalar)) {
        f(
            "tic_tx.bytes",
            super::codec::Scalar::Int(self.tx.len() as u64),
        );
        for (i, b) in self.tx.iter().enumerate() {
            b.visit(&format!("tic_tx[{i}]"), f);
        }
    }
}

/// One tick of the plant node: the tick, the live faults it read, the tapes of its two bus
/// participants and of its Tic pty, and the truth it published.
#[derive(Debug, Clone)]
pub struct PlantRecord {
    /// The tick.
    pub tick: Tick,
    /// The live fault commands it read (`faults`).
    pub input: Vec<FaultCommand>,
    /// The emulated ESCs' participant.
    pub esc: DeviceTape,
    /// The emulated AHRS's and GNSS's participant.
    pub sensor: DeviceTape,
    /// The emulated Tic boards' pty.
    pub serial: SerialTape,
    /// What it published on `truth`.
    pub output: PlantTruth,
}

impl PlantRecord {
    /// Appends the payload of a record of these parts.
    pub fn encode_parts(
        tick: &Tick,
        input: &[FaultCommand],
        esc: &DeviceTape,
        sensor: &DeviceTape,
        serial: &SerialTape,
        output: &PlantTruth,
        out: &mut Vec<u8>,
    ) {
        tick.put(out);
        put_vec(input, out);
        esc.encode(out);
        sensor.encode(out);
        serial.encode(out);
        output.put(out);
    }
}

impl Record for PlantRecord {
    const NODE: NodeName = NodeName::Plant;

    fn encode(&self, out: &mut Vec<u8>) {
        Self::encode_parts(
            &self.tick,
            &self.input,
            &self.esc,
            &self.sensor,
            &self.serial,
            &self.output,
            out,
        );
    }

    fn decode(payload: &[u8]) -> Result<Self, String> {
        let mut r = Reader::new(payload);
        let tick = Tick::get(&mut r).ok_or("the tick runs past the record's end")?;
        let input = get_vec::<FaultCommand>(&mut r, "input `faults`")?;
        let esc = DeviceTape::decode(&mut r)?;
        let sensor = DeviceTape::decode(&mut r)?;
        let serial = SerialTape::decode(&mut r)?;
        let output = PlantTruth::get(&mut r).ok_or("output `truth` runs past the record's end")?;
        no_leftover(&r)?;
        Ok(Self {
            tick,
            input,
            esc,
            sensor,
            serial,
            output,
        })
    }

    fn tick(&self) -> &Tick {
        &self.tick
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(id: u32, data: &[u8], t: u64) -> TimestampedFrame {
        TimestampedFrame {
            frame: CanFrame::new(id, data).unwrap(),
            timestamp_ns: t,
        }
    }

    /// An actuators record with every part present comes back equal, and a record cut short
    /// anywhere is an error, never a panic.
    #[test]
    fn an_actuators_record_round_trips_and_refuses_truncation() {
        let mut tape = DeviceTape::default();
        tape.received(frame(0x123, &[1, 2], 5));
        tape.begin_tick();
        tape.received(frame(0x1abc_def0, &[9; 8], 6));
        tape.received(frame(7, &[], 7));
        tape.last_send_ns = Some(42);
        tape.tics = Some(TicSnapshot {
            faulted: [false, true, false, false],
            measured_m: [0.25, 0.2, 0.3, f64::from_bits(0x7ff8_0000_0000_0001)],
            ..TicSnapshot::default()
        });
        tape.tx.push(CanFrame::new(0x55, &[3, 4, 5]).unwrap());
        tape.tic_targets_m = Some([0.21, 0.22, 0.23, 0.24]);
        let rec = ActuatorsRecord {
            tick: Tick {
                index: 3,
                seq: 3,
                deadline_ns: 10,
                wake_ns: 11,
                skipped: 0,
                period_ns: 2_500_000,
                start_ns: 1,
            },
            input: ActuatorsInput {
                operator: vec![OperatorCommand {
                    timestamp_ns: 9,
                    sequence: 1,
                    command: 1,
                }],
                command: Some(ActuatorCommand {
                    sequence: 8,
                    ..ActuatorCommand::default()
                }),
                state: None,
                param: None,
            },
            tape,
            output: ActuatorFeedback {
                failsafe: 1,
                ..ActuatorFeedback::default()
            },
        };
        let mut out = Vec::new();
        rec.encode(&mut out);
        let mut back = ActuatorsRecord::decode(&out).unwrap();
        // The phase is not encoded: compare everything else.
        back.tape.in_tick = rec.tape.in_tick;
        assert_eq!(back.tape.wait_rx, rec.tape.wait_rx);
        assert_eq!(back.tape.rx, rec.tape.rx);
        assert_eq!(
            back.tape.tics.unwrap().measured_m[3].to_bits(),
            0x7ff8_0000_0000_0001
        );
        assert_eq!(back.input, rec.input);
        assert_eq!(back.tape.tx, rec.tape.tx);
        for cut in 0..out.len() {
            assert!(
                ActuatorsRecord::decode(&out[..cut]).is_err(),
                "cut at {cut}"
            );
        }
        let mut long = out.clone();
        long.push(0);
        assert!(
            ActuatorsRecord::decode(&long)
                .unwrap_err()
                .contains("left over")
        );
    }

    /// A count that the bytes left cannot hold is refused with its offset, before anything is
    /// allocated for it.
    #[test]
    fn an_impossible_count_is_refused_with_its_offset() {
        let mut out = Vec::new();
        Tick {
            index: 0,
            seq: 0,
            deadline_ns: 0,
            wake_ns: 0,
            skipped: 0,
            period_ns: 0,
            start_ns: 0,
        }
        .put(&mut out);
        out.extend_from_slice(&u32::MAX.to_le_bytes());
        let e = SensorsRecord::decode(&out).unwrap_err();
        assert!(e.contains("count 4294967295 at payload offset 56"), "{e}");
    }
}
