//! The status report the daemon publishes on `"{base}/status"`.
//!
//! The service is publish-subscribe with a `[u8]` payload holding one UTF-8
//! JSON object (this struct, serialised with `serde_json`) and history 1, so
//! a subscriber that connects late still gets the latest report. JSON keeps the
//! report readable from any language and lets fields be added without a
//! protocol bump; readers must ignore fields they do not know.

use serde::{Deserialize, Serialize};

/// One status snapshot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusReport {
    /// [`PROTOCOL_VERSION`](crate::PROTOCOL_VERSION) of the daemon.
    pub protocol_version: u32,
    /// Process id of the daemon.
    pub daemon_pid: u32,
    /// Wall-clock start of the daemon, ms since the Unix epoch (uptime = now − this).
    pub started_unix_ms: u64,
    /// When this report was published, ms since the Unix epoch.
    pub published_unix_ms: u64,
    /// The loaded network.
    pub model: ModelStatus,
    /// Compute backend (`"cpu"`, `"wgpu"`).
    pub backend: String,
    /// The device the backend runs on, in words.
    pub device: String,
    /// The GPU adapter on the wgpu backend (`null` on the CPU).
    #[serde(default)]
    pub adapter: Option<AdapterStatus>,
    /// The limits requests are held to.
    pub limits: LimitsStatus,
    /// Whether the engine is computing a request right now.
    pub engine_busy: bool,
    /// Counters summed over every client seen since start.
    pub totals: Counters,
    /// One entry per client currently connected or with requests queued.
    pub clients: Vec<ClientStatus>,
    /// How the engine is shared between requests: preemption, work units and
    /// the memory budget.
    #[serde(default)]
    pub scheduling: SchedulingStatus,
    /// The requests started and not yet finished (computing, or suspended
    /// between work units), oldest first.
    #[serde(default)]
    pub in_progress: Vec<InProgressStatus>,
    /// Which engines the daemon serves, its default, and how many answers
    /// each gave (absent from a protocol-3 daemon's report: empty).
    #[serde(default)]
    pub engines: EnginesStatus,
    /// The span the clients' [`RecentStatus`] cover, seconds (0 from a
    /// daemon that does not report them).
    #[serde(default)]
    pub recent_window_s: f64,
    /// The calibrated rigs requests may name (`rig` field), in the
    /// configuration's order; empty from a daemon without any.
    #[serde(default)]
    pub rigs: Vec<RigStatus>,
}

/// One calibrated rig of the daemon (`[[rig]]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct RigStatus {
    /// What a request's `rig` field names.
    #[serde(default)]
    pub id: u16,
    #[serde(default)]
    pub name: String,
    /// Whether its pairs are rectified by the daemon (a raw calibration).
    #[serde(default)]
    pub rectifies: bool,
    /// The image size it is calibrated for, `null` when any.
    #[serde(default)]
    pub width: Option<u32>,
    #[serde(default)]
    pub height: Option<u32>,
    /// The rectified geometry: `Z = focal_px · baseline_m / (d + doffs)`.
    #[serde(default)]
    pub focal_px: f64,
    #[serde(default)]
    pub baseline_m: f64,
    #[serde(default)]
    pub doffs: f64,
    /// Pixels less confident than this have no depth.
    #[serde(default)]
    pub min_confidence: f32,
    /// Pairs the daemon rectified so far on the host (a preview, the
    /// classical engine, the CPU backend) and in the network's input step on
    /// the GPU.
    #[serde(default)]
    pub rectified_on_host: u64,
    #[serde(default)]
    pub rectified_on_device: u64,
}

/// The engines a daemon serves ([`Engine`](crate::Engine) names).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct EnginesStatus {
    /// The engines requests may ask for: `["s2m2", "classical"]` with a
    /// checkpoint, `["classical"]` without.
    #[serde(default)]
    pub served: Vec<String>,
    /// The engine of requests that ask for the daemon's default (`engine` 0).
    #[serde(default)]
    pub default: String,
    /// Answers (`ok`) computed by the network.
    #[serde(default)]
    pub network_answers: u64,
    /// Answers (`ok`) computed by the classical engine, fallbacks included.
    #[serde(default)]
    pub classical_answers: u64,
    /// Of those, answers given by the classical engine in place of the
    /// network, which could not meet the request's deadline.
    #[serde(default)]
    pub fallback_answers: u64,
}

