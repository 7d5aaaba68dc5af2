//! A client process for the daemon tests.
//!
//! * `s2m2-test-peer hold PREFIX N` — submits N requests, prints `READY`, then
//!   waits to be killed with requests in flight.
//! * `s2m2-test-peer idle PREFIX` — connects, prints `READY`, and waits to be
//!   killed without sending anything.
//! * `s2m2-test-peer loop PREFIX COUNT TIMEOUT_MS [stdin]` — one request after
//!   another on one connection, printing `ok ID HASH` (a hash of the answer's
//!   planes) or `err WHAT` per request, until COUNT requests succeeded (or,
//!   with `stdin`, until its stdin closes; it then prints `done`). Connects
//!   once: it must survive daemon restarts.
//!
//! Misbehaving clients, for the security tests (`tests/security.rs`):
//!
//! * `s2m2-test-peer flood PREFIX` — sends frames back to back without
//!   waiting for answers; when its in-flight allowance is used up it drops
//!   its oldest request and sends again. Prints `READY` after its first
//!   frame, then `sent N` every 100 frames, until killed.
//! * `s2m2-test-peer hog PREFIX N` — sends N frames with a preview, keeps
//!   every answer it gets (never releases the daemon's responses), then
//!   loans one more request and never sends it. Prints `READY ANSWERS`, then
//!   sleeps until killed.
//! * `s2m2-test-peer listen PREFIX NAME` — no client: a listener of its own on
//!   the daemon's response event, under a port name NAME chosen by the caller
//!   (another client's, to impersonate it). Prints `READY`; for each line
//!   `count` on stdin it prints `woken N`, the wake-ups received so far.
//! * `s2m2-test-peer snoop PREFIX PATH...` — tries to open each PATH for
//!   reading and writing, then to connect as a client; prints `open PATH`,
//!   `denied PATH: ERROR` and `connect ok` or `connect err: ERROR`.
//!
//! Across hosts (`tests/remote.rs`):
//!
//! * `s2m2-test-peer remote-hold PREFIX ENDPOINT` — connects to the bridge
//!   at ENDPOINT (PREFIX unused), sends one frame, prints `READY ID`, then
//!   waits to be killed with the request in flight.

use std::collections::VecDeque;
use std::io::{BufRead, Write};
use std::time::Duration;

use s2m2_client::{Answer, Client, ClientOptions, SubmitError, SubmitOptions};
use s2m2_schemas::PixelFormat;

const W: u32 = 96;
const H: u32 = 64;

fn image(shift: usize) -> Vec<u8> {
    (0..(W * H) as usize * 3)
        .map(|i| (((i / 3 + shift) * 7 + i % 3 * 50) % 251) as u8)
        .collect()
}

fn say(line: &str) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}");
    let _ = out.flush();
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (mode, prefix) = match (args.get(1), args.get(2)) {
        (Some(m), Some(p)) => (m.as_str(), p.clone()),
        _ => {
            eprintln!(
                "usage: s2m2-test-peer idle PREFIX | hold PREFIX N | loop PREFIX COUNT \
                 TIMEOUT_MS [stdin] | flood PREFIX | hog PREFIX N | listen PREFIX NAME | snoop \
                 PREFIX PATH..."
            );
            std::process::exit(2);
        }
    };
    match mode {
        "listen" => {
            let name = args.get(3).map_or("", String::as_str);
            if let Err(e) = listen(&prefix, name) {
                say(&format!("err listen {e}"));
                std::process::exit(1);
            }
            return;
        }
        "snoop" => {
            snoop(&prefix, &args[3..]);
            return;
        }
        "remote-hold" => {
            remote_hold(args.get(3).map_or("", String::as_str));
            return;
        }
        _ => {}
    }
    let num = |i: usize| args.get(i).and_then(|s| s.parse::<u64>().ok()).unwrap_or(1);
    let options = ClientOptions {
        ipc_prefix: prefix,
        ..ClientOptions::default()
    };
    let client = match Client::connect(&options) {
        Ok(c) => c,
        Err(e) => {
            say(&format!("err connect {e}"));
            std::process::exit(1);
        }
    };
    let (left, right) = (image(3), image(0));
    match mode {
        "hold" => {
            let mut pending = Vec::new();
            for _ in 0..num(3) {
                match client.submit_copy(
                    &left,
                    &right,
                    W,
                    H,
                    PixelFormat::Rgb8,
                    &SubmitOptions::default(),
                ) {
                    Ok(p) => pending.push(p),
                    Err(e) => say(&format!("err submit {e}")),
                }
            }
            say("READY");
            wait_to_be_killed();
            drop(pending);
        }
        "idle" => {
            say("READY");
            wait_to_be_killed();
        }
        "loop" => {
            let (count, timeout) = (num(3), Duration::from_millis(num(4)));
            let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            if args.get(5).is_some_and(|a| a == "stdin") {
                let stop = std::sync::Arc::clone(&stop);
                std::thread::spawn(move || {
                    let _ = std::io::copy(&mut std::io::stdin().lock(), &mut std::io::sink());
                    stop.store(true, std::sync::atomic::Ordering::SeqCst);
                });
            }
            let mut ok = 0;
            while ok < count && !stop.load(std::sync::atomic::Ordering::SeqCst) {
                match client.submit_copy(
                    &left,
                    &right,
                    W,
                    H,
                    PixelFormat::Rgb8,
                    &SubmitOptions::default(),
                ) {
                    Ok(p) => match p.wait(timeout) {
                        Ok(r) => {
                            ok += 1;
                            say(&format!(
                                "ok {} {:016x}",
                                r.header().request_id,
                                r.fingerprint()
                            ));
                        }
                        Err(e) => say(&format!("err wait {e}")),
                    },
                    Err(e) => {
                        say(&format!("err submit {e}"));
                        std::thread::sleep(Duration::from_millis(100));
                    }
                }
            }
            say("done");
        }
        "flood" => {
            let mut pending = VecDeque::new();
            let mut sent = 0u64;
            loop {
                match client.submit_copy(
                    &left,
                    &right,
                    W,
                    H,
                    PixelFormat::Rgb8,
                    &SubmitOptions::default(),
                ) {
                    Ok(p) => {
                        pending.push_back(p);
                        sent += 1;
                        if sent == 1 {
                            say("READY");
                        }
                        if sent % 100 == 0 {
                            say(&format!("sent {sent}"));
                        }
                    }
                    // The allowance is used up: give up the oldest and go on.
                    Err(SubmitError::TooManyInFlight) => {
                        pending.pop_front();
                    }
                    Err(e) => {
                        say(&format!("err submit {e}"));
                        pending.pop_front();
                    }
                }
            }
        }
        "hog" => {
            let options = SubmitOptions {
                preview: Some(2),
                ..SubmitOptions::default()
            };
            let mut pending = Vec::new();
            for _ in 0..num(3) {
                match client.submit_copy(&left, &right, W, H, PixelFormat::Rgb8, &options) {
                    Ok(p) => pending.push(p),
                    Err(e) => say(&format!("err submit {e}")),
                }
            }
            let mut held = Vec::new();
            for p in &pending {
                loop {
                    match p.next(Duration::from_secs(120)) {
                        Ok(Answer::Preview(r)) => held.push(r),
                        Ok(Answer::Final(r)) => {
                            held.push(r);
                            break;
                        }
                        Err(e) => {
                            say(&format!("err wait {e}"));
                            break;
                        }
                    }
                }
            }
            // A request loaned and never sent.
            let unsent = client.loan_frame(W, H, PixelFormat::Rgb8);
            if let Err(e) = &unsent {
                say(&format!("err loan {e}"));
            }
            say(&format!("READY {}", held.len()));
            wait_to_be_killed();
            drop((unsent, held, pending));
        }
        other => {
            eprintln!("unknown mode {other}");
            std::process::exit(2);
        }
    }
}

