//! [`FaultyBus`]: a [`CanBus`] wrapper that makes the bus misbehave, both ways, for the
//! participant it wraps: frames dropped, delayed, corrupted, nothing passing (bus-off), or a
//! babbling node flooding it. The bench wraps the plant's participants (the emulated ESCs and
//! sensors), so every frame between the control stack and the devices crosses it, and the
//! control stack's own bus code is untouched.
//!
//! Written by hand: no maintained crate injects faults into a SocketCAN-like frame stream.
//! Draws come from a seeded PCG generator, so a run's fault pattern is reproducible.
//!
//! Time is the caller's: [`FaultyBus::advance`] sets "now" (the plant's tick), releases delayed
//! frames that are due and sends the babbler's frames.
//!
//! ```
//! use valhil_drivers::can::{CanBus, CanFrame, loopback::LoopbackBus};
//! use valhil_drivers::can::faulty::{BusFault, FaultyBus};
//!
//! let hub = LoopbackBus::new("doc-faulty", 64);
//! let (a, mut b) = (hub.participant(), hub.participant());
//! let mut a = FaultyBus::new(a, 7);
//! a.set_fault(Some(BusFault::BusOff), 0);
//! a.send(&CanFrame::new(0x100, &[0xC0]).unwrap()).unwrap();
//! assert!(b.try_recv().unwrap().is_none()); // nothing passes
//! assert_eq!(a.counters().blocked, 1);
//! a.set_fault(None, 1);
//! a.send(&CanFrame::new(0x100, &[0xC0]).unwrap()).unwrap();
//! assert!(b.try_recv().unwrap().is_some());
//! ```

use std::collections::VecDeque;
use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

use super::{BusStats, CanBus, CanError, CanFrame, TimestampedFrame};

/// Data type ID of the babbler's frames: in DroneCAN's unregulated vendor range, so receivers
/// skip them as unknown (as they would a real babbler's).
pub const BABBLE_DATA_TYPE_ID: u16 = 20000;
/// Most babble frames one [`FaultyBus::advance`] sends (a babbler that fell behind does not
/// catch up with a burst).
pub const MAX_BABBLE_PER_ADVANCE: u32 = 64;

/// A bus fault as [`FaultyBus`] applies it (times in ns).
#[derive(Debug, Clone, PartialEq)]
pub enum BusFault {
    /// Drop each matching frame with `probability`.
    Drop {
        /// Per frame, [0, 1].
        probability: f64,
        /// Only these DroneCAN data type IDs (empty: all).
        data_type_ids: Vec<u16>,
        /// Only these source node IDs (empty: all).
        source_nodes: Vec<u8>,
    },
    /// Hold each frame `delay_ns` plus a uniform jitter in `[0, jitter_ns]`, keeping the order.
    Delay {
        /// Fixed part.
        delay_ns: u64,
        /// Uniform extra.
        jitter_ns: u64,
    },
    /// Corrupt each frame with `probability` so that DroneCAN receivers reject it: the tail
    /// byte's toggle bit of a single-frame transfer, one payload bit of a multi-frame one.
    Corrupt {
        /// Per frame, [0, 1].
        probability: f64,
    },
    /// Nothing passes, either way.
    BusOff,
    /// Send a priority-0 frame from `node_id` every `period_ns`.
    Babble {
        /// Between frames.
        period_ns: u64,
        /// Source node ID.
        node_id: u8,
    },
}

/// What a [`FaultyBus`] did to the traffic.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FaultCounters {
    /// Frames dropped (`Drop`).
    pub dropped: u64,
    /// Frames delayed (`Delay`).
    pub delayed: u64,
    /// Frames corrupted (`Corrupt`).
    pub corrupted: u64,
    /// Frames that did not pass (`BusOff`).
    pub blocked: u64,
    /// Frames the babbler sent.
    pub babbled: u64,
    /// Frames that matched a `Drop` filter (dropped or not): the denominator of the loss rate.
    pub matched: u64,
}

