//! The codec (thesis ch. 5, §6.1 item 6): textures of interest and their eigen textures, motion
//! coding, the packets, the sender and the receiver, and the comparison with H.264 / AV1.

pub mod allocate;
pub mod baseline;
pub mod bits;
pub mod decoder;
pub mod encoder;
pub mod fcv;
pub mod mesh_code;
pub mod motion;
pub mod novelty;
pub mod packet;
pub mod pca;
pub mod quality;
pub mod reference;
pub mod reference_jpeg;
pub mod refine;
pub mod residual;
pub mod score;
pub mod setup;
pub mod stream;
pub mod toi;
pub mod varint;
