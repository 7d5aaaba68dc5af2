//! Service names and the shared-memory budget the configured limits imply.

use iceoryx2::prelude::ServiceName;
use s2m2_schemas::{
    DEPTH_BORROWED, Outputs, PAYLOAD_ALIGNMENT, REQUEST_HEADER_SIZE, RESPONSE_HEADER_SIZE,
    request_event_service_name, request_service_name, response_event_service_name, response_layout,
    status_service_name,
};

use crate::config::{DaemonConfig, StreamConfig};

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
    /// Largest preview payload (the three planes at scale 2).
    pub max_preview_bytes: usize,
    /// Response chunks the daemon's segment holds.
    pub response_chunks: usize,
    /// Apparent size of the daemon's response segment.
    pub server_reserved_bytes: usize,
    /// Request chunks one client's segment holds.
    pub request_chunks_per_client: usize,
    /// Responses that can be in use at once: the final answer and the
    /// preview (at most scale 2) of every request in flight, whether the
    /// daemon is still writing them or the client holds them. This is what
    /// the daemon's segment can commit.
    pub server_touched_bytes: usize,
    /// Apparent size (`st_size`) of the daemon's response segment file, by
    /// iceoryx2 0.10's chunk rule: [`PAYLOAD_ALIGNMENT`] bytes of segment
    /// per payload byte, see [`segment_chunk_bytes`]. Only the first
    /// [`PAYLOAD_ALIGNMENT`]-th of each chunk is ever written.
    pub server_apparent_bytes: usize,
    /// Apparent size of a client's request segment once it has grown for
    /// the largest request the daemon accepts: `s2m2-client` lets its
    /// segment grow by powers of two (iceoryx2's `PowerOfTwo` strategy
    /// rounds the chunk up), from 5 chunks of its `initial_request_bytes`.
    pub request_apparent_bytes_per_client: usize,
}

/// Bytes iceoryx2 0.10 reserves per chunk of a `[u8]` slice of `len` bytes
/// whose payload alignment is raised to `payload_alignment` (as the
/// depth service does, see `schemas/README.md`): its own header of
/// `port_header` bytes (alignment 8), the user header, and then
/// `align(1, payload_alignment) = payload_alignment` bytes per slice element —
/// iceoryx2 counts an element of a slice with a raised alignment as a whole
/// alignment unit, although the slice it hands out has `len` contiguous bytes.
pub fn segment_chunk_bytes(
    port_header: usize,
    user_header: usize,
    payload_alignment: usize,
    len: usize,
) -> usize {
    let align = |v: usize, a: usize| v.div_ceil(a).saturating_mul(a);
    let headers = align(align(port_header, 8) + user_header, payload_alignment);
    align(
        headers.saturating_add(payload_alignment.saturating_mul(len)),
        payload_alignment,
    )
}

