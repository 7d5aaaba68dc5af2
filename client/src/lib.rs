//! `s2m2-client`: talk to the `s2m2d` depth service over shared memory.
//!
//! ```no_run
//! use std::time::Duration;
//! use s2m2_client::{Client, ClientOptions, SubmitOptions};
//! use s2m2_schemas::PixelFormat;
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let client = Client::connect(&ClientOptions::default())?;
//! // Loan a frame in shared memory and write the pixels in place.
//! let mut frame = client.loan_frame(640, 480, PixelFormat::Rgb8)?;
//! let (left, right) = frame.images_mut();
//! left.fill(128);
//! right.fill(128);
//! let pending = frame.submit(&SubmitOptions::default())?;
//! let result = pending.wait(Duration::from_secs(30))?;
//! let disparity: &[f32] = result.disparity().unwrap_or(&[]);
//! println!("{} values, {:?}", disparity.len(), result.header().timings);
//! # Ok(())
//! # }
//! ```
//!
//! Nothing is copied between processes: the frame is written straight into
//! the loaned request, and the result planes are slices of the daemon's
//! response in shared memory, valid while the [`DepthResult`] lives. A client
//! outlives daemon restarts: a request sent while no daemon runs times out
//! (or fails with [`SubmitError::NoDaemon`]), and the next one after a restart
//! succeeds without reconnecting.

mod client;
mod error;
#[cfg(feature = "zenoh")]
mod remote;
mod resources;
mod result;
mod status;
mod stream;
mod trace;

pub use client::{
    Client, ClientOptions, EngineChoice, Frame, Pending, SubmitOptions, UnknownEngineName,
};
pub use error::{ConnectError, SubmitError, WaitError};
#[cfg(feature = "zenoh")]
pub use remote::{RemoteClient, RemoteDepthSubscriber, RemoteOptions, RemotePending};
pub use resources::{ProcessResources, ResourcesError};
pub use result::{Answer, DepthResult, Relayed};
/// The engine that answered ([`DepthResult::engine`]).
pub use s2m2_schemas::{Engine, StreamStamp};
pub use status::{StatusError, StatusWatcher, read_status};
pub use stream::{DepthSubscriber, StreamError, StreamFrame, StreamPublisher};
