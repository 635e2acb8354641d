//! A userspace broadcast CAN bus over iceoryx2 shared memory: the default bus on machines whose
//! kernel has no SocketCAN.
//!
//! Bus `shm:<name>` is the iceoryx2 publish-subscribe service `<prefix>/<name>` (prefix
//! `valhil/can` unless [`BusOptions::service_prefix`] says otherwise; give each run its own
//! prefix so that two runs on one machine do not share a bus) plus an event service of the same
//! name used for wake-ups. Every participant ([`ShmBus`]) owns one iceoryx2 node with one
//! publisher, one subscriber, one notifier and one listener:
//!
//! - [`CanBus::send`] publishes an [`ShmSample`] (the frame, the participant's sender id, its
//!   per-sender sequence number and the `CLOCK_MONOTONIC` send time) and then notifies the event
//!   service, which wakes every participant blocked in [`CanBus::recv_timeout`].
//! - Receiving drains the subscriber into the participant's own receive queue, dropping the
//!   participant's own frames (the subscriber sees its own publisher too). Sending drains as well,
//!   so a participant that only sends never clogs its queue with its own frames.
//! - [`CanBus::recv_timeout`] blocks in the iceoryx2 listener (a Unix datagram socket, no
//!   polling) until a notification arrives or the timeout expires.
//! - Acceptance filters ([`BusOptions::filters`]) are applied when the participant drains its
//!   subscriber: a frame that passes none is counted in [`BusStats::filtered`] and never
//!   queued. It still woke the participant: the bus has one wake-up event for every frame,
//!   unlike SocketCAN, where the kernel drops the frame before it wakes the reader.
//!
//! # Sizing and overruns
//!
//! The service supports [`BusOptions::max_participants`] publishers, subscribers, notifiers,
//! listeners and nodes (16 by default); every participant of a bus must agree on it and on the
//! receive queue size (an opener that asks for more than the creator configured is refused). The subscriber buffer and the
//! participant's receive queue each hold [`BusOptions::rx_queue`] frames (512 by default).
//!
//! The service is created without iceoryx2's "safe overflow" and publishers discard instead of
//! waiting, so a sender never blocks on a slow receiver: a frame that finds a receiver's buffer
//! full is dropped for that receiver only and the oldest frames stay queued, as in a controller
//! FIFO. The receiver notices the loss as a gap in that sender's sequence numbers when the
//! sender's next frame arrives and adds the gap to [`BusStats::overruns`]; frames dropped at a
//! full local queue are counted at once. Frames lost at the very end of a sender's stream (no
//! later frame arrives), or before the first frame of a sender reaches a receiver, are therefore
//! not counted. Gaps follow [`crate::sequence::sequence_gap`] (modulo 2^64, a step backwards
//! is a restarted sender, never an overflow), and each participant tracks the last
//! [`MAX_SENDERS`] senders it saw (a bounded table; evictions are counted in
//! [`ShmBus::evicted_senders`]). Samples with an identifier beyond 29 bits or
//! a length above 8 are dropped and counted as [`BusStats::error_frames`].
//!
//! # How it differs from a real CAN bus
//!
//! - No arbitration: frames are not ordered by identifier priority and a burst from one sender
//!   never delays another; there is no bit timing and no bus load limit.
//! - Ordering holds only per sender; frames of different senders may be seen in different
//!   orders by different receivers.
//! - No acknowledgement, no error frames, no error counters, no bus-off: a frame sent with
//!   nobody listening simply vanishes, and [`BusStats::error_frames`] only counts malformed
//!   samples.
//! - A participant sees only frames sent after it joined.
//!
//! # Resources
//!
//! iceoryx2 keeps the service in `/dev/shm` (files named with valhil's bus prefix
//! [`BusOptions::DEFAULT_SHM_FILE_PREFIX`], `valhil_bus_`, or the one set with
//! [`BusOptions::shm_file_prefix`], and a hash of the service name) and in `/tmp/iceoryx2`; the
//! last participant to leave removes them. The default prefix has the form of a valhil run's
//! (`valhil_<run>_`, run `bus`), so `valhil clean` finds the files a killed participant left
//! and removes them with the other runs'. The
//! participant's node is created with iceoryx2's signal handling disabled (a library must not
//! swallow `SIGINT`); resources of processes that died are cleaned up by the next participant
//! that opens the service.
//!
//! ```
//! use std::time::Duration;
//! use valhil_drivers::can::{BusOptions, CanBus, CanFrame, shm::ShmBus};
//!
//! let opts = BusOptions::new().service_prefix(format!("valhil-doc-{}/can", std::process::id()));
//! let mut a = ShmBus::open("doc", &opts).unwrap();
//! let mut b = ShmBus::open("doc", &opts).unwrap();
//! a.send(&CanFrame::new(0x1F12_3456, &[1, 2, 3]).unwrap()).unwrap();
//! let got = b.recv_timeout(Duration::from_secs(5)).unwrap().unwrap();
//! assert_eq!(got.data(), &[1, 2, 3]);
//! assert_eq!(a.try_recv().unwrap(), None); // no echo of own frames
//! ```

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};

