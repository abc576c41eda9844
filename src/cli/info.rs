//! `facecall info`: the GPU adapter, and where the analysis's kernels would run.

use std::sync::Arc;

use clap::Args;
use facecall::gpu::{context::GpuContext, dispatch::GpuKernels, routed, RoutedKernels};

#[derive(Args)]
pub struct InfoArgs {
    #[arg(long)]
    software_adapter: bool,
}

impl InfoArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let ctx = Arc::new(GpuContext::new(self.software_adapter)?);
        println!("{}", ctx.describe());
        // The routing the analysis would settle on for a 640x480 camera.
        let routed = RoutedKernels::new(GpuKernels::new(ctx)?);
        routed.calibrate(640, 480);
        println!(
            "routing at 640x480 (measured, best of {} calls a route):\n{}",
            routed::TRIALS,
            routed.describe_routing()
        );
        Ok(())
    }
}
