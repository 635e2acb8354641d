//! Typed iceoryx2 publish-subscribe services for the valhil [samples](crate::ipc::samples).
//!
//! A run is identified by a *run prefix* (for instance `run42`). Every stream of the run is the
//! iceoryx2 service `valhil/<prefix>/<stream>` ([`Stream::name`]: `state`, `setpoint`,
//! `command`, `feedback`, `health/<node>`, `truth`, `events`), and every file iceoryx2 creates
//! for the run (in `/dev/shm` and under `/tmp/iceoryx2`) starts with the iceoryx2 file prefix
//! `valhil_<prefix>_` ([`file_prefix`]): the run is its own iceoryx2 *domain*, so two runs on
//! one machine neither share a service nor see each other's nodes, and a run's resources can be
//! listed ([`resource_files`]) and cleaned ([`clean`]) by prefix.
//!
//! Each process creates one [`ServiceSet`] (one iceoryx2 node) and takes publishers and
//! subscribers from it:
//!
//! ```
//! use valhil_core::ipc::samples::{Sample, StateEstimate};
//! use valhil_core::ipc::services::{ServiceSet, Stream};
//!
//! # fn main() -> Result<(), valhil_core::ipc::services::ServiceError> {
//! # let prefix = format!("doc{}", std::process::id());
//! let set = ServiceSet::builder().prefix(&prefix).node_name("estimator").build()?;
//! let mut state_out = set.publisher::<StateEstimate>(Stream::State)?;
//! let mut state_in = set.subscriber::<StateEstimate>(Stream::State)?;
//!
//! // Stamps sequence 0 and the CLOCK_MONOTONIC time.
//! state_out.publish_stamped(StateEstimate { position_m: [0.0, 0.0, 1.0], ..Default::default() })?;
//! // In iceoryx2 style: loan, write, send.
//! let mut next = StateEstimate { position_m: [0.0, 0.0, 2.0], ..Default::default() };
//! next.stamp(1, valhil_core::ipc::samples::now_ns());
//! state_out.loan()?.write(next).send()?;
//!
//! // A control loop reads the newest sample at its own tick.
//! let newest = state_in.latest()?.expect("two samples were published");
//! assert_eq!((newest.sequence, newest.position_m[2]), (1, 2.0));
//! # Ok(())
//! # }
//! ```
//!
//! # Streams and sizing
//!
//! | stream | publishers | history | sample |
//! |---|---|---|---|
//! | `state`, `setpoint`, `command`, `feedback`, `truth` (the data path) | 1 | [`DATA_PATH_HISTORY`] (0) | see [`Stream::kind`] |
//! | `health/<node>`, `status` | 1 | [`STREAM_HISTORY`] (1) | see [`Stream::kind`] |
//! | `faults` | 1 | 0: a restarted plant reads the run's faults from the run folder ([`crate::faults::write_run_faults`]) | [`FaultCommand`](crate::ipc::samples::FaultCommand) |
//! | `params` | 1 | 0: a restarted control node reads the run's changes from the run folder ([`crate::params::write_changes`]) | [`ParamChange`](crate::ipc::samples::ParamChange) |
//! | `operator` | [`MAX_EVENT_PUBLISHERS`] | 0: a request is never replayed to a late joiner | [`OperatorCommand`](crate::ipc::samples::OperatorCommand) |
//! | `events` | [`MAX_EVENT_PUBLISHERS`] | [`EVENT_HISTORY`] | [`Event`](crate::ipc::samples::Event) |
//!
//! Every service supports [`MAX_SUBSCRIBERS`] subscribers (for instance control and the logger
//! on `state`) and [`MAX_NODES`] nodes. Single-producer streams allow exactly one publisher at
//! a time, so a second estimator publishing `state` is refused instead of interleaving. A
//! history of 1 hands a late joiner the newest sample as soon as the publisher next sends (or
//! calls [`SamplePublisher::update_connections`]); the events history lets a late logger see the
//! start-up events. The data-path streams keep none: they come at 200 Hz to 1 kHz, so a late
//! joiner has a fresh sample within milliseconds, and keeping one cost every send on the
//! sensor-to-ESC path a history update (`valhil bench ipc`'s settings series measured 1.03 to
//! 1.08 times bare iceoryx2 with it, 1.00 to 1.01 without, in a temporary A/B described in
//! docs/benchmarks.md); a node that restarts also cannot be
//! handed an old sample, a command above all, from before it started.
//!
//! Subscribers buffer [`DEFAULT_SUBSCRIBER_BUFFER`] samples (configurable up to
//! [`MAX_SUBSCRIBER_BUFFER`] with [`ServiceSetBuilder::subscriber_buffer`]): at 1 kHz that is
//! 256 ms, so a logger lagging 100 ms loses nothing. Services use iceoryx2's safe overflow: a
//! publisher never blocks; when a subscriber's buffer is full the *oldest* sample is replaced,
//! which is what [`SampleSubscriber::latest`] wants and what [`SampleSubscriber::drain`]
//! detects as a sequence gap and counts in [`SubscriberStats::lost`].
//!
//! # Flavour and threads
//!
//! Ports use the `ipc` flavour (no mutex per call). They are neither `Send` nor `Sync`: create
//! the [`ServiceSet`] and its ports on the thread that uses them (each valhil loop is its own
//! process with its own loop thread).
//!
//! # Housekeeping
//!
//! [`ServiceSetBuilder::build`] first removes the resources of dead nodes of the run (processes
//! that were killed; see [`clean`]) and keeps the report ([`ServiceSet::startup_clean`]). When
//! every port and the set are dropped, iceoryx2 removes the run's services and node files, and
//! the set's drop removes the one file iceoryx2 leaves on purpose: the per-domain node counter
//! `/dev/shm/valhil_<prefix>_…_node.<version>.global_mgmt` (it holds a counter that only helps
//! make node ids unique; ids also contain the process id and creation time, so recreating it
//! is harmless). Drop ports before their set, or the set's drop still sees its node alive and
//! leaves the counter; [`clean`] removes it later.
//!
//! iceoryx2 0.10 also removes dead nodes by itself: whenever a service is opened it cleans the
//! dead nodes registered in that service (`cleanup_dead_nodes_on_open`), and a dropped node
//! cleans all dead nodes of the domain (`cleanup_dead_nodes_on_destruction`); both stay on. Its
//! cleanup on node creation is turned off only because the builder does the same explicitly and
//! reports it. So a restarted node always gets its publisher slot back, even without
//! [`clean`]; [`clean`] is for runs where nothing is left to open the services.
//!
//! iceoryx2 logs through its own logger; on first use this module sets its level to `Error`
//! unless `IOX2_LOG_LEVEL` says otherwise (otherwise every process prints "No config file was
//! loaded" once). iceoryx2 settings come from its usual config file lookup.

