//! The plant node (bench only): the simulated airframe in real time. It plays the ESCs, the
//! AHRS and the GNSS on the bus and the Tic boards of the arms, and publishes the truth. The
//! AHRS and GNSS report the plant's measurement, not its truth: the sensor model of
//! `plant.sensors.*` (noise per channel, delay, seed) that the in-process experiments fly
//! with, its generator state held in the node's plant.

use std::cell::RefCell;
use std::io::Write;
use std::rc::Rc;

use anyhow::{Context, Result};
use nalgebra::Vector3;
use valhil_drivers::can::CanBus;
use valhil_drivers::can::faulty::{BusFault, FaultyBus};
use valhil_drivers::emulated::escs::EmulatedEscs;
use valhil_drivers::emulated::escs::EscFault;
use valhil_drivers::emulated::sensors::{EmulatedSensors, SensorTruth};
use valhil_drivers::emulated::sensors::{SensorFault, SensorTarget};
use valhil_drivers::emulated::tic::{EmulatedTicConfig, TicFault};
use valhil_drivers::emulated::tic::{TicBus, TicPtyEmulator};
use valhil_drivers::faults::{Fault, FaultKind, FaultTarget, TargetClass};
use valhil_plant::params::PlantParams;
use valhil_plant::{ActuatorDemand, Plant};

use crate::config::{Config, TicConfig};
use crate::faults::{FaultSchedule, Transition, run_faults, run_time_s};
use crate::ipc::samples::{EventCode, EventLevel, FaultAction, FaultCommand, PlantTruth};
use crate::ipc::services::{SamplePublisher, SampleSubscriber, Stream};
use crate::journal::{JournalWriter, PlantRecord, SerialTape};
use crate::nodes::tape::{Tape, TapedBus};
use crate::nodes::{EventSink, Node, NodeContext, NodeName, Ports, ProcessBus, run_mass_kg};
use crate::rtloop::Tick;

/// The plant's view of the Tic boards that move its arms: served once per tick, then asked
/// where each arm is.
pub trait ArmBoards {
    /// Serves the boards' traffic and moves them up to `since_start_ns` after the node's start.
    fn serve(&mut self, since_start_ns: u64) -> Result<()>;
    /// Where arm `i` (0..4) is (m), or `None` when no board plays it.
    fn arm_m(&self, i: usize) -> Option<f64>;
    /// Starts (`Some`) or ends (`None`) a fault of arm `i`'s board. By default there are no
    /// emulated boards to fault.
    fn set_fault(&mut self, i: usize, fault: Option<TicFault>) -> Result<()> {
        let _ = fault;
        anyhow::bail!("arm {}: no emulated Tic board to fault", i + 1)
    }
}

/// The four emulated Tic boards the plant plays (on a pty in a process, on recorded bytes in a
/// replay).
pub fn emulated_tic_bus() -> TicBus {
    TicBus::with_devices(4, EmulatedTicConfig::default())
}

/// Where arm `i` (0..4) is on `bus` under `tic` (m): where the board's motor physically is (a
/// reset that loses the board's position counter does not move it).
pub fn board_arm_m(bus: &TicBus, tic: &TicConfig, i: usize) -> Option<f64> {
    let d = *tic.device_numbers.get(i)?;
    let steps = bus.board(d)?.physical_position();
    Some((steps - f64::from(tic.zero_offset_steps)) / tic.steps_per_m)
}

/// Starts (`Some`) or ends (`None`) a fault of arm `i`'s board on `bus`.
pub fn set_board_fault(
    bus: &mut TicBus,
    tic: &TicConfig,
    i: usize,
    fault: Option<TicFault>,
) -> Result<()> {
    let d = *tic
        .device_numbers
        .get(i)
        .with_context(|| format!("arm {}: no Tic device number", i + 1))?;
    anyhow::ensure!(
        bus.set_fault(d, fault),
        "arm {}: no emulated Tic board with device number {d}",
        i + 1
    );
    Ok(())
}

