//! Counting lost messages from per-sender sequence numbers, safely for any sequence a foreign
//! or restarted sender may produce.
//!
//! [`sequence_gap`] is the one rule (the shm CAN bus and the runtime's sample subscribers both
//! use it); [`SequenceTable`] keeps the last sequence number of a bounded number of senders.
//!
//! ```
//! use valhil_drivers::sequence::{SequenceTable, sequence_gap};
//! assert_eq!(sequence_gap(4, 5), 0);
//! assert_eq!(sequence_gap(4, 8), 3); // 5, 6, 7 never arrived
//! assert_eq!(sequence_gap(u64::MAX, 0), 0); // wraps around: contiguous
//! assert_eq!(sequence_gap(9, 2), 0); // backwards: the sender restarted
//! let mut t = SequenceTable::new(2);
//! assert_eq!(t.observe(1u64, 10), 0); // first frame of a sender: no gap known
//! assert_eq!(t.observe(1, 13), 2);
//! t.observe(2, 0);
//! t.observe(3, 0); // a third sender evicts the least recently seen one
//! assert_eq!((t.len(), t.evicted()), (2, 1));
//! ```

/// Messages lost between sequence number `last` and the next one received, `seq`: the forward
/// distance minus one, modulo 2^64 (so `u64::MAX` then `0` is contiguous). A step backwards
/// (more than 2^63 forward, modulo 2^64) or a repeat means the sender restarted or repeated
/// itself: no loss is counted. Never overflows.
pub fn sequence_gap(last: u64, seq: u64) -> u64 {
    let d = seq.wrapping_sub(last);
    if d == 0 || d > 1 << 63 { 0 } else { d - 1 }
}

/// The last sequence number of each of at most `capacity` senders, keyed by sender id.
///
/// A sender not seen before takes a free slot, or, when the table is full, the slot of the
/// sender seen least recently (counted in [`evicted`](Self::evicted)); an evicted sender that
/// comes back starts afresh (its first gap is not counted). Lookup is a linear scan: the
/// tables are small.
#[derive(Debug, Clone)]
pub struct SequenceTable<K> {
    /// `(sender, last sequence, when it was last seen)`.
    slots: Vec<(K, u64, u64)>,
    capacity: usize,
    clock: u64,
    evicted: u64,
}

impl<K: Copy + Eq> SequenceTable<K> {
    /// An empty table for at most `capacity` senders (at least 1).
    pub fn new(capacity: usize) -> Self {
        Self {
            slots: Vec::new(),
            capacity: capacity.max(1),
            clock: 0,
            evicted: 0,
        }
    }

    /// Records `seq` from `sender` and returns the messages lost since its previous one
    /// ([`sequence_gap`]; 0 for a sender new to the table).
    pub fn observe(&mut self, sender: K, seq: u64) -> u64 {
        self.clock = self.clock.wrapping_add(1);
        let now = self.clock;
        if let Some(slot) = self.slots.iter_mut().find(|s| s.0 == sender) {
            let gap = sequence_gap(slot.1, seq);
            slot.1 = seq;
            slot.2 = now;
            return gap;
        }
        if self.slots.len() >= self.capacity
            && let Some(oldest) = self
                .slots
                .iter()
                .enumerate()
                .min_by_key(|(_, s)| s.2)
                .map(|(i, _)| i)
        {
            self.slots.swap_remove(oldest);
            self.evicted = self.evicted.saturating_add(1);
        }
        self.slots.push((sender, seq, now));
        0
    }

    /// Senders in the table.
    pub fn len(&self) -> usize {
        self.slots.len()
    }

    /// True when no sender has been seen.
    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// The most senders the table holds.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Senders dropped from the full table to make room for a new one.
    pub fn evicted(&self) -> u64 {
        self.evicted
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn wrap_and_jumps() {
        assert_eq!(sequence_gap(u64::MAX, 0), 0);
        assert_eq!(sequence_gap(u64::MAX, 5), 5);
        assert_eq!(sequence_gap(u64::MAX - 1, 1), 2);
        assert_eq!(sequence_gap(0, u64::MAX), 0); // one step back
        assert_eq!(sequence_gap(0, 1 << 63), (1 << 63) - 1);
        assert_eq!(sequence_gap(7, 7), 0);
    }

    #[test]
    fn table_stays_bounded_and_counts_evictions() {
        let mut t = SequenceTable::new(8);
        for sender in 0..1000u64 {
            t.observe(sender, sender);
        }
        assert_eq!((t.len(), t.evicted()), (8, 992));
        // The most recent senders are kept, with their gaps.
        assert_eq!(t.observe(999, 1001), 1);
    }

    proptest! {
        /// Any sequence of (sender, sequence number) pairs, foreign ones included: no panic,
        /// and the table stays bounded.
        #[test]
        fn any_sequence_is_safe(pairs in proptest::collection::vec((0u8..40, any::<u64>()), 0..300)) {
            let mut t = SequenceTable::new(16);
            let mut lost = 0u64;
            for (s, q) in pairs {
                lost = lost.saturating_add(t.observe(s, q));
                prop_assert!(t.len() <= 16);
            }
            let _ = lost;
        }
    }
}
