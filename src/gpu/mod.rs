//! One wgpu context (hardware adapter, or lavapipe with `--software-adapter`), the WGSL
//! kernels of the analysis and their CPU twins.

pub mod cpu;
pub mod kernels;
pub mod types;

pub use kernels::{GrowParams, Kernels};
pub use types::*;
