//! Operator commands to a running `valhil run`: `valhil arm` and `valhil disarm`.

use std::time::{Duration, Instant};

use anyhow::Result;

use crate::ipc::samples::{
    ActuatorFeedback, Event, EventCode, NodeId, OperatorCode, OperatorCommand,
};
use crate::ipc::services::{ServiceSet, Stream};

/// How long `valhil arm` / `valhil disarm` wait for the actuator node to confirm.
pub const OPERATOR_CONFIRM_TIMEOUT: Duration = Duration::from_secs(5);

/// How often the request is published again while no confirmation came (a subscriber that
/// connected late, a sample lost).
pub const OPERATOR_RESEND_PERIOD: Duration = Duration::from_millis(200);

/// How often the actuators' feedback and events are read while waiting.
pub const OPERATOR_POLL: Duration = Duration::from_millis(10);

/// `valhil arm` / `valhil disarm`: publishes the request and waits until the actuator node's
/// feedback shows it took effect.
pub fn operator(prefix: &str, arm: bool, timeout: Duration) -> Result<()> {
    let services = ServiceSet::builder()
        .prefix(prefix)
        .node_name("valhil-operator")
        .build()?;
    let mut publisher = services.publisher::<OperatorCommand>(Stream::Operator)?;
    let mut fb = services.subscriber::<ActuatorFeedback>(Stream::Feedback)?;
    let mut events = services.subscriber::<Event>(Stream::Events)?;
    // Refusals older than this request (the events' history) are not ours.
    let asked_ns = crate::ipc::samples::now_ns();
    let t0 = Instant::now();
    let mut last_sent: Option<Instant> = None;
    while t0.elapsed() < timeout {
        if last_sent.is_none_or(|t| t.elapsed() >= OPERATOR_RESEND_PERIOD) {
            publisher.publish_stamped(OperatorCommand {
                command: if arm {
                    OperatorCode::Arm
                } else {
                    OperatorCode::Disarm
                }
                .code(),
                ..OperatorCommand::default()
            })?;
            last_sent = Some(Instant::now());
        }
        if let Ok(Some(f)) = fb.latest()
            && (f.armed != 0) == arm
        {
            return Ok(());
        }
        let mut refused = None;
        let _ = events.drain(|e| {
            if arm
                && e.kind() == Some(EventCode::ArmRefused)
                && e.node_id() == NodeId::Actuators
                && e.timestamp_ns >= asked_ns
                && e.message().starts_with("arming refused")
            {
                refused = Some(e.message().to_string());
            }
        });
        if let Some(why) = refused {
            anyhow::bail!("run `{prefix}`: {why}");
        }
        std::thread::sleep(OPERATOR_POLL);
    }
    anyhow::bail!(
        "run `{prefix}`: the actuator node did not confirm {} within {:?} (is the run up? see `valhil run`)",
        if arm { "arming" } else { "disarming" },
        timeout
    )
}
