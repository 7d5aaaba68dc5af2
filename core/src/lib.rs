#![cfg_attr(test, allow(clippy::unwrap_used))]
//! s2m2-core: the S²M² stereo network (NETWORK.md), its backends, checkpoint
//! loading and image I/O. Knows nothing of IPC.

pub mod backend;
pub mod checkpoint;
pub mod depth;
pub mod eval;
pub mod golden;
pub mod image_io;
pub mod input;
pub mod model;
pub mod network;
pub mod padding;
pub mod plan;
pub mod select;
pub mod sgm;
pub mod tensor;

pub use backend::cpu::CpuBackend;
pub use model::{
    DepthMaps, ImageView, InferError, InferOptions, LoadError, Model, OutputPlanes, PixelOrder,
};
pub use network::NetworkConfig;
pub use select::{AnyModel, BackendChoice, BackendRequest, SelectError};
pub use tensor::HostTensor;
