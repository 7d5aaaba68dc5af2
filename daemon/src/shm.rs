//! Service names and the shared-memory budget the configured limits imply.

use iceoryx2::prelude::ServiceName;
use s2m2_schemas::{
    Outputs, request_event_service_name, request_service_name, response_event_service_name,
    response_layout, status_service_name,
};

use crate::config::DaemonConfig;

/// The four iceoryx2 service names of one daemon.
#[derive(Debug, Clone)]
pub struct ServiceNames {
    pub request: ServiceName,
    pub request_event: ServiceName,
    pub response_event: ServiceName,
    pub status: ServiceName,
}

impl ServiceNames {
    /// Names under `base` (already validated by the configuration).
    pub fn new(base: &str) -> Result<Self, String> {
        let name = |s: String| ServiceName::new(&s).map_err(|e| format!("{s:?}: {e:?}"));
        Ok(ServiceNames {
            request: name(request_service_name(base))?,
            request_event: name(request_event_service_name(base))?,
            response_event: name(response_event_service_name(base))?,
            status: name(status_service_name(base))?,
        })
    }
}

/// Sizes of the shared-memory segments, from iceoryx2's sizing rules.
///
/// The segments are sparse files in /dev/shm: `*_reserved_bytes` is their
/// apparent size, and only chunks that are actually used take memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShmBudget {
    /// Largest request payload a client may send.
    pub max_request_bytes: usize,
    /// Largest response payload (all three planes of the largest frame).
    pub max_response_bytes: usize,
    /// Response chunks the daemon's segment holds.
    pub response_chunks: usize,
    /// Apparent size of the daemon's response segment.
    pub server_reserved_bytes: usize,
    /// Request chunks one client's segment holds.
    pub request_chunks_per_client: usize,
    /// Responses that can be in use at once: the one being computed plus one
    /// borrowed by each client. This is what the daemon's segment can commit.
    pub server_touched_bytes: usize,
}

impl ShmBudget {
    /// The budget of `config`'s limits.
    pub fn for_config(c: &DaemonConfig) -> ShmBudget {
        let max_request_bytes = c.limits().max_payload_bytes;
        let max_response_bytes =
            response_layout(c.max_frame_width, c.max_frame_height, Outputs::ALL)
                .map_or(usize::MAX, |l| l.total_len);
        let clients = c.max_clients as usize;
        let in_flight = c.in_flight_per_client as usize;
        // max_clients × 2 × active requests × (response buffer + borrowed +
        // loaned), 2 each: a preview and the final answer.
        let response_chunks = clients * 2 * in_flight * 6;
        // max_servers × 2 × active requests + loaned requests.
        let request_chunks_per_client = 2 * in_flight + 1;
        ShmBudget {
            max_request_bytes,
            max_response_bytes,
            response_chunks,
            server_reserved_bytes: response_chunks.saturating_mul(max_response_bytes),
            request_chunks_per_client,
            // Each client's request in progress holds its final and preview loans.
            server_touched_bytes: (2 * clients + 1).saturating_mul(max_response_bytes),
        }
    }
}

impl std::fmt::Display for ShmBudget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mib = |b: usize| b as f64 / (1024.0 * 1024.0);
        write!(
            f,
            "responses up to {:.1} MiB: daemon segment {} chunks = {:.0} MiB reserved (sparse), \
             at most {:.0} MiB in use; requests up to {:.1} MiB: {} chunks per client segment",
            mib(self.max_response_bytes),
            self.response_chunks,
            mib(self.server_reserved_bytes),
            mib(self.server_touched_bytes),
            mib(self.max_request_bytes),
            self.request_chunks_per_client,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_limits_budget() {
        let b = ShmBudget::for_config(&DaemonConfig::new("m.pth"));
        assert_eq!(b.max_request_bytes, 2 * 2448 * 2048 * 4);
        assert_eq!(b.max_response_bytes, 64 + 3 * 2448 * 2048 * 4);
        assert_eq!(b.response_chunks, 8 * 2 * 2 * 6);
        assert_eq!(b.server_reserved_bytes, 192 * b.max_response_bytes);
        assert_eq!(b.request_chunks_per_client, 5);
        assert_eq!(b.server_touched_bytes, 17 * b.max_response_bytes);
        assert!(b.to_string().contains("192 chunks"));
    }
}