use std::any::type_name;
use std::fmt;
use std::mem::MaybeUninit;
use std::path::PathBuf;
use std::sync::Once;

use std::time::Duration;

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use serde::Serialize;
use valhil_drivers::sequence::SequenceTable;

use crate::ipc::samples::{NodeId, Sample, SampleKind, now_ns};

pub use super::clean::{CleanReport, FailedNode, NodeRecord, clean, resource_files};

/// The iceoryx2 service flavour of every valhil stream: inter-process, single-threaded ports.
pub type Flavour = ipc::Service;

/// First component of every service name.
pub const SERVICE_ROOT: &str = "valhil";
/// Run prefix used when the builder is given none.
pub const DEFAULT_PREFIX: &str = "default";
/// Longest run prefix.
pub const MAX_PREFIX_LEN: usize = 48;
/// Subscriber buffer (samples) unless [`ServiceSetBuilder::subscriber_buffer`] says otherwise.
pub const DEFAULT_SUBSCRIBER_BUFFER: usize = 256;
/// Largest subscriber buffer a service supports.
pub const MAX_SUBSCRIBER_BUFFER: usize = 512;
/// Subscribers per service.
pub const MAX_SUBSCRIBERS: usize = 8;
/// Nodes that may open one service.
pub const MAX_NODES: usize = 32;
/// Publishers of the `events` stream.
pub const MAX_EVENT_PUBLISHERS: usize = 16;
/// Wakers (notifiers) and waiters (listeners) of one stream's wake-up event service: a
/// producer and a consumer, each with room for incarnations that died and await cleanup.
pub const MAX_WAKE_PORTS: usize = 8;
/// History of the `events` stream.
pub const EVENT_HISTORY: usize = 32;
/// History of the data-path streams (`state`, `setpoint`, `command`, `feedback`, `truth`).
pub const DATA_PATH_HISTORY: usize = 0;
/// History of the other streams (but `events` and `operator`).
pub const STREAM_HISTORY: usize = 1;
/// Samples a publisher may hold on loan at once.
pub const MAX_LOANED_SAMPLES: usize = 2;

/// One stream of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stream {
    /// `state`: [`StateEstimate`](crate::ipc::samples::StateEstimate).
    State,
    /// `setpoint`: [`SetpointSample`](crate::ipc::samples::SetpointSample).
    Setpoint,
    /// `command`: [`ActuatorCommand`](crate::ipc::samples::ActuatorCommand).
    Command,
    /// `feedback`: [`ActuatorFeedback`](crate::ipc::samples::ActuatorFeedback).
    Feedback,
    /// `health/<node>`: [`LoopHealth`](crate::ipc::samples::LoopHealth) of one node.
    Health(NodeId),
    /// `truth`: [`PlantTruth`](crate::ipc::samples::PlantTruth).
    Truth,
    /// `events`: [`Event`](crate::ipc::samples::Event).
    Events,
    /// `operator`: [`OperatorCommand`](crate::ipc::samples::OperatorCommand) (`valhil arm`).
    Operator,
    /// `faults`: [`FaultCommand`](crate::ipc::samples::FaultCommand), live faults the
    /// supervisor forwards to the plant (`valhil inject`).
    Faults,
    /// `status`: [`RunStatus`](crate::ipc::samples::RunStatus), the supervisor's view of the
    /// run (process states, restarts, bus load), for `valhil top`.
    Status,
    /// `params`: [`ParamChange`](crate::ipc::samples::ParamChange), live parameter changes
    /// the supervisor forwards to the control node (`valhil param set`).
    Params,
}