/// The emulated Tic boards on a pty (all four on one line), as `valhil run` wires them: the
/// actuators node talks to [`PtyTicBoards::slave_path`]. With a tape, each tick's pty traffic
/// lands on it (for the plant's journal).
pub struct PtyTicBoards {
    emu: TicPtyEmulator,
    tic: TicConfig,
    tape: Option<Rc<RefCell<SerialTape>>>,
}

impl PtyTicBoards {
    /// Four emulated boards behind a new pty.
    pub fn new(tic: &TicConfig) -> Result<Self> {
        let emu = TicPtyEmulator::new(emulated_tic_bus())
            .context("creating the emulated Tic boards' pty")?;
        Ok(Self {
            emu,
            tic: tic.clone(),
            tape: None,
        })
    }

    /// The boards, with their pty traffic recorded on `tape`.
    pub fn taped(mut self, tape: Rc<RefCell<SerialTape>>) -> Self {
        self.emu.record_io(true);
        self.tape = Some(tape);
        self
    }

    /// The pty the actuators node opens.
    pub fn slave_path(&self) -> &std::path::Path {
        self.emu.slave_path()
    }
}

impl ArmBoards for PtyTicBoards {
    fn serve(&mut self, since_start_ns: u64) -> Result<()> {
        self.emu
            .poll(since_start_ns)
            .context("serving the Tic pty")?;
        if let Some(t) = &self.tape {
            let (rx, tx) = self.emu.last_io();
            let mut t = t.borrow_mut();
            t.rx.extend_from_slice(rx);
            t.tx.extend_from_slice(tx);
        }
        Ok(())
    }

    fn arm_m(&self, i: usize) -> Option<f64> {
        board_arm_m(self.emu.bus(), &self.tic, i)
    }

    fn set_fault(&mut self, i: usize, fault: Option<TicFault>) -> Result<()> {
        set_board_fault(self.emu.bus_mut(), &self.tic, i, fault)
    }
}

/// What the plant node is built with.
pub struct PlantDevices<B, A> {
    /// The participant the emulated ESCs use.
    pub esc_bus: B,
    /// The participant the emulated AHRS and GNSS use.
    pub sensor_bus: B,
    /// The arms' boards; `None` when `run.tic.ports` is not `emulated` (the arms stay at
    /// nominal).
    pub arms: Option<A>,
    /// The run's start (`CLOCK_MONOTONIC` ns) the `[[faults]]` count from; `None`: the
    /// node's own start ([`crate::faults`]).
    pub run_start_ns: Option<u64>,
}

/// The simulated airframe, its emulated ESCs and sensors, one physics step per loop slot.
///
/// It also applies the run's faults that act on the bus, the emulated devices and the airframe
/// ([`crate::faults`]): both bus participants are [`FaultyBus`]es, and each scheduled start and
/// end is an event.
pub struct PlantNode<B: CanBus, A: ArmBoards> {
    plant: Plant,
    params: PlantParams,
    esc_bus: FaultyBus<B>,
    sensor_bus: FaultyBus<B>,
    escs: EmulatedEscs,
    sensors: EmulatedSensors,
    arms: Option<A>,
    arms_m: [f64; 4],
    crashed_reported: bool,
    start_ns: u64,
    faults: FaultSchedule,
    run_start_ns: Option<u64>,
    wind: Option<Wind>,
}

/// An active `wind` fault: the mean, the gust along it, and when it started (run time, s).
#[derive(Debug, Clone, Copy)]
struct Wind {
    mean_m_s: Vector3<f64>,
    gust_m_s: f64,
    gust_period_s: f64,
    since_s: f64,
}

impl Wind {
    /// The wind at run time `t_s`: the mean plus a 1 - cos gust of `gust_m_s` along the mean
    /// (East when the mean is zero), one every `gust_period_s`.
    fn at(&self, t_s: f64) -> Vector3<f64> {
        let dir = self.mean_m_s.try_normalize(1e-9).unwrap_or_else(Vector3::x);
        let phase = (t_s - self.since_s) / self.gust_period_s * std::f64::consts::TAU;
        self.mean_m_s + dir * (self.gust_m_s * 0.5 * (1.0 - phase.cos()))
    }
}

