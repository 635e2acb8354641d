//! `valhil top`: a terminal view of a running run (ratatui on crossterm), fed by
//! [`valhil_core::monitor`] from the run's streams. It only subscribes, so a node never waits
//! for it; arming, disarming, faults and parameter changes go through the same services as
//! `valhil arm`, `valhil inject` and `valhil param`, each in a thread of its own so the screen
//! never blocks.
//!
//! The screen is laid out for 80x24 (an ssh session's default); a larger terminal shows more
//! of the event log. [`draw`] is pure (the view, the UI state and the time in, a frame out), so
//! the tests render it on ratatui's test backend and read the numbers back.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Args;
use ratatui::Frame;
use ratatui::crossterm::event::{self, Event as TermEvent, KeyCode, KeyEventKind, KeyModifiers};
use ratatui::layout::{Constraint, Layout};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::Paragraph;
use valhil_core::config::Schedule;
use valhil_core::ipc::inject::{Inject, InjectRequest};
use valhil_core::ipc::param::{Param, ParamRequest};

use crate::ask::{ask, one_line};
use valhil_core::ipc::samples::{EventLevel, NodeState, PhaseCode, now_ns};
use valhil_core::monitor::{Monitor, RunView, live_runs};
use valhil_lab::command::f64_in;

/// How often the streams are drained (the screen is drawn at `--refresh-hz`): often enough
/// that a 1 kHz stream does not overflow the monitor's buffers between two reads.
const POLL_PERIOD: Duration = Duration::from_millis(40);

/// How long an arm or disarm request waits for the actuators to confirm.
const OPERATOR_TIMEOUT: Duration = Duration::from_secs(5);

/// The options of `valhil top`.
#[derive(Args)]
pub struct TopArgs {
    /// Service prefix of the run [default: the only run that is up; several are listed].
    #[arg(long)]
    prefix: Option<String>,
    /// Screen refreshes per second (0.5..=30).
    #[arg(long, default_value_t = 4.0, value_parser = f64_in(0.5, 30.0, "Hz"))]
    refresh_hz: f64,
}

/// An operator action that needs a `y` first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    /// Arm the actuators.
    Arm,
    /// Disarm them.
    Disarm,
    /// End every fault.
    ClearFaults,
}

impl Action {
    fn question(self) -> &'static str {
        match self {
            Self::Arm => "arm the actuators",
            Self::Disarm => "disarm the actuators",
            Self::ClearFaults => "end every fault",
        }
    }
}

/// What the keys do now.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Mode {
    /// The keys of the footer.
    Normal,
    /// `y` does the action, anything else cancels.
    Confirm(Action),
    /// Typing a fault: `kind target key=value...`; Enter sends it, Esc cancels.
    Inject(String),
    /// Typing a parameter change: `key value` (`valhil param set`); Enter sends it, Esc
    /// cancels.
    Param(String),
}

/// The UI's own state (the run's is in [`RunView`]).
#[derive(Debug, Clone)]
pub struct Ui {
    /// What the keys do.
    pub mode: Mode,
    /// The display is frozen on this copy of the view (`p`); the streams are still read.
    pub frozen: Option<Box<RunView>>,
    /// The reply to the last action, shown above the footer.
    pub message: Option<String>,
}

impl Default for Ui {
    fn default() -> Self {
        Self {
            mode: Mode::Normal,
            frozen: None,
            message: None,
        }
    }
}

/// What a key asks the loop to do besides changing [`Ui`].
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// Nothing more.
    None,
    /// Leave.
    Quit,
    /// Arm (`true`) or disarm.
    Operator(bool),
    /// Send this fault request.
    Inject(Box<InjectRequest>),
    /// Send this parameter change.
    Param(Box<ParamRequest>),
}

/// One key on a line being typed.
enum Typed {
    /// Still typing: the line so far.
    Typing(String),
    /// Enter: the line.
    Enter(String),
    /// Esc.
    Cancel,
}

fn type_key(mut text: String, code: KeyCode) -> Typed {
    match code {
        KeyCode::Esc => Typed::Cancel,
        KeyCode::Enter => Typed::Enter(text),
        KeyCode::Backspace => {
            text.pop();
            Typed::Typing(text)
        }
        KeyCode::Char(c) => {
            text.push(c);
            Typed::Typing(text)
        }
        _ => Typed::Typing(text),
    }
}