impl ShmBudget {
    /// The budget of `config`'s limits.
    pub fn for_config(c: &DaemonConfig) -> ShmBudget {
        let max_request_bytes = c.limits().max_payload_bytes;
        let max_response_bytes =
            response_layout(c.max_frame_width, c.max_frame_height, Outputs::ALL)
                .map_or(usize::MAX, |l| l.total_len);
        // The largest preview is at scale 2.
        let (pw, ph) = s2m2_core::plan::preview_size(
            c.max_frame_width as usize,
            c.max_frame_height as usize,
            2,
        );
        let dim = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
        let max_preview_bytes =
            response_layout(dim(pw), dim(ph), Outputs::ALL).map_or(usize::MAX, |l| l.total_len);
        let clients = c.max_clients as usize;
        let in_flight = c.in_flight_per_client as usize;
        // max_clients × 2 × active requests × (response buffer + borrowed +
        // loaned), 2 each: a preview and the final answer.
        let response_chunks = clients * 2 * in_flight * 6;
        // max_servers × 2 × active requests + loaned requests.
        let request_chunks_per_client = 2 * in_flight + 1;
        let response_chunk = segment_chunk_bytes(
            size_of::<iceoryx2::service::header::request_response::ResponseHeader>(),
            RESPONSE_HEADER_SIZE,
            PAYLOAD_ALIGNMENT,
            max_response_bytes,
        );
        let request_chunk = segment_chunk_bytes(
            size_of::<iceoryx2::service::header::request_response::RequestHeader>(),
            REQUEST_HEADER_SIZE,
            PAYLOAD_ALIGNMENT,
            max_request_bytes,
        );
        // A segment is its chunks plus room to align the first one.
        let segment = |chunk: usize, chunks: usize| {
            chunk
                .saturating_mul(chunks)
                .saturating_add(PAYLOAD_ALIGNMENT - 1)
        };
        ShmBudget {
            server_apparent_bytes: segment(response_chunk, response_chunks),
            request_apparent_bytes_per_client: segment(
                request_chunk
                    .checked_next_power_of_two()
                    .unwrap_or(usize::MAX),
                request_chunks_per_client,
            ),
            max_request_bytes,
            max_response_bytes,
            max_preview_bytes,
            response_chunks,
            server_reserved_bytes: response_chunks.saturating_mul(max_response_bytes),
            request_chunks_per_client,
            // Every chunk in use belongs to a request in flight (the
            // daemon's loans too): its final answer and its preview.
            server_touched_bytes: clients
                .saturating_mul(in_flight)
                .saturating_mul(max_response_bytes.saturating_add(max_preview_bytes)),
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

impl ShmBudget {
    /// The line the daemon prints after the budget: the apparent sizes of
    /// the segment files, and why they are larger than the budget.
    pub fn apparent_sizes(&self) -> String {
        let gib = |b: usize| b as f64 / (1024.0 * 1024.0 * 1024.0);
        format!(
            "segment files have {PAYLOAD_ALIGNMENT} times that apparent size (iceoryx2 reserves \
             {PAYLOAD_ALIGNMENT} bytes per byte of a {PAYLOAD_ALIGNMENT}-byte aligned slice and \
             writes only the first part of each chunk): daemon segment {:.1} GiB, a client's \
             request segment up to {:.1} GiB, never written beyond the budget",
            gib(self.server_apparent_bytes),
            gib(self.request_apparent_bytes_per_client),
        )
    }

    /// A warning when the responses that can be in use at once do not fit
    /// the `/dev/shm` file system of `shm_bytes` bytes (writing past it
    /// would end in SIGBUS), else `None`.
    pub fn capacity_warning(&self, shm_bytes: u64) -> Option<String> {
        let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
        let in_use = self.server_touched_bytes as u64;
        (in_use > shm_bytes).then(|| {
            format!(
                "warning: up to {:.0} MiB of responses can be in use at once, more than the \
                 {:.0} MiB of /dev/shm: a write beyond it ends the writer with SIGBUS; lower \
                 max_clients or the largest frame, or enlarge /dev/shm",
                mib(in_use),
                mib(shm_bytes),
            )
        })
    }
}

/// The daemon's segments of one configured stream: its final and its
/// preview results publishers (`PowerOfTwo`, from 4 KiB chunks).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamShm {
    /// The stream's name.
    pub name: String,
    /// Chunks of each of the two segments, by iceoryx2's publisher rule:
    /// `max_subscribers` × (1 buffered + [`DEPTH_BORROWED`] borrowed) +
    /// 1 history + 2 loans.
    pub chunks_per_segment: usize,
    /// What the two segments can hold written: chunks × (the largest
    /// result + the largest preview).
    pub reserved_bytes: usize,
}

impl StreamShm {
    /// The segments of `stream` under the largest result and preview of `budget`.
    pub fn new(stream: &StreamConfig, budget: &ShmBudget) -> StreamShm {
        let chunks_per_segment = (stream.max_subscribers as usize)
            .saturating_mul(1 + DEPTH_BORROWED)
            .saturating_add(1 + 2);
        StreamShm {
            name: stream.name.clone(),
            chunks_per_segment,
            reserved_bytes: chunks_per_segment.saturating_mul(
                budget
                    .max_response_bytes
                    .saturating_add(budget.max_preview_bytes),
            ),
        }
    }
}

/// Everything in /dev/shm a configuration can make hold, at most: the
/// daemon's response segment, the clients' request segments and the
/// streams' result segments (what `s2m2d --check-config` prints).
///
/// Not counted: the status, trace and event services (a few KiB), a
/// growing segment's predecessor while its last sample is still held, and
/// the cameras' own frames segments (`2 × (1 + FRAMES_BORROWED) + 1` chunks
/// of a frame each, the camera's choice of size).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShmTotals {
    /// The request-response budget.
    pub budget: ShmBudget,
    /// `max_clients`: one request segment each.
    pub clients: usize,
    /// What the clients' request segments can hold written: clients ×
    /// chunks × the largest request.
    pub clients_reserved_bytes: usize,
    /// Each `[[stream]]`'s result segments.
    pub streams: Vec<StreamShm>,
}

impl ShmTotals {
    /// The totals of `config`'s limits.
    pub fn for_config(config: &DaemonConfig) -> ShmTotals {
        let budget = ShmBudget::for_config(config);
        let clients = config.max_clients as usize;
        ShmTotals {
            clients,
            clients_reserved_bytes: clients
                .saturating_mul(budget.request_chunks_per_client)
                .saturating_mul(budget.max_request_bytes),
            streams: config
                .streams
                .iter()
                .map(|st| StreamShm::new(st, &budget))
                .collect(),
            budget,
        }
    }