impl Stream {
    /// The stream's name below the run prefix.
    ///
    /// ```
    /// use valhil_core::ipc::{samples::NodeId, services::Stream};
    /// assert_eq!(Stream::Health(NodeId::Control).name(), "health/control");
    /// assert_eq!(Stream::State.name(), "state");
    /// ```
    pub fn name(self) -> String {
        match self {
            Self::State => "state".into(),
            Self::Setpoint => "setpoint".into(),
            Self::Command => "command".into(),
            Self::Feedback => "feedback".into(),
            Self::Health(node) => format!("health/{node}"),
            Self::Truth => "truth".into(),
            Self::Events => "events".into(),
            Self::Operator => "operator".into(),
            Self::Faults => "faults".into(),
            Self::Status => "status".into(),
            Self::Params => "params".into(),
        }
    }

    /// The sample kind the stream carries.
    pub fn kind(self) -> SampleKind {
        match self {
            Self::State => SampleKind::State,
            Self::Setpoint => SampleKind::Setpoint,
            Self::Command => SampleKind::Command,
            Self::Feedback => SampleKind::Feedback,
            Self::Health(_) => SampleKind::Health,
            Self::Truth => SampleKind::Truth,
            Self::Events => SampleKind::Event,
            Self::Operator => SampleKind::Operator,
            Self::Faults => SampleKind::FaultCommand,
            Self::Status => SampleKind::Status,
            Self::Params => SampleKind::Param,
        }
    }

    /// Publishers the service admits.
    pub fn max_publishers(self) -> usize {
        match self {
            Self::Events | Self::Operator => MAX_EVENT_PUBLISHERS,
            _ => 1,
        }
    }

    /// Samples kept for late-joining subscribers.
    pub fn history(self) -> usize {
        match self {
            Self::Events => EVENT_HISTORY,
            Self::State | Self::Setpoint | Self::Command | Self::Feedback | Self::Truth => {
                DATA_PATH_HISTORY
            }
            // A request is acted on when it is sent, never handed to a node that starts later
            // (a restarted actuators node armed by an arm request from before it started).
            Self::Operator => 0,
            // A restarted plant reads the run's faults from the run folder, whole
            // (crate::faults::write_run_faults); a replayed last command would be a stale one.
            Self::Faults => 0,
            // Likewise: a restarted control node reads the run's changes from the run folder
            // (crate::params::write_changes).
            Self::Params => 0,
            _ => STREAM_HISTORY,
        }
    }
}

impl fmt::Display for Stream {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

/// Why a service operation failed; every variant names the run prefix or service.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The run prefix is unusable.
    #[error("invalid run prefix {prefix:?}: {reason}")]
    InvalidPrefix {
        /// The prefix given.
        prefix: String,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// Creating the iceoryx2 node failed.
    #[error("run {prefix:?}: iceoryx2 node {node:?}: {what}")]
    Node {
        /// Run prefix.
        prefix: String,
        /// Node name.
        node: String,
        /// What failed.
        what: String,
    },
    /// A sample type was used on a stream that carries another.
    #[error("service {service:?} carries {expected:?} samples, not {got}")]
    WrongSampleType {
        /// Full service name.
        service: String,
        /// What the stream carries.
        expected: SampleKind,
        /// The type asked for.
        got: &'static str,
    },
    /// An iceoryx2 call on a service failed.
    #[error("service {service:?}: {what}")]
    Service {
        /// Full service name.
        service: String,
        /// The step and iceoryx2's error.
        what: String,
    },
}

/// The full iceoryx2 service name of `stream` in run `prefix` (`valhil/<prefix>/<stream>`).
///
/// ```
/// use valhil_core::ipc::services::{Stream, service_name};
/// assert_eq!(service_name("run42", Stream::State), "valhil/run42/state");
/// ```
pub fn service_name(prefix: &str, stream: Stream) -> String {
    format!("{SERVICE_ROOT}/{prefix}/{}", stream.name())
}

/// The iceoryx2 file prefix of run `prefix` (`valhil_<prefix>_`): every file of the run in
/// `/dev/shm` and `/tmp/iceoryx2` starts with it.
///
/// ```
/// assert_eq!(valhil_core::ipc::services::file_prefix("run42"), "valhil_run42_");
/// ```
pub fn file_prefix(prefix: &str) -> String {
    format!("{SERVICE_ROOT}_{prefix}_")
}

/// Checks a run prefix: 1 to [`MAX_PREFIX_LEN`] ASCII letters, digits and `-` (no `_`, which
/// separates the prefix in file names, and no `/`).
///
/// ```
/// use valhil_core::ipc::services::validate_prefix;
/// assert!(validate_prefix("run-42").is_ok());
/// assert!(validate_prefix("a/b").is_err());
/// assert!(validate_prefix("a_b").is_err());
/// ```
pub fn validate_prefix(prefix: &str) -> Result<(), ServiceError> {
    let fail = |reason| {
        Err(ServiceError::InvalidPrefix {
            prefix: prefix.to_string(),
            reason,
        })
    };
    if prefix.is_empty() {
        return fail("empty");
    }
    if prefix.len() > MAX_PREFIX_LEN {
        return fail("longer than 48 characters");
    }
    if !prefix
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '-')
    {
        return fail("only ASCII letters, digits and '-' are allowed");
    }
    Ok(())
}

static LOG_LEVEL: Once = Once::new();

/// Sets iceoryx2's log level to `Error` unless `IOX2_LOG_LEVEL` is set (once per process).
pub fn quiet_iceoryx2() {
    LOG_LEVEL.call_once(|| set_log_level_from_env_or(LogLevel::Error));
}