/// How the daemon schedules work on its one engine.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct SchedulingStatus {
    /// Whether a request may be suspended between work units so that another
    /// one runs.
    #[serde(default)]
    pub preemption: bool,
    /// The duration the planner aims at for one work unit, ms.
    #[serde(default)]
    pub unit_target_ms: f64,
    /// The daemon's working-memory budget in bytes (`null` = none).
    #[serde(default)]
    pub memory_budget_bytes: Option<u64>,
    /// The sum of the plans' predicted peaks of the requests in progress, bytes.
    #[serde(default)]
    pub memory_reserved_bytes: u64,
    /// Most requests that may be in progress (started, not finished) at once.
    #[serde(default)]
    pub max_in_progress: u32,
    /// The longest work unit measured so far, ms: the bound on how long a
    /// newly arrived request waits for the engine beyond its own compute.
    #[serde(default)]
    pub longest_unit_ms: f64,
    /// Work units the engine has run since the daemon started.
    #[serde(default)]
    pub units_run: u64,
    /// Measured cost of the work on this device, ms per GFLOP of the
    /// planner's count (`null` until a unit has been timed); the deadline
    /// predictions use it.
    #[serde(default)]
    pub ms_per_gflop: Option<f64>,
}

/// One request in progress.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct InProgressStatus {
    /// The request's `request_id`.
    #[serde(default)]
    pub request_id: u64,
    /// The name of the client port that sent it ([`ClientStatus::name`]).
    #[serde(default)]
    pub client: String,
    /// Frame width, pixels.
    #[serde(default)]
    pub width: u32,
    /// Frame height, pixels.
    #[serde(default)]
    pub height: u32,
    /// Work units planned for the request.
    #[serde(default)]
    pub units_total: u32,
    /// Work units of those already done.
    #[serde(default)]
    pub units_done: u32,
    /// Memory reserved for it: its plan's predicted peak, bytes.
    #[serde(default)]
    pub reserved_bytes: u64,
    /// Whether the request asked for a preview (`preview` = 1).
    #[serde(default)]
    pub preview: bool,
    /// Whether it holds the engine right now; `false` = suspended between
    /// units or waiting for its first unit.
    #[serde(default)]
    pub running: bool,
    /// The engine computing it (`"s2m2"`, `"classical"`; empty from a
    /// protocol-3 daemon).
    #[serde(default)]
    pub engine: String,
}

/// The GPU adapter the daemon computes on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AdapterStatus {
    /// As wgpu names it (`s2m2 devices`).
    pub name: String,
    /// Graphics API: `"Vulkan"`, `"Metal"`, `"Dx12"`.
    pub backend: String,
    /// Driver name and version.
    pub driver: String,
    /// `"DiscreteGpu"`, `"IntegratedGpu"`, `"Cpu"` (software), ...
    pub device_type: String,
    /// Most device memory the buffer pool held at once, bytes.
    pub memory_high_water_bytes: u64,
    /// Device memory the buffer pool holds now (in use and idle), bytes;
    /// idle buffers no frame used for 8 frames are freed.
    #[serde(default)]
    pub memory_held_bytes: u64,
}

/// The network the daemon serves.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelStatus {
    /// Feature channels C.
    pub channels: u32,
    /// Transformer blocks N.
    pub blocks: u32,
    /// Number of parameters.
    pub parameters: u64,
    /// `"S"`, `"M"`, `"L"`, `"XL"` for the released sizes, else `null`.
    pub size_name: Option<String>,
    /// The checkpoint file as the daemon was given it.
    pub checkpoint: String,
}

/// The daemon's limits.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LimitsStatus {
    /// Clients that may connect at once.
    pub max_clients: u32,
    /// Requests one client may have outstanding.
    pub in_flight_per_client: u32,
    /// Requests of one client that may wait for the engine.
    pub lane_depth: u32,
    /// Largest accepted frame width.
    pub max_frame_width: u32,
    /// Largest accepted frame height.
    pub max_frame_height: u32,
    /// Largest accepted request payload, bytes.
    pub max_request_bytes: u64,
    /// Largest response payload, bytes.
    pub max_response_bytes: u64,
    /// `"latest"` or `"reject"`.
    pub queue_policy: String,
    /// Refinement iterations used for requests that ask for the default.
    pub default_refinement_iterations: u8,
}

