//! The frame pipeline: the one place a camera frame is driven through analysis → model →
//! codec. `face` is a frame's face state (points, mesh, pose); `sender` the outgoing side of a
//! call or preview; `clip` a whole file through the same path (`encode`); `analyze` the
//! analysis's JSON lines and debug panels; `loopback` and `bench` the coder against itself
//! and against H.264 / AV1. The network, the app and the command line drive these; nothing
//! below (analysis, model, codec) imports them.

pub mod analyze;
pub mod bench;
pub mod clip;
pub mod face;
pub mod loopback;
pub mod sender;