use super::{
    AcceptanceFilter, BusOptions, BusStats, CanBus, CanError, CanFrame, EXTENDED_ID_MAX,
    TimestampedFrame, monotonic_ns, passes,
};
use crate::sequence::SequenceTable;

/// The iceoryx2 service flavour: inter-process, with thread-safe ports so a bus is `Send`.
pub type ShmService = ipc_threadsafe::Service;

/// One frame on the shm bus, exactly as it lies in shared memory.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::can::ShmSample")]
pub struct ShmSample {
    /// Identifies the sending participant (unique among live participants of the machine).
    pub sender_id: u64,
    /// Per-sender sequence number, starting at 0 and incremented by one per frame.
    pub sequence: u64,
    /// `CLOCK_MONOTONIC` send time in nanoseconds.
    pub timestamp_ns: u64,
    /// The frame.
    pub frame: CanFrame,
}

static NEXT_LOCAL_ID: AtomicU32 = AtomicU32::new(0);

/// Most senders whose sequence numbers one participant tracks (for loss counting); the least
/// recently seen is dropped to make room (see [`ShmBus::evicted_senders`]).
pub const MAX_SENDERS: usize = 64;

/// A sender id unique among the live participants of one machine: process id and a counter.
fn new_sender_id() -> u64 {
    (u64::from(std::process::id()) << 32) | u64::from(NEXT_LOCAL_ID.fetch_add(1, Ordering::Relaxed))
}

/// The iceoryx2 service name of bus `name` under `prefix` (`<prefix>/<name>`).
///
/// ```
/// assert_eq!(valhil_drivers::can::shm::service_name("valhil/can/", "hil"), "valhil/can/hil");
/// ```
pub fn service_name(prefix: &str, name: &str) -> String {
    let prefix = prefix.trim_end_matches('/');
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}/{name}")
    }
}

/// One participant of a shared-memory CAN bus (see the [module docs](self)).
pub struct ShmBus {
    // Ports are declared before the services and the node: fields drop in declaration order.
    publisher: Publisher<ShmService, ShmSample, ()>,
    subscriber: Subscriber<ShmService, ShmSample, ()>,
    notifier: Notifier<ShmService>,
    listener: Listener<ShmService>,
    _frames: publish_subscribe::PortFactory<ShmService, ShmSample, ()>,
    _wakeups: event::PortFactory<ShmService>,
    _node: Node<ShmService>,
    bus: String,
    service: String,
    sender_id: u64,
    next_sequence: u64,
    last_sequence: SequenceTable<u64>,
    queue: VecDeque<TimestampedFrame>,
    capacity: usize,
    stats: BusStats,
    last_send_ns: Option<u64>,
    filters: Vec<AcceptanceFilter>,
}

impl std::fmt::Debug for ShmBus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmBus")
            .field("bus", &self.bus)
            .field("service", &self.service)
            .field("sender_id", &format_args!("{:#x}", self.sender_id))
            .field("stats", &self.stats)
            .finish()
    }
}

