//! Live parameters over IPC: the `param` request-response service of a run
//! (`valhil/<prefix>/param`, `valhil param list|get|set`) and the `params` stream on which the
//! supervisor forwards an accepted change to the node that applies it ([`ParamChange`]). What
//! can change, and how it is checked: [`crate::params`].
//!
//! ```no_run
//! use std::time::Duration;
//! use valhil_core::ipc::param::{ParamClient, ParamRequest};
//! use valhil_core::ipc::services::ServiceSet;
//! let set = ServiceSet::builder().prefix("valhil").node_name("doc").build()?;
//! let client = ParamClient::open(&set)?;
//! let reply = client
//!     .request(
//!         ParamRequest::set("control.val.roll.kp", 7.0).map_err(anyhow::Error::msg)?,
//!         Duration::from_secs(2),
//!     )
//!     .map_err(anyhow::Error::msg)?
//!     .expect("a run answers");
//! println!("{}", reply.text());
//! # Ok::<(), anyhow::Error>(())
//! ```

use iceoryx2::prelude::*;

use super::rpc::{Answer, Rpc, RpcClient, RpcServer, pack, unpack};
use super::samples::ParamChange;
use crate::params::PARAM_KEY_LEN;

/// Capacity of a reply's text (bytes): the whole `list`.
pub const PARAM_REPLY_LEN: usize = 4096;

crate::ipc::samples::wire_codes! {
    /// [`ParamRequest::action`].
    pub enum ParamAction: u8 {
        /// Every live key with its value, unit and range.
        List = 1,
        /// One key's value.
        Get = 2,
        /// Change one key.
        Set = 3,
    }
}

/// A request to the `param` service.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::ParamRequest")]
pub struct ParamRequest {
    /// [`ParamAction`] code.
    pub action: u8,
    /// Bytes of `key` used.
    pub len: u8,
    /// The key (UTF-8), for `Get` and `Set`.
    pub key: [u8; PARAM_KEY_LEN],
    /// The new value, for `Set`.
    pub value: f64,
}

impl PartialEq for ParamRequest {
    /// Same action, key and value (the bytes after `len` are not compared).
    fn eq(&self, other: &Self) -> bool {
        self.action == other.action
            && self.key() == other.key()
            && self.value.to_bits() == other.value.to_bits()
    }
}

/// The reply of the `param` service.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("valhil::ParamReply")]
pub struct ParamReply {
    /// 1 when answered (`List`, `Get`) or applied (`Set`).
    pub accepted: u8,
    /// Bytes of `text` used.
    pub len: u16,
    /// The answer, or why not.
    pub text: [u8; PARAM_REPLY_LEN],
}

/// A key for a request or a change; refused when it does not fit.
fn key_bytes(key: &str) -> Result<([u8; PARAM_KEY_LEN], u8), String> {
    if key.len() > PARAM_KEY_LEN {
        return Err(format!(
            "the key `{key}` is {} bytes; at most {PARAM_KEY_LEN}",
            key.len()
        ));
    }
    let (b, n) = pack::<PARAM_KEY_LEN>(key);
    Ok((b, n as u8))
}

impl ParamRequest {
    fn new(action: ParamAction, key: &str, value: f64) -> Result<Self, String> {
        let (key, len) = key_bytes(key)?;
        Ok(Self {
            action: action.code(),
            len,
            key,
            value,
        })
    }

    /// Every live key.
    pub fn list() -> Self {
        Self {
            action: ParamAction::List.code(),
            len: 0,
            key: [0; PARAM_KEY_LEN],
            value: 0.0,
        }
    }

    /// One key's value.
    pub fn get(key: &str) -> Result<Self, String> {
        Self::new(ParamAction::Get, key, 0.0)
    }

    /// Set `key` to `value`.
    pub fn set(key: &str, value: f64) -> Result<Self, String> {
        Self::new(ParamAction::Set, key, value)
    }

    /// The key.
    pub fn key(&self) -> &str {
        unpack(&self.key, usize::from(self.len))
    }
}

impl ParamReply {
    /// A reply.
    pub fn new(accepted: bool, text: &str) -> Self {
        let (b, n) = pack::<PARAM_REPLY_LEN>(text);
        Self {
            accepted: u8::from(accepted),
            len: n as u16,
            text: b,
        }
    }

    /// Its text.
    pub fn text(&self) -> &str {
        unpack(&self.text, usize::from(self.len))
    }
}

impl ParamChange {
    /// A change of `key` to `value`; refused when the key does not fit.
    pub fn new(key: &str, value: f64) -> Result<Self, String> {
        let (key, len) = key_bytes(key)?;
        Ok(Self {
            key,
            len,
            value,
            ..Self::default()
        })
    }

    /// The key.
    pub fn key(&self) -> &str {
        unpack(&self.key, usize::from(self.len))
    }
}

/// The `param` service: [`ParamRequest`] in, [`ParamReply`] out.
pub struct Param;

impl Answer for ParamReply {
    fn accepted(&self) -> bool {
        self.accepted != 0
    }

    fn text(&self) -> &str {
        ParamReply::text(self)
    }
}

impl Rpc for Param {
    const NAME: &'static str = "param";
    type Request = ParamRequest;
    type Reply = ParamReply;
}

/// The supervisor's end of the `param` service.
pub type ParamServer = RpcServer<Param>;

/// The client's end: `valhil param`.
pub type ParamClient = RpcClient<Param>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_texts_survive_packing_and_a_long_key_is_refused() {
        let r = ParamRequest::set("control.val.roll.kp", 7.5).unwrap();
        assert_eq!(
            (ParamAction::from_code(r.action), r.key(), r.value),
            (Some(ParamAction::Set), "control.val.roll.kp", 7.5)
        );
        let long = "x".repeat(PARAM_KEY_LEN + 1);
        assert!(ParamRequest::get(&long).unwrap_err().contains("at most 48"));
        assert!(ParamChange::new(&long, 1.0).is_err());
        let c = ParamChange::new("control.max_tilt_rad", 0.3).unwrap();
        assert_eq!((c.key(), c.value), ("control.max_tilt_rad", 0.3));
        let text = "é".repeat(PARAM_REPLY_LEN);
        let reply = ParamReply::new(true, &text);
        assert!(reply.text().len() <= PARAM_REPLY_LEN && reply.text().starts_with('é'));
    }
}
