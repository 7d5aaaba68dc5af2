//! `s2m2 top`: a live view of the running daemon, from its status reports.
//!
//! On a terminal it redraws once per `--interval` (ratatui) until `q`; on a
//! pipe it writes one JSON snapshot per interval (JSON Lines), or one with
//! `--once`. The snapshot is [`TopSnapshot`]; the README documents it.

use std::io::{IsTerminal, Write as _};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use clap::Args;
use ratatui::Frame;
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};
use ratatui::layout::{Constraint, Layout};
use ratatui::style::{Modifier, Style};
use ratatui::text::Line;
use ratatui::widgets::{Block, Paragraph, Row, Table};
use s2m2_client::{StatusError, StatusWatcher};
use s2m2_core::plan::fmt_bytes;
use s2m2_schemas::{Counters, StatusReport};
use serde::Serialize;

use super::{DaemonArgs, Outcome, emit, parse_timeout};

#[derive(Debug, Args)]
pub struct TopArgs {
    #[command(flatten)]
    daemon: DaemonArgs,
    /// Seconds between refreshes.
    #[arg(long, value_name = "S", default_value_t = 1.0)]
    interval: f64,
    /// One JSON snapshot on stdout, then exit (for scripts).
    #[arg(long)]
    once: bool,
    /// Seconds to wait for the first report.
    #[arg(long, value_name = "S", default_value_t = 3.0)]
    timeout: f64,
}

/// What `top` shows, as `--once` writes it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TopSnapshot {
    /// When the snapshot was taken, ms since the Unix epoch.
    pub taken_unix_ms: u64,
    /// How old the daemon's report was then, ms.
    pub report_age_ms: u64,
    pub daemon_pid: u32,
    pub uptime_s: f64,
    pub backend: String,
    pub device: String,
    pub engine_busy: bool,
    /// The span of the per-client rates and percentiles, seconds.
    pub recent_window_s: f64,
    /// Every client's `frames_per_s`, summed.
    pub frames_per_s: f64,
    pub memory: TopMemory,
    pub clients: Vec<TopClient>,
    pub in_progress: Vec<TopRequest>,
    /// Counters over every client since start (those gone included).
    pub totals: Counters,
}

/// Engine and device memory.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TopMemory {
    /// The daemon's working-memory budget, bytes (`null` = none).
    pub budget_bytes: Option<u64>,
    /// Reserved by the requests in progress, bytes.
    pub reserved_bytes: u64,
    /// GPU memory the backend holds now and at most, bytes (`null` on the CPU).
    pub device_held_bytes: Option<u64>,
    pub device_high_water_bytes: Option<u64>,
}

/// One client's line.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TopClient {
    pub name: String,
    pub pid: Option<u32>,
    pub connected: bool,
    /// Requests waiting in its lane.
    pub queued: u32,
    /// Its requests started and not finished.
    pub in_progress: u32,
    /// Its `ok` answers over the window.
    pub answers_in_window: u64,
    pub frames_per_s: f64,
    pub latency_p50_ms: Option<f64>,
    pub latency_p99_ms: Option<f64>,
    pub counters: Counters,
}

/// One request in progress.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TopRequest {
    pub request_id: u64,
    pub client: String,
    pub width: u32,
    pub height: u32,
    pub units_done: u32,
    pub units_total: u32,
    pub running: bool,
    pub engine: String,
}

/// The view of one report at `now_unix_ms`.
pub fn snapshot(r: &StatusReport, now_unix_ms: u64) -> TopSnapshot {
    let clients: Vec<TopClient> = r
        .clients
        .iter()
        .map(|c| TopClient {
            name: c.name.clone(),
            pid: c.pid,
            connected: c.connected,
            queued: c.queued,
            in_progress: r.in_progress.iter().filter(|p| p.client == c.name).count() as u32,
            answers_in_window: c.recent.answers,
            frames_per_s: c.recent.frames_per_s,
            latency_p50_ms: c.recent.latency_p50_ms,
            latency_p99_ms: c.recent.latency_p99_ms,
            counters: c.counters,
        })
        .collect();
    TopSnapshot {
        taken_unix_ms: now_unix_ms,
        report_age_ms: now_unix_ms.saturating_sub(r.published_unix_ms),
        daemon_pid: r.daemon_pid,
        uptime_s: now_unix_ms.saturating_sub(r.started_unix_ms) as f64 / 1e3,
        backend: r.backend.clone(),
        device: r.device.clone(),
        engine_busy: r.engine_busy,
        recent_window_s: r.recent_window_s,
        frames_per_s: clients.iter().map(|c| c.frames_per_s).sum(),
        memory: TopMemory {
            budget_bytes: r.scheduling.memory_budget_bytes,
            reserved_bytes: r.scheduling.memory_reserved_bytes,
            device_held_bytes: r.adapter.as_ref().map(|a| a.memory_held_bytes),
            device_high_water_bytes: r.adapter.as_ref().map(|a| a.memory_high_water_bytes),
        },
        clients,
        in_progress: r
            .in_progress
            .iter()
            .map(|p| TopRequest {
                request_id: p.request_id,
                client: p.client.clone(),
                width: p.width,
                height: p.height,
                units_done: p.units_done,
                units_total: p.units_total,
                running: p.running,
                engine: p.engine.clone(),
            })
            .collect(),
        totals: r.totals,
    }
}

fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

pub fn run(args: TopArgs) -> anyhow::Result<Outcome> {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let interval = parse_timeout(args.interval).context("--interval")?;
    let options = args.daemon.options();
    let watcher = StatusWatcher::open(&options).context("cannot read the daemon's status")?;
    let first = watcher
        .next(parse_timeout(args.timeout)?)
        .context("cannot read the daemon's status")?;
    if args.once {
        write_json_line(&snapshot(&first, unix_ms()))?;
        return Ok(Outcome::Success);
    }
    let mut follow = Follow {
        options,
        watcher: Some(watcher),
        latest: first,
    };
    if std::io::stdout().is_terminal() {
        interactive(&mut follow, interval)
    } else {
        json_lines(&mut follow, interval)
    }
}

fn write_json_line(s: &TopSnapshot) -> anyhow::Result<()> {
    let text = serde_json::to_string(s).context("cannot format the snapshot")?;
    emit(&format!("{text}\n"))
}

/// The latest report, following the daemon across restarts.
struct Follow {
    options: s2m2_client::ClientOptions,
    watcher: Option<StatusWatcher>,
    latest: StatusReport,
}

impl Follow {
    /// Takes what was published since the last call; `false` while no
    /// daemon publishes (the view keeps the last report and says so).
    fn refresh(&mut self) -> bool {
        if self.watcher.as_ref().is_none_or(|w| !w.daemon_publishes()) {
            // A restarted daemon creates the service anew: subscribe again.
            self.watcher = None;
            self.watcher = StatusWatcher::open(&self.options).ok();
        }
        let Some(w) = &self.watcher else { return false };
        match w.try_next() {
            Ok(Some(r)) => self.latest = r,
            Ok(None) => {}
            Err(StatusError::Malformed(e)) => tracing::warn!("malformed status report: {e}"),
            Err(_) => return false,
        }
        w.daemon_publishes()
    }
}

fn json_lines(follow: &mut Follow, interval: Duration) -> anyhow::Result<Outcome> {
    loop {
        follow.refresh();
        let text = serde_json::to_string(&snapshot(&follow.latest, unix_ms()))
            .context("cannot format the snapshot")?;
        let mut out = std::io::stdout().lock();
        match writeln!(out, "{text}").and_then(|()| out.flush()) {
            // The reader went away: that is how a pipe says "enough".
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => return Ok(Outcome::Success),
            Err(e) => return Err(anyhow::Error::new(e).context("cannot write to stdout")),
            Ok(()) => {}
        }
        drop(out);
        std::thread::sleep(interval);
    }
}

fn interactive(follow: &mut Follow, interval: Duration) -> anyhow::Result<Outcome> {
    let mut terminal = ratatui::try_init().context("cannot set up the terminal")?;
    let result = (|| -> anyhow::Result<()> {
        loop {
            let alive = follow.refresh();
            let view = snapshot(&follow.latest, unix_ms());
            terminal
                .draw(|f| draw(f, &view, alive))
                .context("cannot draw")?;
            let until = Instant::now() + interval;
            while let Some(left) = until.checked_duration_since(Instant::now()) {
                if !event::poll(left).context("cannot read the terminal")? {
                    break;
                }
                if let Event::Key(k) = event::read().context("cannot read the terminal")? {
                    let ctrl_c =
                        k.code == KeyCode::Char('c') && k.modifiers.contains(KeyModifiers::CONTROL);
                    if k.kind == KeyEventKind::Press
                        && (matches!(k.code, KeyCode::Char('q') | KeyCode::Esc) || ctrl_c)
                    {
                        return Ok(());
                    }
                }
            }
        }
    })();
    ratatui::try_restore().context("cannot restore the terminal")?;
    result.map(|()| Outcome::Success)
}

