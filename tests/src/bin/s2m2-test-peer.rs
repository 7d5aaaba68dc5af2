//! A client process for the daemon tests.
//!
//! * `s2m2-test-peer hold PREFIX N` — submits N requests, prints `READY`, then
//!   sleeps (to be killed with requests in flight).
//! * `s2m2-test-peer loop PREFIX COUNT TIMEOUT_MS` — one request after another
//!   on one connection, printing `ok ID` or `err WHAT` per request, until COUNT
//!   requests succeeded. Connects once: it must survive daemon restarts.

use std::io::Write;
use std::time::Duration;

use s2m2_client::{Client, ClientOptions, SubmitOptions};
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
            eprintln!("usage: s2m2-test-peer hold PREFIX N | loop PREFIX COUNT TIMEOUT_MS");
            std::process::exit(2);
        }
    };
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
            std::thread::sleep(Duration::from_secs(600));
            drop(pending);
        }
        "loop" => {
            let (count, timeout) = (num(3), Duration::from_millis(num(4)));
            let mut ok = 0;
            while ok < count {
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
                            say(&format!("ok {}", r.header().request_id));
                        }
                        Err(e) => say(&format!("err wait {e}")),
                    },
                    Err(e) => {
                        say(&format!("err submit {e}"));
                        std::thread::sleep(Duration::from_millis(100));
                    }
                }
            }
        }
        other => {
            eprintln!("unknown mode {other}");
            std::process::exit(2);
        }
    }
}