/// The DroneCAN data type ID and source node of a frame ID (messages: 16-bit type; services:
/// 8-bit type; anonymous: the 2 low bits).
pub fn frame_type_and_source(id: u32) -> (u16, u8) {
    let source = (id & 0x7F) as u8;
    let service = id & 0x80 != 0;
    let ty = if service {
        ((id >> 16) & 0xFF) as u16
    } else if source == 0 {
        ((id >> 8) & 0x3) as u16
    } else {
        ((id >> 8) & 0xFFFF) as u16
    };
    (ty, source)
}

/// A [`CanBus`] that applies one [`BusFault`] at a time to everything it sends and receives.
pub struct FaultyBus<B> {
    inner: B,
    bypass: bool,
    fault: Option<BusFault>,
    rng: Pcg64Mcg,
    now_ns: u64,
    tx_delayed: VecDeque<(u64, CanFrame)>,
    rx_delayed: VecDeque<(u64, TimestampedFrame)>,
    next_babble_ns: u64,
    babble_transfer_id: u8,
    counters: FaultCounters,
}

impl<B: CanBus> FaultyBus<B> {
    /// Wraps `inner`, no fault active; `seed` seeds the draws.
    pub fn new(inner: B, seed: u64) -> Self {
        Self {
            inner,
            bypass: false,
            fault: None,
            rng: Pcg64Mcg::seed_from_u64(seed),
            now_ns: 0,
            tx_delayed: VecDeque::new(),
            rx_delayed: VecDeque::new(),
            next_babble_ns: 0,
            babble_transfer_id: 0,
            counters: FaultCounters::default(),
        }
    }

    /// `inner` with the injector absent: every call goes straight through and no fault can
    /// be set (`run.fault_injection = false`; the bench's reference).
    pub fn bypass(inner: B) -> Self {
        Self {
            bypass: true,
            ..Self::new(inner, 0)
        }
    }

    /// Starts (`Some`) or ends (`None`) a fault at `now_ns`, replacing the one active; ignored
    /// by a [`FaultyBus::bypass`]. Frames
    /// still held by a delay are released at their due time even after it ends.
    pub fn set_fault(&mut self, fault: Option<BusFault>, now_ns: u64) {
        if self.bypass {
            return;
        }
        self.now_ns = self.now_ns.max(now_ns);
        if let Some(BusFault::Babble { .. }) = fault {
            self.next_babble_ns = self.now_ns;
        }
        self.fault = fault;
    }

    /// Reseeds the draws (a fault's own seed).
    pub fn reseed(&mut self, seed: u64) {
        self.rng = Pcg64Mcg::seed_from_u64(seed);
    }

    /// The active fault.
    pub fn fault(&self) -> Option<&BusFault> {
        self.fault.as_ref()
    }

    /// What was done to the traffic so far.
    pub fn counters(&self) -> FaultCounters {
        self.counters
    }

    /// The wrapped bus.
    pub fn inner(&self) -> &B {
        &self.inner
    }

    /// Sets "now", sends the delayed frames that are due and the babbler's frames.
    pub fn advance(&mut self, now_ns: u64) -> Result<(), CanError> {
        if self.bypass {
            return Ok(());
        }
        self.now_ns = self.now_ns.max(now_ns);
        while let Some(&(due, frame)) = self.tx_delayed.front() {
            if due > self.now_ns {
                break;
            }
            self.tx_delayed.pop_front();
            self.inner.send(&frame)?;
        }
        if let Some(BusFault::Babble { period_ns, node_id }) = self.fault {
            let period = period_ns.max(1);
            let mut sent = 0;
            while self.next_babble_ns <= self.now_ns && sent < MAX_BABBLE_PER_ADVANCE {
                let id = u32::from(BABBLE_DATA_TYPE_ID) << 8 | u32::from(node_id & 0x7F);
                let tail = 0xC0 | (self.babble_transfer_id & 0x1F);
                self.babble_transfer_id = self.babble_transfer_id.wrapping_add(1);
                let frame = CanFrame::new(id, &[0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, tail])
                    .map_err(|e| CanError::Transport {
                        bus: self.inner.name().to_string(),
                        what: format!("babble frame: {e}"),
                    })?;
                // A full queue at a receiver is the babbler's effect, not our error.
                let _ = self.inner.send(&frame);
                self.counters.babbled += 1;
                self.next_babble_ns += period;
                sent += 1;
            }
            if self.next_babble_ns + 1_000_000_000 < self.now_ns {
                self.next_babble_ns = self.now_ns;
            }
        }
        Ok(())
    }

