//! `s2m2-daemon`: the depth-service daemon `s2m2d`.
//!
//! For now this crate holds the daemon's configuration ([`config`]); the
//! iceoryx2 server, scheduler and engine worker are being built.

pub mod config;

pub use config::{Backend, ConfigError, DaemonConfig, Overrides, QueuePolicy};
