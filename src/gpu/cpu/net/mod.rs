//! The tensor-graph interpreter of the face-mesh network (`analysis::landmark_net`): the CPU
//! twin of the `shaders/net_*.wgsl` kernels (`gpu::net_dispatch`). It lives under `gpu`, below
//! the analysis, so `Kernels::run_net` can take a graph and `RoutedKernels::calibrate` can time
//! the shipped one; what the outputs mean (crops, vertices, presence) stays in the analysis.

pub mod graph;
mod kernels;

pub use graph::{Graph, Shape};

use std::sync::OnceLock;

/// MediaPipe's face-mesh regressor, converted (`tools/face_landmark_to_fcnet.py`).
static FACE_MESH: &[u8] = include_bytes!("../../../../assets/face_landmark/face_landmark.fcnet");

/// The network shipped in the binary, parsed once.
pub fn face_mesh() -> anyhow::Result<&'static Graph> {
    static NET: OnceLock<Result<Graph, String>> = OnceLock::new();
    NET.get_or_init(|| Graph::parse(FACE_MESH).map_err(|e| format!("{e:#}")))
        .as_ref()
        .map_err(|e| anyhow::anyhow!("the face-mesh network: {e}"))
}
