//! Runs one golden case directory and prints its report.
fn main() {
    let dir = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "core/tests/fixtures/tiny".into());
    match s2m2_core::golden::check_case(std::path::Path::new(&dir)) {
        Ok(r) => println!("{r}"),
        Err(e) => eprintln!("error: {e}"),
    }
}
