//! The face model (thesis ch. 2 and 4): the generic mesh, the individual model a user enrolls,
//! and its global + local adaptation to each frame.

pub mod adapt;
pub mod displacement;
pub mod enroll;
pub mod individual;
pub mod mesh;
pub mod obj;
pub mod overlay;
pub mod synth;

pub use individual::FaceModel;
pub use mesh::{FaceMesh, Region};
