//! `s2m2 status`: what the daemon has loaded, its limits and its counters.

use std::fmt::Write as _;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use clap::Args;
use s2m2_core::plan::fmt_bytes;
use s2m2_schemas::{Counters, EnginesStatus, InProgressStatus, SchedulingStatus, StatusReport};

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

/// The scheduling section and the requests in progress.
fn scheduling(out: &mut String, s: &SchedulingStatus, in_progress: &[InProgressStatus]) {
    let _ = writeln!(
        out,
        "scheduling  preemption {}, unit target {:.0} ms, longest unit {:.1} ms (the most a new \
         request waits for the engine beyond its own work), up to {} in progress",
        if s.preemption { "on" } else { "off" },
        s.unit_target_ms,
        s.longest_unit_ms,
        s.max_in_progress
    );
    let _ = writeln!(
        out,
        "memory      budget {}, {} reserved by the requests in progress",
        s.memory_budget_bytes.map_or("none".into(), fmt_bytes),
        fmt_bytes(s.memory_reserved_bytes)
    );
    let _ = writeln!(
        out,
        "units       {} run, {}",
        s.units_run,
        s.ms_per_gflop
            .map_or("speed not measured yet".into(), |r| format!(
                "{r:.2} ms per GFLOP measured"
            ))
    );
    if in_progress.is_empty() {
        let _ = writeln!(out, "in progress none");
        return;
    }
    let _ = writeln!(out, "in progress {} request(s)", in_progress.len());
    let _ = writeln!(
        out,
        "  {:<10} {:<16} {:>11} {:>13} {:>11} {:>7} {:<9} state",
        "request", "client", "size", "units", "reserved", "preview", "engine"
    );
    for p in in_progress {
        let _ = writeln!(
            out,
            "  {:<10} {:<16} {:>11} {:>13} {:>11} {:>7} {:<9} {}",
            p.request_id,
            p.client,
            format!("{}x{}", p.width, p.height),
            format!("{}/{}", p.units_done, p.units_total),
            fmt_bytes(p.reserved_bytes),
            if p.preview { "yes" } else { "no" },
            if p.engine.is_empty() {
                "s2m2"
            } else {
                &p.engine
            },
            if p.running { "running" } else { "waiting" }
        );
    }
}

/// One line per calibrated rig a request may name.
fn rigs(out: &mut String, rigs: &[s2m2_schemas::RigStatus]) {
    for r in rigs {
        let size = match (r.width, r.height) {
            (Some(w), Some(h)) => format!("{w}x{h}"),
            _ => "any size".to_owned(),
        };
        let kind = if r.rectifies {
            "raw: rectified by the daemon"
        } else {
            "rectified"
        };
        let _ = write!(
            out,
            "rig {:<7} {:?} ({kind}, {size}): f {:.2} px, baseline {:.4} m, doffs {:.2} px, \
             depth where confidence >= {}",
            r.id, r.name, r.focal_px, r.baseline_m, r.doffs, r.min_confidence
        );
        if r.rectifies {
            let _ = write!(
                out,
                "; rectified {} on the host, {} on the GPU",
                r.rectified_on_host, r.rectified_on_device
            );
        }
        out.push('\n');
    }
}

