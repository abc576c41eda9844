//! What the network's tests share: a real coded clip, and its setup as a progressive
//! sender's of a given generation.

use std::sync::OnceLock;

use crate::codec::encoder::{Encoded, EncoderConfig};
use crate::codec::packet::{open_setup, seal_setup};
use crate::codec::setup::Setup;

/// A real coded clip: six frames of the sample, on the CPU with the generic model.
pub fn coded() -> &'static Encoded {
    static E: OnceLock<Encoded> = OnceLock::new();
    E.get_or_init(|| {
        let k = crate::gpu::cpu::CpuKernels;
        let p = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/sample_cap12.y4m");
        let mut src = crate::capture::open_source(p).unwrap();
        let an = crate::pipeline::clip::analyse(
            &k,
            src.as_mut(),
            crate::model::FaceModel::generic(),
            Some(6),
            0,
            false,
        )
        .unwrap();
        let mut src = crate::capture::open_source(p).unwrap();
        let cfg = EncoderConfig::new(8.0);
        crate::pipeline::clip::encode(&k, &an, src.as_mut(), &cfg, false).unwrap()
    })
}

/// The coded clip's setup packet, marked as generation `g` of a progressive setup.
pub fn setup_of_generation(g: u8) -> Vec<u8> {
    let mut s = Setup::from_bytes(&open_setup(&coded().setup).unwrap()).unwrap();
    s.generation = Some(g);
    seal_setup(&s.to_bytes())
}