/// What happened to the requests of one client (or of all).
///
/// Every received request ends in exactly one of the other counters, or is
/// still `pending` (queued or computing):
/// `received = answered + dropped + rejected + invalid + expired + errors +
/// abandoned + shutting_down + pending`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counters {
    /// Requests received.
    pub received: u64,
    /// Answered with status `ok`.
    pub answered: u64,
    /// Superseded by a newer request (policy `latest`), answered `dropped`.
    pub dropped: u64,
    /// Refused because the lane was full (policy `reject`), answered `overloaded`.
    pub rejected: u64,
    /// Failed validation, answered `invalid-request`.
    pub invalid: u64,
    /// Deadline passed before the engine started, answered `expired`.
    pub expired: u64,
    /// The engine failed, answered `engine-error`.
    pub errors: u64,
    /// The client was gone before its request was computed; not answered.
    pub abandoned: u64,
    /// Answered `shutting-down` while the daemon stopped.
    pub shutting_down: u64,
    /// Queued or computing now.
    pub pending: u64,
}

impl Counters {
    /// Sum of every final outcome plus `pending`; equals `received` in a
    /// consistent report.
    pub fn accounted(&self) -> u64 {
        self.answered
            + self.dropped
            + self.rejected
            + self.invalid
            + self.expired
            + self.errors
            + self.abandoned
            + self.shutting_down
            + self.pending
    }

    /// Adds `other` field by field.
    pub fn add(&mut self, other: &Counters) {
        self.received += other.received;
        self.answered += other.answered;
        self.dropped += other.dropped;
        self.rejected += other.rejected;
        self.invalid += other.invalid;
        self.expired += other.expired;
        self.errors += other.errors;
        self.abandoned += other.abandoned;
        self.shutting_down += other.shutting_down;
        self.pending += other.pending;
    }
}

/// A client's answers over the last [`StatusReport::recent_window_s`]
/// seconds, computed by the daemon when it publishes the report.
///
/// Latency is the daemon's `total_ns` of each answer (request received to
/// final response sent). The percentiles are nearest-rank over the answers
/// of the window, or over its last [`RECENT_LATENCY_SAMPLES`] when it holds
/// more; `frames_per_s` counts every answer of the window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct RecentStatus {
    /// Answers with status `ok` in the window.
    #[serde(default)]
    pub answers: u64,
    /// `answers` per second over the window (or over the time since the
    /// client's first request, when that is shorter).
    #[serde(default)]
    pub frames_per_s: f64,
    /// The latencies the percentiles are taken from (≤ `answers`).
    #[serde(default)]
    pub latency_samples: u64,
    /// Median latency, ms (`null` without answers).
    #[serde(default)]
    pub latency_p50_ms: Option<f64>,
    /// 99th-percentile latency, ms.
    #[serde(default)]
    pub latency_p99_ms: Option<f64>,
    /// Largest latency, ms.
    #[serde(default)]
    pub latency_max_ms: Option<f64>,
}

/// Most latencies per client the daemon keeps for [`RecentStatus`].
pub const RECENT_LATENCY_SAMPLES: usize = 4096;

/// One client's entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClientStatus {
    /// The client port's name (`s2m2-client` uses `"c<pid>-<n>"`).
    pub name: String,
    /// Process id of the client, when known.
    pub pid: Option<u32>,
    /// Whether the client is still connected.
    pub connected: bool,
    /// Requests waiting in this client's lane.
    pub queued: u32,
    /// This client's counters.
    pub counters: Counters,
    /// Its answers over the last seconds (absent from older daemons: zero).
    #[serde(default)]
    pub recent: RecentStatus,
}

impl StatusReport {
    /// The JSON bytes published on the service.
    pub fn to_json(&self) -> Vec<u8> {
        // Serialising plain structs of numbers and strings cannot fail.
        serde_json::to_vec(self).unwrap_or_default()
    }