/// The [`BusFault`] of a bus fault kind (`None` for other kinds).
pub fn bus_fault(kind: &FaultKind) -> Option<BusFault> {
    let ns = |s: f64| (s * 1e9).round() as u64;
    Some(match kind {
        FaultKind::CanDrop {
            probability,
            data_type_ids,
            source_nodes,
        } => BusFault::Drop {
            probability: *probability,
            data_type_ids: data_type_ids.clone(),
            source_nodes: source_nodes.clone(),
        },
        FaultKind::CanDelay { delay_s, jitter_s } => BusFault::Delay {
            delay_ns: ns(*delay_s),
            jitter_ns: ns(*jitter_s),
        },
        FaultKind::CanCorrupt { probability } => BusFault::Corrupt {
            probability: *probability,
        },
        FaultKind::CanBusOff => BusFault::BusOff,
        FaultKind::CanBabble { rate_hz, node_id } => BusFault::Babble {
            period_ns: ns(1.0 / rate_hz).max(1),
            node_id: *node_id,
        },
        _ => return None,
    })
}

impl<B: CanBus, A: ArmBoards> PlantNode<B, A> {
    /// Replaces the config's `[[faults]]` by the run's list as the supervisor keeps it
    /// ([`crate::faults::write_run_faults`]): the config's faults with every injection and
    /// clear so far. Call it before the node starts; the node faults in it are left to the
    /// supervisor, as in the config's list.
    pub fn with_run_faults(mut self, faults: Vec<Fault>) -> Self {
        self.faults = FaultSchedule::new(faults, |f| f.kind.class() != TargetClass::Node);
        self
    }

    /// The schedule of the faults this plant applies.
    pub fn faults(&self) -> &FaultSchedule {
        &self.faults
    }

    /// Starts or ends one fault on the bus, a device or the airframe.
    fn apply(&mut self, t: &Transition, now_ns: u64, t_s: f64) -> Result<()> {
        let f: &Fault = &t.fault;
        if let Some(bus) = bus_fault(&f.kind) {
            let on = t.start.then_some(bus);
            if t.start {
                self.esc_bus.reseed(f.seed);
                self.sensor_bus.reseed(f.seed ^ 0x5eed);
            }
            // A babbler is one node: only the ESC participant babbles.
            let sensor = match &on {
                Some(BusFault::Babble { .. }) => None,
                o => o.clone(),
            };
            self.esc_bus.set_fault(on, now_ns);
            self.sensor_bus.set_fault(sensor, now_ns);
            return Ok(());
        }
        match (&f.kind, &f.target) {
            (
                FaultKind::Wind {
                    wind_m_s,
                    gust_m_s,
                    gust_period_s,
                },
                _,
            ) => {
                self.wind = t.start.then_some(Wind {
                    mean_m_s: Vector3::from(*wind_m_s),
                    gust_m_s: *gust_m_s,
                    gust_period_s: *gust_period_s,
                    since_s: t_s,
                });
                if !t.start {
                    self.plant.set_wind_m_s(Vector3::zeros());
                }
                Ok(())
            }
            (FaultKind::Payload { mass_kg }, _) => {
                self.plant
                    .set_extra_mass_kg(if t.start { *mass_kg } else { 0.0 });
                Ok(())
            }
            _ => self.apply_device(t, now_ns),
        }
    }
}

fn require_simulated_plant(cfg: &Config) -> Result<()> {
    anyhow::ensure!(
        cfg.run.simulated_plant,
        "config key run.simulated_plant is false: there is no plant to run"
    );
    Ok(())
}

impl<B: CanBus, A: ArmBoards> Node for PlantNode<B, A> {
    const NAME: NodeName = NodeName::Plant;
    type Devices = PlantDevices<B, A>;
    /// Live faults from `valhil inject`, forwarded by the supervisor.
    type Input = Vec<FaultCommand>;
    type Output = PlantTruth;

