//! One wgpu context (hardware adapter, or lavapipe with `--software-adapter`), the WGSL
//! kernels of the analysis and their CPU twins.

pub mod context;
pub mod cpu;
pub mod dispatch;
pub mod kernels;
pub mod routed;
pub mod types;

pub use context::{GpuContext, GpuError};
pub use dispatch::GpuKernels;
pub use kernels::{ColourSets, GrowParams, HoughRadii, Kernels};
pub use routed::RoutedKernels;
pub use types::*;
