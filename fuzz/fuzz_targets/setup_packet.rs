#![no_main]
//! The setup packet. The first byte picks the surface:
//! 0: `open_setup` on the rest as sent (checksum, inflate) and `Setup::from_bytes` on its body;
//! 1: `Setup::from_bytes` on the rest directly (the unchecksummed body parser);
//! 2: as 0, with the kind byte and CRC-32 fixed up so the fuzzer reaches the inflate.

use facecall::codec::{packet, setup::Setup};
use facecall_fuzz::fix_setup;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&sel, rest)) = data.split_first() else {
        return;
    };
    match sel % 3 {
        0 => {
            if let Ok(body) = packet::open_setup(rest) {
                let _ = Setup::from_bytes(&body);
            }
        }
        1 => {
            let _ = Setup::from_bytes(rest);
        }
        _ => {
            if let Ok(body) = packet::open_setup(&fix_setup(rest)) {
                let _ = Setup::from_bytes(&body);
            }
        }
    }
});
