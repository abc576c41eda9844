//! One wgpu context (hardware adapter, or lavapipe with `--software-adapter`), the WGSL
//! kernels of the analysis and their CPU twins.

pub mod context;
pub mod cpu;
pub mod dispatch;
pub mod kernels;
mod net_dispatch;
pub mod routed;
pub mod types;

pub use context::{GpuContext, GpuError};
pub use dispatch::GpuKernels;
pub use kernels::{ColourSets, GrowParams, HoughRadii, Kernels};
pub use routed::RoutedKernels;
pub use types::*;

/// Where the work runs, as the command line chooses it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Choice {
    /// The plain-Rust CPU references.
    Cpu,
    /// GPU kernels (organ crops, texture warps and blends on their CPU twins, where a
    /// dispatch costs more than the work), or every kernel on the GPU with `all_gpu`.
    Gpu { software: bool, all_gpu: bool },
}

impl Choice {
    pub fn kernels(self) -> Result<Box<dyn Kernels>, GpuError> {
        match self {
            Choice::Cpu => Ok(Box::new(cpu::CpuKernels)),
            Choice::Gpu { software, all_gpu } => {
                let ctx = match GpuContext::new(software) {
                    Ok(c) => c,
                    // No hardware adapter: the CPU references are the fallback (asked for the
                    // software adapter explicitly, its absence is an error).
                    Err(e) if !software => {
                        static SAID: std::sync::Once = std::sync::Once::new();
                        SAID.call_once(|| eprintln!("facecall: {e}; running the CPU references"));
                        return Ok(Box::new(cpu::CpuKernels));
                    }
                    Err(e) => return Err(e),
                };
                let gpu = GpuKernels::new(std::sync::Arc::new(ctx))?;
                if all_gpu {
                    Ok(Box::new(gpu))
                } else {
                    Ok(Box::new(RoutedKernels::new(gpu)))
                }
            }
        }
    }
}
