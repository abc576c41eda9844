//! Enrollment: building a person's `FaceModel` from two orthogonal photos (thesis ch. 2,
//! `two_view`) or from the first frames of a frontal clip (`video`).

pub mod profile;
pub mod two_view;

pub mod two_view_fit;
pub mod video;
