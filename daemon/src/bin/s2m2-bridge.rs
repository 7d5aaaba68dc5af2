//! `s2m2-bridge`: serves a local `s2m2d` to other hosts over Zenoh.
//!
//! Listens (or connects) only where told: with no endpoint it refuses to
//! start. Exit status: 0 after SIGINT or SIGTERM, 2 when it cannot start.

use std::io::Write;
use std::process::ExitCode;

use clap::Parser;
use s2m2_client::ClientOptions;
use s2m2_daemon::bridge::{BridgeOptions, DEFAULT_MAX_REQUEST_BYTES, run};
use s2m2_schemas::PlaneEncoding;
use tracing_subscriber::EnvFilter;

/// Serves the local s2m2 depth service to other hosts over Zenoh: depth
/// queries, and the configured camera streams' results.
#[derive(Debug, Parser)]
#[command(name = "s2m2-bridge", version)]
struct Args {
    /// Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable).
    /// Nothing listens unless given.
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
    /// Zenoh endpoint (router or peer) to connect to (repeatable).
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// Find peers by multicast scouting as well (off: only the endpoints given).
    #[arg(long)]
    scouting: bool,
    /// A daemon stream whose results are republished (repeatable).
    /// Default: every stream the daemon serves when the bridge connects.
    #[arg(long, value_name = "NAME", conflicts_with = "no_streams")]
    stream: Vec<String>,
    /// Republish no stream (queries only).
    #[arg(long)]
    no_streams: bool,
    /// How the streams' planes travel: f32 (exact) or f16 (half the bytes,
    /// relative error ≤ 2^-11). Remote queries choose their own.
    #[arg(long, value_name = "ENC", default_value = "f32")]
    stream_encoding: PlaneEncoding,
    /// Remote requests kept in flight at the daemon at once (at most the
    /// daemon's in_flight_per_client).
    #[arg(long, value_name = "N", default_value_t = 2)]
    max_in_flight: usize,
    /// Largest remote request accepted, bytes.
    #[arg(long, value_name = "BYTES", default_value_t = DEFAULT_MAX_REQUEST_BYTES)]
    max_request_bytes: usize,
    /// Base of the daemon's service names (default: S2M2_SERVICE or s2m2).
    #[arg(long, value_name = "NAME")]
    service_name: Option<String>,
    /// The daemon's iceoryx2 prefix (default: S2M2_IPC_PREFIX or the default).
    #[arg(long, value_name = "PREFIX")]
    ipc_prefix: Option<String>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    // Fails only when a subscriber is already installed, which main never does.
    let _ = s2m2_daemon::logging::init(
        EnvFilter::try_from_env("S2M2_LOG").unwrap_or_else(|_| EnvFilter::new("info")),
        s2m2_daemon::logging::LogStyle::detect(),
    );
    let mut daemon = ClientOptions::default();
    if let Some(s) = args.service_name {
        daemon.service = s;
    }
    if let Some(p) = args.ipc_prefix {
        daemon.ipc_prefix = p;
    }
    let options = BridgeOptions {
        listen: args.listen,
        connect: args.connect,
        scouting: args.scouting,
        daemon,
        streams: if args.no_streams {
            Some(Vec::new())
        } else if args.stream.is_empty() {
            None
        } else {
            Some(args.stream)
        },
        stream_encoding: args.stream_encoding,
        max_in_flight: args.max_in_flight,
        max_request_bytes: args.max_request_bytes,
    };
    let ready = || {
        // One line on stdout when serving, for scripts and tests to wait on.
        let mut out = std::io::stdout();
        let _ = writeln!(out, "s2m2-bridge: ready");
        let _ = out.flush();
    };
    match run(&options, ready) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("s2m2-bridge: {e}");
            ExitCode::from(2)
        }
    }
}
