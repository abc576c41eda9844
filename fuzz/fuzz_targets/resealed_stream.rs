#![no_main]
//! A whole stream whose setup anyone re-sealed: the hand-made setup body with the input's
//! first 12 bytes over its rate and frame count (the fields that say how much to write) and
//! the rest XORed over the body, re-sealed with a valid checksum, then the hand-made frame
//! packets decoded by `decode_stream`. It is refused, or writes a bounded number of frames:
//! the packets' own, their gaps (127 at most each) and `TAIL_SECONDS` of the highest rate.

use facecall::codec::fcv::Stream;
use facecall::codec::packet::{open_setup, seal_setup};
use facecall::codec::setup::{Setup, MAX_FPS};
use facecall::codec::stream::{decode_stream, TAIL_SECONDS};
use facecall::gpu::cpu::CpuKernels;
use facecall_fuzz::{frames, sealed_setup};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(mut body) = open_setup(&sealed_setup()) else {
        return;
    };
    let Ok(setup) = Setup::from_bytes(&body) else {
        return;
    };
    let (head, rest) = data.split_at(data.len().min(12));
    body[4..4 + head.len()].copy_from_slice(head);
    for (b, x) in body[16..].iter_mut().zip(rest) {
        *b ^= x;
    }
    let packets = frames(&setup.layout());
    let stream = Stream {
        setup: seal_setup(&body),
        frames: packets.clone(),
        trailing: 0,
    };
    let mut written = 0usize;
    if decode_stream(&CpuKernels, None, &stream, &mut |_| {
        written += 1;
        Ok(())
    })
    .is_ok()
    {
        let bound = packets.len() * 128 + (TAIL_SECONDS * MAX_FPS).ceil() as usize;
        assert!(written <= bound, "{written} frames from {} packets", packets.len());
    }
});
