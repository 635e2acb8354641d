//! Asking a running run's supervisor over one of its request-response services
//! ([`valhil_core::ipc::rpc`]): `valhil inject`, `valhil param` and `valhil top`'s keys.

use std::time::Duration;

use anyhow::{Context, Result};
use valhil_core::ipc::rpc::{Answer, Rpc, RpcClient};
use valhil_core::ipc::services::ServiceSet;

/// How long a tool waits for the supervisor's reply.
pub const REPLY_TIMEOUT: Duration = Duration::from_secs(3);

/// Sends `request` to the service `R` of run `prefix` as the iceoryx2 node `node_name`;
/// `None` when no reply came within [`REPLY_TIMEOUT`] (no run with that prefix serves).
pub fn ask<R: Rpc>(prefix: &str, node_name: &str, request: R::Request) -> Result<Option<R::Reply>> {
    let set = ServiceSet::builder()
        .prefix(prefix)
        .node_name(node_name)
        .clean_on_start(false)
        .build()
        .with_context(|| format!("opening the services of run `{prefix}`"))?;
    let client = RpcClient::<R>::open(&set)?;
    client
        .request(request, REPLY_TIMEOUT)
        .map_err(anyhow::Error::msg)
}

/// The reply of [`ask`] in one line: `applied: ...`, `refused: ...` or that none came.
pub fn one_line<A: Answer>(reply: Option<A>) -> String {
    match reply {
        None => format!("no reply within {} s", REPLY_TIMEOUT.as_secs()),
        Some(r) if r.accepted() => format!("applied: {}", r.text()),
        Some(r) => format!("refused: {}", r.text()),
    }
}