    /// The streams' segments together.
    pub fn streams_reserved_bytes(&self) -> usize {
        self.streams
            .iter()
            .fold(0, |a, s| a.saturating_add(s.reserved_bytes))
    }

    /// The daemon's segments: responses and streams.
    pub fn daemon_reserved_bytes(&self) -> usize {
        self.budget
            .server_reserved_bytes
            .saturating_add(self.streams_reserved_bytes())
    }

    /// Everything counted: the daemon's and the clients' segments.
    pub fn total_reserved_bytes(&self) -> usize {
        self.daemon_reserved_bytes()
            .saturating_add(self.clients_reserved_bytes)
    }

    /// The figures as commented TOML lines (`#   key = value  # what`),
    /// then the apparent sizes and, given the size of /dev/shm, its size
    /// and the capacity warning if there is one.
    pub fn report_lines(&self, dev_shm_bytes: Option<u64>) -> Vec<String> {
        let b = &self.budget;
        let row = |key: &str, value: usize, what: String| (format!("{key} = {value}"), what);
        let mut rows: Vec<(String, String)> = vec![
            row(
                "max_request_bytes",
                b.max_request_bytes,
                format!(
                    "{}: two images of the largest frame, 4 B a pixel",
                    size(b.max_request_bytes)
                ),
            ),
            row(
                "max_response_bytes",
                b.max_response_bytes,
                format!(
                    "{}: the header and three f32 planes",
                    size(b.max_response_bytes)
                ),
            ),
            row(
                "max_preview_bytes",
                b.max_preview_bytes,
                format!("{}: the same at preview scale 2", size(b.max_preview_bytes)),
            ),
            row(
                "response_chunks",
                b.response_chunks,
                "the daemon's segment: max_clients × in_flight × 2 × 6".to_owned(),
            ),
            row(
                "responses_reserved_bytes",
                b.server_reserved_bytes,
                format!(
                    "{}: chunks × the largest response (a sparse file)",
                    size(b.server_reserved_bytes)
                ),
            ),
            row(
                "responses_in_use_bytes",
                b.server_touched_bytes,
                format!(
                    "{}: in use at most, answer + preview per request in flight",
                    size(b.server_touched_bytes)
                ),
            ),
            row(
                "request_chunks_per_client",
                b.request_chunks_per_client,
                "a client's segment: 2 × in_flight + 1".to_owned(),
            ),
            row(
                "clients_reserved_bytes",
                self.clients_reserved_bytes,
                format!(
                    "{}: {} clients × {} chunks × the largest request",
                    size(self.clients_reserved_bytes),
                    self.clients,
                    b.request_chunks_per_client
                ),
            ),
        ];
        for st in &self.streams {
            rows.push((
                format!(
                    "stream_reserved_bytes.{} = {}",
                    toml_key(&st.name),
                    st.reserved_bytes
                ),
                format!(
                    "{}: 2 segments (final, preview) of {} chunks",
                    size(st.reserved_bytes),
                    st.chunks_per_segment
                ),
            ));
        }
        rows.push(row(
            "streams_reserved_bytes",
            self.streams_reserved_bytes(),
            if self.streams.is_empty() {
                "no [[stream]]".to_owned()
            } else {
                size(self.streams_reserved_bytes())
            },
        ));
        rows.push(row(
            "total_reserved_bytes",
            self.total_reserved_bytes(),
            format!(
                "{}: responses + clients + streams, all written",
                size(self.total_reserved_bytes())
            ),
        ));
        if let Some(shm) = dev_shm_bytes {
            rows.push((
                format!("dev_shm_bytes = {shm}"),
                format!("{}: /dev/shm on this host", size_u64(shm)),
            ));
        }
        let column = rows.iter().map(|(l, _)| l.len()).max().unwrap_or(0);
        let mut lines: Vec<String> = rows
            .into_iter()
            .map(|(l, c)| format!("#   {l:column$}  # {c}"))
            .collect();
        lines.extend(wrap_comment(&b.apparent_sizes()));
        if let Some(w) = dev_shm_bytes.and_then(|s| b.capacity_warning(s)) {
            lines.extend(wrap_comment(&w));
        }
        lines
    }
}

/// `text` as `# ` comment lines of at most about 88 characters.
fn wrap_comment(text: &str) -> Vec<String> {
    let mut lines = Vec::new();
    let mut line = String::from("#");
    for word in text.split_whitespace() {
        if line.len() > 1 && line.len() + 1 + word.len() > 88 {
            lines.push(std::mem::replace(&mut line, String::from("#")));
        }
        line.push(' ');
        line.push_str(word);
    }
    if line.len() > 1 {
        lines.push(line);
    }
    lines
}

/// A TOML key: bare when it may be, else quoted.
fn toml_key(name: &str) -> String {
    if !name.is_empty()
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
    {
        name.to_owned()
    } else {
        format!("{:?}", name)
    }
}

/// Bytes in the largest binary unit that keeps at least 1 of it.
fn size(bytes: usize) -> String {
    size_u64(bytes as u64)
}

fn size_u64(bytes: u64) -> String {
    const KIB: f64 = 1024.0;
    let b = bytes as f64;
    if b >= KIB * KIB * KIB {
        format!("{:.1} GiB", b / (KIB * KIB * KIB))
    } else if b >= KIB * KIB {
        format!("{:.1} MiB", b / (KIB * KIB))
    } else if b >= KIB {
        format!("{:.1} KiB", b / KIB)
    } else {
        format!("{bytes} B")
    }
}

/// Size in bytes of the file system holding `/dev/shm`, if it can be read.
pub fn dev_shm_bytes() -> Option<u64> {
    let path = c"/dev/shm";
    let mut st = std::mem::MaybeUninit::<libc::statvfs>::uninit();
    // SAFETY: `path` is NUL-terminated and `st` is a writable statvfs buffer
    // that statvfs(3) fills when it returns 0.
    let rc = unsafe { libc::statvfs(path.as_ptr(), st.as_mut_ptr()) };
    if rc != 0 {
        return None;
    }
    // SAFETY: statvfs returned 0, so it initialised `st`.
    let st = unsafe { st.assume_init() };
    (st.f_blocks as u64).checked_mul(st.f_frsize as u64)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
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
        // 8 clients × 2 in flight × (a final answer + a 1224×1024 preview).
        let preview = 64 + 3 * 1224 * 1024 * 4;
        assert_eq!(
            b.server_touched_bytes,
            8 * 2 * (b.max_response_bytes + preview)
        );
        assert!(b.to_string().contains("192 chunks"));
    }

