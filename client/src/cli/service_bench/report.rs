//! `s2m2 bench --report DIR`: HDR histograms of the round trip (all clients
//! and each client) and of every stage, each written as HdrHistogram's
//! "percentile distribution" text (`.hgrm`, values in ms), a `summary.json`
//! naming every file with each histogram's count and p50/p90/p99/max, and
//! the plots of [`super::plots`].

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use hdrhistogram::Histogram;
use s2m2_schemas::Stage;

use super::{Sample, WorkerReport, plots};

/// Significant digits of every histogram (and decimals of its text).
const SIGFIG: u8 = 3;
/// Quantile steps per halving of the distance to 100 %: the default of
/// HdrHistogram's `outputPercentileDistribution`, which its plotter expects.
const TICKS_PER_HALF: u32 = 5;
const NS_PER_MS: f64 = 1e6;

/// A quantity read off a sample; `None` where a sample has none (a frame
/// answered without a preview).
pub(super) type Part = (String, Box<dyn Fn(&Sample) -> Option<u64>>);

/// The parts of a request that follow one another: the client's fill, the
/// queue wait, the upload, each network stage and the download.
pub(super) fn sequential_parts() -> Vec<Part> {
    let mut parts: Vec<Part> = vec![
        ("fill".into(), Box::new(|s: &Sample| Some(s.fill_ns))),
        ("queue_wait".into(), Box::new(|s: &Sample| Some(s.queue_ns))),
        ("upload".into(), Box::new(|s: &Sample| Some(s.upload_ns))),
    ];
    // The spare slot is always 0, as in the summary tables.
    for stage in Stage::ALL.into_iter().filter(|s| *s != Stage::Spare) {
        parts.push((
            stage.name().into(),
            Box::new(move |s: &Sample| Some(s.stages_ns[stage.index()])),
        ));
    }
    parts.push((
        "download".into(),
        Box::new(|s: &Sample| Some(s.download_ns)),
    ));
    parts
}

/// The stage histograms: the sequential parts, the daemon total and the
/// time to the preview.
fn stage_metrics() -> Vec<Part> {
    let mut parts = sequential_parts();
    parts.push((
        "daemon_total".into(),
        Box::new(|s: &Sample| Some(s.daemon_total_ns)),
    ));
    parts.push(("preview".into(), Box::new(|s: &Sample| s.preview_ns)));
    parts
}

/// A histogram (ns, auto-resizing) of `values`.
fn histogram(values: impl IntoIterator<Item = u64>) -> anyhow::Result<Histogram<u64>> {
    let mut h = Histogram::<u64>::new(SIGFIG).context("cannot create a histogram")?;
    for v in values {
        h.record(v)
            .with_context(|| format!("cannot record {v} ns in a histogram"))?;
    }
    Ok(h)
}

fn ms(ns: u64) -> f64 {
    ns as f64 / NS_PER_MS
}

/// HdrHistogram's percentile distribution text, values in ms: the layout
/// of Java's `outputPercentileDistribution(out, 5, 1e6)`, which
/// HdrHistogram's plotter and most tools read.
pub(super) fn percentile_text(h: &Histogram<u64>) -> String {
    let d = usize::from(SIGFIG);
    let mut out = format!(
        "{:>12} {:>14} {:>10} {:>14}\n\n",
        "Value", "Percentile", "TotalCount", "1/(1-Percentile)"
    );
    let mut total = 0u64;
    for v in h.iter_quantiles(TICKS_PER_HALF) {
        total += v.count_since_last_iteration();
        let (value, q) = (ms(v.value_iterated_to()), v.quantile_iterated_to());
        if q < 1.0 {
            let _ = writeln!(
                out,
                "{value:12.d$} {q:2.12} {total:10} {:14.2}",
                1.0 / (1.0 - q)
            );
        } else {
            let _ = writeln!(out, "{value:12.d$} {q:2.12} {total:10}");
        }
    }
    let (mean, stdev) = (h.mean() / NS_PER_MS, h.stdev() / NS_PER_MS);
    let _ = writeln!(
        out,
        "#[Mean    = {mean:12.d$}, StdDeviation   = {stdev:12.d$}]"
    );
    let _ = writeln!(
        out,
        "#[Max     = {:12.d$}, Total count    = {:12}]",
        ms(h.max()),
        h.len()
    );
    let _ = writeln!(
        out,
        "#[Buckets = {:12}, SubBuckets     = {:12}]",
        h.buckets(),
        h.distinct_values()
    );
    out
}

