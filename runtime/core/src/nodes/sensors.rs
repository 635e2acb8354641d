//! The sensors node: decodes the AHRS and GNSS frames on the bus into a state estimate.
//!
//! Each estimate carries, as `source_timestamp_ns`, the bus stamp of the frame that completed
//! the AHRS solution it holds (the sender's send time on the `shm` bus, the kernel's receive
//! stamp on SocketCAN): where the end-to-end latency of a run starts.
//!
//! Its bus participant receives only `ahrs.Solution` and `gnss.Fix2` frames
//! ([`SensorReader::bus_filters`]): on SocketCAN the kernel drops every other frame before it
//! wakes the node; on the `shm` bus the participant drops them as it drains the bus (they
//! still wake it there: that bus has one wake-up for every frame). Its journal's tape holds
//! the frames that passed.
//!
//! On its timer (`run.schedule = "timer"`) the node publishes an estimate at every tick at
//! which the sources are fresh, new or not. Triggered, it waits on the bus for the next AHRS
//! solution ([`SensorsNode::wait_for_ahrs`]) and publishes once per new solution.

use std::time::Duration;

use anyhow::Result;
use valhil_drivers::can::CanBus;
use valhil_drivers::sensors::SensorReader;

use crate::config::{Config, Schedule};
use crate::ipc::samples::StateEstimate;
use crate::ipc::services::{SamplePublisher, Stream, StreamWaker};
use crate::journal::{JournalWriter, SensorsRecord};
use crate::nodes::tape::{Tape, TapedBus};
use crate::nodes::{EventSink, Node, NodeContext, NodeName, Ports, ProcessBus, schedule_of};
use crate::rtloop::{Tick, Wake};

/// Bus frames in, a state estimate out whenever the sources are fresh (triggered: whenever a
/// new AHRS solution arrived and the sources are fresh).
#[derive(Debug)]
pub struct SensorsNode<B: CanBus> {
    bus: B,
    reader: SensorReader,
    seq: u64,
    new_only: bool,
    published_ahrs: u64,
}

impl<B: CanBus> SensorsNode<B> {
    /// Blocks at most `timeout` on the bus for one frame and decodes it: the stamp of that
    /// frame when it completed a new AHRS solution (the trigger of a triggered sensors loop),
    /// `None` otherwise (a timeout, or any other frame: the caller waits again).
    pub fn wait_for_ahrs(&mut self, timeout: Duration) -> Result<Option<u64>> {
        let Some(f) = self.bus.recv_timestamped(timeout)? else {
            return Ok(None);
        };
        let before = self.reader.counters().ahrs_accepted;
        self.reader
            .handle_frame_at(&f.frame, f.timestamp_ns, f.timestamp_ns);
        Ok((self.reader.counters().ahrs_accepted > before).then_some(f.timestamp_ns))
    }
}

impl<B: CanBus> Node for SensorsNode<B> {
    const NAME: NodeName = NodeName::Sensors;
    /// Its participant on the bus.
    type Devices = B;
    type Input = ();
    /// The estimate, when the AHRS and the GNSS are fresh at this tick.
    type Output = Option<StateEstimate>;

    fn new(cfg: &Config, bus: B) -> Result<Self> {
        Ok(Self {
            bus,
            reader: SensorReader::new(cfg.run.sensor_reader.clone())?,
            seq: 0,
            new_only: schedule_of(cfg, NodeName::Sensors) == Schedule::Triggered,
            published_ahrs: 0,
        })
    }

    fn tick(&mut self, tick: &Tick, _: (), _: &mut dyn EventSink) -> Result<Self::Output> {
        let now = tick.wake_ns;
        self.reader.poll(&mut self.bus, now)?;
        if !self.reader.is_fresh(now) {
            return Ok(None);
        }
        let ahrs = self.reader.counters().ahrs_accepted;
        if self.new_only && ahrs == self.published_ahrs {
            return Ok(None);
        }
        self.published_ahrs = ahrs;
        let e = self.reader.estimate();
        self.seq += 1;
        Ok(Some(StateEstimate {
            position_m: e.position_m,
            velocity_m_s: e.velocity_m_s,
            attitude_rad: e.euler_rad,
            rates_rad_s: e.euler_rate_rad_s,
            source_timestamp_ns: e.ahrs.map_or(0, |a| a.frame_ns),
            source_sequence: self.seq,
            ..StateEstimate::default()
        }))
    }
}

/// The sensors node's streams: it publishes `state` and wakes the loops it triggers. With
/// `run.journal`, it also journals every tick, with the tick's [`Tape`] of the bus (see
/// [`crate::journal::records`]).
pub struct SensorsPorts {
    state: SamplePublisher<StateEstimate>,
    wake: StreamWaker,
    journal: Option<(JournalWriter, Tape)>,
}

impl<B: CanBus> Ports<SensorsNode<B>> for SensorsPorts {
    fn read(&mut self) {
        if let Some((_, tape)) = &self.journal {
            tape.borrow_mut().begin_tick();
        }
    }

    fn started(&mut self, now_ns: u64) {
        if let Some((j, _)) = &self.journal {
            j.set_start_ns(now_ns);
        }
    }

    fn after_tick(&mut self, tick: &Tick, output: &Option<StateEstimate>) {
        if let Some((j, tape)) = &self.journal {
            let mut t = tape.borrow_mut();
            j.push_with(tick, |out| {
                SensorsRecord::encode_parts(tick, &t, output, out)
            });
            t.clear();
        }
    }

    fn close(&mut self, events: &mut dyn EventSink) {
        if let Some((j, _)) = self.journal.take() {
            crate::nodes::close_journal(j, events);
        }
    }

    fn write(&mut self, output: &Option<StateEstimate>) {
        if let Some(s) = output
            && self.state.publish_stamped(*s).is_ok()
        {
            let _ = self.wake.wake();
        }
    }

    fn wait(&mut self, node: &mut SensorsNode<B>, timeout: Duration) -> Result<Wake> {
        Ok(node
            .wait_for_ahrs(timeout)?
            .map_or(Wake::Nothing, Wake::Fired))
    }
}

/// The sensors node of a process: on its bus participant, taped when the node journals.
pub type ProcessSensors = SensorsNode<TapedBus<ProcessBus>>;

/// Opens the sensors node's bus participant and streams, and its journal with `run.journal`
/// (for [`crate::nodes::run`]).
pub fn open(ctx: &mut NodeContext) -> Result<(ProcessSensors, SensorsPorts)> {
    let cfg = ctx.cfg.clone();
    let journal = ctx.open_journal(
        &cfg,
        crate::nodes::incarnation_from_env()?,
        None,
        crate::journal::DEFAULT_RING_RECORDS,
        1024,
    )?;
    let tape = journal.as_ref().map(|_| Tape::default());
    // Only the AHRS and GNSS frames: on SocketCAN the kernel drops the rest (ESC commands
    // and statuses, a few thousand frames a second) before they wake this process.
    let bus = ctx.bus_filtered(&SensorReader::bus_filters())?;
    let node = SensorsNode::new(&cfg, TapedBus::new(bus, tape.clone()))?;
    let state = ctx.services.publisher::<StateEstimate>(Stream::State)?;
    let wake = ctx.services.waker(Stream::State)?;
    Ok((
        node,
        SensorsPorts {
            state,
            wake,
            journal: journal.zip(tape),
        },
    ))
}
