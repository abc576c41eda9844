//! Voice: speech in and out of WAV files (any rate and channel count, resampled to the codec's
//! rate), the Opus voice coder, and the receiver's adaptive play-out buffer. The audio
//! devices (cpal) and the call's wire format build on these.

pub mod jitter;
pub mod loopback;
pub mod voice;
pub mod wav;

/// The rate every voice path runs at: Opus's native rate, and what sound cards offer.
pub const SAMPLE_RATE: u32 = 48_000;
/// One voice frame: 20 ms, Opus's VoIP default and the unit the play-out buffer counts in.
pub const FRAME_MS: u32 = 20;
pub const FRAME_SAMPLES: usize = (SAMPLE_RATE * FRAME_MS / 1000) as usize;
