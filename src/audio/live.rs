//! The call's sound on real devices: the microphone (through the echo canceller, with the
//! loudspeaker's output as its reference) as a [`VoiceSource`], the loudspeaker as a
//! [`VoiceSink`]. Either device may be missing or go away mid-call: the call goes on silent
//! that way, the device is tried again every second and picked up when it returns, and the
//! loudspeaker's side keeps the call's 20-ms clock from the wall clock meanwhile (the lip
//! sync and the play-out buffer go on).

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Result;

use super::device::{Microphone, Reconnecting, Speaker, FRAME};
use super::echo::EchoCanceller;
use super::io::{FrameClock, VoiceSink, VoiceSource};
use super::SAMPLE_RATE;

/// The echo path the canceller covers (a laptop in a room: well under this).
const ECHO_TAIL_MS: u32 = 250;
/// What the loudspeaker is kept fed with, ahead of play: three frames.
const SPEAKER_AHEAD_MS: f32 = 60.0;
/// The far-end reference kept for the canceller, at most (beyond, the capture has stalled).
const REFERENCE_MAX: usize = SAMPLE_RATE as usize / 2;

/// What the app sets and reads while a call runs.
pub struct SoundControls {
    pub muted: AtomicBool,
    pub echo_cancel: AtomicBool,
    /// The microphone's level, dBFS (f32 bits), and whether each device is up.
    level_db: AtomicU32,
    pub mic_up: AtomicBool,
    pub speaker_up: AtomicBool,
    /// The voice comes from a speech file (a clip's track), not the microphone.
    pub from_file: AtomicBool,
}

impl Default for SoundControls {
    fn default() -> Self {
        Self {
            muted: AtomicBool::new(false),
            echo_cancel: AtomicBool::new(true),
            level_db: AtomicU32::new((-100.0f32).to_bits()),
            mic_up: AtomicBool::new(false),
            speaker_up: AtomicBool::new(false),
            from_file: AtomicBool::new(false),
        }
    }
}

impl SoundControls {
    pub fn level_db(&self) -> f32 {
        f32::from_bits(self.level_db.load(Ordering::Relaxed))
    }
}

/// The loudspeaker's output as the canceller's reference, from the sink to the source (both
/// run on the call's network loop).
type Reference = Arc<Mutex<VecDeque<f32>>>;

pub struct MicSource {
    mic: Reconnecting<Microphone>,
    echo: EchoCanceller,
    reference: Reference,
    controls: Arc<SoundControls>,
    frame: [f32; FRAME],
    far: Vec<f32>,
}

pub struct SpeakerSink {
    speaker: Reconnecting<Speaker>,
    reference: Reference,
    controls: Arc<SoundControls>,
    clock: FrameClock,
    played: Vec<f32>,
    /// What the loudspeaker had queued at the last look, µs.
    queued_us: u64,
}

/// The pair for one call: `mic` and `speaker` name devices (None: the defaults). Returns
/// why a device is missing at the start, for the status bar.
pub fn open(
    mic: Option<String>,
    speaker: Option<String>,
    controls: Arc<SoundControls>,
) -> (MicSource, SpeakerSink, Vec<String>) {
    let reference: Reference = Arc::default();
    let every = Duration::from_secs(1);
    let mut m = Reconnecting::new(move || Microphone::open(mic.as_deref()), every);
    let mut s = Reconnecting::new(move || Speaker::open(speaker.as_deref()), every);
    let mut missing = Vec::new();
    let (mic_up, spk_up) = (m.poll(0).is_some(), s.poll(0).is_some());
    match (mic_up, spk_up) {
        (false, false) => missing.push(format!(
            "no microphone or loudspeaker ({}): the call goes on silent until they are plugged in",
            m.last_error().unwrap_or("none found")
        )),
        (false, true) => missing.push(format!(
            "no microphone ({}): the other side does not hear you until one is plugged in",
            m.last_error().unwrap_or("none found")
        )),
        (true, false) => missing.push(format!(
            "no loudspeaker ({}): you do not hear the other side until one is plugged in",
            s.last_error().unwrap_or("none found")
        )),
        (true, true) => {}
    }
    controls.mic_up.store(m.is_connected(), Ordering::Relaxed);
    controls
        .speaker_up
        .store(s.is_connected(), Ordering::Relaxed);
    (
        MicSource {
            mic: m,
            echo: EchoCanceller::new(SAMPLE_RATE, FRAME, ECHO_TAIL_MS),
            reference: reference.clone(),
            controls: controls.clone(),
            frame: [0.0; FRAME],
            far: vec![0.0; FRAME],
        },
        SpeakerSink {
            speaker: s,
            reference,
            controls,
            clock: FrameClock::default(),
            played: vec![0.0; FRAME],
            queued_us: 0,
        },
        missing,
    )
}

impl VoiceSource for MicSource {
    fn next_frame(&mut self, now_us: u64) -> Option<Vec<f32>> {
        let up = self.mic.poll(now_us).is_some();
        self.controls.mic_up.store(up, Ordering::Relaxed);
        let m = self.mic.get()?;
        if !m.read_frame(&mut self.frame) {
            return None;
        }
        self.controls
            .level_db
            .store(m.level().to_bits(), Ordering::Relaxed);
        // What the loudspeaker played over the same 20 ms (silence where it played none). A
        // backlog would make the reference older than the echo it explains, which no causal
        // filter can follow: keep at most a frame beyond this one, the newest.
        {
            let mut r = self.reference.lock().unwrap_or_else(|e| e.into_inner());
            let over = r.len().saturating_sub(2 * FRAME);
            r.drain(..over);
            for x in self.far.iter_mut() {
                *x = r.pop_front().unwrap_or(0.0);
            }
        }
        self.echo
            .set_enabled(self.controls.echo_cancel.load(Ordering::Relaxed));
        let mut out = vec![0.0; FRAME];
        self.echo.process(&self.frame, &self.far, &mut out);
        if self.controls.muted.load(Ordering::Relaxed) {
            out.iter_mut().for_each(|x| *x = 0.0);
        }
        Some(out)
    }
}

impl VoiceSink for SpeakerSink {
    fn wants(&mut self, now_us: u64) -> bool {
        let up = self.speaker.poll(now_us).is_some();
        self.controls.speaker_up.store(up, Ordering::Relaxed);
        let Some(s) = self.speaker.get() else {
            self.queued_us = 0;
            return self.clock.due(now_us);
        };
        // The reference: what went out since the last look.
        loop {
            let n = s.take_played(&mut self.played);
            if n == 0 {
                break;
            }
            let mut r = self.reference.lock().unwrap_or_else(|e| e.into_inner());
            r.extend(&self.played[..n]);
            let over = r.len().saturating_sub(REFERENCE_MAX);
            r.drain(..over);
        }
        self.clock.reset();
        let q = s.queued_ms();
        self.queued_us = (q.max(0.0) * 1000.0) as u64;
        q < SPEAKER_AHEAD_MS
    }

    fn latency_us(&self) -> u64 {
        // Whatever is queued ahead of the loudspeaker plays before a frame handed over now.
        self.queued_us
    }

    fn play(&mut self, _: Option<u64>, samples: &[f32]) -> Result<()> {
        if let Some(s) = self.speaker.get() {
            s.write(samples);
        }
        Ok(())
    }
}
