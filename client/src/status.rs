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
    let deadline = Instant::now() + timeout;
    loop {
        match subscriber.receive() {
            Ok(Some(sample)) => {
                return StatusReport::from_json(sample.payload())
                    .map_err(|e| StatusError::Malformed(e.to_string()));
            }
            Ok(None) => {}
            Err(e) => {
                return Err(StatusError::Ipc {
                    what: "receiving the report",
                    detail: format!("{e:?}"),
                });
            }
        }
        if Instant::now() >= deadline {
            if service.dynamic_config().number_of_publishers() == 0 {
                return Err(StatusError::NoDaemon {
                    service: name,
                    prefix: options.ipc_prefix.clone(),
                });
            }
            return Err(StatusError::Timeout(timeout));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}
