//! `s2m2-daemon`: the depth-service daemon `s2m2d`.
//!
//! * [`config`]: the TOML configuration and command-line overrides.
//! * [`server`]: the IPC thread — iceoryx2 services, WaitSet loop,
//!   validation, answering, status.
//! * [`scheduler`]: per-client lanes, round-robin, the queue policies.
//! * [`engine`]: the worker thread that runs the model in place on shared memory.
//! * [`recent`]: each lane's answers over the last seconds, for the status.
//! * [`units`]: which request in progress computes its next work unit.
//! * [`rigs`]: the calibrated rigs requests may name (rectification, depth).
//! * [`shm`]: service names and the shared-memory budget.
//! * [`check`]: `s2m2d --check-config`'s report.
//! * [`logging`]: the log format (colours on a terminal only, journald).
//! * `bridge` (feature `zenoh`): the `s2m2-bridge` process across hosts.

#[cfg(feature = "zenoh")]
pub mod bridge;
pub mod check;
pub mod config;
pub mod engine;
pub mod logging;
pub mod recent;
pub mod rigs;
pub mod scheduler;
pub mod server;
pub mod shm;
mod source;
pub mod units;

pub use config::{Backend, ConfigError, DaemonConfig, Origin, Origins, Overrides, QueuePolicy};