/// The iceoryx2 config of run `prefix`: the global config with the run's file prefix, and
/// iceoryx2's automatic dead-node cleanup on node creation off (the builder does it itself so
/// it can report it).
pub fn domain_config(prefix: &str) -> Result<Config, ServiceError> {
    validate_prefix(prefix)?;
    quiet_iceoryx2();
    let mut config = Config::global_config().clone();
    config.global.prefix =
        FileName::new(file_prefix(prefix).as_bytes()).map_err(|e| ServiceError::InvalidPrefix {
            prefix: prefix.to_string(),
            reason: match e {
                SemanticStringError::ExceedsMaximumLength => "file prefix too long",
                _ => "not a valid file name",
            },
        })?;
    config.global.node.cleanup_dead_nodes_on_creation = false;
    Ok(config)
}

/// Builds a [`ServiceSet`] (see [`ServiceSet::builder`]).
#[derive(Debug, Clone)]
pub struct ServiceSetBuilder {
    prefix: String,
    node_name: String,
    subscriber_buffer: usize,
    clean_on_start: bool,
}

impl Default for ServiceSetBuilder {
    fn default() -> Self {
        Self {
            prefix: DEFAULT_PREFIX.into(),
            node_name: "valhil".into(),
            subscriber_buffer: DEFAULT_SUBSCRIBER_BUFFER,
            clean_on_start: true,
        }
    }
}

impl ServiceSetBuilder {
    /// The run prefix (default [`DEFAULT_PREFIX`]); see [`validate_prefix`].
    pub fn prefix(mut self, prefix: impl Into<String>) -> Self {
        self.prefix = prefix.into();
        self
    }

    /// The iceoryx2 node name (shown by [`clean`]); default `valhil`.
    pub fn node_name(mut self, name: impl Into<String>) -> Self {
        self.node_name = name.into();
        self
    }

    /// Buffer of the subscribers this set creates, clamped to 1..=[`MAX_SUBSCRIBER_BUFFER`]
    /// (default [`DEFAULT_SUBSCRIBER_BUFFER`]).
    pub fn subscriber_buffer(mut self, samples: usize) -> Self {
        self.subscriber_buffer = samples.clamp(1, MAX_SUBSCRIBER_BUFFER);
        self
    }

    /// Whether [`build`](Self::build) first removes dead nodes' resources (default `true`).
    pub fn clean_on_start(mut self, yes: bool) -> Self {
        self.clean_on_start = yes;
        self
    }

    /// Cleans up after dead nodes of the run (unless disabled) and creates the node.
    ///
    /// Fails on an invalid prefix or node name, or when iceoryx2 cannot create the node.
    pub fn build(self) -> Result<ServiceSet, ServiceError> {
        let config = domain_config(&self.prefix)?;
        let node_err = |what: String| ServiceError::Node {
            prefix: self.prefix.clone(),
            node: self.node_name.clone(),
            what,
        };
        let name = NodeName::new(&self.node_name)
            .map_err(|e| node_err(format!("invalid node name: {e:?}")))?;
        let startup_clean = if self.clean_on_start {
            super::clean::clean_domain(&self.prefix, &config, false)
        } else {
            CleanReport::default()
        };
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Flavour>()
            .map_err(|e| node_err(format!("creating the node: {e}")))?;
        Ok(ServiceSet {
            node: Some(node),
            config,
            prefix: self.prefix,
            subscriber_buffer: self.subscriber_buffer,
            startup_clean,
        })
    }
}

/// One process's handle on the services of a run: an iceoryx2 node that hands out typed
/// publishers and subscribers (see the [module docs](self)).
pub struct ServiceSet {
    node: Option<Node<Flavour>>,
    config: Config,
    prefix: String,
    subscriber_buffer: usize,
    startup_clean: CleanReport,
}

impl fmt::Debug for ServiceSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ServiceSet")
            .field("prefix", &self.prefix)
            .field("node", &self.node.as_ref().map(|n| n.name().to_string()))
            .field("subscriber_buffer", &self.subscriber_buffer)
            .finish()
    }
}

impl ServiceSet {
    /// A builder with the defaults (prefix [`DEFAULT_PREFIX`], node name `valhil`).
    ///
    /// ```
    /// # fn main() -> Result<(), valhil_core::ipc::services::ServiceError> {
    /// # let prefix = format!("docb{}", std::process::id());
    /// let set = valhil_core::ipc::services::ServiceSet::builder()
    ///     .prefix(&prefix)
    ///     .node_name("control")
    ///     .build()?;
    /// assert_eq!(set.prefix(), prefix);
    /// assert!(set.startup_clean().dead_nodes_removed.is_empty());
    /// # Ok(())
    /// # }
    /// ```
    pub fn builder() -> ServiceSetBuilder {
        ServiceSetBuilder::default()
    }

    /// The run prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The full service name of `stream` in this run.
    pub fn service_name(&self, stream: Stream) -> String {
        service_name(&self.prefix, stream)
    }

    /// What the start-up cleanup removed.
    pub fn startup_clean(&self) -> &CleanReport {
        &self.startup_clean
    }

    /// `valhil/<prefix>`: what every service name of this run starts with.
    pub fn service_prefix(&self) -> String {
        format!("{SERVICE_ROOT}/{}", self.prefix)
    }

    /// The iceoryx2 node, for the services that are not streams ([`super::inject`]).
    pub(crate) fn iox_node(&self) -> &Node<Flavour> {
        self.node()
    }

