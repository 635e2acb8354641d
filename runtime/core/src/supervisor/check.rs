//! `--check`: the dry run of the commands systemd units start (`valhil node <name>`,
//! `valhil-logger`). It validates the arguments and the configuration as the real start would,
//! and what each node needs before it opens anything (a run prefix the services accept, a bus
//! spec that carries frames between processes, a simulated plant for the plant node, Tic ports
//! the actuators can open without `valhil run`), then returns without touching a bus, a
//! service or a serial port.

use anyhow::{Context, Result};

use crate::config::Config;
use crate::nodes::NodeName;

/// The run prefix a node or the logger started on its own uses: `arg` (`--prefix`), else
/// `run.prefix`; an empty one is an error saying how to give one.
pub fn standalone_prefix(arg: Option<&str>, cfg: &Config) -> Result<String> {
    let prefix = arg.map_or_else(|| cfg.run.prefix.clone(), str::to_string);
    anyhow::ensure!(
        !prefix.is_empty(),
        "no run prefix: pass --prefix or set run.prefix (config key run.prefix is empty, which only `valhil run` fills in, with run<pid>)"
    );
    crate::ipc::services::validate_prefix(&prefix)
        .with_context(|| format!("run prefix `{prefix}` (--prefix or config key run.prefix)"))?;
    Ok(prefix)
}

/// Checks that node `name` of run `prefix` could start with `cfg` (and `--tic-port`); returns
/// a line saying what was checked.
pub fn check_node(
    cfg: &Config,
    prefix: &str,
    name: NodeName,
    tic_port: Option<&str>,
) -> Result<String> {
    crate::supervisor::check_multiprocess_bus(&cfg.run.bus)?;
    anyhow::ensure!(
        !name.spec().simulated_only || cfg.run.simulated_plant,
        "config key run.simulated_plant is false: there is no {} to run",
        name.name()
    );
    match name {
        NodeName::Actuators => {
            if cfg.run.airframe == valhil_plant::params::Airframe::Val
                && cfg.run.tic.ports.iter().any(|p| p == "emulated")
            {
                anyhow::ensure!(
                    tic_port.is_some_and(|p| !p.is_empty()),
                    "config key run.tic.ports says `emulated`, but no pty was given (run through `valhil run`, or pass --tic-port)"
                );
            }
        }
        NodeName::Plant | NodeName::Sensors | NodeName::Control => {}
    }
    Ok(format!(
        "valhil node {}: check passed (prefix `{prefix}`, bus `{}`, airframe {}); nothing was opened",
        name.name(),
        cfg.run.bus,
        cfg.run.airframe
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_empty_prefix_is_refused_with_the_key() {
        let e = standalone_prefix(None, &Config::default()).unwrap_err();
        assert!(format!("{e:#}").contains("run.prefix"), "{e:#}");
        assert_eq!(
            standalone_prefix(Some("p1"), &Config::default()).unwrap(),
            "p1"
        );
    }

    #[test]
    fn emulated_tic_ports_need_a_pty_and_loopback_is_refused() {
        let cfg = Config::default();
        assert!(check_node(&cfg, "p", NodeName::Actuators, None).is_err());
        assert!(check_node(&cfg, "p", NodeName::Actuators, Some("/dev/pts/9")).is_ok());
        let mut lb = Config::default();
        lb.run.bus = "loopback:x".into();
        let e = check_node(&lb, "p", NodeName::Control, None).unwrap_err();
        assert!(format!("{e:#}").contains("loopback"), "{e:#}");
    }
}