/// Handles one key; pure, so the tests drive it without a terminal.
pub fn on_key(ui: &mut Ui, view: &RunView, code: KeyCode, ctrl: bool) -> Request {
    if ctrl && code == KeyCode::Char('c') {
        return Request::Quit;
    }
    match std::mem::replace(&mut ui.mode, Mode::Normal) {
        Mode::Confirm(action) => {
            if code == KeyCode::Char('y') {
                match action {
                    Action::Arm => return Request::Operator(true),
                    Action::Disarm => return Request::Operator(false),
                    Action::ClearFaults => {
                        return Request::Inject(Box::new(InjectRequest::clear()));
                    }
                }
            }
            ui.message = Some(format!("cancelled: {}", action.question()));
            Request::None
        }
        Mode::Inject(text) => {
            match type_key(text, code) {
                Typed::Typing(t) => ui.mode = Mode::Inject(t),
                Typed::Cancel => ui.message = Some("cancelled: inject".into()),
                Typed::Enter(t) => match inject_request(&t) {
                    Ok(r) => return Request::Inject(Box::new(r)),
                    Err(e) => ui.message = Some(format!("inject: {e:#}")),
                },
            }
            Request::None
        }
        Mode::Param(text) => {
            match type_key(text, code) {
                Typed::Typing(t) => ui.mode = Mode::Param(t),
                Typed::Cancel => ui.message = Some("cancelled: param".into()),
                Typed::Enter(t) => match param_request(&t) {
                    Ok(r) => return Request::Param(Box::new(r)),
                    Err(e) => ui.message = Some(format!("param: {e:#}")),
                },
            }
            Request::None
        }
        Mode::Normal => {
            match code {
                KeyCode::Char('q') | KeyCode::Esc => return Request::Quit,
                KeyCode::Char('p') => {
                    ui.frozen = match ui.frozen.take() {
                        Some(_) => None,
                        None => Some(Box::new(view.clone())),
                    }
                }
                KeyCode::Char('a') => ui.mode = Mode::Confirm(Action::Arm),
                KeyCode::Char('d') => ui.mode = Mode::Confirm(Action::Disarm),
                KeyCode::Char('c') => ui.mode = Mode::Confirm(Action::ClearFaults),
                KeyCode::Char('i') => ui.mode = Mode::Inject(String::new()),
                KeyCode::Char('s') => ui.mode = Mode::Param(String::new()),
                _ => {}
            }
            Request::None
        }
    }
}

/// The request of a typed parameter line, `key value`, checked as `valhil param set` checks
/// its arguments (the run checks the key and the range).
fn param_request(text: &str) -> Result<ParamRequest> {
    let mut words = text.split_whitespace();
    let (Some(key), Some(value), None) = (words.next(), words.next(), words.next()) else {
        anyhow::bail!("type a key and a value: control.val.roll.kp 7");
    };
    let value: f64 = value
        .parse()
        .with_context(|| format!("`{value}` is not a number"))?;
    ParamRequest::set(key, value).map_err(anyhow::Error::msg)
}

/// The request of a typed fault line, checked as `valhil inject` checks its arguments.
fn inject_request(text: &str) -> Result<InjectRequest> {
    let mut words = text.split_whitespace().map(str::to_string);
    let kind = words
        .next()
        .context("type a fault: kind, target, then KEY=VALUE parameters")?;
    let rest: Vec<String> = words.collect();
    let table = crate::inject::fault_table(&kind, &rest, None, None)?;
    InjectRequest::start(&table).map_err(anyhow::Error::msg)
}

fn fmt_opt(v: Option<f64>, width: usize, prec: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:>width$.prec$}"),
        _ => format!("{:>width$}", "-"),
    }
}

fn phase_name(code: u8) -> &'static str {
    match PhaseCode::from_code(code) {
        Some(PhaseCode::TakeOff) => "take-off",
        Some(PhaseCode::Path) => "path",
        Some(PhaseCode::Hold) => "hold",
        Some(PhaseCode::Done) => "done",
        None => "?",
    }
}

fn level_style(level: EventLevel) -> Style {
    match level {
        EventLevel::Error => Style::new().fg(Color::Red),
        EventLevel::Warn => Style::new().fg(Color::Yellow),
        _ => Style::new(),
    }
}

/// The run's clock of a `CLOCK_MONOTONIC` stamp (s), when the supervisor's status gave it.
fn run_time_s(view: &RunView, stamp_ns: u64) -> Option<f64> {
    let s = view.status?;
    let start_ns = s.timestamp_ns as f64 - s.elapsed_s * 1e9;
    Some((stamp_ns as f64 - start_ns) / 1e9)
}

