//! In-process CAN bus for unit tests: a [`LoopbackBus`] hub hands out participants; every
//! participant receives the frames of every other participant (never its own), like a wire.
//!
//! Each participant has a bounded receive queue; a frame that finds it full is dropped for that
//! participant and counted in its [`BusStats::overruns`] (like a full controller FIFO, the newest
//! frame is lost). Frames are stamped with the sender's `CLOCK_MONOTONIC` time.
//!
//! ```
//! use std::time::Duration;
//! use valhil_drivers::can::{CanBus, CanFrame, loopback::LoopbackBus};
//!
//! let hub = LoopbackBus::new("unit", 8);
//! let mut esc = hub.participant();
//! let mut fc = hub.participant();
//! fc.send(&CanFrame::new(0x100, &[0xAA]).unwrap()).unwrap();
//! assert_eq!(esc.try_recv().unwrap().unwrap().data(), &[0xAA]);
//! assert_eq!(esc.recv_timeout(Duration::from_millis(1)).unwrap(), None);
//! ```

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, LazyLock, Mutex, MutexGuard, Weak};
use std::time::Duration;

use crossbeam::channel::{self, Receiver, Select, Sender, TryRecvError, TrySendError};

use super::{
    AcceptanceFilter, BusStats, CanBus, CanError, CanFrame, TimestampedFrame, monotonic_ns, passes,
};

/// Hubs opened by name (`loopback:<name>` specs), so that separate `open_bus` calls meet.
static NAMED_HUBS: LazyLock<Mutex<HashMap<String, Weak<Hub>>>> =
    LazyLock::new(|| Mutex::new(HashMap::new()));

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic while holding the lock cannot leave the port list inconsistent.
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

struct Port {
    id: u64,
    tx: Sender<TimestampedFrame>,
    overruns: Arc<AtomicU64>,
    filters: Vec<AcceptanceFilter>,
}

struct Hub {
    name: String,
    capacity: usize,
    next_id: AtomicU64,
    ports: Mutex<Vec<Port>>,
}

/// An in-process CAN hub. Cloning it yields another handle to the same hub.
#[derive(Clone)]
pub struct LoopbackBus {
    hub: Arc<Hub>,
}

impl std::fmt::Debug for LoopbackBus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoopbackBus")
            .field("name", &self.hub.name)
            .field("capacity", &self.hub.capacity)
            .finish()
    }
}

impl LoopbackBus {
    /// A new private hub whose participants queue up to `rx_queue` frames each (at least 1).
    pub fn new(name: &str, rx_queue: usize) -> Self {
        Self {
            hub: Arc::new(Hub {
                name: format!("loopback:{name}"),
                capacity: rx_queue.max(1),
                next_id: AtomicU64::new(0),
                ports: Mutex::new(Vec::new()),
            }),
        }
    }

    /// The process-wide hub called `name`, created with `rx_queue` on first use (a later call
    /// with another `rx_queue` gets the existing hub). It lives while a handle or participant
    /// does.
    pub fn named(name: &str, rx_queue: usize) -> Self {
        let mut hubs = lock(&NAMED_HUBS);
        hubs.retain(|_, hub| hub.strong_count() > 0);
        if let Some(hub) = hubs.get(name).and_then(Weak::upgrade) {
            return Self { hub };
        }
        let bus = Self::new(name, rx_queue);
        hubs.insert(name.to_string(), Arc::downgrade(&bus.hub));
        bus
    }

    /// Attaches a new participant to the hub.
    pub fn participant(&self) -> LoopbackParticipant {
        self.participant_filtered(&[])
    }

    /// Attaches a new participant that receives only the frames passing one of `filters`
    /// (all frames with none): the hub drops the others before queueing them, as a CAN
    /// controller's acceptance filter does, so they never wake the participant.
    ///
    /// ```
    /// use valhil_drivers::can::{AcceptanceFilter, CanBus, CanFrame, loopback::LoopbackBus};
    ///
    /// let hub = LoopbackBus::new("filtered", 8);
    /// let mut tx = hub.participant();
    /// let mut rx = hub.participant_filtered(&[AcceptanceFilter::new(0x100, 0x1FFF_FF00)]);
    /// for id in [0x1AB, 0x200] {
    ///     tx.send(&CanFrame::new(id, &[]).unwrap()).unwrap();
    /// }
    /// assert_eq!(rx.try_recv().unwrap().unwrap().id(), 0x1AB);
    /// assert_eq!(rx.try_recv().unwrap(), None);
    /// ```
    pub fn participant_filtered(&self, filters: &[AcceptanceFilter]) -> LoopbackParticipant {
        let (tx, rx) = channel::bounded(self.hub.capacity);
        let id = self.hub.next_id.fetch_add(1, Ordering::Relaxed);
        let overruns = Arc::new(AtomicU64::new(0));
        lock(&self.hub.ports).push(Port {
            id,
            tx,
            overruns: Arc::clone(&overruns),
            filters: filters.to_vec(),
        });
        LoopbackParticipant {
            hub: Arc::clone(&self.hub),
            id,
            rx,
            overruns,
            stats: BusStats::default(),
            last_send_ns: None,
        }
    }