    fn matches(&mut self, frame: &CanFrame) -> bool {
        match &self.fault {
            Some(BusFault::Drop {
                data_type_ids,
                source_nodes,
                ..
            }) => {
                let (ty, src) = frame_type_and_source(frame.id());
                (data_type_ids.is_empty() || data_type_ids.contains(&ty))
                    && (source_nodes.is_empty() || source_nodes.contains(&src))
            }
            _ => false,
        }
    }

    /// What the active fault does to one frame: `None` when it does not pass now.
    fn apply(&mut self, frame: CanFrame) -> Verdict {
        match self.fault.clone() {
            None | Some(BusFault::Babble { .. }) => Verdict::Pass(frame),
            Some(BusFault::BusOff) => {
                self.counters.blocked += 1;
                Verdict::Gone
            }
            Some(BusFault::Drop { probability, .. }) => {
                if !self.matches(&frame) {
                    return Verdict::Pass(frame);
                }
                self.counters.matched += 1;
                if self.rng.random::<f64>() < probability {
                    self.counters.dropped += 1;
                    Verdict::Gone
                } else {
                    Verdict::Pass(frame)
                }
            }
            Some(BusFault::Corrupt { probability }) => {
                if self.rng.random::<f64>() < probability {
                    self.counters.corrupted += 1;
                    Verdict::Pass(corrupt(frame, &mut self.rng))
                } else {
                    Verdict::Pass(frame)
                }
            }
            Some(BusFault::Delay {
                delay_ns,
                jitter_ns,
            }) => {
                let j = if jitter_ns > 0 {
                    self.rng.random_range(0..=jitter_ns)
                } else {
                    0
                };
                self.counters.delayed += 1;
                Verdict::Hold(self.now_ns + delay_ns + j, frame)
            }
        }
    }
}

enum Verdict {
    Pass(CanFrame),
    Hold(u64, CanFrame),
    Gone,
}

/// Corrupts a DroneCAN frame so that a receiver rejects it (see [`BusFault::Corrupt`]).
fn corrupt(frame: CanFrame, rng: &mut Pcg64Mcg) -> CanFrame {
    let data = frame.data();
    let n = data.len();
    if n == 0 {
        return frame;
    }
    let mut d = [0u8; 8];
    d[..n].copy_from_slice(data);
    let tail = d[n - 1];
    let single = tail & 0xC0 == 0xC0;
    if single || n == 1 {
        d[n - 1] ^= 0x20; // toggle bit
    } else {
        let bit = rng.random_range(0..(n - 1) * 8);
        d[bit / 8] ^= 1 << (bit % 8);
    }
    CanFrame::new(frame.id(), &d[..n]).unwrap_or(frame)
}

/// Keeps the order of held frames: a due time never earlier than the one before it.
fn push_ordered<T>(q: &mut VecDeque<(u64, T)>, due: u64, item: T) {
    let due = q.back().map_or(due, |&(last, _)| due.max(last));
    q.push_back((due, item));
}

impl<B: CanBus> CanBus for FaultyBus<B> {
    fn send(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        if self.bypass {
            return self.inner.send(frame);
        }
        match self.apply(*frame) {
            Verdict::Pass(f) => self.inner.send(&f),
            Verdict::Hold(due, f) => {
                push_ordered(&mut self.tx_delayed, due, f);
                Ok(())
            }
            Verdict::Gone => Ok(()),
        }
    }

    /// The inner bus's: a frame the fault holds back is not sent yet, so the stamp stays
    /// that of the last frame that really went out.
    fn last_send_ns(&self) -> Option<u64> {
        self.inner.last_send_ns()
    }

