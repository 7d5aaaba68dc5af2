//! The classical engine on synthetic pairs whose disparities are known.

use super::*;
use crate::image_io::RgbImage;
use crate::model::OutputPlanes;

/// A reproducible texture value in 0..=255 for coordinate (u, y).
fn noise(u: i64, y: usize, seed: u64) -> u8 {
    let mut z = (u as u64)
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add((y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F))
        .wrapping_add(seed);
    z ^= z >> 31;
    z = z.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z ^= z >> 29;
    (z & 0xff) as u8
}

fn gray_image(w: usize, h: usize, f: impl Fn(usize, usize) -> u8) -> RgbImage {
    let mut data = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            let v = f(x, y);
            data.extend_from_slice(&[v, v, v]);
        }
    }
    RgbImage::new(w, h, data).unwrap()
}

const W: usize = 256;
const H: usize = 128;
const BG: i64 = 8;
const FG: i64 = 20;
/// The foreground in the left image: columns 100..160, rows 30..90.
const FG_X: std::ops::Range<usize> = 100..160;
const FG_Y: std::ops::Range<usize> = 30..90;

fn in_fg(x: usize, y: usize) -> bool {
    FG_X.contains(&x) && FG_Y.contains(&y)
}

/// A textured background at disparity 8 and a textured rectangle in front
/// of it at disparity 20: the true left disparity, and the pair.
fn layered_pair() -> (Vec<f32>, RgbImage, RgbImage) {
    let bg = |u: i64, y| noise(u, y, 1);
    let fg = |u: i64, y| noise(u, y, 2);
    let fg_right = (FG_X.start as i64 - FG)..(FG_X.end as i64 - FG);
    let right = gray_image(W, H, |x, y| {
        if FG_Y.contains(&y) && fg_right.contains(&(x as i64)) {
            fg(x as i64, y)
        } else {
            bg(x as i64, y)
        }
    });
    let left = gray_image(W, H, |x, y| {
        if in_fg(x, y) {
            fg(x as i64 - FG, y)
        } else {
            bg(x as i64 - BG, y)
        }
    });
    let truth = (0..W * H)
        .map(|i| {
            if in_fg(i % W, i / W) {
                FG as f32
            } else {
                BG as f32
            }
        })
        .collect();
    (truth, left, right)
}

/// Left pixels hidden in the right image: background just left of the
/// rectangle, whose match falls behind it.
fn occluded(x: usize, y: usize) -> bool {
    let band = (FG_X.start - (FG - BG) as usize)..FG_X.start;
    FG_Y.contains(&y) && band.contains(&x)
}

/// Left pixels whose match is inside the right image and not hidden.
fn visible(x: usize, y: usize) -> bool {
    !occluded(x, y) && x >= BG as usize
}

fn params() -> SgmParams {
    SgmParams {
        max_disparity: Some(32),
        ..SgmParams::default()
    }
}

const ALL_PATHS: [SgmPaths; 3] = [SgmPaths::Eight, SgmPaths::Five, SgmPaths::Three];

#[test]
fn recovers_integer_disparities_of_visible_pixels() {
    for paths in ALL_PATHS {
        assert_recovers_visible_pixels(&SgmParams { paths, ..params() });
    }
}

/// 41 disparities (−20..21): two blocks of 16 lanes and a tail of 9, with
/// the foreground's disparity (index 40) in the tail.
fn odd_range() -> SgmParams {
    SgmParams {
        min_disparity: -20,
        max_disparity: Some(21),
        ..SgmParams::default()
    }
}

#[test]
fn a_range_that_is_not_a_multiple_of_16_is_handled_whole() {
    for paths in ALL_PATHS {
        assert_recovers_visible_pixels(&SgmParams {
            paths,
            ..odd_range()
        });
    }
}

#[test]
fn occlusion_and_fill_work_with_every_path_set() {
    let (_, left, right) = layered_pair();
    for paths in [SgmPaths::Five, SgmPaths::Three] {
        let maps = match_pair(
            (&left).into(),
            (&right).into(),
            &SgmParams { paths, ..params() },
        )
        .unwrap();
        let (mut band, mut marked, mut background) = (0, 0, 0);
        for y in FG_Y {
            for x in 0..W {
                if occluded(x, y) {
                    let i = y * W + x;
                    band += 1;
                    marked += usize::from(maps.occlusion[i] < 0.5);
                    background += usize::from((maps.disparity[i] - BG as f32).abs() < 1.0);
                }
            }
        }
        assert!(
            marked as f64 >= 0.8 * band as f64,
            "{paths}: {marked} of {band} marked"
        );
        assert!(
            background as f64 >= 0.9 * band as f64,
            "{paths}: {background} of {band} filled"
        );
    }
}

