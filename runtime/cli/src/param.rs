//! `valhil param`: lists, reads and changes the live parameters of a running run over its
//! `param` request-response service (see [`valhil_core::params`] and
//! [`valhil_core::ipc::param`]).

use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use valhil_core::ipc::param::{ParamClient, ParamRequest};
use valhil_core::ipc::services::ServiceSet;

/// How long `valhil param` waits for the supervisor's reply.
pub const REPLY_TIMEOUT: Duration = Duration::from_secs(3);

/// The options of `valhil param`.
#[derive(Args)]
pub struct ParamArgs {
    #[command(subcommand)]
    what: ParamCommand,
}

#[derive(Subcommand)]
enum ParamCommand {
    /// Every live parameter of the run: key, value, range and unit, the node that applies it.
    List {
        /// Service prefix of the run.
        #[arg(long)]
        prefix: String,
    },
    /// One parameter's value.
    Get {
        /// Service prefix of the run.
        #[arg(long)]
        prefix: String,
        /// The dotted config key (`control.val.roll.kp`).
        key: String,
    },
    /// Change one parameter; the control node applies it at its next tick, bumplessly.
    Set {
        /// Service prefix of the run.
        #[arg(long)]
        prefix: String,
        /// The dotted config key (`control.val.roll.kp`).
        key: String,
        /// The new value.
        #[arg(allow_negative_numbers = true)]
        value: f64,
    },
}

/// `valhil param`: exit 0 answered or applied, 1 refused by the run (the reason printed), 2 bad
/// arguments or no run answering.
pub fn param(a: ParamArgs) -> Result<()> {
    let (prefix, request) = match &a.what {
        ParamCommand::List { prefix } => (prefix, Ok(ParamRequest::list())),
        ParamCommand::Get { prefix, key } => (prefix, ParamRequest::get(key)),
        ParamCommand::Set { prefix, key, value } => (prefix, ParamRequest::set(key, *value)),
    };
    let request = match request {
        Ok(r) => r,
        Err(e) => {
            eprintln!("valhil param: {e}");
            std::process::exit(2);
        }
    };
    let set = ServiceSet::builder()
        .prefix(prefix)
        .node_name("valhil-param")
        .clean_on_start(false)
        .build()
        .with_context(|| format!("opening the services of run `{prefix}`"))?;
    let client = ParamClient::open(&set)?;
    match client
        .request(request, REPLY_TIMEOUT)
        .map_err(anyhow::Error::msg)?
    {
        None => {
            eprintln!(
                "valhil param: no reply within {} s: is a `valhil run` with prefix `{prefix}` running?",
                REPLY_TIMEOUT.as_secs(),
            );
            std::process::exit(2);
        }
        Some(r) if r.accepted != 0 => {
            let text = r.text();
            if text.ends_with('\n') {
                print!("{text}");
            } else {
                println!("{text}");
            }
            Ok(())
        }
        Some(r) => {
            eprintln!("valhil param: refused: {}", r.text());
            std::process::exit(1);
        }
    }
}
