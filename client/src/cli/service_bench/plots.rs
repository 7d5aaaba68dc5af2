//! The PNG plots of `s2m2 bench --report`: drawn with plotters into an RGB
//! buffer and encoded by `image` (plotters' own encoder is not built).
//!
//! Times across the worker processes are on CLOCK_MONOTONIC (each sample's
//! `submitted_ns`), so that they share one time axis: seconds since the
//! run's first submit.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::Context;
use plotters::coord::Shift;
use plotters::coord::ranged1d::{SegmentValue, ValueFormatter};
use plotters::prelude::*;

use super::report::sequential_parts;
use super::{Sample, WorkerReport};

/// Width of every plot, in pixels: room for 64 clients' bars and a legend.
pub(super) const WIDTH: u32 = 1200;
/// Height of every plot, in pixels.
pub(super) const HEIGHT: u32 = 700;

/// The TTFs tried after `S2M2_FONT`, in order.
const FONT_PATHS: [&str; 5] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/noto/NotoSans-Regular.ttf",
];

/// The axis descriptions of the plots against time.
const SUBMITTED: &str = "submitted (s since the first submit)";
const ROUND_TRIP: &str = "round trip (ms)";

/// The font family every text of the plots uses.
const FAMILY: &str = "sans-serif";

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
/// A chart on a plot's area (`'b`: the pixel buffer's borrow).
type Chart<'a, 'b, X, Y> = ChartContext<'a, BitMapBackend<'b>, Cartesian2d<X, Y>>;

/// Registers a font for plotters' ab_glyph backend, once per process:
/// `S2M2_FONT`, then [`FONT_PATHS`]. False, after one warning, when none
/// loads: the plots are then drawn without any text.
fn text_available() -> bool {
    static FOUND: OnceLock<bool> = OnceLock::new();
    *FOUND.get_or_init(|| {
        let from_env = std::env::var_os("S2M2_FONT").map(PathBuf::from);
        let mut candidates = from_env
            .into_iter()
            .chain(FONT_PATHS.iter().map(PathBuf::from));
        let found = candidates.any(|p| register_font(&p));
        if !found {
            eprintln!(
                "warning: no font found for the report's plots (set S2M2_FONT to a .ttf file); \
                 they are drawn without captions or labels"
            );
        }
        found
    })
}

fn register_font(path: &Path) -> bool {
    let Ok(bytes) = std::fs::read(path) else {
        return false;
    };
    // plotters keeps a registered font for the life of the process; this
    // runs at most once per candidate file.
    let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
    plotters::style::register_font(FAMILY, FontStyle::Normal, bytes).is_ok()
}

/// Draws into a WIDTH×HEIGHT white RGB image.
fn render(draw: impl FnOnce(&Area) -> anyhow::Result<()>) -> anyhow::Result<image::RgbImage> {
    let mut buf = vec![0u8; WIDTH as usize * HEIGHT as usize * 3];
    {
        let area = BitMapBackend::with_buffer(&mut buf, (WIDTH, HEIGHT)).into_drawing_area();
        area.fill(&WHITE)?;
        draw(&area)?;
        area.present()?;
    }
    image::RgbImage::from_raw(WIDTH, HEIGHT, buf).context("the plot buffer has the wrong size")
}

/// Renders one plot and writes it as `dir/name` (PNG); returns `name`.
fn save(
    dir: &Path,
    name: &str,
    draw: impl FnOnce(&Area) -> anyhow::Result<()>,
) -> anyhow::Result<String> {
    let image = render(draw).with_context(|| format!("cannot draw {name}"))?;
    let path = dir.join(name);
    image
        .save_with_format(&path, image::ImageFormat::Png)
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(name.to_owned())
}

/// Writes latency_cdf.png, stages.png, latency_over_time.png and, for a
/// `--mix` run (`large`: the large frames' size), mix.png; returns their names.
pub(super) fn write_all(
    dir: &Path,
    reports: &[WorkerReport],
    large: Option<(usize, usize)>,
) -> anyhow::Result<Vec<String>> {
    let text = text_available();
    let clients = Clients::new(reports, large.is_some());
    let mut files = vec![
        save(dir, "latency_cdf.png", |a| latency_cdf(a, &clients, text))?,
        save(dir, "stages.png", |a| stages(a, &clients, text))?,
        save(dir, "latency_over_time.png", |a| {
            latency_over_time(a, &clients, text)
        })?,
    ];
    if let Some(size) = large {
        files.push(save(dir, "mix.png", |a| mix(a, &clients, size, text))?);
    }
    Ok(files)
}

