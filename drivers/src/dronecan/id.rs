//! The 29-bit CAN identifier of DroneCAN v0 frames.
//!
//! ```text
//! bits 28..24  priority (0 = highest, 31 = lowest)
//! message:     bits 23..8 data type ID,           bit 7 = 0, bits 6..0 source node ID (1..=127)
//! anonymous:   bits 23..10 discriminator, 9..8 data type ID low bits, bit 7 = 0, source = 0
//! service:     bits 23..16 data type ID, bit 15 request-not-response, bits 14..8
//!              destination node ID, bit 7 = 1, bits 6..0 source node ID
//! ```

use crate::can::{AcceptanceFilter, EXTENDED_ID_MAX};

/// Why a value is not a valid identifier field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum IdError {
    /// A node ID outside 1..=127.
    #[error("node ID {0} is outside 1..=127")]
    NodeId(u8),
    /// A priority above 31.
    #[error("priority {0} exceeds 31")]
    Priority(u8),
    /// A service data type ID above 255.
    #[error("service data type ID {0} exceeds 255")]
    ServiceDataTypeId(u16),
    /// A service frame whose source or destination node ID is 0.
    #[error("service frame with node ID 0")]
    ServiceNodeZero,
    /// An identifier wider than 29 bits.
    #[error("CAN id {0:#x} does not fit in 29 bits")]
    TooWide(u32),
}

/// A node ID, 1..=127 (0 is reserved for anonymous transfers).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct NodeId(u8);

impl NodeId {
    /// Largest node ID.
    pub const MAX: u8 = 127;

    /// Checks that `id` is in 1..=127.
    pub const fn new(id: u8) -> Result<Self, IdError> {
        if id >= 1 && id <= Self::MAX {
            Ok(Self(id))
        } else {
            Err(IdError::NodeId(id))
        }
    }

    /// The numeric ID.
    pub const fn get(self) -> u8 {
        self.0
    }
}

/// A transfer priority, 0 (highest) to 31 (lowest).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Priority(u8);

impl Priority {
    /// Highest priority (0).
    pub const HIGHEST: Self = Self(0);
    /// High priority (8).
    pub const HIGH: Self = Self(8);
    /// Medium priority (16).
    pub const MEDIUM: Self = Self(16);
    /// Low priority (24).
    pub const LOW: Self = Self(24);
    /// Lowest priority (31), pydronecan's default.
    pub const LOWEST: Self = Self(31);

    /// Checks that `p <= 31`.
    pub const fn new(p: u8) -> Result<Self, IdError> {
        if p <= 31 {
            Ok(Self(p))
        } else {
            Err(IdError::Priority(p))
        }
    }

    /// The numeric priority.
    pub const fn get(self) -> u8 {
        self.0
    }
}

/// What kind of transfer a frame belongs to, with the fields specific to that kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TransferKind {
    /// A broadcast message from a node with an ID.
    Message {
        /// Source node.
        source: NodeId,
        /// Data type ID (16 bits).
        data_type_id: u16,
    },
    /// A broadcast message from a node without an ID (single-frame only).
    Anonymous {
        /// 14-bit discriminator (pseudo-random, to reduce ID collisions).
        discriminator: u16,
        /// The 2 low bits of the data type ID (all the frame carries).
        data_type_id_low: u8,
    },
    /// A service request or response.
    Service {
        /// Source node.
        source: NodeId,
        /// Destination node.
        destination: NodeId,
        /// Service data type ID (8 bits).
        data_type_id: u8,
        /// True for a request, false for a response.
        request: bool,
    },
}

/// A parsed DroneCAN v0 CAN identifier.
///
/// ```
/// use valhil_drivers::dronecan::{CanId, NodeId, Priority, TransferKind};
/// let id = CanId::message(Priority::new(8).unwrap(), 1030, NodeId::new(10).unwrap());
/// assert_eq!(id.to_raw(), 0x0804_060A);
/// assert_eq!(CanId::from_raw(0x0804_060A).unwrap(), id);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CanId {
    /// Transfer priority.
    pub priority: Priority,
    /// Transfer kind and its kind-specific fields.
    pub kind: TransferKind,
}

impl CanId {
    /// The identifier of a broadcast message.
    pub const fn message(priority: Priority, data_type_id: u16, source: NodeId) -> Self {
        Self {
            priority,
            kind: TransferKind::Message {
                source,
                data_type_id,
            },
        }
    }

    /// The acceptance filter passing the frames of broadcast message `data_type_id` from any
    /// node at any priority, and no service frame: the data type ID's 16 bits and the
    /// service bit are compared. (An anonymous frame whose discriminator bits happen to
    /// equal the type ID passes too; a decoder tells it from a message by its zero source.)
    ///
    /// ```
    /// use valhil_drivers::dronecan::{CanId, NodeId, Priority};
    /// let f = CanId::message_filter(1000);
    /// let ahrs = CanId::message(Priority::new(16).unwrap(), 1000, NodeId::new(122).unwrap());
    /// let fix2 = CanId::message(Priority::new(16).unwrap(), 1063, NodeId::new(122).unwrap());
    /// assert!(f.matches(ahrs.to_raw()));
    /// assert!(!f.matches(fix2.to_raw()));
    /// ```
    pub fn message_filter(data_type_id: u16) -> AcceptanceFilter {
        AcceptanceFilter::new(u32::from(data_type_id) << 8, 0x00FF_FF80)
    }