/// Draws the whole screen of `view` (or of the frozen copy) at `now_ns`.
pub fn draw(frame: &mut Frame, live: &RunView, ui: &Ui, now_ns: u64) {
    let view = ui.frozen.as_deref().unwrap_or(live);
    let [head, nodes, flight, events, msg, foot] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Length(6),
        Constraint::Length(8),
        Constraint::Min(1),
        Constraint::Length(1),
        Constraint::Length(1),
    ])
    .areas(frame.area());

    // Header: run, time, arm state, failsafe.
    let ended = live.ended(now_ns);
    let mut h = vec![Span::styled(
        format!("valhil top  {}  ", view.prefix),
        Style::new().add_modifier(Modifier::BOLD),
    )];
    if let Some(s) = view.status {
        h.push(Span::raw(format!("{:.1} s  ", s.elapsed_s)));
    }
    // An ended run's last feedback is not its state: its nodes are gone.
    match view.feedback {
        _ if ended => {}
        Some(f) if f.failsafe != 0 => {
            h.push(Span::styled("FAILSAFE", Style::new().fg(Color::Red)));
        }
        Some(f) if f.armed != 0 => h.push(Span::styled("ARMED", Style::new().fg(Color::Green))),
        Some(_) => h.push(Span::raw("disarmed")),
        None => h.push(Span::raw("no actuators")),
    }
    if let Some(f) = view.feedback {
        h.push(Span::raw(format!("  failsafes {}", f.failsafe_count)));
    }
    if ended {
        h.push(Span::styled("  RUN ENDED", Style::new().fg(Color::Yellow)));
    } else if view.samples == 0 {
        h.push(Span::styled(
            "  waiting for samples",
            Style::new().fg(Color::Yellow),
        ));
    }
    if ui.frozen.is_some() {
        h.push(Span::styled(
            "  PAUSED",
            Style::new().add_modifier(Modifier::REVERSED),
        ));
    }
    frame.render_widget(Paragraph::new(Line::from(h)), head);

    // Nodes.
    let mut rows = vec![Line::styled(
        "node       state      sched      rate Hz  late p99  exec p99  misses restarts",
        Style::new().add_modifier(Modifier::UNDERLINED),
    )];
    for (i, n) in view.nodes.iter().enumerate() {
        let silent = view.silent(i, now_ns);
        let state = match (n.state, silent) {
            (Some(NodeState::Running), true) => "silent".to_string(),
            (Some(s), _) => s.name().to_string(),
            (None, true) => "-".to_string(),
            (None, false) => "ticking".to_string(),
        };
        let h = n.health;
        // How late the tick started: against its timer (wake jitter), or after the sample
        // that triggered it (trigger-to-start latency).
        let sched = h.map_or("-", |h| {
            Schedule::from_code(h.schedule).map_or("?", Schedule::name)
        });
        let line = format!(
            "{:<10} {:<10} {:<9} {} {} us {} us {:>7} {:>8}",
            n.key,
            state,
            sched,
            fmt_opt(h.map(|h| h.measured_rate_hz), 8, 1),
            fmt_opt(h.map(|h| h.jitter.p99_ns as f64 / 1e3), 6, 0),
            fmt_opt(h.map(|h| h.exec.p99_ns as f64 / 1e3), 6, 0),
            h.map_or("-".to_string(), |h| h.deadline_misses.to_string()),
            n.restarts,
        );
        let style = if matches!(
            n.state,
            Some(NodeState::Stalled | NodeState::Restarting | NodeState::Exited)
        ) || (n.state.is_some() && silent)
        {
            Style::new().fg(Color::Red)
        } else {
            Style::new()
        };
        rows.push(Line::styled(line, style));
    }
    frame.render_widget(Paragraph::new(rows), nodes);

    // Flight, actuators, bus.
    let mut f = Vec::new();
    let pos = view.position_m();
    let (lat_med, lat_p99) = view
        .state_to_command_us()
        .map_or((None, None), |(m, p)| (Some(m), Some(p)));
    f.push(Line::from(format!(
        "phase {:<8} alt {} m  track err {} m  rms xy {} m",
        view.setpoint.map_or("-", |s| phase_name(s.phase)),
        fmt_opt(pos.map(|p| p[2]), 6, 2),
        fmt_opt(view.tracking_error_m(), 5, 2),
        fmt_opt(view.status.map(|s| s.rms_xy_m), 5, 2),
    )));
    let (e2e_med, e2e_p99) = view
        .sensor_to_esc_us()
        .map_or((None, None), |(m, p)| (Some(m), Some(p)));
    f.push(Line::from(format!(
        "state->command med {} p99 {} us  sensor->esc med {} p99 {} us",
        fmt_opt(lat_med, 5, 0),
        fmt_opt(lat_p99, 5, 0),
        fmt_opt(e2e_med, 5, 0),
        fmt_opt(e2e_p99, 5, 0),
    )));
    let four = |v: Option<[f64; 4]>, w: usize, p: usize| -> String {
        (0..4)
            .map(|i| fmt_opt(v.map(|a| a[i]), w, p))
            .collect::<Vec<_>>()
            .join(" ")
    };
    f.push(Line::from(format!(
        "rotor rad/s cmd {}  meas {}",
        four(view.command.map(|c| c.rotor_speed_rad_s), 6, 1),
        four(view.feedback.map(|f| f.rotor_speed_rad_s), 6, 1),
    )));
    f.push(Line::from(format!(
        "arm m       cmd {}  meas {}",
        four(view.command.map(|c| c.arm_m), 6, 3),
        four(view.feedback.map(|f| f.arm_m), 6, 3),
    )));
    let esc = view.feedback.map(|f| f.esc);
    f.push(Line::from(format!(
        "ESC V {}  A {}  K {}",
        four(esc.map(|e| e.map(|e| e.voltage_v)), 5, 1),
        four(esc.map(|e| e.map(|e| e.current_a)), 5, 1),
        four(esc.map(|e| e.map(|e| e.temperature_k)), 4, 0),
    )));
    let esc_state = |e: &valhil_core::ipc::samples::EscHealth| {
        if e.lost != 0 {
            "LOST".to_string()
        } else {
            e.error_count.to_string()
        }
    };
    let tic_state = |t: &valhil_core::ipc::samples::TicHealth| {
        if t.lost != 0 {
            "LOST".to_string()
        } else if t.error_bits != 0 {
            format!("err{:x}", t.error_bits)
        } else {
            format!("op{}", t.operation_state)
        }
    };
    f.push(Line::from(format!(
        "ESC errors {}   Tic {}",
        view.feedback.map_or("-".into(), |f| f
            .esc
            .iter()
            .map(esc_state)
            .collect::<Vec<_>>()
            .join(" ")),
        view.feedback.map_or("-".into(), |f| f
            .tic
            .iter()
            .map(tic_state)
            .collect::<Vec<_>>()
            .join(" ")),
    )));
    f.push(Line::from(format!(
        "CAN load {} %  frames {}  overruns {}",
        fmt_opt(view.status.map(|s| s.bus_load_pct), 5, 1),
        view.status.map_or("-".into(), |s| s.bus_frames.to_string()),
        view.status
            .map_or("-".into(), |s| s.bus_overruns.to_string()),
    )));
    let fs = match &view.last_failsafe {
        Some(e) => Line::styled(
            format!(
                "last failsafe {}: {}",
                fmt_opt(run_time_s(view, e.timestamp_ns), 0, 1).trim(),
                e.text
            ),
            Style::new().fg(Color::Red),
        ),
        None => Line::from("last failsafe: none"),
    };
    f.push(fs);
    frame.render_widget(Paragraph::new(f), flight);

    // Events, newest first.
    let mut ev = vec![Line::styled(
        "events (newest first)",
        Style::new().add_modifier(Modifier::UNDERLINED),
    )];
    for e in view
        .events
        .iter()
        .take(events.height.saturating_sub(1).into())
    {
        let t = run_time_s(view, e.timestamp_ns);
        ev.push(Line::styled(
            format!("{} {:<9} {}", fmt_opt(t, 7, 2), e.node.name(), e.text),
            level_style(e.level),
        ));
    }
    frame.render_widget(Paragraph::new(ev), events);

    // Prompt or the last reply; keys.
    let m = match &ui.mode {
        Mode::Confirm(a) => Line::styled(
            format!("{}? y to confirm, any other key cancels", a.question()),
            Style::new().add_modifier(Modifier::REVERSED),
        ),
        Mode::Inject(t) => Line::styled(
            format!("inject> {t}_  (kind target key=value; Enter sends, Esc cancels)"),
            Style::new().add_modifier(Modifier::REVERSED),
        ),
        Mode::Param(t) => Line::styled(
            format!("param> {t}_  (key value; Enter sends, Esc cancels)"),
            Style::new().add_modifier(Modifier::REVERSED),
        ),
        Mode::Normal => Line::from(ui.message.clone().unwrap_or_default()),
    };
    frame.render_widget(Paragraph::new(m), msg);
    frame.render_widget(
        Paragraph::new(Line::styled(
            "a arm  d disarm  i inject  c clear faults  s set param  p pause  q quit",
            Style::new().add_modifier(Modifier::DIM),
        )),
        foot,
    );
}