    fn node(&self) -> &Node<Flavour> {
        // `node` is `None` only inside `drop`.
        self.node
            .as_ref()
            .unwrap_or_else(|| unreachable!("node taken before drop"))
    }

    fn open<T: Sample>(
        &self,
        stream: Stream,
    ) -> Result<(String, PortFactory<Flavour, T, ()>), ServiceError> {
        let service = self.service_name(stream);
        if T::KIND != stream.kind() {
            return Err(ServiceError::WrongSampleType {
                service,
                expected: stream.kind(),
                got: type_name::<T>(),
            });
        }
        let err = |what: String| ServiceError::Service {
            service: service.clone(),
            what,
        };
        let name =
            ServiceName::new(&service).map_err(|e| err(format!("invalid service name: {e:?}")))?;
        let factory = stream_settings(
            self.node().service_builder(&name).publish_subscribe::<T>(),
            stream,
        )
        .open_or_create()
        .map_err(|e| err(format!("opening the publish-subscribe service: {e}")))?;
        Ok((service, factory))
    }

    /// A publisher of `T` on `stream`.
    ///
    /// Fails when `T` is not the stream's sample type, when the stream already has its
    /// [`Stream::max_publishers`] publishers, or when the service exists with other settings.
    pub fn publisher<T: Sample>(&self, stream: Stream) -> Result<SamplePublisher<T>, ServiceError> {
        let (service, factory) = self.open::<T>(stream)?;
        let publisher = factory
            .publisher_builder()
            .max_loaned_samples(MAX_LOANED_SAMPLES)
            .create()
            .map_err(|e| ServiceError::Service {
                service: service.clone(),
                what: format!("creating the publisher: {e}"),
            })?;
        Ok(SamplePublisher {
            publisher,
            _factory: factory,
            service,
            next_sequence: 0,
        })
    }

    /// A subscriber of `T` on `stream`, buffering the builder's
    /// [`subscriber_buffer`](ServiceSetBuilder::subscriber_buffer) samples.
    pub fn subscriber<T: Sample>(
        &self,
        stream: Stream,
    ) -> Result<SampleSubscriber<T>, ServiceError> {
        self.subscriber_of(stream, self.subscriber_buffer, false)
    }

    /// A subscriber of `T` on `stream` that holds only the newest sample, for a consumer that
    /// reads [`latest`](SampleSubscriber::latest) at its tick (the control and actuators
    /// loops): a new sample displaces the one waiting, so `latest` takes one sample off the
    /// queue instead of draining it and then seeing it empty, one shared-memory receive less
    /// per sample on the sensor-to-ESC path. The samples displaced are counted as
    /// [`skipped`](SubscriberStats::skipped), not lost: a newest-only reader cannot tell them
    /// apart, and would have skipped them anyway.
    ///
    /// ```
    /// use valhil_core::ipc::samples::{Sample, StateEstimate};
    /// use valhil_core::ipc::services::{ServiceSet, Stream};
    ///
    /// # fn main() -> Result<(), valhil_core::ipc::services::ServiceError> {
    /// # let prefix = format!("docnewest{}", std::process::id());
    /// let set = ServiceSet::builder().prefix(&prefix).build()?;
    /// let mut out = set.publisher::<StateEstimate>(Stream::State)?;
    /// let mut newest = set.newest_subscriber::<StateEstimate>(Stream::State)?;
    /// for _ in 0..3 {
    ///     out.publish_stamped(StateEstimate::default())?;
    /// }
    /// assert_eq!(newest.latest()?.map(|s| s.sequence()), Some(2));
    /// assert_eq!(newest.latest()?, None);
    /// # Ok(())
    /// # }
    /// ```
    pub fn newest_subscriber<T: Sample>(
        &self,
        stream: Stream,
    ) -> Result<SampleSubscriber<T>, ServiceError> {
        self.subscriber_of(stream, 1, true)
    }

