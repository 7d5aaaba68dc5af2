//! The daemon's configuration: a TOML file, optionally overridden from the
//! command line.
//!
//! Every key has a default (`checkpoint`: none, the classical engine
//! only); unknown keys are errors. A
//! [`DaemonConfig`] obtained from [`DaemonConfig::from_toml_str`],
//! [`DaemonConfig::from_file`] or [`DaemonConfig::apply_overrides`] has passed
//! [`DaemonConfig::validate`]. `daemon/s2m2d.example.toml` lists every key.

use std::collections::BTreeSet;
use std::fmt;
use std::path::{Path, PathBuf};
use std::time::Duration;

use iceoryx2::prelude::ServiceName;
use serde::{Deserialize, Serialize};

use s2m2_core::plan::{MIB, parse_bytes};
use s2m2_schemas::{
    DEFAULT_SERVICE_BASE, Limits, MAX_REFINEMENT_ITERATIONS, request_event_service_name,
    request_service_name, response_event_service_name, status_service_name,
};

/// Every key of the configuration file, in the order of the example file.
pub const KEYS: &[&str] = &[
    "service_name",
    "checkpoint",
    "backend",
    "adapter",
    "f16",
    "max_clients",
    "in_flight_per_client",
    "lane_depth",
    "max_frame_width",
    "max_frame_height",
    "queue_policy",
    "refinement_iterations",
    "log_filter",
    "housekeeping_interval_ms",
    "ipc_prefix",
    "memory_budget",
    "unit_target_ms",
    "preemption",
    "max_in_progress",
    "classical_paths",
];

/// Accepted range of `unit_target_ms`.
pub const UNIT_TARGET_MS_RANGE: (u32, u32) = (1, 60_000);
/// Accepted range of `max_in_progress`.
pub const MAX_IN_PROGRESS_RANGE: (u32, u32) = (1, 16);

/// Accepted range of `max_clients`.
pub const MAX_CLIENTS_RANGE: (u32, u32) = (1, 64);
/// Accepted range of `in_flight_per_client`.
pub const IN_FLIGHT_RANGE: (u32, u32) = (1, 8);
/// Accepted range of `lane_depth` (also at most `in_flight_per_client`).
pub const LANE_DEPTH_RANGE: (u32, u32) = (1, 8);
/// Accepted range of `max_frame_width` and `max_frame_height`.
pub const FRAME_SIDE_RANGE: (u32, u32) = (1, 16384);
/// Accepted range of `housekeeping_interval_ms`.
pub const HOUSEKEEPING_MS_RANGE: (u64, u64) = (10, 60_000);

/// Which compute backend the engine uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The CPU backend.
    Cpu,
    /// The wgpu (GPU) backend.
    Wgpu,
    /// wgpu when an adapter is found, else the CPU.
    Auto,
}

impl Backend {
    /// The name used in the configuration file.
    pub const fn as_str(self) -> &'static str {
        match self {
            Backend::Cpu => "cpu",
            Backend::Wgpu => "wgpu",
            Backend::Auto => "auto",
        }
    }
}

impl fmt::Display for Backend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What happens to a request that arrives while its client's lane is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum QueuePolicy {
    /// The oldest queued request of that client is answered `Dropped` and the
    /// new one takes its place (a camera wants the newest frame).
    Latest,
    /// The new request is answered `Overloaded`.
    Reject,
}

impl QueuePolicy {
    /// The name used in the configuration file.
    pub const fn as_str(self) -> &'static str {
        match self {
            QueuePolicy::Latest => "latest",
            QueuePolicy::Reject => "reject",
        }
    }
}

impl fmt::Display for QueuePolicy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Why a configuration could not be loaded or is not valid.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Not valid TOML, a key of the wrong type, or an unknown key (the
    /// message names the key and its line).
    #[error("invalid config {origin}: {source}")]
    Parse {
        /// The file name, or `<string>`.
        origin: String,
        /// The parser's message.
        source: Box<toml::de::Error>,
    },
    /// A key has a value outside its range.
    #[error("invalid value {value} for `{key}`: expected {expected}")]
    Invalid {
        /// The key.
        key: &'static str,
        /// The offending value, as written in TOML.
        value: String,
        /// What would have been accepted.
        expected: String,
    },
}