/// The aggregated sums by the recurrence itself, one direction at a time
/// over the whole cost volume in `u32`: `L(p, d) = C(p, d) + min(L(q, d),
/// L(q, d ± 1) + P1, min L(q) + P2(p, q)) − min L(q)` with `q` the pixel
/// before `p` along the direction (`L = C` where there is none).
fn recurrence_sums(
    cost: &[u8],
    gray: &[u8],
    w: usize,
    h: usize,
    d: usize,
    p: &SgmParams,
    from: &[(isize, isize)],
) -> Vec<u32> {
    let table = aggregate::p2_table(p);
    let mut total = vec![0u32; w * h * d];
    for &(dy, dx) in from {
        let mut l = vec![0u32; w * h * d];
        // Rows top down (the paths from above need the row before); along a
        // row, in the direction the path runs.
        let xs: Vec<usize> = if dx < 0 {
            (0..w).rev().collect()
        } else {
            (0..w).collect()
        };
        for y in 0..h {
            for &x in &xs {
                let i = y * w + x;
                let (qy, qx) = (y as isize - dy, x as isize - dx);
                let inside = qy >= 0 && qx >= 0 && (qx as usize) < w && (qy as usize) < h;
                for k in 0..d {
                    let c = u32::from(cost[i * d + k]);
                    l[i * d + k] = if inside {
                        let q = qy as usize * w + qx as usize;
                        let prev = &l[q * d..(q + 1) * d];
                        let m = *prev.iter().min().unwrap();
                        let p2 = u32::from(table[usize::from(gray[i].abs_diff(gray[q]))]);
                        let mut best = (prev[k]).min(m + p2);
                        if k > 0 {
                            best = best.min(prev[k - 1] + u32::from(p.p1));
                        }
                        if k + 1 < d {
                            best = best.min(prev[k + 1] + u32::from(p.p1));
                        }
                        c + best - m
                    } else {
                        c
                    };
                }
            }
        }
        for (t, v) in total.iter_mut().zip(&l) {
            *t += v;
        }
    }
    total
}

#[test]
fn streamed_sums_follow_the_recurrence() {
    use super::simd::Level;
    let (_, left, right) = layered_pair();
    // A smaller crop keeps the direct recurrence quick.
    let (w, h) = (96, 40);
    let crop = |img: &RgbImage| gray_image(w, h, |x, y| img.pixel(x + 80, y + 20)[0]);
    let (left, right) = (crop(&left), crop(&right));
    for base in [params(), odd_range()] {
        for (paths, from) in [
            (
                SgmPaths::Five,
                &[(0, 1), (0, -1), (1, 0), (1, 1), (1, -1)][..],
            ),
            (SgmPaths::Three, &[(0, 1), (0, -1), (1, 0)][..]),
        ] {
            let p = SgmParams {
                paths,
                ..base.clone()
            };
            let pl = plan(w, h, &p, None).unwrap();
            let d = pl.disparities;
            let (lc, rc, gray) = census::census_pair((&left).into(), (&right).into());
            let mut cost = vec![0u8; w * h * d];
            for y in 0..h {
                aggregate::cost_row(
                    Level::Generic,
                    &lc[y * w..(y + 1) * w],
                    &rc[y * w..(y + 1) * w],
                    d,
                    pl.min_disparity,
                    &mut cost[y * w * d..(y + 1) * w * d],
                );
            }
            let want = recurrence_sums(&cost, &gray, w, h, d, &p, from);
            for level in [Level::Generic, Level::Avx2, Level::Avx512] {
                if !level.available() {
                    continue;
                }
                let mut got = vec![u32::MAX; w * h * d];
                let mut rows = 0;
                let mut keep = |y: usize, sum: &[u16]| {
                    rows += 1;
                    for (k, x) in sum.iter().enumerate() {
                        got[y * w * d + k] = u32::from(*x);
                    }
                };
                simd::with_level(level, || {
                    stream::run(
                        &lc,
                        &rc,
                        &gray,
                        &p,
                        &pl,
                        paths.from_above_streamed().unwrap(),
                        None,
                        Some(&mut keep),
                    )
                    .unwrap()
                });
                assert_eq!(rows, h, "{paths} {level:?}");
                let bad = got.iter().zip(&want).filter(|(g, w)| g != w).count();
                assert_eq!(
                    bad, 0,
                    "{paths} paths, {level:?}, min {}: {bad} sums differ",
                    base.min_disparity
                );
            }
        }
    }
}