    fn new(cfg: &Config, devices: PlantDevices<B, A>) -> Result<Self> {
        require_simulated_plant(cfg)?;
        let mut params = cfg.plant.clone();
        params.mass_kg = run_mass_kg(cfg);
        // The emulated Tic boards move the arms at their own configured speed and acceleration.
        params.stepper.max_speed_m_s = f64::INFINITY;
        params.stepper.max_accel_m_s2 = f64::INFINITY;
        let start_xy = cfg
            .mission
            .waypoints_m
            .first()
            .copied()
            .unwrap_or([0.0, 0.0]);
        let plant = Plant::builder(params.clone(), cfg.run.airframe)
            .dt_s(1.0 / cfg.run.rates.plant_hz)
            .start(valhil_plant::dynamics::RigidBodyState::at_rest(
                Vector3::new(start_xy[0], start_xy[1], 0.0),
            ))
            .build()?;
        let nominal = params.arms.nominal_m();
        Ok(Self {
            plant,
            params,
            esc_bus: if cfg.run.fault_injection {
                FaultyBus::new(devices.esc_bus, 1)
            } else {
                FaultyBus::bypass(devices.esc_bus)
            },
            sensor_bus: if cfg.run.fault_injection {
                FaultyBus::new(devices.sensor_bus, 2)
            } else {
                FaultyBus::bypass(devices.sensor_bus)
            },
            escs: EmulatedEscs::new(cfg.run.emulated_esc.clone())?,
            sensors: EmulatedSensors::new(cfg.run.emulated_sensors.clone())?,
            arms: devices.arms,
            arms_m: [nominal; 4],
            crashed_reported: false,
            start_ns: 0,
            faults: FaultSchedule::new(run_faults(cfg).map_err(anyhow::Error::msg)?, |f| {
                f.kind.class() != TargetClass::Node
            }),
            run_start_ns: devices.run_start_ns,
            wind: None,
        })
    }

    fn start(&mut self, now_ns: u64, _: &mut dyn EventSink) -> Result<()> {
        self.start_ns = now_ns;
        match self.run_start_ns {
            // Started (or restarted) into a run that began earlier: what already ended was
            // reported by the incarnation that saw it.
            Some(run_start) => {
                self.faults.skip_ended(run_time_s(now_ns, run_start));
            }
            None => self.run_start_ns = Some(now_ns),
        }
        Ok(())
    }

    fn tick(
        &mut self,
        tick: &Tick,
        live: Vec<FaultCommand>,
        events: &mut dyn EventSink,
    ) -> Result<PlantTruth> {
        let now = tick.wake_ns;
        let t_s = run_time_s(now, self.run_start_ns.unwrap_or(self.start_ns));
        let mut due = Vec::new();
        for c in &live {
            match FaultAction::from_code(c.action) {
                Some(FaultAction::Clear) => due.extend(self.faults.clear()),
                Some(FaultAction::Start) => match crate::faults::live_fault(c.text()) {
                    Ok(f) => {
                        self.faults.push(f);
                    }
                    Err(e) => events.event(
                        EventLevel::Error,
                        EventCode::Fault,
                        &format!("live fault refused: {e}"),
                    ),
                },
                None => events.event(
                    EventLevel::Error,
                    EventCode::Fault,
                    &format!("live fault with unknown action {}", c.action),
                ),
            }
        }
        due.extend(self.faults.due(t_s));
        for t in due {
            match self.apply(&t, now, t_s) {
                Ok(()) => crate::faults::report(events, &t),
                Err(e) => events.event(
                    EventLevel::Error,
                    EventCode::Fault,
                    &format!("could not apply {}: {e:#}", t.fault.describe()),
                ),
            }
        }
        if let Some(w) = &self.wind {
            self.plant.set_wind_m_s(w.at(t_s));
        }
        self.esc_bus.advance(now)?;
        self.sensor_bus.advance(now)?;
        self.escs.poll(&mut self.esc_bus, now)?;
        // A crashed vehicle stays on the ground: its rotors are stopped. The rotors turn at
        // what the ESCs deliver (a motor failure or a reboot shows here).
        let w_cmd = if self.crashed_reported {
            [0.0; 4]
        } else {
            self.escs.delivered_rad_s(now)
        };
        if let Some(a) = self.arms.as_mut() {
            a.serve(now.saturating_sub(self.start_ns))?;
            for (i, arm_m) in self.arms_m.iter_mut().enumerate() {
                if let Some(m) = a.arm_m(i) {
                    *arm_m = m;
                }
            }
        }
        let demand = ActuatorDemand {
            rotor_speed_rad_s: w_cmd,
            arm_m: self.arms_m,
        };
        for _ in 0..=tick.skipped {
            self.plant.step(&demand);
        }
        let plant = &self.plant;
        self.escs.set_measured_rad_s(plant.rotor_speeds_rad_s());
        let s = plant.state();
        let (measured, sample_ns) = measured(plant, now);
        self.sensors.set_truth(measured, sample_ns);
        // The sensor nodes answer DroneCAN services (GetNodeInfo) on their own participant.
        self.sensors.poll_services(&mut self.sensor_bus, now)?;
        self.sensors.poll(&mut self.sensor_bus, now)?;
        let c = plant.contact();
        let u = plant.inputs();
        let truth = PlantTruth {
            sim_time_s: plant.time_s(),
            position_m: s.position_m.into(),
            velocity_m_s: s.velocity_m_s.into(),
            attitude_rad: s.euler_rad.into(),
            rates_rad_s: s.euler_rate_rad_s.into(),
            rotor_speed_rad_s: plant.rotor_speeds_rad_s(),
            arm_m: plant.arm_lengths_m(),
            inputs: [u.thrust_n, u.torque_nm.x, u.torque_nm.y, u.torque_nm.z],
            on_ground: u8::from(c.on_ground),
            airborne_once: u8::from(c.airborne_once),
            crashed: u8::from(c.crashed),
            ..PlantTruth::default()
        };
        if c.crashed && !self.crashed_reported {
            self.crashed_reported = true;
            let td = plant.last_touchdown().unwrap_or_default();
            let g = self.params.ground;
            events.event(
                EventLevel::Error,
                EventCode::Crash,
                &format!(
                    "plant crashed: touchdown {:.2} m/s, tilt {:.3} rad (limits {:.2} m/s, {:.3} rad)",
                    td.speed_m_s, td.tilt_rad, g.crash_speed_m_s, g.crash_tilt_rad
                ),
            );
        }
        Ok(truth)
    }
}

