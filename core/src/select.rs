//! Choosing a backend at run time: `cpu`, `wgpu` or `auto`, and a model on
//! whichever was chosen ([`AnyModel`]), for the CLI and the daemon.

use crate::network::band::UnitGate;
use crate::plan::PlanBackend;
use std::fmt;
use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use crate::backend::Backend;
use crate::backend::cpu::CpuBackend;
use crate::backend::gpu::{
    AdapterChoice, AdapterSummary, GpuBackend, GpuError, GpuOptions, PoolStats,
};
use crate::checkpoint::LoadProgress;
use crate::model::{
    DepthMaps, ImageView, InferError, InferOptions, LoadError, Model, OutputPlanes,
};
use crate::network::NetworkConfig;

/// Which backend runs the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BackendChoice {
    /// The CPU backend.
    Cpu,
    /// The wgpu backend: the named adapter, else the first hardware one,
    /// else a software one (lavapipe; for testing, it is slow).
    Wgpu,
    /// wgpu on a hardware adapter when there is one, else the CPU (never a
    /// software adapter, which is far slower than the CPU backend, unless
    /// it is named; a named adapter that is missing is an error).
    #[default]
    Auto,
}

impl BackendChoice {
    pub fn as_str(self) -> &'static str {
        match self {
            BackendChoice::Cpu => "cpu",
            BackendChoice::Wgpu => "wgpu",
            BackendChoice::Auto => "auto",
        }
    }
}

impl fmt::Display for BackendChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// An unknown backend name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown backend {0:?}: expected cpu, wgpu or auto")]
pub struct UnknownBackend(pub String);

impl FromStr for BackendChoice {
    type Err = UnknownBackend;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "cpu" => Ok(BackendChoice::Cpu),
            "wgpu" => Ok(BackendChoice::Wgpu),
            "auto" => Ok(BackendChoice::Auto),
            other => Err(UnknownBackend(other.to_owned())),
        }
    }
}

/// Errors of [`select_backend`] and [`AnyModel::load`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SelectError {
    #[error("backend wgpu: {0}")]
    Gpu(#[from] GpuError),
    #[error("an adapter ({0:?}) was named but the backend is cpu")]
    AdapterWithCpu(String),
    #[error("half precision (f16) is a wgpu option; the backend is cpu")]
    HalfWithCpu,
    #[error(transparent)]
    Load(#[from] LoadError),
}

/// What to open: the backend, optionally a named adapter, and whether the
/// GPU's matrix products run in half precision.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct BackendRequest {
    pub choice: BackendChoice,
    /// Part of an adapter's name (case-insensitive).
    pub adapter: Option<String>,
    /// See [`GpuOptions::f16`].
    pub f16: bool,
}

/// An opened backend.
#[derive(Debug)]
#[allow(clippy::large_enum_variant)] // one per process, never moved in a loop
pub enum SelectedBackend {
    Cpu(CpuBackend),
    Gpu(GpuBackend),
}

/// Opens the backend `request` asks for. Returns the backend and, where
/// `auto` fell back to the CPU, why.
pub fn select_backend(
    request: &BackendRequest,
) -> Result<(SelectedBackend, Option<String>), SelectError> {
    let adapter = request.adapter.as_deref();
    let named = adapter.map(|a| AdapterChoice::Named(a.to_owned()));
    let options = GpuOptions {
        f16: request.f16,
        ..GpuOptions::default()
    };
    match request.choice {
        BackendChoice::Cpu => match (adapter, request.f16) {
            (Some(a), _) => Err(SelectError::AdapterWithCpu(a.to_owned())),
            (None, true) => Err(SelectError::HalfWithCpu),
            (None, false) => Ok((SelectedBackend::Cpu(CpuBackend), None)),
        },
        BackendChoice::Wgpu => {
            let gpu = GpuBackend::with_options(&named.unwrap_or(AdapterChoice::Any), &options)?;
            Ok((SelectedBackend::Gpu(gpu), None))
        }
        BackendChoice::Auto => {
            let wanted = named.unwrap_or(AdapterChoice::Hardware);
            match GpuBackend::with_options(&wanted, &options) {
                Ok(gpu) if !gpu.context().adapter().software || adapter.is_some() => {
                    Ok((SelectedBackend::Gpu(gpu), None))
                }
                Ok(gpu) => Ok((
                    SelectedBackend::Cpu(CpuBackend),
                    Some(format!(
                        "{} is a software adapter; using the CPU",
                        gpu.context().adapter().name
                    )),
                )),
                // An adapter asked for by name must be there.
                Err(e) if adapter.is_some() => Err(e.into()),
                Err(e) => Ok((
                    SelectedBackend::Cpu(CpuBackend),
                    Some(format!("{e}; using the CPU")),
                )),
            }
        }
    }
}

