//! `valhil inject`: starts a fault in a running run, or ends them all, over the run's
//! `inject` request-response service (see [`valhil_core::ipc::inject`]).

use anyhow::{Context, Result};
use clap::Args;
use valhil_core::faults::FaultSpec;
use valhil_core::ipc::inject::{Inject, InjectRequest};

/// The options of `valhil inject`.
#[derive(Args)]
pub struct InjectArgs {
    /// Service prefix of the run.
    #[arg(long)]
    prefix: String,
    /// End every fault of the run (scheduled or injected) now.
    #[arg(long, conflicts_with_all = ["kind", "rest", "at_s", "duration_s"])]
    clear: bool,
    /// The fault's kind (`esc_silent`, `can_drop`, `wind`, ...; see docs/faults.md).
    #[arg(required_unless_present = "clear")]
    kind: Option<String>,
    /// Its target (`esc2`, `tic1`, `ahrs`, `control`, ...), then its parameters as
    /// KEY=VALUE with TOML values: `probability=0.05`, `offset=[0,0,0.1]`,
    /// `telemetry_shows=true`.
    rest: Vec<String>,
    /// Start this long from now (s) [default: at once].
    #[arg(long)]
    at_s: Option<f64>,
    /// Last this long (s) [default: until cleared or the run ends].
    #[arg(long)]
    duration_s: Option<f64>,
}

/// The fault of the arguments as a `[[faults]]` table, checked as a config's would be
/// (`inject.<key>` in errors).
pub fn fault_table(
    kind: &str,
    rest: &[String],
    at_s: Option<f64>,
    duration_s: Option<f64>,
) -> Result<String> {
    let mut t = toml::Table::new();
    t.insert("kind".into(), toml::Value::String(kind.to_string()));
    for (i, a) in rest.iter().enumerate() {
        match a.split_once('=') {
            Some((k, v)) => {
                let value = toml::from_str::<toml::Table>(&format!("v = {v}"))
                    .ok()
                    .and_then(|mut t| t.remove("v"))
                    .unwrap_or_else(|| toml::Value::String(v.to_string()));
                t.insert(k.trim().to_string(), value);
            }
            None if i == 0 => {
                t.insert("target".into(), toml::Value::String(a.clone()));
            }
            None => anyhow::bail!("`{a}`: parameters are KEY=VALUE (the target comes first)"),
        }
    }
    t.insert("at_s".into(), toml::Value::Float(at_s.unwrap_or(0.0)));
    if let Some(d) = duration_s {
        t.insert("duration_s".into(), toml::Value::Float(d));
    }
    let text = toml::to_string(&t)?;
    let spec: FaultSpec = toml::from_str(&text).context("inject")?;
    spec.to_fault("inject")?;
    Ok(text)
}

/// `valhil inject`: exit 0 applied, 1 refused by the run (the reason printed), 2 bad
/// arguments or no run answering.
pub fn inject(a: InjectArgs) -> Result<()> {
    let request = if a.clear {
        InjectRequest::clear()
    } else {
        let kind = a.kind.as_deref().unwrap_or_default();
        let text = match fault_table(kind, &a.rest, a.at_s, a.duration_s) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("valhil inject: {e:#}");
                std::process::exit(2);
            }
        };
        InjectRequest::start(&text).map_err(anyhow::Error::msg)?
    };
    match crate::ask::ask::<Inject>(&a.prefix, "valhil-inject", request)? {
        None => {
            eprintln!(
                "valhil inject: no reply within {} s: is a `valhil run` with prefix `{}` running?",
                crate::ask::REPLY_TIMEOUT.as_secs(),
                a.prefix
            );
            std::process::exit(2);
        }
        Some(r) if r.accepted != 0 => {
            println!("applied: {}", r.text());
            Ok(())
        }
        Some(r) => {
            eprintln!("valhil inject: refused: {}", r.text());
            std::process::exit(1);
        }
    }
}