/// The engines line: which are served, the default, the answers of each.
fn engines(out: &mut String, e: &EnginesStatus) {
    if e.served.is_empty() {
        // A protocol-3 daemon: the network only.
        let _ = writeln!(out, "engines     s2m2 (the daemon does not say more)");
        return;
    }
    let served: Vec<String> = e
        .served
        .iter()
        .map(|name| {
            if *name == e.default {
                format!("{name} (default)")
            } else {
                name.clone()
            }
        })
        .collect();
    let _ = writeln!(
        out,
        "engines     {}; answers: {} by the network, {} classical ({} as deadline fallbacks)",
        served.join(", "),
        e.network_answers,
        e.classical_answers,
        e.fallback_answers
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
    let network = r.engines.served.is_empty() || r.engines.served.iter().any(|e| e == "s2m2");
    if network {
        let _ = writeln!(
            out,
            "model       {} (C {}, N {}, {} parameters) from {}",
            m.size_name.as_deref().unwrap_or("custom"),
            m.channels,
            m.blocks,
            m.parameters,
            m.checkpoint
        );
    } else {
        let _ = writeln!(
            out,
            "model       none (no checkpoint): every request gets the classical engine"
        );
    }
    engines(&mut out, &r.engines);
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
    scheduling(&mut out, &r.scheduling, &r.in_progress);
    rigs(&mut out, &r.rigs);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_scheduling_section_shows_budget_units_and_progress() {
        let mut out = String::new();
        scheduling(&mut out, &SchedulingStatus::default(), &[]);
        assert!(
            out.contains("preemption off") && out.contains("budget none"),
            "{out}"
        );
        assert!(out.contains("in progress none"), "{out}");
        assert!(out.contains("speed not measured yet"), "{out}");

        let s = SchedulingStatus {
            preemption: true,
            unit_target_ms: 50.0,
            memory_budget_bytes: Some(8 << 30),
            memory_reserved_bytes: 3 << 30,
            max_in_progress: 4,
            longest_unit_ms: 61.5,
            units_run: 17,
            ms_per_gflop: Some(2.5),
        };
        let p = [InProgressStatus {
            request_id: 9,
            client: "c1-0".into(),
            width: 2448,
            height: 2048,
            units_total: 12,
            units_done: 5,
            reserved_bytes: 3 << 30,
            preview: true,
            running: true,
            engine: "classical".into(),
        }];
        let mut out = String::new();
        scheduling(&mut out, &s, &p);
        for needle in [
            "preemption on",
            "unit target 50 ms",
            "longest unit 61.5 ms",
            "budget 8.00 GiB",
            "3.00 GiB reserved",
            "2448x2048",
            "5/12",
            "running",
            "c1-0",
            "in progress 1 request(s)",
            "17 run",
            "2.50 ms per GFLOP",
            "classical",
        ] {
            assert!(out.contains(needle), "{needle:?} not in\n{out}");
        }
    }

    #[test]
    fn each_rig_has_a_line() {
        let mut out = String::new();
        rigs(
            &mut out,
            &[s2m2_schemas::RigStatus {
                id: 700,
                name: "front".into(),
                rectifies: true,
                width: Some(1280),
                height: Some(720),
                focal_px: 1000.25,
                baseline_m: 0.12,
                doffs: 0.0,
                min_confidence: 0.5,
                rectified_on_host: 3,
                rectified_on_device: 41,
            }],
        );
        assert_eq!(out.lines().count(), 1, "{out}");
        for needle in [
            "rig 700",
            "\"front\"",
            "raw",
            "1280x720",
            "f 1000.25 px",
            "0.1200 m",
            ">= 0.5",
            "rectified 3 on the host, 41 on the GPU",
        ] {
            assert!(out.contains(needle), "{needle} in {out}");
        }
    }

    #[test]
    fn the_engines_line_names_the_default_and_the_answers() {
        let mut out = String::new();
        engines(
            &mut out,
            &EnginesStatus {
                served: vec!["s2m2".into(), "classical".into()],
                default: "s2m2".into(),
                network_answers: 4,
                classical_answers: 3,
                fallback_answers: 1,
            },
        );
        assert!(
            out.contains("s2m2 (default), classical")
                && out.contains("4 by the network")
                && out.contains("3 classical (1 as deadline fallbacks)"),
            "{out}"
        );
        let mut out = String::new();
        engines(
            &mut out,
            &EnginesStatus {
                served: vec!["classical".into()],
                default: "classical".into(),
                ..EnginesStatus::default()
            },
        );
        assert!(out.contains("engines     classical (default);"), "{out}");
        let mut out = String::new();
        engines(&mut out, &EnginesStatus::default());
        assert!(out.contains("s2m2"), "{out}");
    }
}
