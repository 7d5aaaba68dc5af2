use super::*;

fn s_config() -> NetworkConfig {
    NetworkConfig {
        channels: 128,
        blocks: 1,
    }
}

fn req(w: usize, h: usize, budget: Option<u64>) -> PlanRequest {
    PlanRequest {
        threads: 2,
        memory_budget: budget,
        ..PlanRequest::new(s_config(), w, h)
    }
}

#[test]
fn every_plan_fits_its_budget_or_names_the_minimum() {
    let sizes = [
        (64, 32),
        (100, 75),
        (640, 480),
        (741, 500),
        (1216, 1024),
        (2448, 2048),
    ];
    let budgets = [64 * MIB, 384 * MIB, 768 * MIB, 1280 * MIB, 4096 * MIB];
    for (w, h) in sizes {
        let open = plan(&req(w, h, None)).unwrap();
        let minimum = open.full.minimum_bytes;
        assert!(minimum <= open.full.peak_bytes, "{w}x{h}");
        for b in budgets {
            match plan(&req(w, h, Some(b))) {
                Ok(p) => {
                    assert!(
                        p.full.peak_bytes <= b,
                        "{w}x{h} under {b}: {}",
                        p.full.peak_bytes
                    );
                    assert_eq!(p.full.minimum_bytes, minimum, "{w}x{h}");
                }
                Err(PlanError::BudgetTooSmall {
                    minimum: m, budget, ..
                }) => {
                    assert_eq!(budget, b);
                    assert_eq!(m, minimum, "{w}x{h}");
                    assert!(b < minimum, "{w}x{h}: {b} refused with minimum {minimum}");
                    let text = PlanError::BudgetTooSmall {
                        width: w,
                        height: h,
                        budget,
                        minimum: m,
                    }
                    .to_string();
                    assert!(text.contains(&fmt_bytes(minimum)), "{text}");
                }
                Err(e) => panic!("{w}x{h}: {e}"),
            }
        }
        // The minimum itself is a budget that plans.
        let at_min = plan(&req(w, h, Some(minimum))).unwrap();
        assert!(at_min.full.peak_bytes <= minimum);
    }
}

#[test]
fn the_minimum_grows_with_the_frame() {
    let mut last = 0;
    for (w, h) in [
        (32, 32),
        (96, 64),
        (320, 240),
        (641, 479),
        (1280, 960),
        (2448, 2048),
        (3000, 2500),
    ] {
        let m = plan(&req(w, h, None)).unwrap().full.minimum_bytes;
        assert!(m > last, "{w}x{h}: minimum {m} not above {last}");
        last = m;
    }
}

#[test]
fn a_tighter_budget_never_plans_more_memory_and_costs_at_least_as_much() {
    let open = plan(&req(2448, 2048, None)).unwrap();
    let tight = plan(&req(2448, 2048, Some(open.full.minimum_bytes))).unwrap();
    assert!(tight.full.peak_bytes < open.full.peak_bytes);
    assert!(tight.full.gflop() >= open.full.gflop());
    assert!(tight.full.units.len() > open.full.units.len());
}

#[test]
fn forced_bands_and_bad_requests() {
    let one = plan(&PlanRequest {
        bands: Some(1),
        ..req(640, 480, None)
    })
    .unwrap();
    let four = plan(&PlanRequest {
        bands: Some(4),
        ..req(640, 480, None)
    })
    .unwrap();
    let lr = |p: &Plan| {
        p.full
            .units
            .iter()
            .filter(|u| u.stage == "local_refinement")
            .count()
    };
    assert!(lr(&four) > lr(&one), "{} vs {}", lr(&four), lr(&one));
    assert!(matches!(
        plan(&PlanRequest {
            bands: Some(0),
            ..req(640, 480, None)
        }),
        Err(PlanError::Bands { .. })
    ));
    assert!(matches!(
        plan(&PlanRequest {
            bands: Some(10_000),
            ..req(640, 480, None)
        }),
        Err(PlanError::Bands { .. })
    ));
    assert!(matches!(
        plan(&req(0, 480, None)),
        Err(PlanError::Empty { .. })
    ));
    assert!(matches!(
        plan(&PlanRequest {
            preview_scale: Some(3),
            ..req(640, 480, None)
        }),
        Err(PlanError::PreviewScale(3))
    ));
}

#[test]
fn the_preview_is_planned_on_the_downscaled_frame() {
    let p = plan(&PlanRequest {
        preview_scale: Some(4),
        ..req(2448, 2048, None)
    })
    .unwrap();
    let (scale, pv) = p.preview.as_ref().unwrap();
    assert_eq!(*scale, 4);
    assert_eq!((pv.width, pv.height), (612, 512));
    assert!(pv.gflop() * 8.0 < p.full.gflop());
    assert!(p.peak_bytes() >= p.full.peak_bytes);
}

#[test]
fn a_unit_target_cuts_long_units() {
    let open = plan(&req(1216, 1024, None)).unwrap();
    let matching = |p: &Plan| -> Vec<f64> {
        p.full
            .units
            .iter()
            .filter(|u| u.stage == "global_matching")
            .map(|u| u.predicted_ms)
            .collect()
    };
    assert_eq!(matching(&open).len(), 1);
    let target = matching(&open)[0] / 4.0;
    let cut = plan(&PlanRequest {
        unit_target_ms: Some(target),
        ..req(1216, 1024, None)
    })
    .unwrap();
    assert!(cut.full.units.len() > open.full.units.len());
    // The matching is cut into row bands of at most the target each.
    let m = matching(&cut);
    assert!(m.len() >= 4, "{m:?}");
    assert!(m.iter().all(|&ms| ms <= target * 1.1), "{m:?} vs {target}");
    // Cutting costs little: the halos of smaller bands stay within 3 %,
    // and no unit gets longer.
    assert!(
        cut.full.gflop() <= open.full.gflop() * 1.03,
        "{} vs {} GFLOP",
        cut.full.gflop(),
        open.full.gflop()
    );
    assert!(cut.full.longest_unit_ms() <= open.full.longest_unit_ms());
}

#[test]
fn sizes_parse_and_print() {
    assert_eq!(parse_bytes("1GiB").unwrap(), 1 << 30);
    assert_eq!(parse_bytes("768MiB").unwrap(), 768 << 20);
    assert_eq!(parse_bytes("1.25 GiB").unwrap(), 1280 << 20);
    assert_eq!(parse_bytes("4096").unwrap(), 4096);
    assert_eq!(parse_bytes("2g").unwrap(), 2 << 30);
    assert!(parse_bytes("lots").is_err());
    assert!(parse_bytes("3 parsecs").is_err());
    assert!(parse_bytes("-1G").is_err());
    assert_eq!(fmt_bytes(1280 << 20), "1.25 GiB");
    assert_eq!(fmt_bytes(384 << 20), "384.0 MiB");
}
