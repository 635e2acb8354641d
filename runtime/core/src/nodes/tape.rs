//! Taped devices: a journaling node's bus participant and Tic link, wrapped so that
//! everything that passes through them in a tick lands on the tick's [`DeviceTape`], which the
//! node's ports journal after the tick ([`crate::journal`]). Without a tape they pass
//! everything through and record nothing.
//!
//! The node and its ports run on one thread (the loop's), so the tape is shared between them
//! as an `Rc<RefCell<_>>`: no lock, and a borrow never outlives one device call.
//!
//! ```
//! use valhil_core::nodes::tape::{Tape, TapedBus};
//! use valhil_drivers::can::{CanBus, CanFrame};
//! use valhil_drivers::can::loopback::LoopbackBus;
//!
//! let hub = LoopbackBus::new("tape-doc", 16);
//! let mut other = hub.participant();
//! let tape = Tape::default();
//! let mut bus = TapedBus::new(hub.participant(), Some(tape.clone()));
//! other.send(&CanFrame::new(0x10, &[1])?)?;
//! tape.borrow_mut().begin_tick();
//! assert!(bus.try_recv()?.is_some());
//! bus.send(&CanFrame::new(0x20, &[2])?)?;
//! assert_eq!(tape.borrow().rx.len(), 1);
//! assert_eq!(tape.borrow().tx[0].id(), 0x20);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::cell::RefCell;
use std::rc::Rc;
use std::time::Duration;

use valhil_drivers::can::{BusStats, CanBus, CanError, CanFrame, TimestampedFrame};

use crate::journal::DeviceTape;
use crate::nodes::actuators::tic::{TicLink, TicSnapshot};

/// A tape shared by a node's taped devices and its ports.
pub type Tape = Rc<RefCell<DeviceTape>>;

/// A bus participant that records, on its tape, each frame it receives (with its stamp) and
/// sends, and the send time it reports.
pub struct TapedBus<B> {
    inner: B,
    tape: Option<Tape>,
}

impl<B> TapedBus<B> {
    /// `inner`, taped on `tape` (`None`: passes everything through).
    pub fn new(inner: B, tape: Option<Tape>) -> Self {
        Self { inner, tape }
    }
}

impl<B: CanBus> CanBus for TapedBus<B> {
    fn send(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        self.inner.send(frame)?;
        if let Some(t) = &self.tape {
            t.borrow_mut().tx.push(*frame);
        }
        Ok(())
    }

    fn try_recv_timestamped(&mut self) -> Result<Option<TimestampedFrame>, CanError> {
        let f = self.inner.try_recv_timestamped()?;
        if let (Some(f), Some(t)) = (&f, &self.tape) {
            t.borrow_mut().received(*f);
        }
        Ok(f)
    }

    fn wait_readable(&mut self, timeout: Duration) -> Result<(), CanError> {
        self.inner.wait_readable(timeout)
    }

    fn stats(&self) -> BusStats {
        self.inner.stats()
    }

    fn name(&self) -> &str {
        self.inner.name()
    }

    fn last_send_ns(&self) -> Option<u64> {
        let v = self.inner.last_send_ns();
        if let Some(t) = &self.tape {
            t.borrow_mut().last_send_ns = v;
        }
        v
    }
}

/// A Tic link that records, on its tape, the snapshot the node reads and the targets it sets.
pub struct TapedTics<T> {
    inner: T,
    tape: Option<Tape>,
}

impl<T> TapedTics<T> {
    /// `inner`, taped on `tape` (`None`: passes everything through).
    pub fn new(inner: T, tape: Option<Tape>) -> Self {
        Self { inner, tape }
    }
}

impl<T: TicLink> TicLink for TapedTics<T> {
    fn snapshot(&self) -> TicSnapshot {
        let s = self.inner.snapshot();
        if let Some(t) = &self.tape {
            t.borrow_mut().tics = Some(s);
        }
        s
    }

    fn set_targets_m(&mut self, targets_m: [f64; 4]) {
        self.inner.set_targets_m(targets_m);
        if let Some(t) = &self.tape {
            t.borrow_mut().tic_targets_m = Some(targets_m);
        }
    }

    fn take_report(&mut self) -> Option<String> {
        self.inner.take_report()
    }

    fn shutdown(&mut self) -> anyhow::Result<()> {
        self.inner.shutdown()
    }
}