    /// Packs into the 29-bit identifier.
    pub const fn to_raw(&self) -> u32 {
        let prio = (self.priority.0 as u32 & 0x1F) << 24;
        match self.kind {
            TransferKind::Message {
                source,
                data_type_id,
            } => prio | (data_type_id as u32) << 8 | source.0 as u32,
            TransferKind::Anonymous {
                discriminator,
                data_type_id_low,
            } => {
                prio | (discriminator as u32 & 0x3FFF) << 10 | (data_type_id_low as u32 & 0x3) << 8
            }
            TransferKind::Service {
                source,
                destination,
                data_type_id,
                request,
            } => {
                prio | (data_type_id as u32) << 16
                    | (request as u32) << 15
                    | (destination.0 as u32 & 0x7F) << 8
                    | 0x80
                    | source.0 as u32
            }
        }
    }

    /// Parses a 29-bit identifier. Fails on identifiers wider than 29 bits and on service
    /// frames with a zero source or destination node ID.
    pub const fn from_raw(raw: u32) -> Result<Self, IdError> {
        if raw > EXTENDED_ID_MAX {
            return Err(IdError::TooWide(raw));
        }
        let priority = Priority(((raw >> 24) & 0x1F) as u8);
        let source = (raw & 0x7F) as u8;
        let kind = if raw & 0x80 != 0 {
            let destination = ((raw >> 8) & 0x7F) as u8;
            if source == 0 || destination == 0 {
                return Err(IdError::ServiceNodeZero);
            }
            TransferKind::Service {
                source: NodeId(source),
                destination: NodeId(destination),
                data_type_id: ((raw >> 16) & 0xFF) as u8,
                request: raw & 0x8000 != 0,
            }
        } else if source == 0 {
            TransferKind::Anonymous {
                discriminator: ((raw >> 10) & 0x3FFF) as u16,
                data_type_id_low: ((raw >> 8) & 0x3) as u8,
            }
        } else {
            TransferKind::Message {
                source: NodeId(source),
                data_type_id: ((raw >> 8) & 0xFFFF) as u16,
            }
        };
        Ok(Self { priority, kind })
    }

    /// The source node, `None` for anonymous transfers.
    pub const fn source(&self) -> Option<NodeId> {
        match self.kind {
            TransferKind::Message { source, .. } | TransferKind::Service { source, .. } => {
                Some(source)
            }
            TransferKind::Anonymous { .. } => None,
        }
    }

    /// The data type ID as far as the frame carries it (only 2 bits for anonymous frames).
    pub const fn data_type_id(&self) -> u16 {
        match self.kind {
            TransferKind::Message { data_type_id, .. } => data_type_id,
            TransferKind::Anonymous {
                data_type_id_low, ..
            } => data_type_id_low as u16,
            TransferKind::Service { data_type_id, .. } => data_type_id as u16,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node(n: u8) -> NodeId {
        NodeId::new(n).unwrap()
    }

    #[test]
    fn message_id_layout() {
        // NodeStatus (341 = 0x155) from node 127 at priority 31 (pydronecan's default).
        let id = CanId::message(Priority::LOWEST, 341, node(127));
        assert_eq!(id.to_raw(), 0x1F01_557F);
        assert_eq!(CanId::from_raw(0x1F01_557F).unwrap(), id);
        assert_eq!(id.source(), Some(node(127)));
        assert_eq!(id.data_type_id(), 341);
        // Full 16-bit data type ID range.
        let id = CanId::message(Priority::HIGHEST, 0xFFFF, node(1));
        assert_eq!(id.to_raw(), 0x00FF_FF01);
    }

    #[test]
    fn anonymous_id_layout() {
        let raw = (3 << 24) | (0x2AAA << 10) | (0b10 << 8);
        let id = CanId::from_raw(raw).unwrap();
        assert_eq!(
            id.kind,
            TransferKind::Anonymous {
                discriminator: 0x2AAA,
                data_type_id_low: 2
            }
        );
        assert_eq!(id.priority.get(), 3);
        assert_eq!(id.to_raw(), raw);
        assert_eq!(id.source(), None);
    }

    #[test]
    fn service_id_layout() {
        // GetNodeInfo (1) request from 10 to 42.
        let raw = (30 << 24) | (1 << 16) | (1 << 15) | (42 << 8) | 0x80 | 10;
        let id = CanId::from_raw(raw).unwrap();
        assert_eq!(
            id.kind,
            TransferKind::Service {
                source: node(10),
                destination: node(42),
                data_type_id: 1,
                request: true
            }
        );
        assert_eq!(id.to_raw(), raw);
        assert_eq!(
            CanId::from_raw(0x80 | (42 << 8)),
            Err(IdError::ServiceNodeZero)
        );
        assert_eq!(CanId::from_raw(0x80 | 5), Err(IdError::ServiceNodeZero));
    }

    #[test]
    fn rejects_bad_fields() {
        assert_eq!(NodeId::new(0), Err(IdError::NodeId(0)));
        assert_eq!(NodeId::new(128), Err(IdError::NodeId(128)));
        assert_eq!(Priority::new(32), Err(IdError::Priority(32)));
        assert_eq!(
            CanId::from_raw(0x2000_0000),
            Err(IdError::TooWide(0x2000_0000))
        );
    }

    #[test]
    fn every_raw_id_round_trips() {
        // Sample the 29-bit space with a stride that hits every field.
        let mut raw = 0u32;
        while raw <= EXTENDED_ID_MAX {
            if let Ok(id) = CanId::from_raw(raw) {
                let back = id.to_raw();
                // Every bit of each layout is meaningful, so every bit must survive.
                assert_eq!(back, raw, "{raw:#x}");
            }
            raw += 0x1_0001;
        }
    }
}