fn default_service_name() -> String {
    DEFAULT_SERVICE_BASE.to_owned()
}
fn default_backend() -> Backend {
    Backend::Auto
}
fn default_max_clients() -> u32 {
    8
}
fn default_in_flight_per_client() -> u32 {
    2
}
fn default_max_frame_width() -> u32 {
    2448
}
fn default_max_frame_height() -> u32 {
    2048
}
fn default_queue_policy() -> QueuePolicy {
    QueuePolicy::Latest
}
fn default_refinement_iterations() -> u8 {
    3
}
fn default_log_filter() -> String {
    "info".to_owned()
}
fn default_housekeeping_interval_ms() -> u64 {
    500
}

fn default_unit_target_ms() -> u32 {
    200
}
fn default_preemption() -> bool {
    true
}
fn default_max_in_progress() -> u32 {
    4
}
fn default_lane_depth() -> u32 {
    1
}
fn default_classical_paths() -> u8 {
    s2m2_core::sgm::SgmPaths::default().count() as u8
}

/// iceoryx2's own default prefix.
fn default_ipc_prefix() -> String {
    "iox2_".to_owned()
}

/// The daemon's configuration. See `daemon/README.md` for every key.
///
/// It serializes to the TOML it was read from (a path that is not UTF-8
/// lossily); [`DaemonConfig::effective_toml`] writes it with comments.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DaemonConfig {
    /// Base of all service names (`"{service_name}/depth"`, ...).
    #[serde(default = "default_service_name")]
    pub service_name: String,
    /// The model checkpoint (`.pth` or `.safetensors`); `None` (the key
    /// left out): no network, every request is answered by the classical
    /// engine.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        serialize_with = "serialize_path"
    )]
    pub checkpoint: Option<PathBuf>,
    /// Compute backend.
    #[serde(default = "default_backend")]
    pub backend: Backend,
    /// The GPU adapter for wgpu/auto: part of its name (case-insensitive);
    /// empty = the first hardware adapter (wgpu also takes a software one).
    #[serde(default)]
    pub adapter: String,
    /// On wgpu: matrix products in half precision (needs SHADER_F16).
    #[serde(default)]
    pub f16: bool,
    /// Clients that may connect at once.
    #[serde(default = "default_max_clients")]
    pub max_clients: u32,
    /// Requests one client may have outstanding at once.
    #[serde(default = "default_in_flight_per_client")]
    pub in_flight_per_client: u32,
    /// Requests of one client that may wait for the engine (its lane).
    #[serde(default = "default_lane_depth")]
    pub lane_depth: u32,
    /// Widest accepted frame, in pixels.
    #[serde(default = "default_max_frame_width")]
    pub max_frame_width: u32,
    /// Tallest accepted frame, in pixels.
    #[serde(default = "default_max_frame_height")]
    pub max_frame_height: u32,
    /// What happens when a client's lane is full.
    #[serde(default = "default_queue_policy")]
    pub queue_policy: QueuePolicy,
    /// Local refinement iterations when a request asks for the server default.
    #[serde(default = "default_refinement_iterations")]
    pub refinement_iterations: u8,
    /// `RUST_LOG`-style filter for the daemon's log.
    #[serde(default = "default_log_filter")]
    pub log_filter: String,
    /// Period of the housekeeping tick (dead-client cleanup, statistics).
    #[serde(default = "default_housekeeping_interval_ms")]
    pub housekeeping_interval_ms: u64,
    /// Prefix of every iceoryx2 file (shared memory, sockets): daemons and
    /// clients only see each other under the same prefix.
    #[serde(default = "default_ipc_prefix")]
    pub ipc_prefix: String,
    /// Working memory all requests in progress may hold together, e.g.
    /// `"1.25GiB"`; empty = no limit (only `max_in_progress` bounds them).
    #[serde(default)]
    pub memory_budget: String,
    /// How long one work unit should take, ms: the planner cuts the
    /// matching and the banded chains to about this.
    #[serde(default = "default_unit_target_ms")]
    pub unit_target_ms: u32,
    /// Switch between requests of different clients at work-unit
    /// boundaries; off = whole frames one at a time.
    #[serde(default = "default_preemption")]
    pub preemption: bool,
    /// Requests (of different clients) in progress at once.
    #[serde(default = "default_max_in_progress")]
    pub max_in_progress: u32,
    /// The classical engine's aggregation paths: 8, 5 or 3.
    #[serde(default = "default_classical_paths")]
    pub classical_paths: u8,
    /// Camera streams the daemon subscribes to (`[[stream]]` tables).
    #[serde(default, rename = "stream")]
    pub streams: Vec<StreamConfig>,
    /// Calibrated stereo rigs requests may name (`[[rig]]` tables).
    #[serde(default, rename = "rig")]
    pub rigs: Vec<RigConfig>,
}