/// Parks until the test kills this process.
fn wait_to_be_killed() {
    loop {
        std::thread::park();
    }
}

/// A listener named `name` on the daemon's response event, as a client's
/// would be; answers `count` lines on stdin with the wake-ups received.
fn listen(prefix: &str, name: &str) -> Result<(), String> {
    use iceoryx2::prelude::*;
    let dbg = |e: &dyn std::fmt::Debug| format!("{e:?}");
    let config = s2m2_schemas::iceoryx2_config(prefix).map_err(|e| e.to_string())?;
    let node = NodeBuilder::new()
        .config(&config)
        .create::<ipc::Service>()
        .map_err(|e| dbg(&e))?;
    let service_name =
        s2m2_schemas::response_event_service_name(s2m2_schemas::DEFAULT_SERVICE_BASE);
    let service = node
        .service_builder(&ServiceName::new(&service_name).map_err(|e| dbg(&e))?)
        .event()
        .open()
        .map_err(|e| dbg(&e))?;
    let listener = service
        .listener_builder()
        .name(&PortName::new(name).map_err(|e| dbg(&e))?)
        .create()
        .map_err(|e| dbg(&e))?;
    say("READY");
    let mut woken = 0u64;
    for line in std::io::stdin().lock().lines().map_while(Result::ok) {
        if line.trim() == "count" {
            listener.try_wait(|_| woken += 1).map_err(|e| dbg(&e))?;
            say(&format!("woken {woken}"));
        }
    }
    Ok(())
}

/// Tries to open every path for reading and writing, then to connect.
fn snoop(prefix: &str, paths: &[String]) {
    for path in paths {
        match std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
        {
            Ok(_) => say(&format!("open {path}")),
            Err(e) => match std::fs::File::open(path) {
                Ok(_) => say(&format!("open {path} (read only; read-write: {e})")),
                Err(e) => say(&format!("denied {path}: {e}")),
            },
        }
    }
    let options = ClientOptions {
        ipc_prefix: prefix.to_owned(),
        ..ClientOptions::default()
    };
    match Client::connect(&options) {
        Ok(_) => say("connect ok"),
        Err(e) => say(&format!("connect err: {e}")),
    }
}

fn remote_hold(endpoint: &str) {
    let options = s2m2_client::RemoteOptions::new(endpoint);
    let client = match s2m2_client::RemoteClient::connect(&options) {
        Ok(c) => c,
        Err(e) => {
            say(&format!("err connect {e}"));
            std::process::exit(1);
        }
    };
    let (left, right) = (image(3), image(0));
    match client.submit_copy(
        &left,
        &right,
        W,
        H,
        PixelFormat::Rgb8,
        &SubmitOptions::default(),
    ) {
        Ok(p) => {
            say(&format!("READY {}", p.request_id()));
            wait_to_be_killed();
            drop(p);
        }
        Err(e) => {
            say(&format!("err submit {e}"));
            std::process::exit(1);
        }
    }
}
