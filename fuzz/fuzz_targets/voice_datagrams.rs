#![no_main]
//! Voice datagrams from a hostile peer: the parser, the play-out buffer and the Opus decoder
//! (what a call does with each datagram it receives, on a clock that moves 20 ms a datagram).

use std::sync::Mutex;

use facecall::audio::jitter::{AudioJitter, Play};
use facecall::audio::voice::VoiceDecoder;
use facecall::net::{media, voice_wire};
use libfuzzer_sys::fuzz_target;

static STATE: Mutex<Option<(AudioJitter, VoiceDecoder, u64, u64)>> = Mutex::new(None);

fuzz_target!(|data: &[u8]| {
    let mut st = STATE.lock().unwrap_or_else(|e| e.into_inner());
    if st.is_none() {
        let Ok(dec) = VoiceDecoder::new() else {
            return;
        };
        *st = Some((AudioJitter::new(), dec, 0, 0));
    }
    let Some((jb, dec, now, last)) = st.as_mut() else {
        return;
    };
    *now += 20_000;
    if let Ok(d) = voice_wire::parse(data) {
        let seq = media::extend(*last, d.seq);
        *last = seq;
        for (back, f) in d.frames.iter().enumerate() {
            let s = seq.saturating_sub(back as u64);
            if back < d.fresh {
                jb.push(s, s * 20_000, f.to_vec(), *now);
            } else {
                jb.push_redundant(s, s * 20_000, f.to_vec(), *now);
            }
        }
    }
    match jb.pull(*now) {
        Some(Play::Packet { payload, .. }) => {
            let _ = dec.decode(&payload);
        }
        Some(Play::Fec { next, .. }) => {
            let _ = dec.recover(&next);
        }
        Some(Play::Conceal { .. }) => {
            let _ = dec.conceal();
        }
        Some(Play::Stretch) | None => {}
    }
});