/// One `[[rig]]` table: a calibrated stereo rig. A request whose `rig`
/// field is its `id` gets its pair rectified first (a raw calibration) and
/// may ask for a depth plane.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RigConfig {
    /// A name for logs and the status report: 1 to 64 of `A-Z a-z 0-9 _ - .`.
    pub name: String,
    /// What a request's `rig` field names: 1..=65535, unique.
    pub id: u16,
    /// Middlebury `calib.txt`, or an OpenCV YAML/XML file: rectified (P1 P2
    /// or Q) or raw (K1 D1 K2 D2 R T with the image size).
    pub calibration: PathBuf,
    /// For a raw calibration: OpenCV's `stereoRectify` alpha, 0 (only valid
    /// pixels) ..= 1 (every source pixel), negative: no scaling.
    #[serde(default)]
    pub alpha: f64,
    /// Pixels less confident than this (0..=1) have no depth (0).
    #[serde(default)]
    pub min_confidence: f32,
}

/// Rigs one daemon may hold.
pub const MAX_RIGS: usize = 64;

/// One `[[stream]]` table: a camera stream the daemon serves.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct StreamConfig {
    /// The stream's name (its services are `{service_name}/stream/{name}/…`).
    pub name: String,
    /// Depth subscribers that may read the stream at once.
    #[serde(default = "default_stream_subscribers")]
    pub max_subscribers: u32,
}

fn default_stream_subscribers() -> u32 {
    4
}

/// Accepted range of a stream's `max_subscribers`.
pub const STREAM_SUBSCRIBERS_RANGE: (u32, u32) = (1, 32);
/// Streams one daemon may serve.
pub const MAX_STREAMS: usize = 16;

/// Values given on the command line; each `Some` replaces the file's value.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Overrides {
    /// Replaces `service_name`.
    pub service_name: Option<String>,
    /// Sets `checkpoint` (taken as given, relative to the working directory).
    pub checkpoint: Option<PathBuf>,
    /// Replaces `backend`.
    pub backend: Option<Backend>,
    /// Replaces `adapter`.
    pub adapter: Option<String>,
    /// Replaces `f16`.
    pub f16: Option<bool>,
    /// Replaces `max_clients`.
    pub max_clients: Option<u32>,
    /// Replaces `in_flight_per_client`.
    pub in_flight_per_client: Option<u32>,
    /// Replaces `lane_depth`.
    pub lane_depth: Option<u32>,
    /// Replaces `max_frame_width`.
    pub max_frame_width: Option<u32>,
    /// Replaces `max_frame_height`.
    pub max_frame_height: Option<u32>,
    /// Replaces `queue_policy`.
    pub queue_policy: Option<QueuePolicy>,
    /// Replaces `refinement_iterations`.
    pub refinement_iterations: Option<u8>,
    /// Replaces `log_filter`.
    pub log_filter: Option<String>,
    /// Replaces `housekeeping_interval_ms`.
    pub housekeeping_interval_ms: Option<u64>,
    /// Replaces `ipc_prefix`.
    pub ipc_prefix: Option<String>,
    /// Replaces `memory_budget`.
    pub memory_budget: Option<String>,
    /// Replaces `unit_target_ms`.
    pub unit_target_ms: Option<u32>,
    /// Replaces `preemption`.
    pub preemption: Option<bool>,
    /// Replaces `max_in_progress`.
    pub max_in_progress: Option<u32>,
}

