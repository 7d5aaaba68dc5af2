//! Times loading and one inference of a checkpoint on a synthetic pair.
use std::time::Instant;
fn main() {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .unwrap_or_else(|| "core/tests/fixtures/tiny/weights.pth".into());
    let w: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(96);
    let h: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(64);
    let t = Instant::now();
    let model = s2m2_core::Model::load(std::path::Path::new(&path)).expect("load");
    eprintln!("load {:?}", t.elapsed());
    let img: Vec<u8> = (0..w * h * 3).map(|i| ((i * 7919) % 251) as u8).collect();
    let view = s2m2_core::ImageView::rgb(w, h, &img);
    let t = Instant::now();
    let out = model.infer(view, view, &Default::default()).expect("infer");
    eprintln!("infer {:?}", t.elapsed());
    for (s, d) in &out.stage_times {
        eprintln!("  {s:<20} {d:?}");
    }
}
