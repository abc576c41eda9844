//! Voice: speech in and out of WAV files (any rate and channel count, resampled to the codec's
//! rate), the Opus voice coder, the receiver's adaptive play-out buffer, the echo canceller,
//! the sound devices (cpal, on their own threads behind lock-free rings), and the two traits a
//! call's loop polls for sound in and out (`io`; files there, devices in `live`).

pub mod device;
pub mod echo;
pub mod io;
pub mod jitter;
pub mod live;
pub mod loopback;
pub mod voice;
pub mod wav;

/// The rate every voice path runs at: Opus's native rate, and what sound cards offer.
pub const SAMPLE_RATE: u32 = 48_000;
/// One voice frame: 20 ms, Opus's VoIP default and the unit the play-out buffer counts in.
pub const FRAME_MS: u32 = 20;
pub const FRAME_SAMPLES: usize = (SAMPLE_RATE * FRAME_MS / 1000) as usize;
