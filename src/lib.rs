//! facecall: a model-based videophone (Yin 2000). The module tree follows the pipeline:
//! capture -> analysis -> model -> codec -> net -> render/ui.

pub mod analysis;
pub mod audio;
pub mod capture;
pub mod codec;
pub mod gpu;
pub mod live;
pub mod model;
pub mod net;
pub mod pipeline;
pub mod render;
pub mod ui;
