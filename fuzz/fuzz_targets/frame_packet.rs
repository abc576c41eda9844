#![no_main]
//! Frame packets against one valid decoder (built once): `FrameParams::read` and
//! `Decoder::frame` on the input as sent, then again with its kind byte and CRC-16 fixed up so
//! the bit parser, the mesh decode, the texture blend and the rasterizer see fuzzed fields.

use std::sync::{Mutex, OnceLock};

use facecall::codec::decoder::Decoder;
use facecall::codec::packet::FrameParams;
use facecall::gpu::cpu::CpuKernels;
use facecall_fuzz::{fix_frame, sealed_setup};
use libfuzzer_sys::fuzz_target;

static DECODER: OnceLock<Mutex<Decoder>> = OnceLock::new();

fn run(decoder: &mut Decoder, packet: &[u8]) {
    let _ = FrameParams::read(packet, decoder.layout());
    let _ = decoder.frame(&CpuKernels, packet);
}

fuzz_target!(|data: &[u8]| {
    let decoder = DECODER.get_or_init(|| {
        Mutex::new(Decoder::new(&sealed_setup(), None).expect("the hand-made setup decodes"))
    });
    let mut decoder = decoder.lock().unwrap_or_else(|e| e.into_inner());
    run(&mut decoder, data);
    let fixed = fix_frame(data);
    if fixed != data {
        run(&mut decoder, &fixed);
    }
});