fn opt_ms(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.1}"))
}

fn uptime(s: f64) -> String {
    let s = s as u64;
    match s {
        0..3600 => format!("{}m{:02}s", s / 60, s % 60),
        _ => format!("{}h{:02}m", s / 3600, (s % 3600) / 60),
    }
}

/// The header lines: the daemon, its rate and its memory.
fn summary_lines(v: &TopSnapshot, alive: bool) -> Vec<Line<'static>> {
    let state = if !alive {
        "NO DAEMON (last report shown)"
    } else if v.engine_busy {
        "busy"
    } else {
        "idle"
    };
    let mut memory = format!(
        "memory: {} reserved of {}",
        fmt_bytes(v.memory.reserved_bytes),
        v.memory.budget_bytes.map_or("no budget".into(), fmt_bytes)
    );
    if let (Some(held), Some(high)) = (v.memory.device_held_bytes, v.memory.device_high_water_bytes)
    {
        memory += &format!(
            " · device holds {} (at most {})",
            fmt_bytes(held),
            fmt_bytes(high)
        );
    }
    let t = &v.totals;
    vec![
        Line::from(format!(
            "s2m2d pid {} · up {} · {} on {} · {state} · {:.1} frames/s over {:.0} s",
            v.daemon_pid,
            uptime(v.uptime_s),
            v.backend,
            v.device,
            v.frames_per_s,
            v.recent_window_s
        )),
        Line::from(memory),
        Line::from(format!(
            "since start: {} received, {} answered, {} dropped, {} rejected, {} expired, \
             {} invalid, {} errors, {} abandoned",
            t.received,
            t.answered,
            t.dropped,
            t.rejected,
            t.expired,
            t.invalid,
            t.errors,
            t.abandoned
        )),
    ]
}

fn client_rows(v: &TopSnapshot) -> Vec<Row<'static>> {
    v.clients
        .iter()
        .map(|c| {
            let k = &c.counters;
            Row::new(vec![
                c.name.clone(),
                c.pid.map_or("-".into(), |p| p.to_string()),
                c.queued.to_string(),
                c.in_progress.to_string(),
                format!("{:.1}", c.frames_per_s),
                opt_ms(c.latency_p50_ms),
                opt_ms(c.latency_p99_ms),
                k.received.to_string(),
                k.answered.to_string(),
                (k.dropped + k.rejected).to_string(),
                k.expired.to_string(),
                (k.invalid + k.errors + k.abandoned).to_string(),
            ])
        })
        .collect()
}

fn request_rows(v: &TopSnapshot) -> Vec<Row<'static>> {
    v.in_progress
        .iter()
        .map(|p| {
            let bar_len = 20usize;
            let done = (p.units_done as usize * bar_len)
                .checked_div(p.units_total as usize)
                .unwrap_or(0)
                .min(bar_len);
            Row::new(vec![
                p.request_id.to_string(),
                p.client.clone(),
                format!("{}×{}", p.width, p.height),
                format!(
                    "[{}{}] {}/{}",
                    "#".repeat(done),
                    ".".repeat(bar_len - done),
                    p.units_done,
                    p.units_total
                ),
                p.engine.clone(),
                if p.running { "computing" } else { "suspended" }.into(),
            ])
        })
        .collect()
}

