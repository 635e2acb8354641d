//! Request-response services of a run (`valhil/<prefix>/<name>`): the supervisor serves, the
//! command-line tools ask. One generic server and client over iceoryx2's request-response
//! messaging pattern, for fixed-size request and reply types; each service is a [`Rpc`]
//! (`inject`: [`crate::ipc::inject`], `param`: [`crate::ipc::param`]).

use std::fmt::Debug;
use std::marker::PhantomData;
use std::time::{Duration, Instant};

use iceoryx2::port::client::Client;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;

use super::services::{Flavour, ServiceError, ServiceSet};

/// One request-response service: its name below the run prefix and its message types.
pub trait Rpc {
    /// The service's name below the run prefix (`inject`, `param`).
    const NAME: &'static str;
    /// What the client sends.
    type Request: Debug + Copy + ZeroCopySend + 'static;
    /// What the server answers.
    type Reply: Answer + Debug + Copy + ZeroCopySend + 'static;
}

/// What every reply says: whether the request was accepted, and a text (what was done, or
/// why not).
pub trait Answer {
    /// Whether the server accepted (answered or applied) the request.
    fn accepted(&self) -> bool;
    /// What it did, or why not.
    fn text(&self) -> &str;
}

/// Packs `s` into a fixed buffer of a request, a reply or a sample, cut at a character
/// boundary when longer; returns the buffer and the bytes used.
pub(crate) fn pack<const N: usize>(s: &str) -> ([u8; N], usize) {
    let mut b = [0u8; N];
    let mut n = s.len().min(N);
    while !s.is_char_boundary(n) {
        n -= 1;
    }
    b[..n].copy_from_slice(&s.as_bytes()[..n]);
    (b, n)
}

/// The text of the first `len` bytes of `b` (`(not UTF-8)` when a foreign writer put other
/// bytes there).
pub(crate) fn unpack(b: &[u8], len: usize) -> &str {
    std::str::from_utf8(&b[..len.min(b.len())]).unwrap_or("(not UTF-8)")
}

type Factory<R> = iceoryx2::service::port_factory::request_response::PortFactory<
    Flavour,
    <R as Rpc>::Request,
    (),
    <R as Rpc>::Reply,
    (),
>;

fn open<R: Rpc>(set: &ServiceSet) -> Result<(String, Factory<R>), ServiceError> {
    let service = format!("{}/{}", set.service_prefix(), R::NAME);
    let err = |what: String| ServiceError::Service {
        service: service.clone(),
        what,
    };
    let name =
        ServiceName::new(&service).map_err(|e| err(format!("invalid service name: {e:?}")))?;
    let factory = set
        .iox_node()
        .service_builder(&name)
        .request_response::<R::Request, R::Reply>()
        .open_or_create()
        .map_err(|e| err(format!("opening the request-response service: {e}")))?;
    Ok((service, factory))
}

/// The server's end (the supervisor's).
pub struct RpcServer<R: Rpc> {
    server: Server<Flavour, R::Request, (), R::Reply, ()>,
    _factory: Factory<R>,
}

impl<R: Rpc> RpcServer<R> {
    /// Opens the service of `set`'s run and its server.
    pub fn open(set: &ServiceSet) -> Result<Self, ServiceError> {
        let (service, factory) = open::<R>(set)?;
        let server = factory
            .server_builder()
            .create()
            .map_err(|e| ServiceError::Service {
                service,
                what: format!("creating the server: {e}"),
            })?;
        Ok(Self {
            server,
            _factory: factory,
        })
    }

    /// Answers every pending request with `handle`, without waiting; returns how many.
    pub fn serve(&mut self, mut handle: impl FnMut(&R::Request) -> R::Reply) -> usize {
        let mut n = 0;
        while let Ok(Some(active)) = self.server.receive() {
            let reply = handle(&active);
            let _ = active.send_copy(reply);
            n += 1;
        }
        n
    }
}

/// The client's end (a command-line tool's).
pub struct RpcClient<R: Rpc> {
    client: Client<Flavour, R::Request, (), R::Reply, ()>,
    _factory: Factory<R>,
    _rpc: PhantomData<R>,
}

impl<R: Rpc> RpcClient<R> {
    /// Opens the service of `set`'s run and a client.
    pub fn open(set: &ServiceSet) -> Result<Self, ServiceError> {
        let (service, factory) = open::<R>(set)?;
        let client = factory
            .client_builder()
            .create()
            .map_err(|e| ServiceError::Service {
                service,
                what: format!("creating the client: {e}"),
            })?;
        Ok(Self {
            client,
            _factory: factory,
            _rpc: PhantomData,
        })
    }

    /// Sends `request` and waits up to `timeout` for the reply; `None` when none came (no
    /// supervisor serves this run).
    pub fn request(
        &self,
        request: R::Request,
        timeout: Duration,
    ) -> Result<Option<R::Reply>, String> {
        let pending = self
            .client
            .send_copy(request)
            .map_err(|e| format!("sending the request: {e}"))?;
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            match pending.receive() {
                Ok(Some(r)) => return Ok(Some(*r)),
                // A tool's wait for a human-scale reply, not a loop's synchronisation.
                Ok(None) => std::thread::sleep(Duration::from_millis(5)),
                Err(e) => return Err(format!("receiving the reply: {e}")),
            }
        }
        Ok(None)
    }
}