/// The reports with their legend labels and the run's time origin.
struct Clients<'a> {
    reports: &'a [WorkerReport],
    labels: Vec<String>,
    /// CLOCK_MONOTONIC of the first submit (warm-up included), in ns.
    origin_ns: u64,
}

impl<'a> Clients<'a> {
    /// `sized`: label each client with its frame size (a mixed workload).
    fn new(reports: &'a [WorkerReport], sized: bool) -> Self {
        let labels = reports
            .iter()
            .map(|r| match sized {
                true => format!("{} ({}x{})", r.client, r.width, r.height),
                false => r.client.clone(),
            })
            .collect();
        let submits = reports.iter().flat_map(|r| {
            let warmups = r.warmup_ns.iter().map(|w| w.0);
            r.samples.iter().map(|s| s.submitted_ns).chain(warmups)
        });
        Clients {
            reports,
            labels,
            origin_ns: submits.min().unwrap_or(0),
        }
    }

    /// Seconds from the first submit to `ns`.
    fn seconds(&self, ns: u64) -> f64 {
        ns.saturating_sub(self.origin_ns) as f64 / 1e9
    }

    /// (submitted s, round trip ms) of each of a client's requests.
    fn over_time(&self, r: &WorkerReport) -> Vec<(f64, f64)> {
        r.samples
            .iter()
            .map(|s| (self.seconds(s.submitted_ns), ms(s.round_trip_ns)))
            .collect()
    }
}

fn ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

fn color(i: usize) -> RGBAColor {
    Palette99::pick(i).to_rgba()
}

/// A chart with a caption and label areas when there is text, none without.
fn builder<'a, 'b>(
    area: &'a Area<'b>,
    caption: &str,
    text: bool,
) -> ChartBuilder<'a, 'b, BitMapBackend<'b>> {
    let mut b = ChartBuilder::on(area);
    b.margin(24);
    if text {
        b.caption(caption, (FAMILY, 26))
            .x_label_area_size(50)
            .y_label_area_size(80);
    }
    b
}

/// A tick label: at most 3 decimals, no trailing zeros (log axes' ticks
/// carry float noise, and "100.0" beside "90.0" overlaps).
fn short(v: &f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" { "0".into() } else { s.into() }
}

/// A range for a linear axis from 0 that holds `max` (never empty).
fn upto(max: f64) -> std::ops::Range<f64> {
    let top = if max.is_finite() && max > 0.0 {
        max * 1.08
    } else {
        1.0
    };
    0.0..top
}

/// The legend, when there is text to write it with.
fn legend<'a, 'b: 'a, X, Y>(
    chart: &mut Chart<'a, 'b, X, Y>,
    position: SeriesLabelPosition,
    text: bool,
) -> anyhow::Result<()>
where
    X: Ranged,
    Y: Ranged,
{
    if text {
        chart
            .configure_series_labels()
            .position(position)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FAMILY, 15))
            .draw()?;
    }
    Ok(())
}

/// A legend mark: a short line.
fn line_mark(c: RGBAColor) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3))
}

/// A legend mark: a filled square.
fn box_mark(c: RGBAColor) -> impl Fn((i32, i32)) -> Rectangle<(i32, i32)> {
    move |(x, y)| Rectangle::new([(x, y - 6), (x + 14, y + 6)], c.filled())
}

/// The empirical CDF as a staircase: (value, fraction at or below it).
fn cdf(mut values_ms: Vec<f64>) -> Vec<(f64, f64)> {
    values_ms.sort_by(f64::total_cmp);
    let n = values_ms.len() as f64;
    let mut out = Vec::with_capacity(values_ms.len() * 2);
    for (i, v) in values_ms.into_iter().enumerate() {
        out.push((v, i as f64 / n));
        out.push((v, (i + 1) as f64 / n));
    }
    out
}