impl<B: CanBus, A: ArmBoards> PlantNode<B, A> {
    /// Starts or ends a fault of an emulated ESC, Tic board or sensor.
    fn apply_device(&mut self, t: &Transition, now_ns: u64) -> Result<()> {
        let f = &t.fault;
        let k = &f.kind;
        match &f.target {
            FaultTarget::Esc(i) => {
                let fault = match k {
                    FaultKind::EscSilent => EscFault::Silent,
                    FaultKind::EscReboot { down_s } => EscFault::Reboot { down_s: *down_s },
                    FaultKind::EscTelemetryStuck => EscFault::TelemetryStuck,
                    FaultKind::EscMotorFailure {
                        thrust_fraction,
                        telemetry_shows,
                    } => EscFault::MotorFailure {
                        thrust_fraction: *thrust_fraction,
                        telemetry_shows: *telemetry_shows,
                    },
                    FaultKind::EscOverheat { temperature_k } => EscFault::Overheat {
                        temperature_k: *temperature_k,
                    },
                    FaultKind::EscOverCurrent { current_a } => EscFault::OverCurrent {
                        current_a: *current_a,
                    },
                    _ => anyhow::bail!("{} does not act on an ESC", k.name()),
                };
                anyhow::ensure!(*i < 4, "ESC {} of 4", i + 1);
                self.escs.set_fault(*i, t.start.then_some(fault), now_ns);
                Ok(())
            }
            FaultTarget::Tic(i) => {
                let fault = match k {
                    FaultKind::TicStall => TicFault::Stall,
                    FaultKind::TicNoReply => TicFault::NoReply,
                    FaultKind::TicCorrupt { probability } => TicFault::CorruptBytes {
                        probability: *probability,
                        seed: f.seed,
                    },
                    FaultKind::TicReset => TicFault::Reset,
                    _ => anyhow::bail!("{} does not act on a Tic board", k.name()),
                };
                let arms = self
                    .arms
                    .as_mut()
                    .context("the arms have no emulated Tic boards (run.tic.ports)")?;
                arms.set_fault(*i, t.start.then_some(fault))
            }
            FaultTarget::Ahrs | FaultTarget::Gnss => {
                let target = if f.target == FaultTarget::Ahrs {
                    SensorTarget::Ahrs
                } else {
                    SensorTarget::Gnss
                };
                let fault = match k {
                    FaultKind::SensorDropout => SensorFault::Dropout,
                    FaultKind::SensorStuck => SensorFault::Stuck,
                    FaultKind::SensorBias { offset } => SensorFault::Bias { offset: *offset },
                    FaultKind::SensorNoise { sigma } => SensorFault::Noise {
                        sigma: *sigma,
                        seed: f.seed,
                    },
                    FaultKind::SensorDelay { delay_s } => SensorFault::Delay { delay_s: *delay_s },
                    FaultKind::GnssLoss => SensorFault::GnssLoss,
                    FaultKind::GnssJump { jump_m } => SensorFault::GnssJump { jump_m: *jump_m },
                    _ => anyhow::bail!("{} does not act on a sensor", k.name()),
                };
                self.sensors
                    .set_fault(target, t.start.then_some(fault))
                    .map_err(|e| anyhow::anyhow!("{e}"))
            }
            other => anyhow::bail!("{} does not act on {other}", k.name()),
        }
    }
}