fn draw(f: &mut Frame, v: &TopSnapshot, alive: bool) {
    let bold = Style::default().add_modifier(Modifier::BOLD);
    let [head, clients, requests, foot] = Layout::vertical([
        Constraint::Length(3),
        Constraint::Min(4),
        Constraint::Length(v.in_progress.len().clamp(1, 8) as u16 + 3),
        Constraint::Length(1),
    ])
    .areas(f.area());
    f.render_widget(Paragraph::new(summary_lines(v, alive)), head);
    let header = Row::new(vec![
        "client", "pid", "queued", "running", "frames/s", "p50 ms", "p99 ms", "received",
        "answered", "dropped", "expired", "failed",
    ])
    .style(bold);
    let widths = [
        Constraint::Min(14),
        Constraint::Length(8),
        Constraint::Length(6),
        Constraint::Length(7),
        Constraint::Length(8),
        Constraint::Length(8),
        Constraint::Length(8),
        Constraint::Length(9),
        Constraint::Length(9),
        Constraint::Length(8),
        Constraint::Length(8),
        Constraint::Length(7),
    ];
    let title = format!(
        "clients (rates and latency over the last {:.0} s)",
        v.recent_window_s
    );
    f.render_widget(
        Table::new(client_rows(v), widths)
            .header(header)
            .block(Block::bordered().title(title)),
        clients,
    );
    let header = Row::new(vec![
        "request", "client", "size", "units", "engine", "state",
    ])
    .style(bold);
    let widths = [
        Constraint::Length(10),
        Constraint::Min(14),
        Constraint::Length(11),
        Constraint::Length(32),
        Constraint::Length(10),
        Constraint::Length(10),
    ];
    f.render_widget(
        Table::new(request_rows(v), widths)
            .header(header)
            .block(Block::bordered().title("in progress")),
        requests,
    );
    f.render_widget(
        Paragraph::new(format!("q quits · report {} ms old", v.report_age_ms)),
        foot,
    );
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use ratatui::Terminal;
    use ratatui::backend::TestBackend;
    use s2m2_schemas::{ClientStatus, InProgressStatus, RecentStatus};

    fn report() -> StatusReport {
        let counters = Counters {
            received: 10,
            answered: 7,
            dropped: 1,
            pending: 2,
            ..Counters::default()
        };
        let client = |name: &str, fps: f64| ClientStatus {
            name: name.into(),
            pid: Some(42),
            connected: true,
            queued: 1,
            counters,
            recent: RecentStatus {
                answers: 7,
                frames_per_s: fps,
                latency_samples: 7,
                latency_p50_ms: Some(12.5),
                latency_p99_ms: Some(30.0),
                latency_max_ms: Some(31.0),
            },
        };
        let mut totals = counters;
        totals.add(&counters);
        let json = serde_json::json!({
            "protocol_version": 4, "daemon_pid": 7, "started_unix_ms": 1_000,
            "published_unix_ms": 61_000,
            "model": {"size_name": "S", "channels": 1, "blocks": 1, "parameters": 1, "checkpoint": "x"},
            "backend": "cpu", "device": "cpu (2 threads)",
            "limits": {"max_clients": 1, "in_flight_per_client": 1, "lane_depth": 1,
                "max_frame_width": 1, "max_frame_height": 1, "max_request_bytes": 1,
                "max_response_bytes": 1, "queue_policy": "latest",
                "default_refinement_iterations": 1},
            "engine_busy": true, "totals": Counters::default(), "clients": [],
        });
        let mut r: StatusReport = serde_json::from_value(json).unwrap();
        r.totals = totals;
        r.clients = vec![client("c1-0", 2.5), client("c2-0", 4.0)];
        r.recent_window_s = 10.0;
        r.in_progress = vec![InProgressStatus {
            request_id: 99,
            client: "c2-0".into(),
            width: 2448,
            height: 2048,
            units_total: 10,
            units_done: 4,
            running: true,
            engine: "s2m2".into(),
            ..InProgressStatus::default()
        }];
        r
    }

    #[test]
    fn the_snapshot_sums_rates_and_attributes_requests() {
        let s = snapshot(&report(), 61_500);
        assert_eq!(s.report_age_ms, 500);
        assert!((s.uptime_s - 60.5).abs() < 1e-9);
        assert!((s.frames_per_s - 6.5).abs() < 1e-9);
        assert_eq!(s.clients[0].in_progress, 0);
        assert_eq!(s.clients[1].in_progress, 1);
        assert_eq!(s.totals.received, 20);
        let json = serde_json::to_value(&s).unwrap();
        assert_eq!(json["clients"][1]["latency_p99_ms"], 30.0);
        assert_eq!(json["in_progress"][0]["units_done"], 4);
    }

    #[test]
    fn the_view_shows_clients_progress_and_state() {
        let s = snapshot(&report(), 61_500);
        let mut t = Terminal::new(TestBackend::new(140, 24)).unwrap();
        t.draw(|f| draw(f, &s, true)).unwrap();
        let screen: String = t
            .backend()
            .buffer()
            .content()
            .iter()
            .map(|c| c.symbol())
            .collect::<Vec<_>>()
            .chunks(140)
            .map(|l| l.concat() + "\n")
            .collect();
        assert!(screen.contains("c1-0"), "{screen}");
        assert!(screen.contains("c2-0"), "{screen}");
        assert!(screen.contains("6.5 frames/s"), "{screen}");
        assert!(screen.contains("[########............] 4/10"), "{screen}");
        assert!(screen.contains("busy"), "{screen}");
        t.draw(|f| draw(f, &s, false)).unwrap();
        let cells: String = t
            .backend()
            .buffer()
            .content()
            .iter()
            .map(|c| c.symbol())
            .collect();
        assert!(cells.contains("NO DAEMON"));
    }
}