/// A positive range around every value (for a log axis; never empty).
fn positive_range(values: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (lo, hi) = values
        .filter(|v| v.is_finite() && *v > 0.0)
        .fold((f64::MAX, 0.0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if hi <= 0.0 {
        return 0.1..10.0;
    }
    lo / 1.2..hi * 1.2
}

/// latency_cdf.png: the round trip's CDF, one line per client.
fn latency_cdf(area: &Area, clients: &Clients, text: bool) -> anyhow::Result<()> {
    let curves: Vec<Vec<(f64, f64)>> = clients
        .reports
        .iter()
        .map(|r| cdf(r.samples.iter().map(|s| ms(s.round_trip_ns)).collect()))
        .collect();
    let x = positive_range(curves.iter().flatten().map(|p| p.0));
    let mut b = builder(area, "round trip latency CDF", text);
    // plotters puts a log axis's ticks on decades: a narrower range would
    // have none, and reads as well on a linear axis.
    if x.end / x.start >= 10.0 {
        let mut chart = b.build_cartesian_2d(x.log_scale(), 0.0..1.0)?;
        mesh(
            &mut chart,
            "round trip (ms, log scale)",
            "fraction of requests",
            text,
        )?;
        cdf_lines(&mut chart, curves, clients, text)
    } else {
        let mut chart = b.build_cartesian_2d(x, 0.0..1.0)?;
        mesh(&mut chart, "round trip (ms)", "fraction of requests", text)?;
        cdf_lines(&mut chart, curves, clients, text)
    }
}

/// Draws each client's CDF and the legend.
fn cdf_lines<'a, 'b: 'a, X, Y>(
    chart: &mut Chart<'a, 'b, X, Y>,
    curves: Vec<Vec<(f64, f64)>>,
    clients: &Clients,
    text: bool,
) -> anyhow::Result<()>
where
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    for (i, (curve, label)) in curves.into_iter().zip(&clients.labels).enumerate() {
        let c = color(i);
        chart
            .draw_series(LineSeries::new(curve, c.stroke_width(2)))?
            .label(label)
            .legend(line_mark(c));
    }
    legend(chart, SeriesLabelPosition::LowerRight, text)
}

/// The median (upper, nearest rank) of `values`; 0 when empty.
fn median(mut values: Vec<u64>) -> u64 {
    values.sort_unstable();
    super::super::nearest_rank(&values, 0.5)
}

/// Per client, the median of each sequential part and of the rest of the
/// round trip (transport and the daemon's hand-offs), in ms.
fn stage_medians(reports: &[WorkerReport]) -> (Vec<String>, Vec<Vec<f64>>) {
    let parts = sequential_parts();
    let mut names: Vec<String> = parts.iter().map(|(n, _)| n.clone()).collect();
    names.push("transport + handoff".into());
    let rest = |s: &Sample| {
        let engine = s.queue_ns + s.upload_ns + s.stages_ns.iter().sum::<u64>() + s.download_ns;
        s.round_trip_ns.saturating_sub(engine)
    };
    let medians = reports
        .iter()
        .map(|r| {
            let mut m: Vec<f64> = parts
                .iter()
                .map(|(_, get)| ms(median(r.samples.iter().filter_map(get).collect())))
                .collect();
            m.push(ms(median(r.samples.iter().map(rest).collect())));
            m
        })
        .collect();
    (names, medians)
}

/// Width of the stage plot's legend panel, right of its chart: a legend
/// inside would hide the bars, which fill the chart's height.
const LEGEND_WIDTH: u32 = 230;

/// The stages' colours, top of the stack first, with their names when there
/// is text.
fn stage_legend(panel: &Area, names: &[String], text: bool) -> anyhow::Result<()> {
    for (row, (j, name)) in names.iter().enumerate().rev().enumerate() {
        let y = 70 + 26 * row as i32;
        panel.draw(&Rectangle::new([(8, y), (24, y + 16)], color(j).filled()))?;
        if text {
            panel.draw(&Text::new(name.as_str(), (32, y), (FAMILY, 16)))?;
        }
    }
    Ok(())
}

/// stages.png: one bar per client, the medians of its stages stacked.
fn stages(area: &Area, clients: &Clients, text: bool) -> anyhow::Result<()> {
    let (names, medians) = stage_medians(clients.reports);
    let (area, panel) = area.split_horizontally(WIDTH - LEGEND_WIDTH);
    stage_legend(&panel, &names, text)?;
    let n = medians.len().max(1);
    let top = medians
        .iter()
        .map(|m| m.iter().sum::<f64>())
        .fold(0.0, f64::max);
    // A segmented 0..k has k + 1 slots.
    let mut chart = builder(&area, "median per stage, stacked, per client", text)
        .build_cartesian_2d((0..n - 1).into_segmented(), upto(top))?;
    let labels = &clients.labels;
    let label = |v: &SegmentValue<usize>| match v {
        SegmentValue::CenterOf(i) => labels.get(*i).cloned().unwrap_or_default(),
        _ => String::new(),
    };
    let mut mesh = chart.configure_mesh();
    mesh.disable_x_mesh()
        .x_labels(n)
        .x_label_formatter(&label)
        .y_label_formatter(&short);
    if text {
        mesh.y_desc("ms (median of each stage)")
            .axis_desc_style((FAMILY, 18));
    }
    mesh.draw()?;
    // A gap of a fifth of a slot between bars.
    let gap = ((WIDTH - LEGEND_WIDTH) / n as u32 / 10).min(40);
    let mut base = vec![0.0; medians.len()];
    for j in 0..names.len() {
        let c = color(j);
        let bars = medians.iter().enumerate().map(|(i, m)| {
            let (y0, y1) = (base[i], base[i] + m[j]);
            let mut bar = Rectangle::new(
                [
                    (SegmentValue::Exact(i), y0),
                    (SegmentValue::Exact(i + 1), y1),
                ],
                c.filled(),
            );
            bar.set_margin(0, 0, gap, gap);
            bar
        });
        let bars: Vec<_> = bars.collect();
        for (i, m) in medians.iter().enumerate() {
            base[i] += m[j];
        }
        chart.draw_series(bars)?;
    }
    Ok(())
}

