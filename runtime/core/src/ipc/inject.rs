//! Live fault injection: the `inject` request-response service of a run
//! (`valhil/<prefix>/inject`) and the `faults` stream the supervisor forwards accepted device
//! faults on (see [`crate::faults`]).
//!
//! `valhil inject` is the client: its request carries the fault as a TOML table (the same
//! keys as a `[[faults]]` table; `at_s` is a delay from now), or a clear. The supervisor is
//! the server: it reads the fault with the config's parser, checks that this run can apply it
//! and that its target is free, and replies with what was applied or why not. Nothing is
//! accepted that is not applied: a node fault it applies itself, a device fault it forwards
//! to the plant as a [`FaultCommand`] with the start on the run's clock.

use iceoryx2::prelude::*;

use super::rpc::{Answer, Rpc, RpcClient, RpcServer};
use super::samples::{FaultAction, FaultCommand};

/// Capacity of a request's fault text and of a reply's text (bytes).
pub const INJECT_TEXT_LEN: usize = 400;

/// A request to the `inject` service.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::InjectRequest")]
pub struct InjectRequest {
    /// [`FaultAction`] code.
    pub action: u8,
    /// Bytes of `text` used.
    pub len: u16,
    /// The fault as a TOML table (for `Start`).
    pub text: [u8; INJECT_TEXT_LEN],
}

impl PartialEq for InjectRequest {
    /// Same action and same text (the bytes after `len` are not compared).
    fn eq(&self, other: &Self) -> bool {
        self.action == other.action && self.text() == other.text()
    }
}

/// The reply of the `inject` service.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::InjectReply")]
pub struct InjectReply {
    /// 1 when applied.
    pub accepted: u8,
    /// Bytes of `text` used.
    pub len: u16,
    /// What was applied, or why not.
    pub text: [u8; INJECT_TEXT_LEN],
}

fn pack(s: &str) -> ([u8; INJECT_TEXT_LEN], u16) {
    let (b, n) = super::rpc::pack::<INJECT_TEXT_LEN>(s);
    (b, n as u16)
}

fn unpack(b: &[u8; INJECT_TEXT_LEN], len: u16) -> &str {
    super::rpc::unpack(b, usize::from(len))
}

impl InjectRequest {
    /// A request to start the fault `toml` (a `[[faults]]` table's keys); refused when it does
    /// not fit in [`INJECT_TEXT_LEN`] bytes.
    pub fn start(toml: &str) -> Result<Self, String> {
        if toml.len() > INJECT_TEXT_LEN {
            return Err(format!(
                "the fault's text is {} bytes; at most {INJECT_TEXT_LEN}",
                toml.len()
            ));
        }
        let (text, len) = pack(toml);
        Ok(Self {
            action: FaultAction::Start.code(),
            len,
            text,
        })
    }

    /// A request to end every fault of the run.
    pub fn clear() -> Self {
        Self {
            action: FaultAction::Clear.code(),
            len: 0,
            text: [0; INJECT_TEXT_LEN],
        }
    }

    /// The fault's text.
    pub fn text(&self) -> &str {
        unpack(&self.text, self.len)
    }
}

impl InjectReply {
    /// A reply.
    pub fn new(accepted: bool, text: &str) -> Self {
        let (b, len) = pack(text);
        Self {
            accepted: u8::from(accepted),
            len,
            text: b,
        }
    }

    /// Its text.
    pub fn text(&self) -> &str {
        unpack(&self.text, self.len)
    }
}

impl FaultCommand {
    /// A command carrying `toml` (a fault whose `at_s` is on the run's clock).
    pub fn start(toml: &str) -> Self {
        let (text, len) = pack(toml);
        Self {
            action: FaultAction::Start.code(),
            len,
            text,
            ..Self::default()
        }
    }

    /// A command ending every fault.
    pub fn clear() -> Self {
        Self {
            action: FaultAction::Clear.code(),
            ..Self::default()
        }
    }

    /// Its fault text.
    pub fn text(&self) -> &str {
        unpack(&self.text, self.len)
    }
}

/// The `inject` service: [`InjectRequest`] in, [`InjectReply`] out.
pub struct Inject;

impl Answer for InjectReply {
    fn accepted(&self) -> bool {
        self.accepted != 0
    }

    fn text(&self) -> &str {
        InjectReply::text(self)
    }
}

impl Rpc for Inject {
    const NAME: &'static str = "inject";
    type Request = InjectRequest;
    type Reply = InjectReply;
}

/// The supervisor's end of the `inject` service.
pub type InjectServer = RpcServer<Inject>;

/// The client's end: `valhil inject`.
pub type InjectClient = RpcClient<Inject>;