#[test]
fn a_streamed_plan_holds_no_volume_and_counts_its_units() {
    use crate::backend::BackendError;
    use std::sync::atomic::{AtomicUsize, Ordering};
    let big = SgmParams {
        max_disparity: Some(256),
        paths: SgmPaths::Five,
        ..SgmParams::default()
    };
    let (w, h) = (2448, 2048);
    let streamed = plan(w, h, &big, None).unwrap();
    let eight = plan(
        w,
        h,
        &SgmParams {
            paths: SgmPaths::Eight,
            ..big.clone()
        },
        None,
    )
    .unwrap();
    assert_eq!(streamed.strips, 1);
    // Frame-sized buffers (about 58 B a pixel at most) and a few rows.
    assert!(streamed.peak_bytes < 300 << 20, "{streamed:?}");
    assert!(
        streamed.peak_bytes < eight.minimum_bytes && streamed.peak_bytes * 3 < eight.peak_bytes,
        "{streamed:?} against {eight:?}"
    );
    match plan(w, h, &big, Some(streamed.peak_bytes - 1)) {
        Err(SgmError::BudgetTooSmall { minimum, .. }) => assert_eq!(minimum, streamed.peak_bytes),
        other => panic!("expected BudgetTooSmall, got {other:?}"),
    }
    struct Count(AtomicUsize);
    impl UnitGate for Count {
        fn unit_done(&self, _: &'static str) -> Result<(), BackendError> {
            self.0.fetch_add(1, Ordering::SeqCst);
            Ok(())
        }
    }
    let (_, left, right) = layered_pair();
    for paths in [SgmPaths::Five, SgmPaths::Three] {
        let p = SgmParams { paths, ..params() };
        let pl = plan(W, H, &p, None).unwrap();
        let count = Count(AtomicUsize::new(0));
        match_into(
            (&left).into(),
            (&right).into(),
            &p,
            &pl,
            OutputPlanes::default(),
            Some(&count),
        )
        .unwrap();
        assert_eq!(count.0.load(Ordering::SeqCst), pl.units(), "{paths}");
        assert_eq!(pl.units(), H.div_ceil(stream::UNIT_ROWS) + 2);
    }
}

fn assert_recovers_visible_pixels(params: &SgmParams) {
    let (truth, left, right) = layered_pair();
    let maps = match_pair((&left).into(), (&right).into(), params).unwrap();
    let (mut total, mut exact) = (0, 0);
    for y in 0..H {
        for x in 0..W {
            if visible(x, y) {
                total += 1;
                let i = y * W + x;
                exact += usize::from(maps.disparity[i].round() == truth[i]);
            }
        }
    }
    let share = exact as f64 / total as f64;
    assert!(
        share >= 0.99,
        "{exact} of {total} visible pixels exact ({share:.4})"
    );
}

#[test]
fn occlusion_map_marks_the_hidden_band_and_only_it() {
    let (_, left, right) = layered_pair();
    let maps = match_pair((&left).into(), (&right).into(), &params()).unwrap();
    let (mut band, mut band_marked, mut seen, mut seen_marked) = (0, 0, 0, 0);
    for y in 0..H {
        for x in 0..W {
            let o = maps.occlusion[y * W + x];
            assert!((0.0..=1.0).contains(&o));
            if occluded(x, y) {
                band += 1;
                band_marked += usize::from(o < 0.5);
            } else if visible(x, y) {
                seen += 1;
                seen_marked += usize::from(o < 0.5);
            }
        }
    }
    assert!(
        band_marked as f64 >= 0.8 * band as f64,
        "{band_marked} of {band} occluded pixels marked"
    );
    assert!(
        (seen_marked as f64) <= 0.01 * seen as f64,
        "{seen_marked} of {seen} visible pixels marked occluded"
    );
}