    fn subscriber_of<T: Sample>(
        &self,
        stream: Stream,
        buffer: usize,
        newest_only: bool,
    ) -> Result<SampleSubscriber<T>, ServiceError> {
        let (service, factory) = self.open::<T>(stream)?;
        let subscriber = factory
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| ServiceError::Service {
                service: service.clone(),
                what: format!("creating the subscriber: {e}"),
            })?;
        Ok(SampleSubscriber {
            subscriber,
            _factory: factory,
            service,
            last_sequence: SequenceTable::new(MAX_TRACKED_PUBLISHERS),
            last: None,
            stats: SubscriberStats::default(),
            newest_only,
        })
    }

    fn open_wake(&self, stream: Stream) -> Result<(String, EventFactory<Flavour>), ServiceError> {
        let service = self.service_name(stream);
        let err = |what: String| ServiceError::Service {
            service: service.clone(),
            what,
        };
        let name =
            ServiceName::new(&service).map_err(|e| err(format!("invalid service name: {e:?}")))?;
        let factory = self
            .node()
            .service_builder(&name)
            .event()
            .max_notifiers(MAX_WAKE_PORTS)
            .max_listeners(MAX_WAKE_PORTS)
            .max_nodes(MAX_NODES)
            .open_or_create()
            .map_err(|e| err(format!("opening the wake-up event service: {e}")))?;
        Ok((service, factory))
    }

    /// A waker of `stream`'s wake-up event service (an iceoryx2 event service of the same name
    /// as the stream): its producer calls [`StreamWaker::wake`] after each publish, which ends
    /// the wait of every [`StreamWaiter`] of the stream (a triggered loop, `run.schedule =
    /// "triggered"`). With nobody waiting, a wake costs a look at the listener list.
    ///
    /// ```
    /// # fn main() -> Result<(), valhil_core::ipc::services::ServiceError> {
    /// use std::time::Duration;
    /// use valhil_core::ipc::services::{ServiceSet, Stream};
    /// # let prefix = format!("docw{}", std::process::id());
    /// let set = ServiceSet::builder().prefix(&prefix).build()?;
    /// let waiter = set.waiter(Stream::State)?;
    /// let waker = set.waker(Stream::State)?;
    /// assert!(!waiter.wait(Duration::from_millis(1))?); // nothing yet: timed out
    /// waker.wake()?;
    /// assert!(waiter.wait(Duration::from_secs(5))?);
    /// # Ok(())
    /// # }
    /// ```
    pub fn waker(&self, stream: Stream) -> Result<StreamWaker, ServiceError> {
        let (service, factory) = self.open_wake(stream)?;
        let notifier = factory
            .notifier_builder()
            .create()
            .map_err(|e| ServiceError::Service {
                service: service.clone(),
                what: format!("creating the notifier: {e}"),
            })?;
        Ok(StreamWaker {
            notifier,
            _factory: factory,
            service,
        })
    }

    /// A waiter on `stream`'s wake-up event service (see [`ServiceSet::waker`]).
    pub fn waiter(&self, stream: Stream) -> Result<StreamWaiter, ServiceError> {
        let (service, factory) = self.open_wake(stream)?;
        let listener = factory
            .listener_builder()
            .create()
            .map_err(|e| ServiceError::Service {
                service: service.clone(),
                what: format!("creating the listener: {e}"),
            })?;
        Ok(StreamWaiter {
            listener,
            _factory: factory,
            service,
        })
    }

    /// The run's files in `/dev/shm` and `/tmp/iceoryx2` (see [`resource_files`]).
    pub fn resource_files(&self) -> Vec<PathBuf> {
        super::clean::domain_files(&self.prefix, &self.config)
    }
}

impl Drop for ServiceSet {
    fn drop(&mut self) {
        drop(self.node.take());
        super::clean::remove_counter_if_unused(&self.config);
    }
}

/// The iceoryx2 settings of `stream`'s publish-subscribe service, applied to `builder`: what
/// [`ServiceSet`] opens every stream with (`valhil bench ipc` opens a bare iceoryx2 service
/// with them, to tell the cost of the settings from the cost of this layer).
pub fn stream_settings<T: fmt::Debug + iceoryx2::prelude::ZeroCopySend>(
    builder: iceoryx2::service::builder::publish_subscribe::Builder<T, (), Flavour>,
    stream: Stream,
) -> iceoryx2::service::builder::publish_subscribe::Builder<T, (), Flavour> {
    builder
        .max_publishers(stream.max_publishers())
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
        .history_size(stream.history())
        .subscriber_max_buffer_size(MAX_SUBSCRIBER_BUFFER)
        .subscriber_max_borrowed_samples(1)
        .enable_safe_overflow(true)
}

/// Publishes samples of type `T` on one stream (see [`ServiceSet::publisher`]).
pub struct SamplePublisher<T: Sample> {
    publisher: Publisher<Flavour, T, ()>,
    _factory: PortFactory<Flavour, T, ()>,
    service: String,
    next_sequence: u64,
}

impl<T: Sample> fmt::Debug for SamplePublisher<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SamplePublisher")
            .field("service", &self.service)
            .field("next_sequence", &self.next_sequence)
            .finish()
    }
}

impl<T: Sample> SamplePublisher<T> {
    /// The full service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// The sequence number [`publish_stamped`](Self::publish_stamped) gives the next sample.
    pub fn next_sequence(&self) -> u64 {
        self.next_sequence
    }

    /// Loans an uninitialised sample in shared memory: the first step of loan → write → send.
    ///
    /// Fails when [`MAX_LOANED_SAMPLES`] are already on loan.
    pub fn loan(&self) -> Result<LoanedSample<'_, T>, ServiceError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| ServiceError::Service {
                service: self.service.clone(),
                what: format!("loaning a sample: {e}"),
            })?;
        Ok(LoanedSample {
            sample,
            service: &self.service,
        })
    }

    /// Publishes a copy of `sample` as it is (sequence and timestamp included); returns the
    /// number of subscribers it reached.
    pub fn publish(&self, sample: &T) -> Result<usize, ServiceError> {
        self.loan()?.write(*sample).send()
    }

    /// Stamps `sample` with this publisher's next sequence number (0, 1, 2, …) and the current
    /// [`now_ns`], publishes it and returns the stamped sample.
    pub fn publish_stamped(&mut self, mut sample: T) -> Result<T, ServiceError> {
        sample.stamp(self.next_sequence, now_ns());
        self.publish(&sample)?;
        self.next_sequence += 1;
        Ok(sample)
    }

    /// Connects subscribers that joined since the last send and hands them the history, without
    /// sending.
    pub fn update_connections(&self) -> Result<(), ServiceError> {
        self.publisher
            .update_connections()
            .map_err(|e| ServiceError::Service {
                service: self.service.clone(),
                what: format!("updating connections: {e}"),
            })
    }
}