/// The grid, and the axis descriptions when there is text.
fn mesh<'a, 'b: 'a, X, Y>(
    chart: &mut Chart<'a, 'b, X, Y>,
    x_desc: &str,
    y_desc: &str,
    text: bool,
) -> anyhow::Result<()>
where
    X: Ranged<ValueType = f64> + ValueFormatter<f64>,
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let mut mesh = chart.configure_mesh();
    mesh.x_label_formatter(&short).y_label_formatter(&short);
    if text {
        mesh.x_desc(x_desc)
            .y_desc(y_desc)
            .axis_desc_style((FAMILY, 18));
    }
    mesh.draw()?;
    Ok(())
}

/// Draws `points` as a line with dots, labelled in the legend.
fn time_series<'a, 'b: 'a, X, Y>(
    chart: &mut Chart<'a, 'b, X, Y>,
    points: Vec<(f64, f64)>,
    label: &str,
    c: RGBAColor,
) -> anyhow::Result<()>
where
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    chart
        .draw_series(LineSeries::new(points, c.stroke_width(1)).point_size(3))?
        .label(label)
        .legend(line_mark(c));
    Ok(())
}

/// latency_over_time.png: each request's round trip against its submit
/// time, one series per client (warm-up and stalls show).
fn latency_over_time(area: &Area, clients: &Clients, text: bool) -> anyhow::Result<()> {
    let series: Vec<Vec<(f64, f64)>> = clients
        .reports
        .iter()
        .map(|r| clients.over_time(r))
        .collect();
    let points = || series.iter().flatten();
    let x = upto(points().map(|p| p.0).fold(0.0, f64::max));
    let y = upto(points().map(|p| p.1).fold(0.0, f64::max));
    let mut chart = builder(area, "round trip over time", text).build_cartesian_2d(x, y)?;
    mesh(&mut chart, SUBMITTED, ROUND_TRIP, text)?;
    for (i, (points, label)) in series.into_iter().zip(&clients.labels).enumerate() {
        time_series(&mut chart, points, label, color(i))?;
    }
    legend(&mut chart, SeriesLabelPosition::UpperRight, text)
}

/// (start s, end s) of every large frame, warm-up included.
fn large_spans(clients: &Clients, large: (usize, usize)) -> Vec<(f64, f64)> {
    let of_large = clients
        .reports
        .iter()
        .filter(|r| (r.width, r.height) == large);
    of_large
        .flat_map(|r| {
            let measured = r
                .samples
                .iter()
                .map(|s| (s.submitted_ns, s.submitted_ns + s.round_trip_ns));
            r.warmup_ns.iter().copied().chain(measured)
        })
        .map(|(a, b)| (clients.seconds(a), clients.seconds(b)))
        .collect()
}

/// The union of `spans`, sorted: overlapping shades would darken where
/// several large frames were in progress at once.
fn union(mut spans: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    spans.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut out: Vec<(f64, f64)> = Vec::with_capacity(spans.len());
    for (a, b) in spans {
        match out.last_mut() {
            Some(last) if a <= last.1 => last.1 = last.1.max(b),
            _ => out.push((a, b)),
        }
    }
    out
}