#[test]
fn fill_takes_the_background_and_no_fill_leaves_holes() {
    let (_, left, right) = layered_pair();
    let filled = match_pair((&left).into(), (&right).into(), &params()).unwrap();
    let holes = SgmParams {
        fill: false,
        ..params()
    };
    let open = match_pair((&left).into(), (&right).into(), &holes).unwrap();
    let (mut band, mut nan, mut background) = (0, 0, 0);
    for y in FG_Y {
        for x in 0..W {
            if occluded(x, y) {
                let i = y * W + x;
                band += 1;
                nan += usize::from(open.disparity[i].is_nan());
                // Filled from the background side, not the rectangle.
                background += usize::from((filled.disparity[i] - BG as f32).abs() < 1.0);
                // A hole has no confidence (a kept pixel may have none
                // too: one whose own census distance is no better than
                // chance).
                if open.disparity[i].is_nan() {
                    assert_eq!(filled.confidence[i], 0.0);
                }
            }
        }
    }
    assert!(nan as f64 >= 0.8 * band as f64, "{nan} of {band} holes");
    assert!(
        background as f64 >= 0.9 * band as f64,
        "{background} of {band} from the background"
    );
    assert!(filled.disparity.iter().all(|d| d.is_finite()));
    // Holes have no confidence; valid pixels keep theirs.
    for (d, c) in open.disparity.iter().zip(&open.confidence) {
        assert!((0.0..=1.0).contains(c));
        if d.is_nan() {
            assert_eq!(*c, 0.0);
        }
    }
}

#[test]
fn left_right_check_rejects_a_region_without_a_match() {
    let (_, left, right) = layered_pair();
    // Unrelated noise in the left image: nothing in the right matches it.
    let patch = |x: usize, y: usize| (170..210).contains(&x) && (40..80).contains(&y);
    let left = gray_image(W, H, |x, y| {
        if patch(x, y) {
            noise(x as i64, y, 99)
        } else {
            left.pixel(x, y)[0]
        }
    });
    let holes = SgmParams {
        fill: false,
        speckle_size: 0,
        ..params()
    };
    let maps = match_pair((&left).into(), (&right).into(), &holes).unwrap();
    // Inside the patch by more than the census window's half size.
    let (mut n, mut rejected, mut confident) = (0, 0, 0);
    for y in 44..76 {
        for x in 174..206 {
            n += 1;
            let i = y * W + x;
            rejected += usize::from(maps.disparity[i].is_nan());
            confident += usize::from(maps.confidence[i] > 0.5);
        }
    }
    // Random winners rarely agree with the right view's own choice. A few
    // pixels of i.i.d. noise are the brightest or darkest of their window,
    // whose all-ones or all-zeros census matches such a pixel anywhere: a
    // chance match that looks real (about 1 in 20 here).
    assert!(
        rejected as f64 >= 0.6 * n as f64,
        "{rejected} of {n} rejected"
    );
    assert!(
        confident as f64 <= 0.1 * n as f64,
        "{confident} of {n} confident"
    );
}

#[test]
fn fractional_shift_is_refined_below_a_pixel() {
    // A smooth texture (sum of sines) shifted by 10.5 pixels.
    let tex = |u: f64, y: usize| {
        let y = y as f64;
        let v = 128.0
            + 50.0 * (u * 0.31 + y * 0.17).sin()
            + 40.0 * (u * 0.113 - y * 0.29).sin()
            + 30.0 * (u * 0.53 + y * 0.07).cos();
        v.round().clamp(0.0, 255.0) as u8
    };
    let shift = 10.5;
    let right = gray_image(W, H, |x, y| tex(x as f64, y));
    let left = gray_image(W, H, |x, y| tex(x as f64 - shift, y));
    let maps = match_pair((&left).into(), (&right).into(), &params()).unwrap();
    let mut errors: Vec<f32> = (0..W * H)
        .filter(|&i| i % W >= 16)
        .map(|i| (maps.disparity[i] - shift as f32).abs())
        .collect();
    errors.sort_by(f32::total_cmp);
    let median = errors[errors.len() / 2];
    let mean = errors.iter().sum::<f32>() / errors.len() as f32;
    // An integer answer would be 0.5 off everywhere.
    assert!(median < 0.3, "median error {median}");
    assert!(mean < 0.35, "mean error {mean}");
}

