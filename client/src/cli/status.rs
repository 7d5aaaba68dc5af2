//! `s2m2 status`: what the daemon has loaded, its limits and its counters.

use std::fmt::Write as _;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use clap::Args;
use s2m2_schemas::{Counters, StatusReport};

use super::{DaemonArgs, Outcome, emit, parse_timeout};

#[derive(Debug, Args)]
pub struct StatusArgs {
    #[command(flatten)]
    daemon: DaemonArgs,
    /// Seconds to wait for the report.
    #[arg(long, value_name = "S", default_value_t = 3.0)]
    timeout: f64,
    /// The report as JSON on stdout (the document the daemon publishes).
    #[arg(long)]
    json: bool,
}

pub fn run(args: StatusArgs) -> anyhow::Result<Outcome> {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let report = s2m2_client::read_status(&args.daemon.options(), parse_timeout(args.timeout)?)
        .context("cannot read the daemon's status")?;
    if args.json {
        let text = serde_json::to_string_pretty(&report).context("cannot format the report")?;
        emit(&format!("{text}\n"))?;
    } else {
        emit(&render(&report))?;
    }
    Ok(Outcome::Success)
}

fn counters_row(out: &mut String, name: &str, queued: &str, c: &Counters) {
    let _ = writeln!(
        out,
        "  {name:<16} {queued:>6} {:>9} {:>8} {:>7} {:>8} {:>7} {:>7} {:>6} {:>9} {:>9} {:>7}",
        c.received,
        c.answered,
        c.dropped,
        c.rejected,
        c.invalid,
        c.expired,
        c.errors,
        c.abandoned,
        c.shutting_down,
        c.pending
    );
}

fn render(r: &StatusReport) -> String {
    let now_ms = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64);
    let uptime = Duration::from_millis(now_ms.saturating_sub(r.started_unix_ms));
    let mut out = String::new();
    let m = &r.model;
    let _ = writeln!(
        out,
        "daemon      pid {}, up {:.0} s, protocol {}",
        r.daemon_pid,
        uptime.as_secs_f64(),
        r.protocol_version
    );
    let _ = writeln!(
        out,
        "model       {} (C {}, N {}, {} parameters) from {}",
        m.size_name.as_deref().unwrap_or("custom"),
        m.channels,
        m.blocks,
        m.parameters,
        m.checkpoint
    );
    let _ = writeln!(
        out,
        "backend     {} on {}{}",
        r.backend,
        r.device,
        if r.engine_busy { ", busy" } else { ", idle" }
    );
    if let Some(a) = &r.adapter {
        let _ = writeln!(
            out,
            "adapter     {} ({}, {}, driver {}), device memory {:.1} MiB held, \
             {:.1} MiB high-water",
            a.name,
            a.device_type,
            a.backend,
            a.driver,
            a.memory_held_bytes as f64 / (1u64 << 20) as f64,
            a.memory_high_water_bytes as f64 / (1u64 << 20) as f64
        );
    }
    let l = &r.limits;
    let _ = writeln!(
        out,
        "limits      {} clients, {} in flight and {} queued per client ({}), frames up to {}x{}, \
         default {} iteration(s)",
        l.max_clients,
        l.in_flight_per_client,
        l.lane_depth,
        l.queue_policy,
        l.max_frame_width,
        l.max_frame_height,
        l.default_refinement_iterations
    );
    let _ = writeln!(
        out,
        "  {:<16} {:>6} {:>9} {:>8} {:>7} {:>8} {:>7} {:>7} {:>6} {:>9} {:>9} {:>7}",
        "client",
        "queued",
        "received",
        "answered",
        "dropped",
        "rejected",
        "invalid",
        "expired",
        "errors",
        "abandoned",
        "shutdown",
        "pending"
    );
    for c in &r.clients {
        let name = match (c.pid, c.connected) {
            (_, false) => format!("{} (gone)", c.name),
            _ => c.name.clone(),
        };
        counters_row(&mut out, &name, &c.queued.to_string(), &c.counters);
    }
    let queued: u32 = r.clients.iter().map(|c| c.queued).sum();
    counters_row(&mut out, "total", &queued.to_string(), &r.totals);
    out
}
