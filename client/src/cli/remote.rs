//! `--remote ENDPOINT`: the same commands against a daemon on another host,
//! through its Zenoh bridge (feature `zenoh`).

use std::time::Duration;

use clap::Args;
use s2m2_client::{
    Answer, Client, DepthResult, DepthSubscriber, Pending, SubmitOptions, WaitError,
};
use s2m2_schemas::{PixelFormat, PlaneEncoding};

use super::DaemonArgs;

#[derive(Debug, Clone, Args)]
pub struct RemoteArgs {
    /// Reach the daemon on another host through its bridge (s2m2-bridge),
    /// e.g. tcp/10.0.0.2:7447. Needs a build with the `zenoh` feature.
    #[arg(long, value_name = "ENDPOINT")]
    pub remote: Option<String>,
    /// With --remote: how the planes travel back: f32 (exact) or f16 (half
    /// the bytes; relative error ≤ 2^-11).
    #[arg(long, value_name = "ENC", default_value = "f32", requires = "remote")]
    pub planes: PlaneEncoding,
}

#[cfg(feature = "zenoh")]
impl RemoteArgs {
    fn options(&self, endpoint: &str, daemon: &DaemonArgs) -> s2m2_client::RemoteOptions {
        s2m2_client::RemoteOptions {
            service: daemon.service.clone(),
            encoding: self.planes,
            ..s2m2_client::RemoteOptions::new(endpoint)
        }
    }
}

#[cfg(not(feature = "zenoh"))]
fn no_zenoh() -> anyhow::Error {
    anyhow::anyhow!(
        "--remote needs the zenoh feature: cargo build --release -p s2m2-client --features zenoh"
    )
}

/// A connection to the daemon, local or remote.
pub enum Connection {
    Local(Client),
    #[cfg(feature = "zenoh")]
    Remote(s2m2_client::RemoteClient),
}

impl Connection {
    pub fn open(daemon: &DaemonArgs, remote: &RemoteArgs) -> anyhow::Result<Connection> {
        match &remote.remote {
            None => Ok(Connection::Local(daemon.connect()?)),
            #[cfg(feature = "zenoh")]
            Some(endpoint) => {
                use anyhow::Context;
                let client = s2m2_client::RemoteClient::connect(&remote.options(endpoint, daemon))
                    .with_context(|| format!("cannot reach the bridge at {endpoint}"))?;
                Ok(Connection::Remote(client))
            }
            #[cfg(not(feature = "zenoh"))]
            Some(_) => Err(no_zenoh()),
        }
    }

    pub fn submit_copy(
        &self,
        left: &[u8],
        right: &[u8],
        size: (u32, u32),
        format: PixelFormat,
        options: &SubmitOptions,
    ) -> Result<AnyPending<'_>, s2m2_client::SubmitError> {
        let (w, h) = (size.0, size.1);
        Ok(match self {
            Connection::Local(c) => {
                AnyPending::Local(c.submit_copy(left, right, w, h, format, options)?)
            }
            #[cfg(feature = "zenoh")]
            Connection::Remote(c) => {
                AnyPending::Remote(c.submit_copy(left, right, w, h, format, options)?)
            }
        })
    }
}

/// A request in flight, local or remote.
pub enum AnyPending<'c> {
    Local(Pending<'c>),
    #[cfg(feature = "zenoh")]
    Remote(s2m2_client::RemotePending),
}

impl AnyPending<'_> {
    pub fn next(&self, timeout: Duration) -> Result<Answer, WaitError> {
        match self {
            AnyPending::Local(p) => p.next(timeout),
            #[cfg(feature = "zenoh")]
            AnyPending::Remote(p) => p.next(timeout),
        }
    }
}

/// A stream subscriber, local or remote.
pub enum AnySubscriber {
    Local(DepthSubscriber),
    #[cfg(feature = "zenoh")]
    Remote(s2m2_client::RemoteDepthSubscriber),
}

impl AnySubscriber {
    pub fn open(
        daemon: &DaemonArgs,
        remote: &RemoteArgs,
        name: &str,
        previews: bool,
    ) -> anyhow::Result<AnySubscriber> {
        match &remote.remote {
            None => {
                let opts = daemon.options();
                Ok(AnySubscriber::Local(if previews {
                    DepthSubscriber::open_previews(&opts, name)?
                } else {
                    DepthSubscriber::open(&opts, name)?
                }))
            }
            #[cfg(feature = "zenoh")]
            Some(endpoint) => {
                use s2m2_client::RemoteDepthSubscriber as R;
                let opts = remote.options(endpoint, daemon);
                Ok(AnySubscriber::Remote(if previews {
                    R::open_previews(&opts, name)?
                } else {
                    R::open(&opts, name)?
                }))
            }
            #[cfg(not(feature = "zenoh"))]
            Some(_) => Err(no_zenoh()),
        }
    }

    pub fn next(&self, timeout: Duration) -> Result<DepthResult, WaitError> {
        match self {
            AnySubscriber::Local(s) => s.next(timeout),
            #[cfg(feature = "zenoh")]
            AnySubscriber::Remote(s) => s.next(timeout),
        }
    }
}
