//! The viewer layout a recording opens with: the 3-D view of the vehicle and its path, and
//! the plots of every stream.

/// The default viewer layout sent with every recording: the 3D scene and the events on the
/// left; on the right, tabs of time series: position against setpoint, attitude, rotors, arms
/// (commanded against measured), saturation, ESC telemetry, loop health and latency.
///
/// The viewer's own panels start collapsed, so the views get the whole window: the blueprint
/// tree and the selection (each a click away, top right) and the time panel, which keeps its
/// one-line time slider, on the `time` timeline (`sequence` is per producer). The play state is
/// left to the viewer: a file opens at its end, whole plots and trajectory drawn (`Following`
/// would do that too, but makes the plots scroll a window of the run along with the cursor).
pub fn blueprint() -> rerun::blueprint::Blueprint {
    // Every node's loop health, from the table of nodes.
    let loop_paths: Vec<String> = ["rate_hz", "jitter_p99_us", "deadline_misses"]
        .iter()
        .flat_map(|field| {
            valhil_core::nodes::NODES
                .iter()
                .map(move |n| format!("health/{}/{field}", n.key))
        })
        .collect();
    use rerun::blueprint::components::PanelState;
    use rerun::blueprint::{
        Blueprint, BlueprintPanel, Horizontal, SelectionPanel, Spatial3DView, Tabs, TextLogView,
        TimePanel, TimeSeriesView, Vertical,
    };
    let series = |name: &str, queries: &[&str]| {
        TimeSeriesView::new(name)
            .with_origin("/")
            .with_contents(queries.iter().map(|q| format!("+ {q}")))
    };
    Blueprint::new(Horizontal::new([
        Vertical::new([
            Spatial3DView::new("vehicle").with_origin("world").into(),
            TextLogView::new("events").with_origin("events").into(),
        ])
        .with_row_shares([3.0, 1.0])
        .into(),
        Tabs::new([
            series(
                "position",
                &[
                    "vehicle/truth/position_m/**",
                    "vehicle/setpoint/position_m/**",
                    "vehicle/state/position_m/**",
                ],
            )
            .into(),
            series(
                "attitude",
                &[
                    "vehicle/truth/attitude_rad/**",
                    "vehicle/state/attitude_rad/**",
                ],
            )
            .into(),
            series(
                "rotors",
                &[
                    "vehicle/command/rotor_speed_rad_s/**",
                    "vehicle/feedback/rotor_speed_rad_s/**",
                ],
            )
            .into(),
            series(
                "arms",
                &["vehicle/command/arm_m/**", "vehicle/feedback/arm_m/**"],
            )
            .into(),
            series(
                "saturation",
                &[
                    "vehicle/command/motor_saturated/**",
                    "vehicle/command/arm_saturated/**",
                    "vehicle/command/thrust_saturated",
                    "vehicle/command/torque_saturated/**",
                ],
            )
            .into(),
            series(
                "ESC telemetry",
                &[
                    "vehicle/feedback/esc/1/**",
                    "vehicle/feedback/esc/2/**",
                    "vehicle/feedback/esc/3/**",
                    "vehicle/feedback/esc/4/**",
                ],
            )
            .into(),
            series(
                "loops",
                &loop_paths.iter().map(String::as_str).collect::<Vec<_>>(),
            )
            .into(),
            series(
                "latency",
                &[
                    "vehicle/feedback/sensor_to_esc_us",
                    "vehicle/command/state_to_command_us",
                    "vehicle/state/age_us",
                ],
            )
            .into(),
        ])
        .into(),
    ]))
    .with_blueprint_panel(BlueprintPanel::from_state(PanelState::Collapsed))
    .with_selection_panel(SelectionPanel::from_state(PanelState::Collapsed))
    .with_time_panel(
        TimePanel::new()
            .with_state(PanelState::Collapsed)
            .with_timeline("time"),
    )
}