    fn try_recv_timestamped(&mut self) -> Result<Option<TimestampedFrame>, CanError> {
        if self.bypass {
            return self.inner.try_recv_timestamped();
        }
        while let Some(t) = self.inner.try_recv_timestamped()? {
            match self.apply(t.frame) {
                Verdict::Pass(frame) => {
                    if self.rx_delayed.is_empty() {
                        return Ok(Some(TimestampedFrame { frame, ..t }));
                    }
                    // Behind frames still held: keep the order.
                    let due = self.now_ns;
                    push_ordered(&mut self.rx_delayed, due, TimestampedFrame { frame, ..t });
                }
                Verdict::Hold(due, frame) => {
                    push_ordered(&mut self.rx_delayed, due, TimestampedFrame { frame, ..t });
                }
                Verdict::Gone => {}
            }
        }
        match self.rx_delayed.front() {
            Some(&(due, t)) if due <= self.now_ns => {
                self.rx_delayed.pop_front();
                Ok(Some(TimestampedFrame {
                    frame: t.frame,
                    timestamp_ns: t.timestamp_ns.max(due),
                }))
            }
            _ => Ok(None),
        }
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::loopback::{LoopbackBus, LoopbackParticipant};
    use crate::dronecan::{Decoder, EscStatus, NodeId, Priority, Publisher};

    fn pair(name: &str) -> (FaultyBus<LoopbackParticipant>, LoopbackParticipant) {
        let hub = LoopbackBus::new(name, 100_000);
        (FaultyBus::new(hub.participant(), 42), hub.participant())
    }

    fn status_frames(n: usize) -> Vec<CanFrame> {
        // esc.Status is a multi-frame transfer (14 bytes): exercises CRC rejection.
        let mut p = Publisher::new(NodeId::new(5).unwrap());
        (0..n)
            .flat_map(|i| {
                let msg = EscStatus {
                    error_count: i as u32,
                    esc_index: 1,
                    ..Default::default()
                };
                p.publish(&msg, Priority::MEDIUM)
                    .iter()
                    .copied()
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    fn drain(b: &mut LoopbackParticipant) -> Vec<CanFrame> {
        std::iter::from_fn(|| b.try_recv().unwrap()).collect()
    }

    /// Within 5 standard deviations of the binomial mean (deterministic: the seed is fixed).
    fn within_binomial(k: u64, n: u64, p: f64) -> bool {
        let mean = n as f64 * p;
        let sd = (n as f64 * p * (1.0 - p)).sqrt();
        (k as f64 - mean).abs() <= 5.0 * sd.max(1.0)
    }

    #[test]
    fn drop_rate_is_p_within_a_binomial_bound_both_ways() {
        for p in [0.05, 0.3] {
            let (mut a, mut b) = pair(&format!("faulty-drop-{p}"));
            a.set_fault(
                Some(BusFault::Drop {
                    probability: p,
                    data_type_ids: vec![],
                    source_nodes: vec![],
                }),
                0,
            );
            let n = 20_000u64;
            let f = CanFrame::new(0x10_0105, &[1, 2, 0xC0]).unwrap();
            for _ in 0..n {
                a.send(&f).unwrap();
            }
            let seen = drain(&mut b).len() as u64;
            assert!(
                within_binomial(n - seen, n, p),
                "tx p={p}: lost {}",
                n - seen
            );
            // Receive direction.
            for _ in 0..n {
                b.send(&f).unwrap();
            }
            let got = std::iter::from_fn(|| a.try_recv().unwrap()).count() as u64;
            assert!(within_binomial(n - got, n, p), "rx p={p}: lost {}", n - got);
            assert_eq!(a.counters().dropped, 2 * n - seen - got);
        }
    }

    #[test]
    fn drop_filters_by_data_type_and_source() {
        let (mut a, mut b) = pair("faulty-filter");
        a.set_fault(
            Some(BusFault::Drop {
                probability: 1.0,
                data_type_ids: vec![1034],
                source_nodes: vec![2],
            }),
            0,
        );
        let msg = |ty: u32, src: u32| CanFrame::new(16 << 24 | ty << 8 | src, &[0xC0]).unwrap();
        for f in [msg(1034, 2), msg(1034, 3), msg(341, 2), msg(1034, 2)] {
            a.send(&f).unwrap();
        }
        let ids: Vec<u32> = drain(&mut b).iter().map(|f| f.id()).collect();
        assert_eq!(ids, vec![msg(1034, 3).id(), msg(341, 2).id()]);
        assert_eq!(frame_type_and_source(msg(1034, 2).id()), (1034, 2));
    }

    #[test]
    fn corrupted_frames_are_rejected_by_a_dronecan_receiver() {
        let (mut a, mut b) = pair("faulty-corrupt");
        a.set_fault(Some(BusFault::Corrupt { probability: 1.0 }), 0);
        let frames = status_frames(50);
        for f in &frames {
            a.send(f).unwrap();
        }
        let mut dec = Decoder::new(Default::default());
        let mut decoded = 0;
        for f in drain(&mut b) {
            if matches!(dec.push(&f, 0), Ok(Some(_))) {
                decoded += 1;
            }
        }
        assert_eq!(decoded, 0, "every corrupted transfer must be rejected");
        assert!(dec.stats().frames_dropped > 0, "and counted as errors");
        assert_eq!(a.counters().corrupted, frames.len() as u64);
        // Without the fault the same frames decode.
        a.set_fault(None, 0);
        for f in &status_frames(50) {
            a.send(f).unwrap();
        }
        let mut dec = Decoder::new(Default::default());
        let ok = drain(&mut b)
            .iter()
            .filter(|f| matches!(dec.push(f, 0), Ok(Some(_))))
            .count();
        assert_eq!(ok, 50);
    }

    #[test]
    fn bus_off_blocks_both_ways_and_delay_holds_in_order() {
        let (mut a, mut b) = pair("faulty-off");
        a.set_fault(Some(BusFault::BusOff), 0);
        let f = CanFrame::new(0x100, &[0xC0]).unwrap();
        a.send(&f).unwrap();
        b.send(&f).unwrap();
        assert!(drain(&mut b).is_empty());
        assert!(a.try_recv().unwrap().is_none());
        assert_eq!(a.counters().blocked, 2);

        a.set_fault(
            Some(BusFault::Delay {
                delay_ns: 5_000_000,
                jitter_ns: 1_000_000,
            }),
            10_000_000,
        );
        for i in 0..20u8 {
            a.send(&CanFrame::new(0x100, &[i, 0xC0]).unwrap()).unwrap();
        }
        a.advance(14_999_999).unwrap();
        assert!(drain(&mut b).is_empty(), "nothing before the fixed delay");
        a.advance(16_000_000).unwrap();
        let got: Vec<u8> = drain(&mut b).iter().map(|f| f.data()[0]).collect();
        assert_eq!(
            got,
            (0..20).collect::<Vec<_>>(),
            "all out by delay + jitter, in order"
        );
        // Receive direction: held until due, stamped no earlier than its release.
        b.send(&f).unwrap();
        assert!(a.try_recv().unwrap().is_none());
        a.advance(22_000_000).unwrap();
        let t = a.try_recv_timestamped().unwrap().unwrap();
        assert!(t.timestamp_ns >= 15_000_000);
    }

    #[test]
    fn babbler_sends_at_its_rate_with_priority_zero() {
        let (mut a, mut b) = pair("faulty-babble");
        a.set_fault(
            Some(BusFault::Babble {
                period_ns: 1_000_000,
                node_id: 100,
            }),
            0,
        );
        for ms in 0..=100u64 {
            a.advance(ms * 1_000_000).unwrap();
        }
        let frames = drain(&mut b);
        assert_eq!(frames.len(), 101);
        assert!(frames.iter().all(|f| f.id() >> 24 == 0));
        assert_eq!(
            frame_type_and_source(frames[0].id()),
            (BABBLE_DATA_TYPE_ID, 100)
        );
        a.set_fault(None, 100_000_000);
        a.advance(200_000_000).unwrap();
        assert!(drain(&mut b).is_empty());
    }
}