    #[test]
    fn the_apparent_size_is_the_alignment_times_the_payload_plus_headers() {
        let b = ShmBudget::for_config(&DaemonConfig::new("m.pth"));
        // Measured on a running s2m2d with the defaults: 739 272 094 670
        // bytes, that is these chunks plus 911 bytes of iceoryx2's own.
        assert_eq!(
            segment_chunk_bytes(48, 256, 64, b.max_response_bytes),
            320 + 64 * b.max_response_bytes
        );
        assert!(b.server_apparent_bytes >= 64 * b.server_reserved_bytes);
        assert!(b.server_apparent_bytes <= 64 * b.server_reserved_bytes + 192 * 512);
        assert!(b.request_apparent_bytes_per_client >= 5 * 64 * b.max_request_bytes);
        assert!(
            b.apparent_sizes().contains("daemon segment 688.5 GiB"),
            "{}",
            b.apparent_sizes()
        );
        assert_eq!(segment_chunk_bytes(48, 256, 64, 0), 320);
    }

    #[test]
    fn the_totals_add_the_clients_and_the_streams() {
        let mut c = DaemonConfig::classical();
        c.max_clients = 3;
        c.max_frame_width = 640;
        c.max_frame_height = 480;
        let t = ShmTotals::for_config(&c);
        let (response, preview, request) = (
            64 + 3 * 640 * 480 * 4,
            64 + 3 * 320 * 240 * 4,
            2 * 640 * 480 * 4,
        );
        assert_eq!(t.budget.max_preview_bytes, preview);
        assert_eq!(t.clients_reserved_bytes, 3 * 5 * request);
        assert_eq!(t.streams_reserved_bytes(), 0);
        assert_eq!(
            t.total_reserved_bytes(),
            3 * 2 * 2 * 6 * response + 3 * 5 * request
        );
        c.streams.push(StreamConfig {
            name: "front".into(),
            max_subscribers: 4,
        });
        let t = ShmTotals::for_config(&c);
        // 4 subscribers × (1 buffered + 2 borrowed) + 1 history + 2 loans.
        assert_eq!(t.streams[0].chunks_per_segment, 15);
        assert_eq!(t.streams_reserved_bytes(), 15 * (response + preview));
        let lines = t.report_lines(Some(1 << 40));
        assert!(
            lines
                .iter()
                .any(|l| l.contains("stream_reserved_bytes.front = ")),
            "{lines:?}"
        );
        let table: toml::Table = toml::from_str(
            &lines
                .iter()
                .filter_map(|l| l.strip_prefix("#   "))
                .collect::<Vec<_>>()
                .join("\n"),
        )
        .unwrap();
        assert_eq!(
            table["total_reserved_bytes"].as_integer(),
            Some(t.total_reserved_bytes() as i64)
        );
        assert!(
            lines.iter().all(|l| !l.contains("warning")),
            "1 TiB of /dev/shm fits: {lines:?}"
        );
    }

    #[test]
    fn the_capacity_warning_names_both_sizes() {
        let b = ShmBudget::for_config(&DaemonConfig::new("m.pth"));
        assert_eq!(b.capacity_warning(24 << 30), None);
        let w = b.capacity_warning(512 << 20).unwrap_or_default();
        assert!(
            w.contains("1148 MiB") && w.contains("512 MiB of /dev/shm"),
            "{w}"
        );
    }
}