    /// Parses a published payload.
    pub fn from_json(bytes: &[u8]) -> Result<StatusReport, serde_json::Error> {
        serde_json::from_slice(bytes)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn counters_account_and_add() {
        let a = Counters {
            received: 9,
            answered: 2,
            dropped: 1,
            rejected: 1,
            invalid: 1,
            expired: 1,
            errors: 1,
            abandoned: 1,
            shutting_down: 0,
            pending: 1,
        };
        assert_eq!(a.accounted(), 9);
        let mut t = Counters::default();
        t.add(&a);
        t.add(&a);
        assert_eq!(t.received, 18);
        assert_eq!(t.accounted(), 18);
    }

    #[test]
    fn json_round_trip_ignores_unknown_fields() {
        let r = StatusReport {
            protocol_version: 1,
            daemon_pid: 42,
            started_unix_ms: 1,
            published_unix_ms: 2,
            model: ModelStatus {
                channels: 128,
                blocks: 1,
                parameters: 10,
                size_name: Some("S".into()),
                checkpoint: "w.pth".into(),
            },
            backend: "cpu".into(),
            device: "cpu (2 threads)".into(),
            adapter: None,
            limits: LimitsStatus {
                max_clients: 8,
                in_flight_per_client: 2,
                lane_depth: 1,
                max_frame_width: 2448,
                max_frame_height: 2048,
                max_request_bytes: 1,
                max_response_bytes: 2,
                queue_policy: "latest".into(),
                default_refinement_iterations: 3,
            },
            engine_busy: false,
            totals: Counters::default(),
            clients: vec![ClientStatus {
                name: "c1-0".into(),
                pid: Some(1),
                connected: true,
                queued: 0,
                counters: Counters::default(),
                recent: RecentStatus {
                    answers: 30,
                    frames_per_s: 3.0,
                    latency_samples: 30,
                    latency_p50_ms: Some(41.5),
                    latency_p99_ms: Some(80.25),
                    latency_max_ms: Some(90.0),
                },
            }],
            scheduling: SchedulingStatus {
                preemption: true,
                unit_target_ms: 50.0,
                memory_budget_bytes: Some(8 << 30),
                memory_reserved_bytes: 3 << 30,
                max_in_progress: 4,
                longest_unit_ms: 61.5,
                units_run: 40,
                ms_per_gflop: Some(12.5),
            },
            in_progress: vec![InProgressStatus {
                request_id: 9,
                client: "c1-0".into(),
                width: 2448,
                height: 2048,
                units_total: 12,
                units_done: 5,
                reserved_bytes: 3 << 30,
                preview: false,
                running: true,
                engine: "s2m2".into(),
            }],
            engines: EnginesStatus {
                served: vec!["s2m2".into(), "classical".into()],
                default: "s2m2".into(),
                network_answers: 3,
                classical_answers: 2,
                fallback_answers: 1,
            },
            recent_window_s: 10.0,
            rigs: vec![RigStatus {
                id: 3,
                name: "front".into(),
                rectifies: true,
                width: Some(640),
                height: Some(480),
                focal_px: 700.5,
                baseline_m: 0.12,
                doffs: 1.5,
                min_confidence: 0.5,
                rectified_on_host: 2,
                rectified_on_device: 9,
            }],
        };
        let bytes = r.to_json();
        assert_eq!(StatusReport::from_json(&bytes).unwrap(), r);
        let mut v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
        v["future_field"] = serde_json::json!(7);
        assert_eq!(
            StatusReport::from_json(v.to_string().as_bytes()).unwrap(),
            r
        );
        assert!(StatusReport::from_json(b"{").is_err());

        // A report of an older daemon, without the scheduling fields, parses
        // with their defaults.
        let mut old = v.clone();
        let obj = old.as_object_mut().unwrap();
        obj.remove("scheduling");
        obj.remove("in_progress");
        obj.remove("engines");
        let parsed = StatusReport::from_json(old.to_string().as_bytes()).unwrap();
        assert_eq!(parsed.engines, EnginesStatus::default());
        assert_eq!(parsed.scheduling, SchedulingStatus::default());
        assert!(parsed.in_progress.is_empty());
        assert_eq!(parsed.clients, r.clients);
        // And partial objects fill in what is missing.
        v["scheduling"] = serde_json::json!({ "preemption": true });
        v["in_progress"] = serde_json::json!([{ "request_id": 3, "running": true }]);
        let parsed = StatusReport::from_json(v.to_string().as_bytes()).unwrap();
        assert!(parsed.scheduling.preemption);
        assert_eq!(parsed.scheduling.memory_budget_bytes, None);
        assert_eq!(parsed.in_progress[0].request_id, 3);
        assert!(parsed.in_progress[0].running && !parsed.in_progress[0].preview);
    }
}