fn run_planned(left: &RgbImage, right: &RgbImage, p: &SgmParams, plan: &SgmPlan) -> [Vec<f32>; 3] {
    let n = left.width * left.height;
    let (mut d, mut c, mut o) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let planes = OutputPlanes {
        disparity: Some(&mut d),
        confidence: Some(&mut c),
        occlusion: Some(&mut o),
    };
    match_into(left.into(), right.into(), p, plan, planes, None).unwrap();
    [d, c, o]
}

/// Eight paths, the one path set that runs as strips.
fn eight() -> SgmParams {
    SgmParams {
        paths: SgmPaths::Eight,
        ..params()
    }
}

#[test]
fn strips_give_the_same_bits_as_one_pass() {
    let (_, left, right) = layered_pair();
    let p = eight();
    let whole = plan(W, H, &p, None).unwrap();
    assert_eq!(whole.strips, 1);
    let reference = run_planned(&left, &right, &p, &whole);
    for strips in [2, 3, 7, 16] {
        let rows = H.div_ceil(strips);
        let cut = SgmPlan {
            strip_rows: rows,
            strips: H.div_ceil(rows),
            ..whole
        };
        let maps = run_planned(&left, &right, &p, &cut);
        for (a, b) in maps.iter().zip(&reference) {
            let same = a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(same, "{strips} strips differ from one pass");
        }
    }
}

#[test]
fn the_budget_chooses_strips_and_its_floor_is_refused() {
    let p = SgmParams {
        max_disparity: Some(256),
        paths: SgmPaths::Eight,
        ..SgmParams::default()
    };
    let (w, h) = (2448, 2048);
    let open = plan(w, h, &p, None).unwrap();
    assert!(open.peak_bytes <= aggregate::DEFAULT_BUDGET, "{open:?}");
    assert!(open.strips > 1);
    let tight = plan(w, h, &p, Some(open.minimum_bytes)).unwrap();
    assert!(tight.peak_bytes <= open.minimum_bytes);
    assert!(tight.strips >= open.strips);
    let roomy = plan(w, h, &p, Some(8 << 30)).unwrap();
    assert_eq!(roomy.strips, 1);
    match plan(w, h, &p, Some(open.minimum_bytes - 1)) {
        Err(SgmError::BudgetTooSmall { minimum, .. }) => assert_eq!(minimum, open.minimum_bytes),
        other => panic!("expected BudgetTooSmall, got {other:?}"),
    }
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let (_, left, right) = layered_pair();
    let small = gray_image(W / 2, H, |_, _| 0);
    assert!(matches!(
        match_pair((&left).into(), (&small).into(), &params()),
        Err(SgmError::SizeMismatch { .. })
    ));
    // A frame narrower than the disparity range.
    let narrow = SgmParams {
        max_disparity: Some(W as i32 + 1),
        ..params()
    };
    assert!(matches!(
        match_pair((&left).into(), (&right).into(), &narrow),
        Err(SgmError::Range { .. })
    ));
    let empty = SgmParams {
        min_disparity: 10,
        max_disparity: Some(10),
        ..params()
    };
    assert!(matches!(
        match_pair((&left).into(), (&right).into(), &empty),
        Err(SgmError::Range { .. })
    ));
    let zero = ImageView::rgb(0, 0, &[]);
    assert!(matches!(
        match_pair(zero, zero, &params()),
        Err(SgmError::View(_))
    ));
    let short = ImageView::rgb(W, H, &left.data[..100]);
    assert!(matches!(
        match_pair(short, short, &params()),
        Err(SgmError::View(_))
    ));
    let flat = SgmParams {
        p1: 20,
        p2: 10,
        ..params()
    };
    assert!(matches!(
        match_pair((&left).into(), (&right).into(), &flat),
        Err(SgmError::Param { .. })
    ));
    let whole = plan(W, H, &params(), None).unwrap();
    let mut d = vec![0.0; 5];
    let planes = OutputPlanes {
        disparity: Some(&mut d),
        ..OutputPlanes::default()
    };
    assert!(matches!(
        match_into(
            (&left).into(),
            (&right).into(),
            &params(),
            &whole,
            planes,
            None
        ),
        Err(SgmError::OutputSize { .. })
    ));
    let other = plan(W, H / 2, &params(), None).unwrap();
    assert!(matches!(
        match_into(
            (&left).into(),
            (&right).into(),
            &params(),
            &other,
            OutputPlanes::default(),
            None
        ),
        Err(SgmError::Param { name: "plan", .. })
    ));
}

