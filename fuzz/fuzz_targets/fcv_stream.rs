#![no_main]
//! `.fcv` container parsing, then the setup record it holds: checksum, inflate, body parse.

use facecall::codec::{fcv, packet, setup::Setup};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(s) = fcv::parse(data) {
        if let Ok(body) = packet::open_setup(&s.setup) {
            let _ = Setup::from_bytes(&body);
        }
        for f in &s.frames {
            let _ = packet::kind_of(f);
        }
    }
});
