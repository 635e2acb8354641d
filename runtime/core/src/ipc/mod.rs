//! Inter-process communication of a run: the fixed-size [`samples`], the typed iceoryx2
//! [`services`] named by run prefix, the request-response services the tools ask the
//! supervisor through ([`rpc`]: [`inject`], [`param`]), and the [`clean`]-up of what dead
//! processes left.

pub mod clean;
pub mod inject;
pub mod param;
pub mod rpc;
pub mod samples;
pub mod services;