impl Overrides {
    /// The keys these overrides set, in the order of [`KEYS`].
    pub fn keys(&self) -> Vec<&'static str> {
        let set = [
            ("service_name", self.service_name.is_some()),
            ("checkpoint", self.checkpoint.is_some()),
            ("backend", self.backend.is_some()),
            ("adapter", self.adapter.is_some()),
            ("f16", self.f16.is_some()),
            ("max_clients", self.max_clients.is_some()),
            ("in_flight_per_client", self.in_flight_per_client.is_some()),
            ("lane_depth", self.lane_depth.is_some()),
            ("max_frame_width", self.max_frame_width.is_some()),
            ("max_frame_height", self.max_frame_height.is_some()),
            ("queue_policy", self.queue_policy.is_some()),
            (
                "refinement_iterations",
                self.refinement_iterations.is_some(),
            ),
            ("log_filter", self.log_filter.is_some()),
            (
                "housekeeping_interval_ms",
                self.housekeeping_interval_ms.is_some(),
            ),
            ("ipc_prefix", self.ipc_prefix.is_some()),
            ("memory_budget", self.memory_budget.is_some()),
            ("unit_target_ms", self.unit_target_ms.is_some()),
            ("preemption", self.preemption.is_some()),
            ("max_in_progress", self.max_in_progress.is_some()),
        ];
        set.into_iter()
            .filter(|(_, s)| *s)
            .map(|(k, _)| k)
            .collect()
    }
}

/// Where an effective value came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// Neither the file nor a flag set it.
    Default,
    /// The configuration file.
    File,
    /// A command-line flag (which wins over the file).
    Flag,
}

impl Origin {
    /// `default`, `file` or `flag`.
    pub const fn as_str(self) -> &'static str {
        match self {
            Origin::Default => "default",
            Origin::File => "file",
            Origin::Flag => "flag",
        }
    }
}

/// Which keys the file and the flags set (see [`Origin`]).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Origins {
    /// Top-level keys of the file (`stream` for `[[stream]]` tables).
    pub file: BTreeSet<String>,
    /// Keys set by flags ([`Overrides::keys`]).
    pub flags: BTreeSet<&'static str>,
}

impl Origins {
    /// Where `key`'s value came from.
    pub fn of(&self, key: &str) -> Origin {
        if self.flags.contains(key) {
            Origin::Flag
        } else if self.file.contains(key) {
            Origin::File
        } else {
            Origin::Default
        }
    }
}

fn serialize_path<S: serde::Serializer>(p: &Option<PathBuf>, s: S) -> Result<S::Ok, S::Error> {
    match p {
        Some(p) => s.serialize_str(&p.to_string_lossy()),
        None => s.serialize_none(),
    }
}

impl DaemonConfig {
    /// The defaults with a checkpoint. Not validated (the checkpoint might
    /// be empty); see [`DaemonConfig::validate`].
    pub fn new(checkpoint: impl Into<PathBuf>) -> Self {
        DaemonConfig {
            checkpoint: Some(checkpoint.into()),
            ..Self::classical()
        }
    }

