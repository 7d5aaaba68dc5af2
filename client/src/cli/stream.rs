//! `s2m2 stream`: replay image pairs to the daemon as a camera would, at a
//! fixed frame rate, and report the achieved rate, latency and drops.
//!
//! A camera does not wait: every 1/fps a frame is due. If the client already
//! has as many frames in flight as it may (`--in-flight`), the due frame is
//! skipped (counted as "skipped"); the daemon's queue policy may drop frames
//! too (counted as "dropped").
//!
//! With `--publish NAME` the pairs go to the camera stream `NAME` instead
//! (publish-subscribe): each due frame is published and nothing is awaited;
//! `s2m2 watch NAME` reads the results.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use s2m2_client::{DepthSubscriber, Pending, StreamPublisher, SubmitOptions, WaitError};
use s2m2_core::image_io::{self, RgbImage};
use s2m2_schemas::{PixelFormat, Status};

use super::{DaemonArgs, Outcome, emit, nearest_rank};

#[derive(Debug, Args)]
pub struct StreamArgs {
    #[command(flatten)]
    daemon: DaemonArgs,
    /// Folder of left images (PNG, JPEG, PNM), taken in name order.
    #[arg(long, value_name = "A")]
    left_dir: PathBuf,
    /// Folder of right images, paired with the left ones in name order.
    #[arg(long, value_name = "B")]
    right_dir: PathBuf,
    /// Frames per second to send.
    #[arg(long, value_name = "N")]
    fps: f64,
    /// Start over after the last pair (stop with --frames or Ctrl-C).
    #[arg(long = "loop")]
    repeat: bool,
    /// Stop after sending this many frames.
    #[arg(long, value_name = "N")]
    frames: Option<u64>,
    /// Frames in flight at once (at most the daemon's in_flight_per_client).
    #[arg(long, value_name = "N", default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=8))]
    in_flight: u32,
    /// Refinement iterations (default: the daemon's).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u8).range(0..=3))]
    iters: Option<u8>,
    /// Give each frame one frame period (1/fps) as its deadline: a frame
    /// whose computation has not started by then is answered `expired`.
    #[arg(long)]
    frame_deadline: bool,
    /// With --frame-deadline: when the network cannot meet the deadline,
    /// answer with the classical engine instead of `expired`.
    #[arg(long, requires = "frame_deadline")]
    fallback: bool,
    /// Results as one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Publish the frames on this camera stream (a `[[stream]]` of the
    /// daemon's config) instead of sending requests.
    #[arg(long, value_name = "NAME")]
    publish: Option<String>,
    /// With --publish: after the last frame, wait up to this many seconds
    /// for the daemon to publish its result before exiting (a publisher
    /// that exits takes the frames the daemon has not yet taken with it).
    #[arg(long, value_name = "S", default_value_t = 30.0)]
    linger: f64,
}

fn images_in(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let ext = p
                .extension()
                .map(|e| e.to_string_lossy().to_ascii_lowercase());
            matches!(
                ext.as_deref(),
                Some("png" | "jpg" | "jpeg" | "ppm" | "pgm" | "pnm")
            )
        })
        .collect();
    files.sort();
    Ok(files)
}

/// Latency statistics of a run.
fn summary(latencies: &mut [u64]) -> [f64; 4] {
    if latencies.is_empty() {
        return [0.0; 4];
    }
    latencies.sort_unstable();
    let rank = |p: f64| nearest_rank(latencies, p) as f64 / 1e6;
    [rank(0.5), rank(0.9), rank(0.99), rank(1.0)]
}

