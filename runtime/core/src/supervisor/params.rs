//! The supervisor's side of live parameters (`valhil param`, see [`crate::params`]): it
//! answers the `param` service from the run's live config, checks each change as the config
//! loader would, records it in the run folder and forwards it to the node that applies it.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::config::Config;
use crate::ipc::param::{ParamAction, ParamReply, ParamRequest, ParamServer};
use crate::ipc::samples::ParamChange;
use crate::ipc::services::{SamplePublisher, ServiceSet, Stream};
use crate::params::{self, Change};

/// The run's live parameters as the supervisor keeps them.
pub(super) struct LiveParams {
    cfg: Config,
    file: PathBuf,
    changes: Vec<Change>,
    publisher: SamplePublisher<ParamChange>,
    server: ParamServer,
}

impl LiveParams {
    /// Serves the `param` service of `services`' run for a run of `cfg`, its record in
    /// `run_dir` (written now, empty).
    pub(super) fn open(services: &ServiceSet, cfg: &Config, run_dir: &Path) -> Result<Self> {
        let file = run_dir.join(params::RUN_PARAMS_FILE);
        params::write_changes(&file, &[]).with_context(|| format!("writing {}", file.display()))?;
        Ok(Self {
            cfg: cfg.clone(),
            file,
            changes: Vec::new(),
            publisher: services.publisher::<ParamChange>(Stream::Params)?,
            server: ParamServer::open(services)?,
        })
    }

    /// The run's config with the changes accepted so far.
    pub(super) fn config(&self) -> &Config {
        &self.cfg
    }

    /// The run's record of changes (for the control node's environment).
    pub(super) fn file(&self) -> &Path {
        &self.file
    }

    /// Answers every pending request; `log` gets one line per accepted change.
    pub(super) fn serve(&mut self, now_run_s: f64, mut log: impl FnMut(&str)) {
        let Self {
            cfg,
            file,
            changes,
            publisher,
            server,
        } = self;
        server.serve(|req| {
            let reply = handle(req, now_run_s, cfg, file, changes, publisher);
            if req.action == ParamAction::Set.code() {
                log(&super::reply_line(
                    "param",
                    reply.accepted != 0,
                    reply.text(),
                ));
            }
            reply
        });
    }
}

/// Every live key of `cfg`, one line each: `key = value  [lo, hi] unit  (node)`.
pub fn list_text(cfg: &Config) -> String {
    let keys = params::live_keys(cfg);
    let width = keys.iter().map(|k| k.key.len()).max().unwrap_or(0);
    let mut s = String::new();
    for k in keys {
        let v = params::get(cfg, &k.key).map_or_else(|e| e.to_string(), |v| v.to_string());
        s += &format!(
            "{:width$} = {v:<10} {}  ({})\n",
            k.key,
            k.range.text(),
            k.node.name()
        );
    }
    s
}

fn handle(
    req: &ParamRequest,
    now_run_s: f64,
    cfg: &mut Config,
    file: &Path,
    changes: &mut Vec<Change>,
    publisher: &mut SamplePublisher<ParamChange>,
) -> ParamReply {
    let key = req.key();
    match ParamAction::from_code(req.action) {
        Some(ParamAction::List) => ParamReply::new(true, &list_text(cfg)),
        Some(ParamAction::Get) => match params::get(cfg, key) {
            Ok(v) => ParamReply::new(true, &format!("{key} = {v}")),
            Err(e) => ParamReply::new(false, &e.to_string()),
        },
        Some(ParamAction::Set) => {
            let new = match params::set(cfg, key, req.value) {
                Ok(c) => c,
                Err(e) => return ParamReply::new(false, &e.to_string()),
            };
            let old = params::get(cfg, key).unwrap_or(f64::NAN);
            let change = match ParamChange::new(key, req.value) {
                Ok(c) => c,
                Err(e) => return ParamReply::new(false, &e),
            };
            // Recorded before it is forwarded (a control node starting now finds it in the
            // file or on the stream); a change that cannot be recorded is not applied.
            let mut with = changes.clone();
            with.push(Change {
                key: key.to_string(),
                value: req.value,
                at_s: now_run_s,
            });
            if let Err(e) = params::write_changes(file, &with) {
                return ParamReply::new(
                    false,
                    &format!("could not record the change in {}: {e}", file.display()),
                );
            }
            if publisher.publish_stamped(change).is_err() {
                let _ = params::write_changes(file, changes);
                return ParamReply::new(false, "could not reach the nodes (params stream)");
            }
            *changes = with;
            *cfg = new;
            let node = params::node_of(cfg, key).map_or("its", |n| n.name());
            ParamReply::new(
                true,
                &format!(
                    "{key}: {old} -> {} at {now_run_s:.3} s of run time (the {node} node applies it at its next tick)",
                    req.value
                ),
            )
        }
        None => ParamReply::new(false, &format!("unknown action {}", req.action)),
    }
}