    /// The defaults without a checkpoint: the classical engine only.
    pub fn classical() -> Self {
        DaemonConfig {
            service_name: default_service_name(),
            checkpoint: None,
            backend: default_backend(),
            adapter: String::new(),
            f16: false,
            max_clients: default_max_clients(),
            in_flight_per_client: default_in_flight_per_client(),
            lane_depth: default_lane_depth(),
            max_frame_width: default_max_frame_width(),
            max_frame_height: default_max_frame_height(),
            queue_policy: default_queue_policy(),
            refinement_iterations: default_refinement_iterations(),
            log_filter: default_log_filter(),
            housekeeping_interval_ms: default_housekeeping_interval_ms(),
            ipc_prefix: default_ipc_prefix(),
            memory_budget: String::new(),
            unit_target_ms: default_unit_target_ms(),
            preemption: default_preemption(),
            max_in_progress: default_max_in_progress(),
            classical_paths: default_classical_paths(),
            streams: Vec::new(),
            rigs: Vec::new(),
        }
    }

    /// Parses and validates a TOML document. A relative `checkpoint` stays
    /// relative (to the working directory).
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        Self::parse(text, "<string>")
    }

    /// Reads, parses and validates a TOML file. A relative `checkpoint` is taken
    /// relative to the directory of the file.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        Self::read_file(path.as_ref()).map(|(config, _)| config)
    }

    /// [`DaemonConfig::from_file`], and the top-level keys the file sets
    /// (`stream` for `[[stream]]` tables): what `s2m2d --check-config`
    /// marks as coming from the file.
    pub fn from_file_with_keys(
        path: impl AsRef<Path>,
    ) -> Result<(Self, BTreeSet<String>), ConfigError> {
        let path = path.as_ref();
        let (config, text) = Self::read_file(path)?;
        // The same text just parsed as a configuration: valid TOML.
        let table: toml::Table = toml::from_str(&text).map_err(|e| ConfigError::Parse {
            origin: path.display().to_string(),
            source: Box::new(e),
        })?;
        Ok((config, table.keys().cloned().collect()))
    }

    /// Reads, parses and validates the file; the configuration and the text.
    fn read_file(path: &Path) -> Result<(Self, String), ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let mut config = Self::parse(&text, &path.display().to_string())?;
        if let Some(ckpt) = &mut config.checkpoint
            && ckpt.is_relative()
            && let Some(dir) = path.parent()
        {
            *ckpt = dir.join(&*ckpt);
        }
        Ok((config, text))
    }

    fn parse(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let config: DaemonConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_owned(),
            source: Box::new(e),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// Applies command-line values, then validates the result. On error `self`
    /// is left unchanged.
    pub fn apply_overrides(&mut self, o: &Overrides) -> Result<(), ConfigError> {
        let mut c = self.clone();
        if let Some(v) = &o.service_name {
            c.service_name.clone_from(v);
        }
        if let Some(v) = &o.checkpoint {
            c.checkpoint = Some(v.clone());
        }
        if let Some(v) = o.backend {
            c.backend = v;
        }
        if let Some(v) = &o.adapter {
            c.adapter.clone_from(v);
        }
        if let Some(v) = o.f16 {
            c.f16 = v;
        }
        if let Some(v) = o.max_clients {
            c.max_clients = v;
        }
        if let Some(v) = o.in_flight_per_client {
            c.in_flight_per_client = v;
        }
        if let Some(v) = o.lane_depth {
            c.lane_depth = v;
        }
        if let Some(v) = o.max_frame_width {
            c.max_frame_width = v;
        }
        if let Some(v) = o.max_frame_height {
            c.max_frame_height = v;
        }
        if let Some(v) = o.queue_policy {
            c.queue_policy = v;
        }
        if let Some(v) = o.refinement_iterations {
            c.refinement_iterations = v;
        }
        if let Some(v) = &o.log_filter {
            c.log_filter.clone_from(v);
        }
        if let Some(v) = o.housekeeping_interval_ms {
            c.housekeeping_interval_ms = v;
        }
        if let Some(v) = &o.ipc_prefix {
            c.ipc_prefix.clone_from(v);
        }
        if let Some(v) = &o.memory_budget {
            c.memory_budget.clone_from(v);
        }
        if let Some(v) = o.unit_target_ms {
            c.unit_target_ms = v;
        }
        if let Some(v) = o.preemption {
            c.preemption = v;
        }
        if let Some(v) = o.max_in_progress {
            c.max_in_progress = v;
        }
        c.validate()?;
        *self = c;
        Ok(())
    }

    /// Checks every value against its range; the first bad key is reported.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_service_name(&self.service_name)?;
        if self
            .checkpoint
            .as_ref()
            .is_some_and(|c| c.as_os_str().is_empty())
        {
            return Err(invalid(
                "checkpoint",
                "\"\"",
                "a path to a .pth or .safetensors file (leave the key out for the classical engine only)",
            ));
        }
        if self.adapter.len() > 256 || self.adapter.chars().any(char::is_control) {
            return Err(invalid(
                "adapter",
                format!("{:?}", self.adapter),
                "part of an adapter name: at most 256 bytes, no control characters",
            ));
        }
        if self.f16 && self.backend == Backend::Cpu {
            return Err(invalid(
                "f16",
                "true",
                "false with backend = \"cpu\" (half precision needs wgpu or auto)",
            ));
        }
        if !self.adapter.is_empty() && self.backend == Backend::Cpu {
            return Err(invalid(
                "adapter",
                format!("{:?}", self.adapter),
                "\"\" with backend = \"cpu\" (an adapter needs wgpu or auto)",
            ));
        }
        check_range("max_clients", self.max_clients, MAX_CLIENTS_RANGE)?;
        check_range(
            "in_flight_per_client",
            self.in_flight_per_client,
            IN_FLIGHT_RANGE,
        )?;
        check_range("lane_depth", self.lane_depth, LANE_DEPTH_RANGE)?;
        if self.lane_depth > self.in_flight_per_client {
            return Err(invalid(
                "lane_depth",
                self.lane_depth,
                format!(
                    "at most in_flight_per_client ({})",
                    self.in_flight_per_client
                ),
            ));
        }
        check_range("max_frame_width", self.max_frame_width, FRAME_SIDE_RANGE)?;
        check_range("max_frame_height", self.max_frame_height, FRAME_SIDE_RANGE)?;
        check_range(
            "refinement_iterations",
            self.refinement_iterations,
            (0, MAX_REFINEMENT_ITERATIONS),
        )?;
        check_log_filter(&self.log_filter)?;
        check_range(
            "housekeeping_interval_ms",
            self.housekeeping_interval_ms,
            HOUSEKEEPING_MS_RANGE,
        )?;
        check_ipc_prefix(&self.ipc_prefix)?;
        if !self.memory_budget.trim().is_empty() {
            match parse_bytes(&self.memory_budget) {
                Ok(b) if b >= MIB => {}
                _ => {
                    return Err(invalid(
                        "memory_budget",
                        format!("{:?}", self.memory_budget),
                        "a size of at least 1 MiB such as \"768MiB\" or \"1.25GiB\", or \"\" for none",
                    ));
                }
            }
        }
        check_range("unit_target_ms", self.unit_target_ms, UNIT_TARGET_MS_RANGE)?;
        check_range(
            "max_in_progress",
            self.max_in_progress,
            MAX_IN_PROGRESS_RANGE,
        )?;
        if self.classical_paths_set().is_none() {
            return Err(invalid(
                "classical_paths",
                self.classical_paths,
                "8, 5 or 3 (the classical engine's aggregation paths)",
            ));
        }
        if self.streams.len() > MAX_STREAMS {
            return Err(invalid(
                "stream",
                format!("{} tables", self.streams.len()),
                format!("at most {MAX_STREAMS} streams"),
            ));
        }
        for (i, st) in self.streams.iter().enumerate() {
            let earlier = self.streams[..i].iter().map(|o| o.name.as_str());
            check_table_name("stream.name", "[[stream]]", &st.name, earlier)?;
            check_range(
                "stream.max_subscribers",
                st.max_subscribers,
                STREAM_SUBSCRIBERS_RANGE,
            )?;
        }
        self.validate_rigs()
    }

    fn validate_rigs(&self) -> Result<(), ConfigError> {
        if self.rigs.len() > MAX_RIGS {
            return Err(invalid(
                "rig",
                format!("{} tables", self.rigs.len()),
                format!("at most {MAX_RIGS} rigs"),
            ));
        }
        for (i, rig) in self.rigs.iter().enumerate() {
            let earlier = &self.rigs[..i];
            let names = earlier.iter().map(|o| o.name.as_str());
            check_table_name("rig.name", "[[rig]]", &rig.name, names)?;
            if rig.id == 0 || earlier.iter().any(|o| o.id == rig.id) {
                return Err(invalid(
                    "rig.id",
                    rig.id,
                    "1..=65535, an id no other [[rig]] has (0 means no rig)",
                ));
            }
            if rig.calibration.as_os_str().is_empty() {
                return Err(invalid(
                    "rig.calibration",
                    "\"\"",
                    "the path of a calib.txt or OpenCV YAML/XML calibration",
                ));
            }
            if !(-1.0..=1.0).contains(&rig.alpha) {
                return Err(invalid(
                    "rig.alpha",
                    rig.alpha,
                    "-1 ..= 1 (0 valid pixels only, 1 every source pixel, negative no scaling)",
                ));
            }
            if !(0.0..=1.0).contains(&rig.min_confidence) {
                return Err(invalid("rig.min_confidence", rig.min_confidence, "0 ..= 1"));
            }
        }
        Ok(())
    }

    /// `classical_paths` as the engine's setting (`None` when not 8, 5 or 3).
    pub fn classical_paths_set(&self) -> Option<s2m2_core::sgm::SgmPaths> {
        s2m2_core::sgm::SgmPaths::from_count(self.classical_paths.into())
    }

    /// `memory_budget` in bytes (`None`: no limit). Validated values parse.
    pub fn memory_budget_bytes(&self) -> Option<u64> {
        let t = self.memory_budget.trim();
        if t.is_empty() {
            None
        } else {
            parse_bytes(t).ok()
        }
    }

    /// Requests in progress at once: 1 without preemption.
    pub fn in_progress_limit(&self) -> usize {
        if self.preemption {
            self.max_in_progress as usize
        } else {
            1
        }
    }

    /// The request limits the server checks frames against (the network is
    /// served when there is a checkpoint).
    pub fn limits(&self) -> Limits {
        Limits {
            max_memory_budget: self.memory_budget_bytes(),
            network: self.checkpoint.is_some(),
            ..Limits::for_max_frame(self.max_frame_width, self.max_frame_height)
        }
    }

    /// The housekeeping period.
    pub fn housekeeping_interval(&self) -> Duration {
        Duration::from_millis(self.housekeeping_interval_ms)
    }

    /// Every value as a TOML document that [`DaemonConfig::from_toml_str`]
    /// reads back to `self`: the keys in the order of [`KEYS`], each with a
    /// comment saying where it came from, then the `[[stream]]` tables. A
    /// `checkpoint` of `None` is a comment (the key left out).
    pub fn effective_toml(&self, origins: &Origins) -> Result<String, toml::ser::Error> {
        let table = toml::Table::try_from(self)?;
        let mut lines: Vec<(String, String)> = Vec::with_capacity(KEYS.len());
        for &key in KEYS {
            let origin = origins.of(key).as_str();
            match table.get(key) {
                Some(value) => lines.push((format!("{key} = {value}"), origin.to_owned())),
                None => lines.push((
                    format!("# {key}: none"),
                    format!("{origin}: the classical engine only"),
                )),
            }
        }
        // Comments in one column, unless a line is too long for it.
        let column = lines
            .iter()
            .map(|(l, _)| l.len())
            .filter(|&n| n <= 40)
            .max()
            .unwrap_or(0);
        let mut out = String::new();
        for (line, comment) in lines {
            out.push_str(&format!("{line:column$}  # {comment}\n"));
        }
        let stream_origin = origins.of("stream").as_str();
        for st in &self.streams {
            out.push_str(&format!("\n[[stream]]  # {stream_origin}\n"));
            out.push_str(&format!(
                "name = {}\nmax_subscribers = {}\n",
                toml::Value::String(st.name.clone()),
                st.max_subscribers
            ));
        }
        let rig_origin = origins.of("rig").as_str();
        for rig in &self.rigs {
            out.push_str(&format!("\n[[rig]]  # {rig_origin}\n"));
            let table = toml::Table::try_from(rig)?;
            out.push_str(&toml::to_string(&table)?);
        }
        Ok(out)
    }
}

