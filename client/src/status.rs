//! Reading the daemon's status report.

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use s2m2_schemas::{StatusReport, status_service_name};

use crate::client::ClientOptions;

/// Why [`read_status`] failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StatusError {
    /// No daemon has created the status service.
    #[error("no s2m2 daemon publishes {service:?} (ipc prefix {prefix:?})")]
    NoDaemon { service: String, prefix: String },
    /// The service exists but no report arrived in time.
    #[error("no status report within {0:?}")]
    Timeout(Duration),
    /// The report is not valid JSON of the expected shape.
    #[error("malformed status report: {0}")]
    Malformed(String),
    /// Any other iceoryx2 failure.
    #[error("iceoryx2: {what}: {detail}")]
    Ipc { what: &'static str, detail: String },
}

/// Subscribes to the status service and returns the latest report (the
/// daemon keeps one in the service's history, refreshed when anything changes).
pub fn read_status(
    options: &ClientOptions,
    timeout: Duration,
) -> Result<StatusReport, StatusError> {
    StatusWatcher::open(options)?.next(timeout)
}

/// A subscription to the status reports, for views that follow the daemon
/// (`s2m2 top`). The daemon publishes a report when anything changed, at most
/// once per housekeeping tick.
pub struct StatusWatcher {
    service_name: String,
    prefix: String,
    service: iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        crate::client::Svc,
        [u8],
        (),
    >,
    subscriber: iceoryx2::port::subscriber::Subscriber<crate::client::Svc, [u8], ()>,
    // Dropped last: the ports above belong to it.
    _node: Node<crate::client::Svc>,
}

impl std::fmt::Debug for StatusWatcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StatusWatcher")
            .field("service", &self.service_name)
            .field("prefix", &self.prefix)
            .finish_non_exhaustive()
    }
}

impl StatusWatcher {
    /// Opens the status service of the daemon `options` name.
    pub fn open(options: &ClientOptions) -> Result<StatusWatcher, StatusError> {
        let name = status_service_name(&options.service);
        let ipc = |what| move |e: String| StatusError::Ipc { what, detail: e };
        let node = crate::client::client_node(&options.ipc_prefix)
            .map_err(|(what, detail)| StatusError::Ipc { what, detail })?;
        let service_name = ServiceName::new(&name)
            .map_err(|e| format!("{e:?}"))
            .map_err(ipc("service name"))?;
        let service = node
            .service_builder(&service_name)
            .publish_subscribe::<[u8]>()
            .open()
            .map_err(|e| {
                let detail = format!("{e:?}");
                if detail.contains("DoesNotExist") {
                    StatusError::NoDaemon {
                        service: name.clone(),
                        prefix: options.ipc_prefix.clone(),
                    }
                } else {
                    StatusError::Ipc {
                        what: "opening the status service",
                        detail,
                    }
                }
            })?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| format!("{e:?}"))
            .map_err(ipc("creating the subscriber"))?;
        Ok(StatusWatcher {
            service_name: name,
            prefix: options.ipc_prefix.clone(),
            service,
            subscriber,
            _node: node,
        })
    }

    /// The newest report published since the last call, if any.
    pub fn try_next(&self) -> Result<Option<StatusReport>, StatusError> {
        let mut newest = None;
        loop {
            match self.subscriber.receive() {
                Ok(Some(sample)) => newest = Some(sample),
                Ok(None) => break,
                Err(e) => {
                    return Err(StatusError::Ipc {
                        what: "receiving the report",
                        detail: format!("{e:?}"),
                    });
                }
            }
        }
        newest
            .map(|sample| {
                StatusReport::from_json(sample.payload())
                    .map_err(|e| StatusError::Malformed(e.to_string()))
            })
            .transpose()
    }

    /// Waits up to `timeout` for a report newer than the last one returned.
    pub fn next(&self, timeout: Duration) -> Result<StatusReport, StatusError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(report) = self.try_next()? {
                return Ok(report);
            }
            if Instant::now() >= deadline {
                if !self.daemon_publishes() {
                    return Err(StatusError::NoDaemon {
                        service: self.service_name.clone(),
                        prefix: self.prefix.clone(),
                    });
                }
                return Err(StatusError::Timeout(timeout));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Whether a daemon still publishes on the service.
    pub fn daemon_publishes(&self) -> bool {
        self.service.dynamic_config().number_of_publishers() > 0
    }
}