/// One histogram of the report and the file it goes to.
struct Entry {
    name: String,
    file: String,
    histogram: Histogram<u64>,
}

impl Entry {
    fn new(
        name: String,
        file: String,
        values: impl IntoIterator<Item = u64>,
    ) -> anyhow::Result<Self> {
        Ok(Self {
            name,
            file,
            histogram: histogram(values)?,
        })
    }

    fn summary(&self) -> serde_json::Value {
        let h = &self.histogram;
        let at = |q: f64| ms(h.value_at_quantile(q));
        serde_json::json!({
            "name": self.name,
            "file": self.file,
            "count": h.len(),
            "p50_ms": at(0.50),
            "p90_ms": at(0.90),
            "p99_ms": at(0.99),
            "max_ms": ms(h.max()),
            "mean_ms": h.mean() / NS_PER_MS,
        })
    }
}

/// Characters other than `[A-Za-z0-9._-]` become `_` (client names are
/// `c<pid>-<n>`; this only guards the file name).
fn file_safe(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "._-".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// The round trip overall, per client, and per stage (the preview only when
/// previews came).
fn entries(reports: &[WorkerReport]) -> anyhow::Result<Vec<Entry>> {
    let all = || reports.iter().flat_map(|r| &r.samples);
    let mut out = vec![Entry::new(
        "round_trip".into(),
        "round_trip.hgrm".into(),
        all().map(|s| s.round_trip_ns),
    )?];
    for r in reports {
        out.push(Entry::new(
            format!("client {}", r.client),
            format!("client-{}.hgrm", file_safe(&r.client)),
            r.samples.iter().map(|s| s.round_trip_ns),
        )?);
    }
    for (name, get) in stage_metrics() {
        let values: Vec<u64> = all().filter_map(get).collect();
        if name == "preview" && values.is_empty() {
            continue;
        }
        let file = format!("stage-{name}.hgrm");
        out.push(Entry::new(format!("stage {name}"), file, values)?);
    }
    Ok(out)
}

/// What a report wrote.
#[derive(Debug)]
pub(super) struct Written {
    dir: PathBuf,
    /// File names in `dir`, summary.json last.
    files: Vec<String>,
}

impl Written {
    /// The folder and its files, one a line, for the end of the output.
    pub(super) fn listing(&self) -> String {
        let mut out = format!("report: {}\n", self.dir.display());
        for f in &self.files {
            let _ = writeln!(out, "  {f}");
        }
        out
    }
}

fn write_file(dir: &Path, name: &str, bytes: &[u8]) -> anyhow::Result<()> {
    let path = dir.join(name);
    std::fs::write(&path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

/// Writes the report of `reports` into `dir` (created with its parents).
/// `large` is the large frames' size of a `--mix` run (it adds mix.png).
pub(super) fn write(
    dir: &Path,
    reports: &[WorkerReport],
    large: Option<(usize, usize)>,
) -> anyhow::Result<Written> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the report folder {}", dir.display()))?;
    let entries = entries(reports)?;
    let mut files = Vec::new();
    for e in &entries {
        write_file(dir, &e.file, percentile_text(&e.histogram).as_bytes())?;
        files.push(e.file.clone());
    }
    files.extend(plots::write_all(dir, reports, large)?);
    let summary = serde_json::json!({
        "files": files,
        "histograms": entries.iter().map(Entry::summary).collect::<Vec<_>>(),
    });
    write_file(dir, "summary.json", format!("{summary:#}\n").as_bytes())?;
    files.push("summary.json".into());
    Ok(Written {
        dir: dir.to_path_buf(),
        files,
    })
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// A sample of `ms` milliseconds round trip, submitted at `at_ms`.
    pub(crate) fn sample(ms: u64, at_ms: u64) -> Sample {
        let ns = ms * 1_000_000;
        let mut stages_ns = [0; s2m2_schemas::STAGE_COUNT];
        stages_ns[0] = ns / 4;
        stages_ns[2] = ns / 4;
        Sample {
            round_trip_ns: ns,
            fill_ns: ns / 10,
            queue_ns: ns / 8,
            upload_ns: ns / 16,
            stages_ns,
            download_ns: ns / 16,
            daemon_total_ns: ns * 3 / 4,
            preview_ns: None,
            submitted_ns: 5_000_000_000 + at_ms * 1_000_000,
        }
    }

    /// Two clients of 64x48, the second slower, and one 160x120 client.
    pub(crate) fn reports() -> Vec<WorkerReport> {
        let client = |name: &str, w, h, samples: Vec<Sample>| WorkerReport {
            client: name.into(),
            width: w,
            height: h,
            samples,
            warmup_ns: vec![(5_000_000_000, 5_020_000_000)],
            failures: Vec::new(),
            wall_ns: 1_000_000_000,
        };
        let series = |base: u64, n: u64| (0..n).map(|i| sample(base + i % 7, i * 30)).collect();
        vec![
            client("c1-0", 64, 48, series(3, 30)),
            client("c1-1", 64, 48, series(9, 25)),
            client("c2-0", 160, 120, series(200, 4)),
        ]
    }

    /// (value ms, percentile, total count) of each line of the text.
    fn rows(text: &str) -> Vec<(f64, f64, u64)> {
        text.lines()
            .skip(2)
            .take_while(|l| !l.starts_with('#'))
            .map(|l| {
                let f: Vec<&str> = l.split_whitespace().collect();
                (
                    f[0].parse().expect("value"),
                    f[1].parse().expect("percentile"),
                    f[2].parse().expect("count"),
                )
            })
            .collect()
    }

    #[test]
    fn percentile_text_counts_every_sample_and_rises() {
        let values: Vec<u64> = (1..=1000u64).map(|i| i * i * 1_000).collect();
        let h = histogram(values.iter().copied()).expect("histogram");
        let text = percentile_text(&h);
        assert!(text.starts_with("       Value     Percentile TotalCount 1/(1-Percentile)\n\n"));
        let rows = rows(&text);
        assert!(rows.len() > 10, "{text}");
        for w in rows.windows(2) {
            assert!(w[1].0 >= w[0].0, "values fall: {w:?}");
            assert!(w[1].1 >= w[0].1, "percentiles fall: {w:?}");
            assert!(w[1].2 >= w[0].2, "counts fall: {w:?}");
        }
        let last = rows.last().expect("rows");
        assert_eq!((last.1, last.2), (1.0, 1000));
        // 1000² µs = 1000 ms, within 3 significant digits.
        assert!((last.0 - 1000.0).abs() < 1.0, "{last:?}");
        assert!(text.contains("Total count    =         1000]"), "{text}");
        assert!(text.contains("#[Mean    = "), "{text}");
    }

    #[test]
    fn an_empty_histogram_has_a_zero_count() {
        let text = percentile_text(&histogram([]).expect("histogram"));
        assert!(rows(&text).is_empty());
        assert!(text.contains("Total count    =            0]"), "{text}");
    }

    #[test]
    fn the_report_writes_every_file_summary_json_names() {
        let dir = std::env::temp_dir().join(format!("s2m2-report-{}", std::process::id()));
        let nested = dir.join("a/b");
        let written = write(&nested, &reports(), Some((160, 120))).expect("report");
        let summary: serde_json::Value = serde_json::from_slice(
            &std::fs::read(nested.join("summary.json")).expect("summary.json"),
        )
        .expect("json");
        let files = summary["files"].as_array().expect("files");
        for f in files {
            let f = f.as_str().expect("name");
            assert!(nested.join(f).is_file(), "{f}");
            assert!(written.files.iter().any(|w| w == f));
        }
        for f in [
            "round_trip.hgrm",
            "client-c1-1.hgrm",
            "stage-features.hgrm",
            "mix.png",
        ] {
            assert!(files.iter().any(|v| v == f), "{f} missing");
        }
        assert!(!files.iter().any(|v| v == "stage-preview.hgrm"));
        let hist = summary["histograms"].as_array().expect("histograms");
        assert_eq!(hist[0]["count"], 59);
        assert_eq!(hist[1]["count"], 30);
        assert!(hist[0]["p99_ms"].as_f64() <= hist[0]["max_ms"].as_f64());
        assert!(written.listing().ends_with("  summary.json\n"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