/// A table's `name`: 1 to 64 of `A-Z a-z 0-9 _ - .`, none of `earlier`.
fn check_table_name<'a>(
    key: &'static str,
    table: &str,
    name: &str,
    mut earlier: impl Iterator<Item = &'a str>,
) -> Result<(), ConfigError> {
    if !s2m2_schemas::valid_stream_name(name) {
        return Err(invalid(
            key,
            format!("{name:?}"),
            "1 to 64 of A-Z a-z 0-9 _ - .",
        ));
    }
    if earlier.any(|o| o == name) {
        return Err(invalid(
            key,
            format!("{name:?}"),
            format!("a name no other {table} has"),
        ));
    }
    Ok(())
}

fn invalid(
    key: &'static str,
    value: impl fmt::Display,
    expected: impl Into<String>,
) -> ConfigError {
    ConfigError::Invalid {
        key,
        value: value.to_string(),
        expected: expected.into(),
    }
}

fn check_range<T: PartialOrd + fmt::Display + Copy>(
    key: &'static str,
    value: T,
    (lo, hi): (T, T),
) -> Result<(), ConfigError> {
    if value < lo || value > hi {
        return Err(invalid(key, value, format!("{lo}..={hi}")));
    }
    Ok(())
}

/// The base must make every derived name a valid iceoryx2 service name, and be
/// printable ASCII without spaces, not starting or ending with `/`.
fn check_service_name(base: &str) -> Result<(), ConfigError> {
    let bad = |why: &str| invalid("service_name", format!("{base:?}"), why);
    if base.is_empty() {
        return Err(bad("a non-empty name"));
    }
    if !base.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(bad("printable ASCII characters without spaces"));
    }
    if base.starts_with('/') || base.ends_with('/') {
        return Err(bad("a name that does not start or end with '/'"));
    }
    for name in [
        request_service_name(base),
        request_event_service_name(base),
        response_event_service_name(base),
        status_service_name(base),
    ] {
        if let Err(e) = ServiceName::new(&name) {
            return Err(bad(&format!(
                "a base that makes {name:?} a valid iceoryx2 service name \
                 (at most {} bytes; {e})",
                ServiceName::max_len()
            )));
        }
    }
    Ok(())
}

/// The prefix starts every iceoryx2 file name; the schemas' configuration
/// builder is the one place that knows what it may contain.
fn check_ipc_prefix(prefix: &str) -> Result<(), ConfigError> {
    s2m2_schemas::iceoryx2_config(prefix)
        .map(|_| ())
        .map_err(|_| {
            invalid(
                "ipc_prefix",
                format!("{prefix:?}"),
                "1 to 64 of the characters A-Z a-z 0-9 . _ -",
            )
        })
}

fn check_log_filter(filter: &str) -> Result<(), ConfigError> {
    let bad = |why: String| invalid("log_filter", format!("{filter:?}"), why);
    if filter.trim().is_empty() {
        return Err(bad(
            "a non-empty filter such as \"info\" or \"warn,s2m2=debug\"".to_owned(),
        ));
    }
    tracing_subscriber::EnvFilter::try_new(filter)
        .map_err(|e| bad(format!("a RUST_LOG-style filter ({e})")))?;
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests;