#[test]
fn a_gate_error_stops_the_pass_and_units_are_counted() {
    use crate::backend::BackendError;
    use std::sync::atomic::{AtomicUsize, Ordering};
    struct Count(AtomicUsize, usize);
    impl UnitGate for Count {
        fn unit_done(&self, _: &'static str) -> Result<(), BackendError> {
            let n = self.0.fetch_add(1, Ordering::SeqCst) + 1;
            if n == self.1 {
                return Err(BackendError::Unsupported("stop".into()));
            }
            Ok(())
        }
    }
    let (_, left, right) = layered_pair();
    let p = eight();
    let whole = plan(W, H, &p, None).unwrap();
    let cut = SgmPlan {
        strip_rows: 32,
        strips: 4,
        ..whole
    };
    let all = Count(AtomicUsize::new(0), usize::MAX);
    let planes = OutputPlanes::default();
    match_into(
        (&left).into(),
        (&right).into(),
        &p,
        &cut,
        planes,
        Some(&all),
    )
    .unwrap();
    assert_eq!(all.0.load(Ordering::SeqCst), cut.units());
    let stop = Count(AtomicUsize::new(0), 3);
    let r = match_into(
        (&left).into(),
        (&right).into(),
        &p,
        &cut,
        OutputPlanes::default(),
        Some(&stop),
    );
    assert!(matches!(r, Err(SgmError::Stopped(_))), "{r:?}");
    assert_eq!(stop.0.load(Ordering::SeqCst), 3);
}

#[test]
fn default_range_is_a_quarter_of_the_width_in_sixteens() {
    assert_eq!(default_max_disparity(741), 192);
    assert_eq!(default_max_disparity(640), 160);
    assert_eq!(default_max_disparity(10), 16);
    let p = plan(741, 500, &SgmParams::default(), None).unwrap();
    assert_eq!((p.min_disparity, p.disparities), (0, 192));
}

#[test]
fn every_instruction_set_gives_the_same_bits() {
    use super::simd::Level;
    let (_, left, right) = layered_pair();
    for base in [params(), odd_range()] {
        for paths in ALL_PATHS {
            let p = SgmParams {
                paths,
                ..base.clone()
            };
            let whole = plan(W, H, &p, None).unwrap();
            let reference =
                simd::with_level(Level::Generic, || run_planned(&left, &right, &p, &whole));
            for level in [Level::Avx2, Level::Avx512] {
                if !level.available() {
                    continue;
                }
                let maps = simd::with_level(level, || run_planned(&left, &right, &p, &whole));
                assert_eq!(maps, reference, "{paths} paths, {level:?}");
            }
        }
    }
}

#[test]
fn median_network_agrees_with_sorting() {
    let special = [0.0f32, -0.0, 1.5, -1.5, 1e-30, -1e-30, 255.75, -3.0, 7.0];
    for t in 0..20_000u64 {
        let mut v = [0.0f32; 9];
        for (i, x) in v.iter_mut().enumerate() {
            let r = noise(i as i64, t as usize, 7);
            // Few distinct values (ties) half the time, special ones often.
            *x = match r % 4 {
                0 => special[usize::from(r) % special.len()],
                1 => f32::from(r % 3),
                _ => (f32::from(r) - 128.0) / 4.0,
            };
        }
        let mut sorted = v;
        sorted.sort_unstable_by(f32::total_cmp);
        let got = post::median9(&v);
        assert_eq!(got.to_bits(), sorted[4].to_bits(), "{v:?}");
        // The first n of them (a window with invalid pixels): element n / 2.
        let n = 1 + (t as usize % 9);
        let mut first = v[..n].to_vec();
        first.sort_unstable_by(f32::total_cmp);
        let keys = v.map(|x| {
            let b = x.to_bits() as i32;
            b ^ (((b >> 31) as u32) >> 1) as i32
        });
        let k = post::median_of_first(keys, n);
        let back = f32::from_bits((k ^ (((k >> 31) as u32) >> 1) as i32) as u32);
        assert_eq!(back.to_bits(), first[n / 2].to_bits(), "{n} of {v:?}");
    }
}