pub fn run(args: StreamArgs) -> anyhow::Result<Outcome> {
    if !(args.fps.is_finite() && args.fps > 0.0 && args.fps <= 10_000.0) {
        bail!(
            "--fps must be a positive rate up to 10000, not {}",
            args.fps
        );
    }
    let (lefts, rights) = (images_in(&args.left_dir)?, images_in(&args.right_dir)?);
    if lefts.is_empty() {
        bail!("no images in {}", args.left_dir.display());
    }
    if lefts.len() != rights.len() {
        bail!(
            "{} has {} images but {} has {}",
            args.left_dir.display(),
            lefts.len(),
            args.right_dir.display(),
            rights.len()
        );
    }
    let pairs: Vec<(RgbImage, RgbImage)> = lefts
        .iter()
        .zip(&rights)
        .map(|(l, r)| -> anyhow::Result<_> {
            let li =
                image_io::read_rgb(l).with_context(|| format!("cannot read {}", l.display()))?;
            let ri =
                image_io::read_rgb(r).with_context(|| format!("cannot read {}", r.display()))?;
            if (li.width, li.height) != (ri.width, ri.height) {
                bail!("{} and {} differ in size", l.display(), r.display());
            }
            Ok((li, ri))
        })
        .collect::<anyhow::Result<_>>()?;
    let total = match (args.frames, args.repeat) {
        (Some(n), _) => n,
        (None, true) => u64::MAX,
        (None, false) => pairs.len() as u64,
    };

    let period = Duration::from_secs_f64(1.0 / args.fps);
    let options = SubmitOptions {
        iterations: args.iters,
        deadline: args.frame_deadline.then_some(period),
        fallback: args.fallback,
        ..SubmitOptions::default()
    };
    if let Some(name) = &args.publish {
        return publish(&args, name, &pairs, total, period, &options);
    }
    let client = args.daemon.connect()?;
    let mut in_flight: Vec<Pending<'_>> = Vec::new();
    let (mut sent, mut skipped, mut ok, mut dropped, mut other) = (0u64, 0u64, 0u64, 0u64, 0u64);
    let mut latencies = Vec::new();
    let started = Instant::now();
    let mut next_due = started;
    let mut due = 0u64;
    while due < total || !in_flight.is_empty() {
        let now = Instant::now();
        if due < total && now >= next_due {
            if in_flight.len() < args.in_flight as usize {
                let (l, r) = &pairs[(due % pairs.len() as u64) as usize];
                let (w, h) = (u32::try_from(l.width)?, u32::try_from(l.height)?);
                in_flight.push(client.submit_copy(
                    &l.data,
                    &r.data,
                    w,
                    h,
                    PixelFormat::Rgb8,
                    &options,
                )?);
                sent += 1;
            } else {
                skipped += 1;
            }
            due += 1;
            next_due += period;
            continue;
        }
        // Collect whatever has arrived.
        let mut i = 0;
        while i < in_flight.len() {
            match in_flight[i].try_receive() {
                Ok(Some(result)) => {
                    ok += 1;
                    latencies.push(result.round_trip().as_nanos() as u64);
                    in_flight.swap_remove(i);
                }
                Ok(None) => i += 1,
                Err(WaitError::Rejected {
                    status: Status::Dropped,
                    ..
                }) => {
                    dropped += 1;
                    in_flight.swap_remove(i);
                }
                Err(WaitError::Rejected { .. }) => {
                    other += 1;
                    in_flight.swap_remove(i);
                }
                Err(e) => return Err(e).context("receiving a result"),
            }
        }
        let until_due = if due < total {
            next_due.saturating_duration_since(Instant::now())
        } else {
            Duration::from_millis(100)
        };
        if !until_due.is_zero() {
            client.wait_for_event(until_due.min(Duration::from_millis(100)))?;
        }
    }
    let wall = started.elapsed().as_secs_f64();
    let [p50, p90, p99, max] = summary(&mut latencies);
    if args.json {
        let v = serde_json::json!({
            "requested_fps": args.fps, "achieved_fps": ok as f64 / wall, "sent": sent, "ok": ok,
            "dropped": dropped, "skipped": skipped, "other": other, "wall_s": wall,
            "latency_ms": {"p50": p50, "p90": p90, "p99": p99, "max": max},
        });
        emit(&format!("{v}\n"))?;
    } else {
        emit(&format!(
            "{sent} frame(s) sent in {wall:.2} s at {:.2} fps requested: {ok} ok ({:.2} fps achieved), \
             {dropped} dropped by the daemon, {skipped} skipped (in flight full), {other} other\n\
             latency ms: p50 {p50:.1}, p90 {p90:.1}, p99 {p99:.1}, max {max:.1}\n",
            args.fps,
            ok as f64 / wall
        ))?;
    }
    Ok(Outcome::Success)
}

/// `--publish`: every due frame is loaned on the stream, written in place
/// and published; the camera never waits for results.
fn publish(
    args: &StreamArgs,
    name: &str,
    pairs: &[(RgbImage, RgbImage)],
    total: u64,
    period: Duration,
    options: &SubmitOptions,
) -> anyhow::Result<Outcome> {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    if !(args.linger.is_finite() && args.linger >= 0.0) {
        bail!(
            "--linger must be a number of seconds ≥ 0, not {}",
            args.linger
        );
    }
    let mut camera = StreamPublisher::open(&args.daemon.options(), name)
        .with_context(|| format!("cannot open stream {name:?}"))?;
    if !camera.daemon_present() {
        eprintln!("no daemon subscribes to stream {name:?} yet: frames published now are lost");
    }
    // To see the last frame's result before leaving (None: not served).
    let results = DepthSubscriber::open(&args.daemon.options(), name).ok();
    let started = Instant::now();
    let mut next_due = started;
    let mut published = 0u64;
    let mut last_sequence = 0;
    while published < total {
        let wait = next_due.saturating_duration_since(Instant::now());
        if !wait.is_zero() {
            std::thread::sleep(wait);
        }
        let (l, r) = &pairs[(published % pairs.len() as u64) as usize];
        let (w, h) = (u32::try_from(l.width)?, u32::try_from(l.height)?);
        let mut frame = camera.loan_frame(w, h, PixelFormat::Rgb8)?;
        let (a, b) = frame.images_mut();
        a.copy_from_slice(&l.data);
        b.copy_from_slice(&r.data);
        last_sequence = frame.publish(options)?;
        published += 1;
        next_due += period;
    }
    let wall = started.elapsed().as_secs_f64();
    let mut last_answered = false;
    if let Some(sub) = &results {
        let until = Instant::now() + Duration::from_secs_f64(args.linger);
        while !last_answered {
            let left = until.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            last_answered = match sub.next(left) {
                Ok(r) => r.header().request_id == last_sequence,
                Err(WaitError::Rejected { request_id, .. }) => request_id == last_sequence,
                Err(WaitError::Timeout(_)) => false,
                Err(e) => return Err(e).context("waiting for the last frame's result"),
            };
        }
        if !last_answered {
            eprintln!(
                "the daemon published no result for frame {last_sequence} within {} s",
                args.linger
            );
        }
    }
    if args.json {
        let v = serde_json::json!({
            "stream": name, "requested_fps": args.fps, "published": published,
            "last_answered": last_answered,
            "achieved_fps": published as f64 / wall.max(1e-9), "wall_s": wall,
        });
        emit(&format!("{v}\n"))?;
    } else {
        emit(&format!(
            "{published} frame(s) published on stream {name:?} in {wall:.2} s ({:.2} fps)\n",
            published as f64 / wall.max(1e-9)
        ))?;
    }
    Ok(Outcome::Success)
}