/// A model on the CPU or the wgpu backend.
#[derive(Debug)]
#[allow(clippy::large_enum_variant)] // one per process, never moved in a loop
pub enum AnyModel {
    Cpu(Model<CpuBackend>),
    Gpu(Model<GpuBackend>),
}

impl AnyModel {
    /// Opens the backend `request` asks for (see [`select_backend`]) and
    /// loads the checkpoint onto it. The note says why `auto` took the CPU.
    pub fn load(
        path: &Path,
        request: &BackendRequest,
        progress: &mut dyn FnMut(LoadProgress),
    ) -> Result<(AnyModel, Option<String>), SelectError> {
        let (backend, note) = select_backend(request)?;
        let model = match backend {
            SelectedBackend::Cpu(b) => AnyModel::Cpu(Model::load_with(b, path, progress)?),
            SelectedBackend::Gpu(b) => AnyModel::Gpu(Model::load_with(b, path, progress)?),
        };
        Ok((model, note))
    }

    pub fn config(&self) -> NetworkConfig {
        match self {
            AnyModel::Cpu(m) => m.config(),
            AnyModel::Gpu(m) => m.config(),
        }
    }

    /// The backend and device, in words.
    pub fn describe(&self) -> String {
        match self {
            AnyModel::Cpu(m) => m.backend().describe(),
            AnyModel::Gpu(m) => m.backend().describe(),
        }
    }

    /// `cpu` or `wgpu`.
    pub fn backend_name(&self) -> &'static str {
        match self {
            AnyModel::Cpu(_) => "cpu",
            AnyModel::Gpu(_) => "wgpu",
        }
    }

    /// The GPU adapter, on the wgpu backend.
    pub fn adapter(&self) -> Option<&AdapterSummary> {
        match self {
            AnyModel::Cpu(_) => None,
            AnyModel::Gpu(m) => Some(m.backend().context().adapter()),
        }
    }

    /// Device memory statistics (high-water mark), on the wgpu backend.
    pub fn device_memory(&self) -> Option<PoolStats> {
        match self {
            AnyModel::Cpu(_) => None,
            AnyModel::Gpu(m) => Some(m.backend().context().pool_stats()),
        }
    }

    pub fn infer<'a>(
        &self,
        left: impl Into<ImageView<'a>>,
        right: impl Into<ImageView<'a>>,
        opts: &InferOptions,
    ) -> Result<DepthMaps, InferError> {
        match self {
            AnyModel::Cpu(m) => m.infer(left, right, opts),
            AnyModel::Gpu(m) => m.infer(left, right, opts),
        }
    }

    pub fn infer_into(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
        opts: &InferOptions,
        planes: OutputPlanes<'_>,
    ) -> Result<Vec<(&'static str, Duration)>, InferError> {
        match self {
            AnyModel::Cpu(m) => m.infer_into(left, right, opts, planes),
            AnyModel::Gpu(m) => m.infer_into(left, right, opts, planes),
        }
    }

    /// As [`Model::infer_into_gated`].
    pub fn infer_into_gated(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
        opts: &InferOptions,
        planes: OutputPlanes<'_>,
        gate: &dyn UnitGate,
    ) -> Result<Vec<(&'static str, Duration)>, InferError> {
        match self {
            AnyModel::Cpu(m) => m.infer_into_gated(left, right, opts, planes, gate),
            AnyModel::Gpu(m) => m.infer_into_gated(left, right, opts, planes, gate),
        }
    }

    /// As [`Model::infer_gated`].
    pub fn infer_gated(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
        opts: &InferOptions,
        gate: &dyn UnitGate,
    ) -> Result<DepthMaps, InferError> {
        match self {
            AnyModel::Cpu(m) => m.infer_gated(left, right, opts, gate),
            AnyModel::Gpu(m) => m.infer_gated(left, right, opts, gate),
        }
    }

    /// The planner's backend kind for this model.
    pub fn plan_backend(&self) -> PlanBackend {
        match self {
            AnyModel::Cpu(_) => PlanBackend::Cpu,
            AnyModel::Gpu(_) => PlanBackend::Wgpu,
        }
    }
}
