//! Plain-Rust twins of the WGSL kernels (`gpu/shaders/NAME.wgsl` <-> `gpu/cpu/NAME.rs`).