impl ShmBus {
    /// Joins (creating if needed) the shm bus `name` with the given options.
    ///
    /// Fails with [`CanError::Transport`] naming the bus, the service and the iceoryx2 step that
    /// failed (for instance when all `max_participants` slots are taken, or when the service
    /// exists with smaller limits).
    pub fn open(name: &str, opts: &BusOptions) -> Result<Self, CanError> {
        let bus = format!("shm:{name}");
        let service = service_name(opts.get_service_prefix(), name);
        let fail = |what: String| CanError::Transport {
            bus: bus.clone(),
            what: format!("iceoryx2 service {service:?}: {what}"),
        };
        if name.is_empty()
            || !name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
        {
            return Err(fail("invalid bus name".into()));
        }
        let n = opts.get_max_participants();
        let capacity = opts.get_rx_queue();

        let service_name =
            ServiceName::new(&service).map_err(|e| fail(format!("invalid service name: {e}")))?;
        let mut builder = NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled);
        if let Some(prefix) = opts.get_shm_file_prefix() {
            let mut config = Config::global_config().clone();
            config.global.prefix = FileName::new(prefix.as_bytes())
                .map_err(|e| fail(format!("invalid iceoryx2 file prefix {prefix:?}: {e}")))?;
            builder = builder.config(&config);
        }
        let node = builder
            .create::<ShmService>()
            .map_err(|e| fail(format!("creating the node: {e}")))?;
        let frames = node
            .service_builder(&service_name)
            .publish_subscribe::<ShmSample>()
            .max_publishers(n)
            .max_subscribers(n)
            .max_nodes(n)
            .history_size(0)
            .subscriber_max_buffer_size(capacity)
            .subscriber_max_borrowed_samples(1)
            .enable_safe_overflow(false)
            .open_or_create()
            .map_err(|e| fail(format!("opening the publish-subscribe service: {e}")))?;
        let wakeups = node
            .service_builder(&service_name)
            .event()
            .max_notifiers(n)
            .max_listeners(n)
            .max_nodes(n)
            .open_or_create()
            .map_err(|e| fail(format!("opening the event service: {e}")))?;
        // The subscriber and listener exist before the first frame is sent, so nothing this
        // participant sends is missed by itself (it is filtered out anyway) and everything
        // others send from now on is delivered.
        let subscriber = frames
            .subscriber_builder()
            .buffer_size(capacity)
            .create()
            .map_err(|e| fail(format!("creating the subscriber: {e}")))?;
        let listener = wakeups
            .listener_builder()
            .create()
            .map_err(|e| fail(format!("creating the listener: {e}")))?;
        let publisher = frames
            .publisher_builder()
            .max_loaned_samples(1)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(|e| fail(format!("creating the publisher: {e}")))?;
        let notifier = wakeups
            .notifier_builder()
            .create()
            .map_err(|e| fail(format!("creating the notifier: {e}")))?;

        Ok(Self {
            publisher,
            subscriber,
            notifier,
            listener,
            _frames: frames,
            _wakeups: wakeups,
            _node: node,
            bus,
            service,
            sender_id: new_sender_id(),
            next_sequence: 0,
            last_sequence: SequenceTable::new(MAX_SENDERS),
            queue: VecDeque::with_capacity(capacity),
            capacity,
            stats: BusStats::default(),
            last_send_ns: None,
            filters: opts.get_filters().to_vec(),
        })
    }

    /// The iceoryx2 service name of this bus (`<prefix>/<name>`).
    pub fn service(&self) -> &str {
        &self.service
    }

    /// Senders dropped from this participant's per-sender sequence table (it holds the last
    /// [`MAX_SENDERS`] senders seen; one that comes back after eviction starts afresh, its
    /// first gap uncounted).
    pub fn evicted_senders(&self) -> u64 {
        self.last_sequence.evicted()
    }

    /// This participant's sender id as carried in its [`ShmSample`]s.
    pub fn sender_id(&self) -> u64 {
        self.sender_id
    }

    fn error(&mut self, what: String) -> CanError {
        self.stats.errors += 1;
        CanError::Transport {
            bus: self.bus.clone(),
            what,
        }
    }

    /// Takes one sample off the bus into the local queue, applying the wire rules.
    fn accept(&mut self, s: ShmSample) {
        if s.sender_id == self.sender_id {
            return;
        }
        if s.frame.id > EXTENDED_ID_MAX || s.frame.len > 8 {
            self.stats.error_frames += 1;
            return;
        }
        // Sequence numbers count every frame of a sender, so a filtered frame is observed too:
        // skipping it would look like a loss.
        let gap = self.last_sequence.observe(s.sender_id, s.sequence);
        self.stats.overruns = self.stats.overruns.saturating_add(gap);
        if !passes(&self.filters, s.frame.id) {
            self.stats.filtered += 1;
            return;
        }
        if self.queue.len() >= self.capacity {
            self.stats.overruns += 1;
            return;
        }
        self.queue.push_back(TimestampedFrame {
            frame: s.frame,
            timestamp_ns: s.timestamp_ns,
        });
    }

    /// Moves everything the subscriber holds into the local queue.
    fn pump(&mut self) -> Result<(), CanError> {
        loop {
            let sample = match self.subscriber.receive() {
                Ok(Some(sample)) => *sample.payload(),
                Ok(None) => return Ok(()),
                Err(e) => {
                    let what = format!("receiving a sample on {:?}: {e}", self.service);
                    return Err(self.error(what));
                }
            };
            self.accept(sample);
        }
    }

    fn pop(&mut self) -> Result<Option<TimestampedFrame>, CanError> {
        self.pump()?;
        let f = self.queue.pop_front();
        if f.is_some() {
            self.stats.rx_frames += 1;
        }
        Ok(f)
    }
}