/// What the emulated AHRS and GNSS report at `now_ns`, and when it was true: the plant's
/// sensor model (`plant.sensors.*`, the model the in-process experiments fly with: white noise
/// per channel, a delay in whole plant steps, seeded by `plant.sensors.seed`) applied to the
/// truth. The sample time is `now_ns` less the measurement's age on the plant's clock, so the
/// messages' timestamps say when the reported state was true. The specific force (which the
/// sensor model does not cover) is the current truth's.
fn measured(plant: &Plant, now_ns: u64) -> (SensorTruth, u64) {
    let m = plant.measurement();
    let age_ns = ((plant.time_s() - m.time_s).max(0.0) * 1e9).round() as u64;
    let s = &m.state;
    let truth = SensorTruth {
        position_m: s.position_m.into(),
        velocity_m_s: s.velocity_m_s.into(),
        euler_rad: s.euler_rad.into(),
        euler_rate_rad_s: s.euler_rate_rad_s.into(),
        specific_force_body_m_s2: plant.specific_force_body_m_s2().into(),
    };
    (truth, now_ns.saturating_sub(age_ns))
}

/// The plant node's journal: the writer and the tapes of its two bus participants and its pty.
struct PlantJournalPorts {
    writer: JournalWriter,
    esc: Tape,
    sensor: Tape,
    serial: Rc<RefCell<SerialTape>>,
    last_input: Vec<FaultCommand>,
}

/// The plant node's streams: it publishes `truth` and reads `faults`. With `run.journal`, it
/// also journals every tick, with the tapes of its bus participants and its Tic pty (see
/// [`crate::journal::records`]).
pub struct PlantPorts {
    truth: SamplePublisher<PlantTruth>,
    faults: SampleSubscriber<FaultCommand>,
    journal: Option<PlantJournalPorts>,
}

impl<B: CanBus, A: ArmBoards> Ports<PlantNode<B, A>> for PlantPorts {
    fn read(&mut self) -> Vec<FaultCommand> {
        let mut v = Vec::new();
        let _ = self.faults.drain(|c| v.push(*c));
        if let Some(j) = &mut self.journal {
            j.esc.borrow_mut().begin_tick();
            j.sensor.borrow_mut().begin_tick();
            j.last_input.clone_from(&v);
        }
        v
    }

    fn write(&mut self, output: &PlantTruth) {
        let _ = self.truth.publish_stamped(*output);
    }

    fn started(&mut self, now_ns: u64) {
        if let Some(j) = &self.journal {
            j.writer.set_start_ns(now_ns);
        }
    }

    fn after_tick(&mut self, tick: &Tick, output: &PlantTruth) {
        if let Some(j) = &self.journal {
            let (mut esc, mut sensor, mut serial) = (
                j.esc.borrow_mut(),
                j.sensor.borrow_mut(),
                j.serial.borrow_mut(),
            );
            j.writer.push_with(tick, |out| {
                PlantRecord::encode_parts(tick, &j.last_input, &esc, &sensor, &serial, output, out)
            });
            esc.clear();
            sensor.clear();
            serial.clear();
        }
    }

