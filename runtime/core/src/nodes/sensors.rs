//! The sensors node: decodes the AHRS and GNSS frames on the bus into a state estimate.

use anyhow::Result;
use valhil_drivers::can::CanBus;
use valhil_drivers::sensors::SensorReader;

use crate::config::Config;
use crate::ipc::samples::StateEstimate;
use crate::ipc::services::{SamplePublisher, Stream};
use crate::nodes::{EventSink, Node, NodeContext, NodeName, Ports, ProcessBus};
use crate::rtloop::Tick;

/// Bus frames in, a state estimate out whenever the sources are fresh.
#[derive(Debug)]
pub struct SensorsNode<B: CanBus> {
    bus: B,
    reader: SensorReader,
    seq: u64,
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
        })
    }

    fn tick(&mut self, tick: &Tick, _: (), _: &mut dyn EventSink) -> Result<Self::Output> {
        let now = tick.wake_ns;
        self.reader.poll(&mut self.bus, now)?;
        if !self.reader.is_fresh(now) {
            return Ok(None);
        }
        let e = self.reader.estimate();
        self.seq += 1;
        Ok(Some(StateEstimate {
            position_m: e.position_m,
            velocity_m_s: e.velocity_m_s,
            attitude_rad: e.euler_rad,
            rates_rad_s: e.euler_rate_rad_s,
            source_timestamp_ns: e.ahrs.map_or(0, |a| a.received_ns),
            source_sequence: self.seq,
            ..StateEstimate::default()
        }))
    }
}

/// The sensors node's streams: it publishes `state`.
pub struct SensorsPorts {
    state: SamplePublisher<StateEstimate>,
}

impl<B: CanBus> Ports<SensorsNode<B>> for SensorsPorts {
    fn read(&mut self) {}

    fn write(&mut self, output: &Option<StateEstimate>) {
        if let Some(s) = output {
            let _ = self.state.publish_stamped(*s);
        }
    }
}

/// Opens the sensors node's bus participant and streams (for [`crate::nodes::run`]).
pub fn open(ctx: &mut NodeContext) -> Result<(SensorsNode<ProcessBus>, SensorsPorts)> {
    let node = SensorsNode::new(&ctx.cfg, ctx.bus()?)?;
    let state = ctx.services.publisher::<StateEstimate>(Stream::State)?;
    Ok((node, SensorsPorts { state }))
}