/// The run to attach to: `--prefix`, else the only one that is up.
fn choose_prefix(given: Option<String>) -> Result<String> {
    if let Some(p) = given {
        return Ok(p);
    }
    let runs = live_runs();
    match runs.as_slice() {
        [one] => Ok(one.clone()),
        [] => anyhow::bail!("no run is up on this machine (`valhil run` starts one)"),
        many => anyhow::bail!(
            "{} runs are up: {}; pick one with --prefix",
            many.len(),
            many.join(", ")
        ),
    }
}

/// Runs `req` off the UI thread; its one-line outcome comes back on `tx`.
fn spawn_request(prefix: &str, req: Request, tx: mpsc::Sender<String>) {
    let prefix = prefix.to_string();
    std::thread::spawn(move || {
        let line = match req {
            Request::Operator(arm) => {
                match valhil_core::supervisor::operator(&prefix, arm, OPERATOR_TIMEOUT) {
                    Ok(()) => (if arm { "armed" } else { "disarmed" }).to_string(),
                    Err(e) => format!("{e:#}"),
                }
            }
            Request::Inject(r) => match ask::<Inject>(&prefix, "valhil-top-inject", *r) {
                Ok(reply) => one_line(reply),
                Err(e) => format!("inject: {e:#}"),
            },
            Request::Param(r) => match ask::<Param>(&prefix, "valhil-top-param", *r) {
                Ok(reply) => one_line(reply),
                Err(e) => format!("param: {e:#}"),
            },
            Request::None | Request::Quit => return,
        };
        let _ = tx.send(line);
    });
}

