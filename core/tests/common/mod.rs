//! What the test files share.

/// What was opened, or `None` when no GPU adapter opens: the test then
/// passes vacuously and says it skipped. With `CI` set it fails instead, as
/// CI installs Mesa's Vulkan driver (`gpu_adapter_present_or_allowed` in
/// `gpu.rs` fails on every machine without one unless `S2M2_ALLOW_NO_GPU=1`).
pub fn opened_or_skip<T, E: std::fmt::Display>(result: Result<T, E>) -> Option<T> {
    match result {
        Ok(t) => Some(t),
        Err(e) => {
            assert!(
                std::env::var_os("CI").is_none(),
                "no GPU adapter in CI: {e}"
            );
            eprintln!("skipped: no GPU adapter: {e}");
            None
        }
    }
}