    fn close(&mut self, events: &mut dyn EventSink) {
        if let Some(j) = self.journal.take() {
            crate::nodes::close_journal(j.writer, events);
        }
    }
}

/// The plant node of a process: on two bus participants, with the Tic boards on a pty, all
/// taped when the node journals.
pub type ProcessPlant = PlantNode<TapedBus<ProcessBus>, PtyTicBoards>;

/// The ring of the plant's journal: 4 s of ticks at 1 kHz.
const JOURNAL_RING_RECORDS: usize = 4096;

/// Opens the plant node's two bus participants, its Tic pty (its path printed on stdout as
/// `tic-pty <path>` for `valhil run`), its stream and, with `run.journal`, its journal (for
/// [`crate::nodes::run`]).
pub fn open(ctx: &mut NodeContext) -> Result<(ProcessPlant, PlantPorts)> {
    require_simulated_plant(&ctx.cfg)?;
    let journaling = ctx.cfg.run.journal;
    let tapes = journaling.then(|| (Tape::default(), Tape::default()));
    let serial = journaling.then(|| Rc::new(RefCell::new(SerialTape::default())));
    let esc_bus = TapedBus::new(ctx.bus()?, tapes.as_ref().map(|t| t.0.clone()));
    let sensor_bus = TapedBus::new(ctx.bus()?, tapes.as_ref().map(|t| t.1.clone()));
    let tic = &ctx.cfg.run.tic;
    let arms = if tic.ports.iter().any(|p| p == "emulated") {
        let mut boards = PtyTicBoards::new(tic)?;
        if let Some(s) = &serial {
            boards = boards.taped(s.clone());
        }
        // `valhil run` reads this line to hand the pty to the actuator node.
        println!("tic-pty {}", boards.slave_path().display());
        let _ = std::io::stdout().flush();
        Some(boards)
    } else {
        None
    };
    let run_start_ns = crate::faults::run_start_from_env();
    let node = PlantNode::new(
        &ctx.cfg,
        PlantDevices {
            esc_bus,
            sensor_bus,
            arms,
            run_start_ns,
        },
    )?;
    let truth = ctx.services.publisher::<PlantTruth>(Stream::Truth)?;
    let faults = ctx.services.subscriber::<FaultCommand>(Stream::Faults)?;
    // Read after subscribing: the supervisor writes the file before it forwards an injection,
    // so each one is in the file, on the stream, or both (the schedule keeps one).
    let mut journal_cfg = ctx.cfg.clone();
    let node = match std::env::var_os(crate::faults::RUN_FAULTS_ENV) {
        Some(path) => {
            let path = std::path::Path::new(&path);
            let faults = crate::faults::read_run_faults(path).map_err(anyhow::Error::msg)?;
            for (i, f) in faults.iter().enumerate() {
                crate::faults::check_applicable(&ctx.cfg, f)
                    .map_err(|why| anyhow::anyhow!("{}: faults[{i}]: {why}", path.display()))?;
            }
            // The journal's config carries the list the node flies, so that its replay does.
            journal_cfg.faults = faults.iter().map(Fault::to_spec).collect();
            node.with_run_faults(faults)
        }
        None => node,
    };
    let journal = match (tapes, serial) {
        (Some((esc, sensor)), Some(serial)) => {
            let incarnation = crate::nodes::incarnation_from_env()?;
            ctx.open_journal_with(
                &journal_cfg,
                incarnation,
                |h| h.run_start_ns = run_start_ns.unwrap_or(0),
                JOURNAL_RING_RECORDS,
                crate::journal::DEFAULT_RECORD_BYTES,
            )?
            .map(|writer| PlantJournalPorts {
                writer,
                esc,
                sensor,
                serial,
                last_input: Vec::new(),
            })
        }
        _ => None,
    };
    Ok((
        node,
        PlantPorts {
            truth,
            faults,
            journal,
        },
    ))
}
