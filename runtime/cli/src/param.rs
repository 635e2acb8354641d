//! `valhil param`: lists, reads and changes the live parameters of a running run over its
//! `param` request-response service (see [`valhil_core::params`] and
//! [`valhil_core::ipc::param`]).

use anyhow::Result;
use clap::{Args, Subcommand};
use valhil_core::ipc::param::{Param, ParamRequest};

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
    /// Change one parameter; the node it belongs to applies it at its next tick (gains bumplessly).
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
    match crate::ask::ask::<Param>(prefix, "valhil-param", request)? {
        None => {
            eprintln!(
                "valhil param: no reply within {} s: is a `valhil run` with prefix `{prefix}` running?",
                crate::ask::REPLY_TIMEOUT.as_secs(),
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