/// Wakes the waiters of one stream (see [`ServiceSet::waker`]).
pub struct StreamWaker {
    notifier: Notifier<Flavour>,
    _factory: EventFactory<Flavour>,
    service: String,
}

impl fmt::Debug for StreamWaker {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("StreamWaker")
            .field("service", &self.service)
            .finish()
    }
}

impl StreamWaker {
    /// Ends the wait of every waiter of the stream; returns how many it reached.
    pub fn wake(&self) -> Result<usize, ServiceError> {
        self.notifier.notify().map_err(|e| ServiceError::Service {
            service: self.service.clone(),
            what: format!("notifying the waiters: {e}"),
        })
    }
}

/// Waits for a stream's producer to wake it (see [`ServiceSet::waiter`]).
pub struct StreamWaiter {
    listener: Listener<Flavour>,
    _factory: EventFactory<Flavour>,
    service: String,
}

impl fmt::Debug for StreamWaiter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("StreamWaiter")
            .field("service", &self.service)
            .finish()
    }
}

impl StreamWaiter {
    /// Blocks (in the iceoryx2 listener: a Unix datagram socket, no polling) until a wake
    /// arrives or `timeout` passes; true when woken. Every wake pending is taken at once, so
    /// a burst of wakes ends one wait. A signal ends the wait early (false).
    pub fn wait(&self, timeout: Duration) -> Result<bool, ServiceError> {
        match self.listener.timed_wait(|_| {}, timeout) {
            Ok(n) => Ok(n > 0),
            Err(ListenerWaitError::InterruptSignal) => Ok(false),
            Err(e) => Err(ServiceError::Service {
                service: self.service.clone(),
                what: format!("waiting for a wake-up: {e}"),
            }),
        }
    }
}

/// A loaned, not yet written sample ([`SamplePublisher::loan`]); dropping it returns the memory.
pub struct LoanedSample<'p, T: Sample> {
    sample: SampleMutUninit<Flavour, MaybeUninit<T>, ()>,
    service: &'p str,
}

impl<'p, T: Sample> LoanedSample<'p, T> {
    /// Writes the payload in place.
    pub fn write(self, value: T) -> WrittenSample<'p, T> {
        WrittenSample {
            sample: self.sample.write_payload(value),
            service: self.service,
        }
    }
}

/// A written sample, ready to send ([`LoanedSample::write`]).
pub struct WrittenSample<'p, T: Sample> {
    sample: SampleMut<Flavour, T, ()>,
    service: &'p str,
}

impl<T: Sample> WrittenSample<'_, T> {
    /// The payload in shared memory.
    pub fn payload(&self) -> &T {
        self.sample.payload()
    }

    /// The payload in shared memory, to adjust before sending.
    pub fn payload_mut(&mut self) -> &mut T {
        self.sample.payload_mut()
    }

    /// Delivers the sample to every connected subscriber; returns how many it reached.
    pub fn send(self) -> Result<usize, ServiceError> {
        let service = self.service;
        self.sample.send().map_err(|e| ServiceError::Service {
            service: service.to_string(),
            what: format!("sending a sample: {e}"),
        })
    }
}

/// Most publishers of one stream whose sequence numbers a subscriber tracks (publishers that
/// come and go each get a new id); the least recently seen is dropped to make room.
pub const MAX_TRACKED_PUBLISHERS: usize = 64;

/// What a subscriber has seen so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct SubscriberStats {
    /// Samples taken off the queue.
    pub received: u64,
    /// Samples that never arrived: gaps in a publisher's sequence numbers (a full buffer
    /// overwrote them, or the publisher skipped them).
    pub lost: u64,
    /// Samples [`SampleSubscriber::latest`] took off the queue but discarded for a newer one,
    /// or, on a [`ServiceSet::newest_subscriber`], that a newer one displaced in the queue.
    pub skipped: u64,
}

/// Receives samples of type `T` from one stream (see [`ServiceSet::subscriber`]).
pub struct SampleSubscriber<T: Sample> {
    subscriber: Subscriber<Flavour, T, ()>,
    _factory: PortFactory<Flavour, T, ()>,
    service: String,
    /// Last sequence number seen per publisher (by iceoryx2 publisher id), for the last
    /// [`MAX_TRACKED_PUBLISHERS`] publishers seen.
    last_sequence: SequenceTable<u128>,
    last: Option<T>,
    stats: SubscriberStats,
    /// A [`ServiceSet::newest_subscriber`]: a buffer of one sample.
    newest_only: bool,
}

impl<T: Sample> fmt::Debug for SampleSubscriber<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SampleSubscriber")
            .field("service", &self.service)
            .field("stats", &self.stats)
            .finish()
    }
}

impl<T: Sample> SampleSubscriber<T> {
    /// The full service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// Counters so far.
    pub fn stats(&self) -> SubscriberStats {
        self.stats
    }

    /// The newest sample ever received (by [`latest`](Self::latest) or
    /// [`drain`](Self::drain)), however old.
    pub fn last(&self) -> Option<&T> {
        self.last.as_ref()
    }