impl CanBus for ShmBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        self.pump()?;
        let sample = ShmSample {
            sender_id: self.sender_id,
            sequence: self.next_sequence,
            timestamp_ns: monotonic_ns(),
            frame: *frame,
        };
        let sent_ns = sample.timestamp_ns;
        let loaned = match self.publisher.loan_uninit() {
            Ok(l) => l,
            Err(e) => {
                let what = format!("loaning a sample on {:?}: {e}", self.service);
                return Err(self.error(what));
            }
        };
        if let Err(e) = loaned.write_payload(sample).send() {
            let what = format!("publishing a sample on {:?}: {e}", self.service);
            return Err(self.error(what));
        }
        self.next_sequence += 1;
        self.stats.tx_frames += 1;
        self.last_send_ns = Some(sent_ns);
        if let Err(e) = self.notifier.notify() {
            let what = format!(
                "notifying the other participants on {:?}: {e}",
                self.service
            );
            return Err(self.error(what));
        }
        Ok(())
    }

    fn try_recv_timestamped(&mut self) -> Result<Option<TimestampedFrame>, CanError> {
        self.pop()
    }

    /// Blocks in the iceoryx2 listener. A notification that arrives after the last poll
    /// drained the subscriber stays pending in the listener, so this returns at once instead
    /// of missing the frame.
    fn wait_readable(&mut self, timeout: Duration) -> Result<(), CanError> {
        match self.listener.timed_wait(|_| {}, timeout) {
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => {
                let what = format!("waiting for a wake-up on {:?}: {e}", self.service);
                Err(self.error(what))
            }
        }
    }

    fn stats(&self) -> BusStats {
        self.stats
    }

    fn name(&self) -> &str {
        &self.bus
    }

    /// The send stamp of the last frame published (the one its receivers see).
    fn last_send_ns(&self) -> Option<u64> {
        self.last_send_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts(tag: &str) -> BusOptions {
        BusOptions::new().service_prefix(format!("valhil-unit-{}-{tag}/can", std::process::id()))
    }

    #[test]
    fn bus_is_send() {
        fn assert_send<T: Send>() {}
        assert_send::<ShmBus>();
    }

    #[test]
    fn rejects_bad_names_and_full_buses() {
        let e = ShmBus::open("a/b", &opts("bad")).unwrap_err();
        assert!(e.to_string().contains("shm:a/b"), "{e}");

        let o = opts("full").max_participants(2);
        let _a = ShmBus::open("full", &o).unwrap();
        let _b = ShmBus::open("full", &o).unwrap();
        let e = ShmBus::open("full", &o).unwrap_err();
        assert!(matches!(e, CanError::Transport { ref bus, .. } if bus == "shm:full"));
    }

    #[test]
    fn sender_ids_are_distinct() {
        let o = opts("ids");
        let a = ShmBus::open("ids", &o).unwrap();
        let b = ShmBus::open("ids", &o).unwrap();
        assert_ne!(a.sender_id(), b.sender_id());
        assert_eq!(
            a.service(),
            format!("valhil-unit-{}-ids/can/ids", std::process::id())
        );
    }

    /// A filtered participant queues only the frames that pass, counts the others, and does
    /// not take the filtered frames' sequence numbers for losses; an unfiltered one on the
    /// same bus gets everything.
    #[test]
    fn acceptance_filters_drop_and_count_without_false_overruns() {
        let o = opts("filters");
        let mut tx = ShmBus::open("filters", &o).unwrap();
        let mut only = ShmBus::open(
            "filters",
            &o.clone()
                .filters([AcceptanceFilter::new(0x100, 0x1FFF_FF00)]),
        )
        .unwrap();
        let mut all = ShmBus::open("filters", &o).unwrap();
        for id in [0x101, 0x200, 0x201, 0x1FF, 0x102] {
            tx.send(&CanFrame::new(id, &[]).unwrap()).unwrap();
        }
        let ids = |b: &mut ShmBus| {
            std::iter::from_fn(|| b.try_recv().unwrap())
                .map(|f| f.id())
                .collect::<Vec<_>>()
        };
        assert_eq!(ids(&mut only), [0x101, 0x1FF, 0x102]);
        assert_eq!(ids(&mut all), [0x101, 0x200, 0x201, 0x1FF, 0x102]);
        let s = only.stats();
        assert_eq!((s.rx_frames, s.filtered, s.overruns), (3, 2, 0), "{s:?}");
        assert_eq!(all.stats().filtered, 0);
    }

    #[test]
    fn timestamps_are_send_times() {
        let o = opts("ts");
        let mut a = ShmBus::open("ts", &o).unwrap();
        let mut b = ShmBus::open("ts", &o).unwrap();
        let before = monotonic_ns();
        a.send(&CanFrame::new(1, &[]).unwrap()).unwrap();
        let after = monotonic_ns();
        let got = b
            .recv_timestamped(Duration::from_secs(10))
            .unwrap()
            .unwrap();
        assert!((before..=after).contains(&got.timestamp_ns));
    }
}