    /// Number of participants currently attached.
    pub fn participants(&self) -> usize {
        lock(&self.hub.ports).len()
    }
}

/// One node on a [`LoopbackBus`]; detaches from the hub when dropped.
pub struct LoopbackParticipant {
    hub: Arc<Hub>,
    id: u64,
    rx: Receiver<TimestampedFrame>,
    overruns: Arc<AtomicU64>,
    stats: BusStats,
    last_send_ns: Option<u64>,
}

impl std::fmt::Debug for LoopbackParticipant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoopbackParticipant")
            .field("bus", &self.hub.name)
            .field("id", &self.id)
            .field("stats", &self.stats())
            .finish()
    }
}

impl Drop for LoopbackParticipant {
    fn drop(&mut self) {
        lock(&self.hub.ports).retain(|p| p.id != self.id);
    }
}

impl LoopbackParticipant {
    fn received(&mut self, f: TimestampedFrame) -> TimestampedFrame {
        self.stats.rx_frames += 1;
        f
    }

    fn disconnected(&mut self) -> CanError {
        self.stats.errors += 1;
        CanError::Transport {
            bus: self.hub.name.clone(),
            what: "receive queue disconnected from the hub".into(),
        }
    }
}

impl CanBus for LoopbackParticipant {
    fn send(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        let stamped = TimestampedFrame {
            frame: *frame,
            timestamp_ns: monotonic_ns(),
        };
        for port in lock(&self.hub.ports)
            .iter()
            .filter(|p| p.id != self.id && passes(&p.filters, frame.id()))
        {
            match port.tx.try_send(stamped) {
                Ok(()) | Err(TrySendError::Disconnected(_)) => {}
                Err(TrySendError::Full(_)) => {
                    port.overruns.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        self.stats.tx_frames += 1;
        self.last_send_ns = Some(stamped.timestamp_ns);
        Ok(())
    }

    fn last_send_ns(&self) -> Option<u64> {
        self.last_send_ns
    }

    fn try_recv_timestamped(&mut self) -> Result<Option<TimestampedFrame>, CanError> {
        match self.rx.try_recv() {
            Ok(f) => Ok(Some(self.received(f))),
            Err(TryRecvError::Empty) => Ok(None),
            Err(TryRecvError::Disconnected) => Err(self.disconnected()),
        }
    }

    /// Waits on the receive queue without taking a frame (a disconnected queue counts as
    /// ready, so the next poll reports it).
    fn wait_readable(&mut self, timeout: Duration) -> Result<(), CanError> {
        let mut select = Select::new();
        select.recv(&self.rx);
        // Ready or timed out: either way the caller polls again.
        let _ = select.ready_timeout(timeout);
        Ok(())
    }

    fn stats(&self) -> BusStats {
        BusStats {
            overruns: self.overruns.load(Ordering::Relaxed),
            ..self.stats
        }
    }

    fn name(&self) -> &str {
        &self.hub.name
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn participants_detach_on_drop() {
        let hub = LoopbackBus::new("detach", 4);
        let a = hub.participant();
        {
            let _b = hub.participant();
            assert_eq!(hub.participants(), 2);
        }
        assert_eq!(hub.participants(), 1);
        drop(a);
        assert_eq!(hub.participants(), 0);
    }

    #[test]
    fn named_hubs_are_shared_while_alive() {
        let mut a = LoopbackBus::named("shared-unit", 4).participant();
        let mut b = LoopbackBus::named("shared-unit", 4).participant();
        let f = CanFrame::new(0x42, &[9]).unwrap();
        a.send(&f).unwrap();
        assert_eq!(b.try_recv().unwrap(), Some(f));
        assert_eq!(a.name(), "loopback:shared-unit");
        drop((a, b));
        assert_eq!(LoopbackBus::named("shared-unit", 4).participants(), 0);
    }

    #[test]
    fn timestamps_are_send_times() {
        let hub = LoopbackBus::new("ts", 4);
        let (mut a, mut b) = (hub.participant(), hub.participant());
        let before = monotonic_ns();
        a.send(&CanFrame::new(1, &[]).unwrap()).unwrap();
        let after = monotonic_ns();
        let got = b.recv_timestamped(Duration::from_secs(1)).unwrap().unwrap();
        assert!((before..=after).contains(&got.timestamp_ns));
    }
}