    /// Takes one sample off the queue, accounting for sequence gaps per publisher.
    fn next(&mut self) -> Result<Option<T>, ServiceError> {
        let sample = match self.subscriber.receive() {
            Ok(Some(sample)) => sample,
            Ok(None) => return Ok(None),
            Err(e) => {
                return Err(ServiceError::Service {
                    service: self.service.clone(),
                    what: format!("receiving a sample: {e}"),
                });
            }
        };
        let value = *sample.payload();
        let origin = sample.header().publisher_id().value();
        drop(sample);
        let seq = value.sequence();
        // The drivers' one rule: modulo 2^64, a step back is a restarted publisher; bounded.
        let gap = self.last_sequence.observe(origin, seq);
        if self.newest_only {
            self.stats.skipped = self.stats.skipped.saturating_add(gap);
        } else {
            self.stats.lost = self.stats.lost.saturating_add(gap);
        }
        self.stats.received += 1;
        self.last = Some(value);
        Ok(Some(value))
    }

    /// Takes the oldest sample off the queue (`None`: nothing is waiting): a consumer that must
    /// see every sample, one per tick (the control node's parameter changes).
    pub fn oldest(&mut self) -> Result<Option<T>, ServiceError> {
        self.next()
    }

    /// Drains the queue and returns only the newest sample, or `None` when nothing arrived
    /// since the last call: a consumer reads the newest sample at its own tick, and a slow or
    /// dead producer never blocks it (check the sample's `timestamp_ns` for staleness).
    pub fn latest(&mut self) -> Result<Option<T>, ServiceError> {
        if self.newest_only {
            // The queue holds at most the newest sample.
            return self.next();
        }
        let mut newest = None;
        while let Some(s) = self.next()? {
            if newest.replace(s).is_some() {
                self.stats.skipped += 1;
            }
        }
        Ok(newest)
    }

    /// Hands every queued sample to `f`, oldest first, and returns how many; losses (gaps in a
    /// publisher's sequence numbers) are added to [`SubscriberStats::lost`]. For the logger,
    /// which must see every sample.
    pub fn drain(&mut self, mut f: impl FnMut(&T)) -> Result<usize, ServiceError> {
        let mut n = 0;
        while let Some(s) = self.next()? {
            f(&s);
            n += 1;
        }
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::samples::{Event, StateEstimate};

    #[test]
    fn names() {
        assert_eq!(
            service_name("r1", Stream::Health(NodeId::Other(9))),
            "valhil/r1/health/node9"
        );
        assert_eq!(Stream::Events.max_publishers(), MAX_EVENT_PUBLISHERS);
        assert_eq!(Stream::Command.max_publishers(), 1);
        assert!(validate_prefix(&"x".repeat(MAX_PREFIX_LEN)).is_ok());
        assert!(validate_prefix(&"x".repeat(MAX_PREFIX_LEN + 1)).is_err());
        assert!(validate_prefix("").is_err());
    }

    #[test]
    fn a_newest_subscriber_takes_one_sample_and_counts_the_displaced_as_skipped() {
        let prefix = format!("unit-newest-{}", std::process::id());
        let set = ServiceSet::builder().prefix(&prefix).build().unwrap();
        let mut out = set.publisher::<StateEstimate>(Stream::State).unwrap();
        let mut newest = set
            .newest_subscriber::<StateEstimate>(Stream::State)
            .unwrap();
        let mut every = set.subscriber::<StateEstimate>(Stream::State).unwrap();
        // The first sample makes the publisher known (its sequence is where counting starts).
        out.publish_stamped(StateEstimate::default()).unwrap();
        assert_eq!(newest.latest().unwrap().map(|s| s.sequence), Some(0));
        assert_eq!(every.latest().unwrap().map(|s| s.sequence), Some(0));
        for _ in 0..4 {
            out.publish_stamped(StateEstimate::default()).unwrap();
        }
        assert_eq!(newest.latest().unwrap().map(|s| s.sequence), Some(4));
        assert_eq!(newest.latest().unwrap(), None);
        let n = newest.stats();
        assert_eq!((n.received, n.skipped, n.lost), (2, 3, 0), "{n:?}");
        // The buffered subscriber drained all four to find the same newest one.
        assert_eq!(every.latest().unwrap().map(|s| s.sequence), Some(4));
        let e = every.stats();
        assert_eq!((e.received, e.skipped, e.lost), (5, 3, 0), "{e:?}");
        // One more: both see it, and nothing was skipped for it.
        out.publish_stamped(StateEstimate::default()).unwrap();
        assert_eq!(newest.latest().unwrap().map(|s| s.sequence), Some(5));
        assert_eq!(newest.stats().skipped, 3);
        assert_eq!(newest.last().map(|s| s.sequence), Some(5));
    }

    #[test]
    fn wrong_type_names_the_service() {
        let prefix = format!("unit-wrong-{}", std::process::id());
        let set = ServiceSet::builder().prefix(&prefix).build().unwrap();
        let e = set.publisher::<Event>(Stream::State).unwrap_err();
        assert!(matches!(e, ServiceError::WrongSampleType { .. }));
        assert!(
            e.to_string().contains(&format!("valhil/{prefix}/state")),
            "{e}"
        );
        assert!(set.subscriber::<StateEstimate>(Stream::State).is_ok());
    }

    #[test]
    fn bad_prefix_is_refused() {
        let e = ServiceSet::builder().prefix("a/b").build().unwrap_err();
        assert!(e.to_string().contains("\"a/b\""), "{e}");
    }
}
