#![no_main]
//! What a peer sends on the call, hostile: media datagrams (whole, fragments, bundles) through
//! the parser, the reassembler and the jitter buffer, and control-stream messages.

use std::sync::Mutex;

use facecall::net::control::Control;
use facecall::net::jitter::{JitterBuffer, JitterConfig};
use facecall::net::media::{self, Body, Reassembler};
use libfuzzer_sys::fuzz_target;

static STATE: Mutex<Option<(Reassembler, JitterBuffer, u64)>> = Mutex::new(None);

fuzz_target!(|data: &[u8]| {
    if data.len() >= 3 {
        if let Ok(n) = Control::body_len([data[0], data[1], data[2]]) {
            let _ = Control::decode(data[0], &data[3..(3 + n).min(data.len())]);
        }
    }
    let mut st = STATE.lock().unwrap_or_else(|e| e.into_inner());
    let (reasm, jb, now) = st.get_or_insert_with(|| {
        (
            Reassembler::default(),
            JitterBuffer::new(JitterConfig::for_fps(25.0)),
            0,
        )
    });
    *now += 40_000;
    let Ok(p) = media::parse(data) else {
        return;
    };
    let seq = media::extend(jb.next_seq(), p.seq);
    let index = media::extend(seq, p.index);
    match p.body {
        Body::Whole(b) => jb.push(*now, seq, index, b.to_vec()),
        Body::Part { part, count, bytes } => {
            if let Some(f) = reasm.add(seq, index, part, count, bytes) {
                jb.push(*now, seq, index, f);
            }
        }
        Body::Bundle(items) => {
            for (k, (off, b)) in items.into_iter().enumerate() {
                jb.push(*now, seq + k as u64, index + off, b.to_vec());
            }
        }
    }
    let _ = jb.poll(*now);
    reasm.forget_before(jb.next_seq());
});