/// `valhil top`.
pub fn top(a: TopArgs) -> Result<()> {
    use std::io::IsTerminal;
    anyhow::ensure!(
        std::io::stdout().is_terminal(),
        "valhil top needs a terminal (for a record of a run, see its summary and .rrd)"
    );
    let prefix = choose_prefix(a.prefix)?;
    valhil_core::ipc::services::quiet_iceoryx2();
    let mut monitor =
        Monitor::attach(&prefix).with_context(|| format!("attaching to run `{prefix}`"))?;
    let mut view = RunView::new(&prefix);
    let mut ui = Ui::default();
    let (tx, rx) = mpsc::channel();
    let draw_period = Duration::from_secs_f64(1.0 / a.refresh_hz);
    // SIGHUP (the ssh session dropped, the tmux window killed), SIGTERM or SIGINT end top as
    // `q` does: the terminal restored and the run's services closed, so it leaves no files of
    // the run in /dev/shm (the default action would kill it without that).
    // The terminal is read on a thread of its own: on a terminal that hung up, crossterm's
    // `event::poll` spins and never returns (seen under tmux kill-session), and the loop must
    // still see the stop flag. The thread ends with the process.
    let stop = crate::stop_flag()?;
    let (key_tx, key_rx) = mpsc::channel();
    std::thread::Builder::new()
        .name("top-terminal".into())
        .spawn(move || {
            loop {
                let ev = event::read();
                let failed = ev.is_err();
                if key_tx.send(ev).is_err() || failed {
                    return;
                }
            }
        })
        .context("starting the terminal reader")?;
    let mut terminal = ratatui::init();
    let result = (|| -> Result<()> {
        let mut drawn: Option<Instant> = None;
        loop {
            if stop.load(std::sync::atomic::Ordering::SeqCst) {
                return Ok(());
            }
            monitor.poll(&mut view)?;
            while let Ok(line) = rx.try_recv() {
                ui.message = Some(line);
            }
            if drawn.is_none_or(|t| t.elapsed() >= draw_period) {
                drawn = Some(Instant::now());
                terminal.draw(|f| draw(f, &view, &ui, now_ns()))?;
            }
            let ev = match key_rx.recv_timeout(POLL_PERIOD) {
                Ok(ev) => ev.context("reading the terminal")?,
                Err(mpsc::RecvTimeoutError::Timeout) => continue,
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    anyhow::bail!("the terminal reader stopped")
                }
            };
            // Any event (a resize too) redraws at once.
            drawn = None;
            if let TermEvent::Key(k) = ev
                && k.kind == KeyEventKind::Press
            {
                let ctrl = k.modifiers.contains(KeyModifiers::CONTROL);
                match on_key(&mut ui, &view, k.code, ctrl) {
                    Request::Quit => return Ok(()),
                    Request::None => {}
                    r => {
                        ui.message = Some("sent; waiting for the run's reply".into());
                        spawn_request(monitor.prefix(), r, tx.clone());
                    }
                }
            }
        }
    })();
    ratatui::restore();
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratatui::Terminal;
    use ratatui::backend::TestBackend;
    use valhil_core::ipc::samples::{
        ActuatorCommand, ActuatorFeedback, DurationStats, Event, EventCode, LoopHealth, NodeId,
        RunStatus, SetpointSample, StateEstimate,
    };

    const NOW: u64 = 100_000_000_000;

    fn screen(view: &RunView, ui: &Ui, w: u16, h: u16) -> Vec<String> {
        let mut t = Terminal::new(TestBackend::new(w, h)).unwrap();
        t.draw(|f| draw(f, view, ui, NOW)).unwrap();
        let buf = t.backend().buffer().clone();
        (0..h)
            .map(|y| (0..w).map(|x| buf[(x, y)].symbol()).collect::<String>())
            .collect()
    }

    fn row<'a>(lines: &'a [String], start: &str) -> &'a str {
        lines
            .iter()
            .find(|l| l.starts_with(start))
            .unwrap_or_else(|| panic!("no line starts with {start:?}:\n{}", lines.join("\n")))
    }

    fn fed() -> RunView {
        let mut v = RunView::new("run42");
        let mut status = RunStatus {
            timestamp_ns: NOW - 100_000_000,
            elapsed_s: 12.5,
            bus_load_pct: 46.25,
            bus_frames: 123_456,
            rms_xy_m: 0.28,
            ..RunStatus::default()
        };
        status.node_state = [NodeState::Running.code(); 4];
        status.node_state[2] = NodeState::Stalled.code();
        status.node_restarts[2] = 3;
        v.on_status(&status);
        for (node, rate) in [
            (NodeId::Plant, 1000.4),
            (NodeId::Sensors, 999.9),
            (NodeId::Control, 987.6),
            (NodeId::Actuators, 400.1),
        ] {
            v.on_health(&LoopHealth {
                timestamp_ns: NOW - 50_000_000,
                node: node.code(),
                measured_rate_hz: rate,
                jitter: DurationStats {
                    p99_ns: 45_000,
                    ..DurationStats::default()
                },
                exec: DurationStats {
                    p99_ns: 81_000,
                    ..DurationStats::default()
                },
                deadline_misses: 17,
                schedule: if node == NodeId::Plant {
                    Schedule::Timer.code()
                } else {
                    Schedule::Triggered.code()
                },
                ..LoopHealth::default()
            });
        }
        v.on_setpoint(&SetpointSample {
            position_m: [1.0, 0.0, 2.0],
            phase: PhaseCode::Path.code(),
            ..SetpointSample::default()
        });
        v.on_state(&StateEstimate {
            position_m: [1.3, 0.4, 1.95],
            ..StateEstimate::default()
        });
        v.on_command(&ActuatorCommand {
            timestamp_ns: 5_000_480_000,
            state_timestamp_ns: 5_000_000_000,
            rotor_speed_rad_s: [501.5, 502.5, 503.5, 504.5],
            arm_m: [0.25, 0.26, 0.27, 0.28],
            ..ActuatorCommand::default()
        });
        let mut fb = ActuatorFeedback {
            armed: 1,
            esc_command_source_ns: 7_000_000_000,
            esc_command_sent_ns: 7_000_312_000,
            failsafe_count: 2,
            rotor_speed_rad_s: [500.0; 4],
            arm_m: [0.25; 4],
            ..ActuatorFeedback::default()
        };
        fb.esc[1].voltage_v = 15.9;
        fb.esc[3].lost = 1;
        fb.tic[2].error_bits = 0x10;
        v.on_feedback(&fb);
        let mut e = Event::new(
            EventLevel::Error,
            EventCode::Failsafe,
            NodeId::Actuators,
            "failsafe (esc_lost): ESC 4 lost",
        );
        e.timestamp_ns = NOW - 100_000_000 - 2_500_000_000;
        v.on_event(&e);
        let mut e = Event::new(
            EventLevel::Info,
            EventCode::Armed,
            NodeId::Actuators,
            "armed",
        );
        e.timestamp_ns = NOW - 100_000_000 - 1_000_000_000;
        v.on_event(&e);
        v
    }

    #[test]
    fn the_screen_shows_the_numbers_fed_on_80x24() {
        let lines = screen(&fed(), &Ui::default(), 80, 24);
        let all = lines.join("\n");
        assert!(
            lines[0].contains("run42") && lines[0].contains("12.5 s"),
            "{all}"
        );
        assert!(
            lines[0].contains("ARMED") && lines[0].contains("failsafes 2"),
            "{all}"
        );
        let control = row(&lines, "control");
        assert!(control.contains("stalled"), "{control}");
        assert!(control.contains("987.6"), "{control}");
        assert!(
            control.contains("45 us") && control.contains("81 us"),
            "{control}"
        );
        assert!(control.trim_end().ends_with('3'), "restarts: {control}");
        assert!(control.contains("triggered"), "{control}");
        assert!(row(&lines, "plant").contains("1000.4"), "{all}");
        assert!(row(&lines, "plant").contains("timer"), "{all}");
        assert!(row(&lines, "node").contains("late p99"), "{all}");
        assert!(lines.iter().all(|l| l.chars().count() <= 80), "{all}");
        assert!(row(&lines, "actuators").contains("400.1"), "{all}");
        let phase = row(&lines, "phase");
        assert!(phase.contains("path") && phase.contains("1.95"), "{phase}");
        // Horizontal error: hypot(0.3, 0.4) = 0.5.
        assert!(phase.contains("0.50") && phase.contains("0.28"), "{phase}");
        let latency = row(&lines, "state->command");
        assert!(latency.contains("med   480 p99   480 us"), "{latency}");
        assert!(
            latency.contains("sensor->esc med   312 p99   312 us"),
            "{latency}"
        );
        let rotors = row(&lines, "rotor");
        for x in ["501.5", "502.5", "503.5", "504.5", "500.0"] {
            assert!(rotors.contains(x), "{x} in {rotors}");
        }
        assert!(row(&lines, "arm m").contains("0.280"), "{all}");
        assert!(row(&lines, "ESC V").contains("15.9"), "{all}");
        let errs = row(&lines, "ESC errors");
        assert!(errs.contains("LOST") && errs.contains("err10"), "{errs}");
        assert!(
            row(&lines, "CAN load").contains("46.2") || row(&lines, "CAN load").contains("46.3")
        );
        assert!(row(&lines, "CAN load").contains("123456"), "{all}");
        // The failsafe at run time 10.0 s (12.5 s - 2.5 s), the newest event first.
        let fs = row(&lines, "last failsafe");
        assert!(fs.contains("10.0") && fs.contains("esc_lost"), "{fs}");
        let ev = lines
            .iter()
            .position(|l| l.starts_with("events"))
            .expect("events header");
        assert!(
            lines[ev + 1].contains("armed") && lines[ev + 1].contains("11.50"),
            "{all}"
        );
        assert!(lines[ev + 2].contains("failsafe (esc_lost)"), "{all}");
        assert!(lines[23].contains("q quit"), "{all}");
    }

    #[test]
    fn an_empty_view_and_an_ended_run_render_without_numbers() {
        let v = RunView::new("nobody");
        let lines = screen(&v, &Ui::default(), 80, 24);
        assert!(lines[0].contains("waiting for samples"), "{}", lines[0]);
        assert!(
            row(&lines, "control").contains(" - "),
            "{}",
            lines.join("\n")
        );
        let mut v = fed();
        let mut s = v.status.unwrap();
        s.ending = 1;
        v.on_status(&s);
        let lines = screen(&v, &Ui::default(), 80, 24);
        assert!(lines[0].contains("RUN ENDED"), "{}", lines[0]);
        assert!(
            v.feedback.is_some_and(|f| f.armed != 0) && !lines[0].contains("ARMED"),
            "the last feedback said armed; an ended run is not: {}",
            lines[0]
        );
        // Smaller than 80x24 must not panic.
        let _ = screen(&v, &Ui::default(), 20, 5);
    }

    #[test]
    fn a_silent_node_is_shown_silent() {
        let mut v = fed();
        // The plant's health is 5 s old.
        v.on_health(&LoopHealth {
            timestamp_ns: NOW - 5_000_000_000,
            node: NodeId::Plant.code(),
            measured_rate_hz: 1000.0,
            ..LoopHealth::default()
        });
        let lines = screen(&v, &Ui::default(), 80, 24);
        assert!(
            row(&lines, "plant").contains("silent"),
            "{}",
            lines.join("\n")
        );
        assert!(row(&lines, "sensors").contains("running"));
    }

    #[test]
    fn keys_confirm_arm_and_build_fault_requests() {
        let v = fed();
        let mut ui = Ui::default();
        assert_eq!(
            on_key(&mut ui, &v, KeyCode::Char('a'), false),
            Request::None
        );
        assert_eq!(ui.mode, Mode::Confirm(Action::Arm));
        let lines = screen(&v, &ui, 80, 24);
        assert!(
            lines[22].contains("arm the actuators? y to confirm"),
            "{}",
            lines[22]
        );
        assert_eq!(
            on_key(&mut ui, &v, KeyCode::Char('y'), false),
            Request::Operator(true)
        );
        // Anything but y cancels.
        on_key(&mut ui, &v, KeyCode::Char('d'), false);
        assert_eq!(
            on_key(&mut ui, &v, KeyCode::Char('n'), false),
            Request::None
        );
        assert_eq!(ui.mode, Mode::Normal);
        assert!(ui.message.as_deref().unwrap().contains("cancelled"));
        // A fault typed and sent.
        on_key(&mut ui, &v, KeyCode::Char('i'), false);
        for c in "esc_silent esc2x".chars() {
            on_key(&mut ui, &v, KeyCode::Char(c), false);
        }
        on_key(&mut ui, &v, KeyCode::Backspace, false);
        let lines = screen(&v, &ui, 80, 24);
        assert!(
            lines[22].contains("inject> esc_silent esc2_"),
            "{}",
            lines[22]
        );
        match on_key(&mut ui, &v, KeyCode::Enter, false) {
            Request::Inject(r) => {
                assert!(
                    r.text().contains("esc_silent") && r.text().contains("esc2"),
                    "{}",
                    r.text()
                )
            }
            other => panic!("{other:?}"),
        }
        // A bad one is refused with the reason, nothing sent.
        on_key(&mut ui, &v, KeyCode::Char('i'), false);
        for c in "no_such_fault esc1".chars() {
            on_key(&mut ui, &v, KeyCode::Char(c), false);
        }
        assert_eq!(on_key(&mut ui, &v, KeyCode::Enter, false), Request::None);
        assert!(
            ui.message.as_deref().unwrap().contains("no_such_fault"),
            "{:?}",
            ui.message
        );
        // A parameter change typed and sent; a line that is not `key value` is refused.
        on_key(&mut ui, &v, KeyCode::Char('s'), false);
        for c in "control.val.roll.kp 7.5".chars() {
            on_key(&mut ui, &v, KeyCode::Char(c), false);
        }
        let lines = screen(&v, &ui, 80, 24);
        assert!(
            lines[22].contains("param> control.val.roll.kp 7.5_"),
            "{}",
            lines[22]
        );
        assert_eq!(
            on_key(&mut ui, &v, KeyCode::Enter, false),
            Request::Param(Box::new(
                ParamRequest::set("control.val.roll.kp", 7.5).unwrap()
            ))
        );
        on_key(&mut ui, &v, KeyCode::Char('s'), false);
        for c in "control.val.roll.kp fast".chars() {
            on_key(&mut ui, &v, KeyCode::Char(c), false);
        }
        assert_eq!(on_key(&mut ui, &v, KeyCode::Enter, false), Request::None);
        assert!(
            ui.message
                .as_deref()
                .unwrap()
                .contains("`fast` is not a number"),
            "{:?}",
            ui.message
        );
        // Clear asks first.
        on_key(&mut ui, &v, KeyCode::Char('c'), false);
        assert_eq!(
            on_key(&mut ui, &v, KeyCode::Char('y'), false),
            Request::Inject(Box::new(InjectRequest::clear()))
        );
        assert_eq!(
            on_key(&mut ui, &v, KeyCode::Char('q'), false),
            Request::Quit
        );
        assert_eq!(on_key(&mut ui, &v, KeyCode::Char('c'), true), Request::Quit);
    }

    #[test]
    fn pause_freezes_the_display_not_the_view() {
        let mut v = fed();
        let mut ui = Ui::default();
        on_key(&mut ui, &v, KeyCode::Char('p'), false);
        v.on_state(&StateEstimate {
            position_m: [1.3, 0.4, 7.77],
            ..StateEstimate::default()
        });
        let lines = screen(&v, &ui, 80, 24);
        assert!(lines[0].contains("PAUSED"));
        assert!(row(&lines, "phase").contains("1.95"), "frozen");
        on_key(&mut ui, &v, KeyCode::Char('p'), false);
        let lines = screen(&v, &ui, 80, 24);
        assert!(row(&lines, "phase").contains("7.77"), "live again");
    }
}