/// mix.png: the small clients' round trip over time, with the intervals
/// during which a large frame was in progress shaded behind it.
fn mix(area: &Area, clients: &Clients, large: (usize, usize), text: bool) -> anyhow::Result<()> {
    let spans = union(large_spans(clients, large));
    let small: Vec<(usize, Vec<(f64, f64)>)> = clients
        .reports
        .iter()
        .enumerate()
        .filter(|(_, r)| (r.width, r.height) != large)
        .map(|(i, r)| (i, clients.over_time(r)))
        .collect();
    let span_end = spans.iter().map(|s| s.1).fold(0.0, f64::max);
    let points = || small.iter().flat_map(|(_, p)| p);
    let x = upto(points().map(|p| p.0).fold(span_end, f64::max));
    let y = upto(points().map(|p| p.1).fold(0.0, f64::max));
    let top = y.end;
    let caption = format!(
        "small clients' round trip; shaded: a {}x{} frame in progress",
        large.0, large.1
    );
    let mut chart = builder(area, &caption, text).build_cartesian_2d(x, y)?;
    mesh(&mut chart, SUBMITTED, ROUND_TRIP, text)?;
    let shade = RGBColor(120, 120, 120).mix(0.25);
    let rects = spans
        .iter()
        .map(|&(a, b)| Rectangle::new([(a, 0.0), (b, top)], shade.filled()));
    chart
        .draw_series(rects)?
        .label(format!("{}x{} in progress", large.0, large.1))
        .legend(box_mark(shade));
    for (i, points) in small {
        time_series(&mut chart, points, &clients.labels[i], color(i))?;
    }
    legend(&mut chart, SeriesLabelPosition::UpperRight, text)
}

#[cfg(test)]
mod tests {
    use super::super::report::tests::reports;
    use super::*;

    /// Whether the image has more than one colour.
    fn drawn(image: &image::RgbImage) -> bool {
        let first = image.get_pixel(0, 0);
        image.pixels().any(|p| p != first)
    }

    #[test]
    fn every_plot_draws_without_text() {
        let reports = reports();
        let clients = Clients::new(&reports, true);
        type Plot<'a> = &'a dyn Fn(&Area) -> anyhow::Result<()>;
        let plots: [Plot; 4] = [
            &|a| latency_cdf(a, &clients, false),
            &|a| stages(a, &clients, false),
            &|a| latency_over_time(a, &clients, false),
            &|a| mix(a, &clients, (160, 120), false),
        ];
        for plot in plots {
            let image = render(plot).expect("drawn");
            assert_eq!(image.dimensions(), (WIDTH, HEIGHT));
            assert!(drawn(&image));
        }
    }

    #[test]
    fn a_written_png_decodes_to_the_plot_size() {
        let reports = reports();
        let dir = std::env::temp_dir().join(format!("s2m2-plots-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let files = write_all(&dir, &reports, None).expect("plots");
        assert_eq!(
            files,
            ["latency_cdf.png", "stages.png", "latency_over_time.png"]
        );
        for f in &files {
            let image = image::open(dir.join(f)).expect("decodes").to_rgb8();
            assert_eq!(image.dimensions(), (1200, 700), "{f}");
            assert!(drawn(&image), "{f} is one flat colour");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn plots_of_clients_without_samples_still_draw() {
        let mut reports = reports();
        for r in &mut reports {
            r.samples.clear();
            r.warmup_ns.clear();
        }
        let clients = Clients::new(&reports, true);
        render(|a| latency_cdf(a, &clients, false)).expect("cdf");
        render(|a| stages(a, &clients, false)).expect("stages");
        render(|a| mix(a, &clients, (160, 120), false)).expect("mix");
    }

    #[test]
    fn one_client_draws() {
        let reports = &reports()[..1];
        let clients = Clients::new(reports, false);
        render(|a| stages(a, &clients, false)).expect("stages");
        render(|a| latency_over_time(a, &clients, false)).expect("over time");
    }

    #[test]
    fn overlapping_spans_merge() {
        let spans = vec![(5.0, 6.0), (0.0, 2.0), (1.0, 3.0), (3.0, 4.0)];
        assert_eq!(union(spans), [(0.0, 4.0), (5.0, 6.0)]);
    }

    #[test]
    fn tick_labels_are_short() {
        assert_eq!(short(&100.0), "100");
        assert_eq!(short(&0.25), "0.25");
        assert_eq!(short(&30.000000000000004), "30");
        assert_eq!(short(&0.0), "0");
    }

    #[test]
    fn the_cdf_climbs_to_one() {
        let c = cdf(vec![3.0, 1.0, 2.0]);
        assert_eq!(c.first(), Some(&(1.0, 0.0)));
        assert_eq!(c.last(), Some(&(3.0, 1.0)));
        assert!(c.windows(2).all(|w| w[1].0 >= w[0].0 && w[1].1 >= w[0].1));
    }
}
