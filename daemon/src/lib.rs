//! `s2m2-daemon`: the depth-service daemon `s2m2d`.
//!
//! * [`config`]: the TOML configuration and command-line overrides.
//! * [`server`]: the IPC thread — iceoryx2 services, WaitSet loop,
//!   validation, answering, status.
//! * [`scheduler`]: per-client lanes, round-robin, the queue policies.
//! * [`engine`]: the worker thread that runs the model in place on shared memory.
//! * [`recent`]: each lane's answers over the last seconds, for the status.
//! * [`units`]: which request in progress computes its next work unit.
//! * [`shm`]: service names and the shared-memory budget.
//! * `bridge` (feature `zenoh`): the `s2m2-bridge` process across hosts.

#[cfg(feature = "zenoh")]
pub mod bridge;
pub mod config;
pub mod engine;
pub mod recent;
pub mod scheduler;
pub mod server;
pub mod shm;
mod source;
pub mod units;

pub use config::{Backend, ConfigError, DaemonConfig, Overrides, QueuePolicy};
