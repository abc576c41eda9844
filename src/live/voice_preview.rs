//! The preview's voice: the microphone (or, with the sample clip, its speech track) coded as a
//! call codes it, through the same simulated network as the picture, into the call's play-out
//! buffer and decoder, and heard only with "hear yourself" on (headphones: on loudspeakers the
//! microphone would hear itself again). Its rate, play-out delay and concealment go to the
//! plots. On its own thread, on the wall clock, 5 ms a step.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Result;

use crate::audio::io::{Silent, SpeechFile, VoiceSink, VoiceSource};
use crate::audio::live::SoundControls;
use crate::audio::voice::DEFAULT_KBPS;
use crate::net::impair::{Impairment, Rng};
use crate::net::voice_link::{LossWindow, VoiceIn, VoiceOut};
use crate::net::voice_wire;

/// What the plots show of the voice.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct VoiceFigures {
    /// Opus payload (copies included) over the last second, kbit/s.
    pub kbps: f64,
    pub delay_ms: f64,
    /// Share of the frames played that were concealed, over the last second.
    pub concealed: f64,
    pub level_db: f32,
    /// Where the sound comes from ("microphone", "the sample clip's speech", or none).
    pub source: &'static str,
}

pub struct VoicePreview {
    pub controls: Arc<SoundControls>,
    /// Play what the loopback decodes.
    pub hear: Arc<AtomicBool>,
    pub net: Arc<Mutex<Impairment>>,
    figures: Arc<Mutex<VoiceFigures>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// Where the preview's sound comes from.
pub enum VoiceInput {
    /// The microphone (and the loudspeaker for "hear yourself"), by name (None: defaults).
    Devices {
        microphone: Option<String>,
        speaker: Option<String>,
    },
    /// A speech file, looped (the sample clip's track).
    File(std::path::PathBuf),
}

impl VoicePreview {
    pub fn start(input: VoiceInput, controls: Arc<SoundControls>) -> Result<Self> {
        let hear = Arc::new(AtomicBool::new(false));
        let net = Arc::new(Mutex::new(Impairment::default()));
        let figures = Arc::new(Mutex::new(VoiceFigures::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let (source, speaker, what): (Box<dyn VoiceSource>, Option<Box<dyn VoiceSink>>, _) =
            match input {
                VoiceInput::Devices {
                    microphone,
                    speaker,
                } => {
                    let (m, s, _) = crate::audio::live::open(microphone, speaker, controls.clone());
                    (
                        Box::new(m),
                        Some(Box::new(s) as Box<dyn VoiceSink>),
                        "microphone",
                    )
                }
                VoiceInput::File(p) => (
                    Box::new(SpeechFile::open(&p, true)?),
                    None,
                    "the sample clip's speech",
                ),
            };
        let thread = {
            let (hear, net, figures, stop) =
                (hear.clone(), net.clone(), figures.clone(), stop.clone());
            let controls = controls.clone();
            std::thread::Builder::new()
                .name("voice-preview".into())
                .spawn(move || {
                    let r = run(
                        source, speaker, what, &hear, &net, &figures, &stop, &controls,
                    );
                    if let Err(e) = r {
                        tracing::warn!("voice preview: {e:#}");
                    }
                })?
        };
        Ok(Self {
            controls,
            hear,
            net,
            figures,
            stop,
            thread: Some(thread),
        })
    }

    pub fn figures(&self) -> VoiceFigures {
        self.figures.lock().map(|f| *f).unwrap_or_default()
    }
}

impl Drop for VoicePreview {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn run(
    mut source: Box<dyn VoiceSource>,
    mut speaker: Option<Box<dyn VoiceSink>>,
    what: &'static str,
    hear: &AtomicBool,
    net: &Mutex<Impairment>,
    figures: &Mutex<VoiceFigures>,
    stop: &AtomicBool,
    controls: &SoundControls,
) -> Result<()> {
    let start = Instant::now();
    let us = || start.elapsed().as_micros() as u64;
    let mut out = VoiceOut::new(DEFAULT_KBPS)?;
    let mut inn = VoiceIn::new()?;
    let mut silent = Silent::default();
    let mut rng = Rng::new(1);
    let mut flight: Vec<(u64, Vec<u8>)> = Vec::new();
    let (mut last, mut bytes0, mut played0, mut concealed0) = (0u64, 0u64, 0u64, 0u64);
    // The loss the receiver sees, told to the sender as a call's reports do.
    let mut loss = LossWindow::default();
    while !stop.load(Ordering::Relaxed) {
        let now = us();
        while let Some(f) = source.next_frame(now) {
            out.push(&f, now)?;
        }
        if out.due(now) {
            if let Some(d) = out.take(false, 1200) {
                let plan = net.lock().map(|n| n.clone()).unwrap_or_default();
                for delay in plan.fate(Duration::from_micros(now), &mut rng) {
                    flight.push((now + delay.as_micros() as u64, d.clone()));
                }
            }
        }
        flight.sort_by_key(|f| f.0);
        let due = flight.partition_point(|f| f.0 <= now);
        for (_, d) in flight.drain(..due) {
            if let Ok(v) = voice_wire::parse(&d) {
                inn.datagram(&v, now);
            }
        }
        let sink: &mut dyn VoiceSink = match (&mut speaker, hear.load(Ordering::Relaxed)) {
            (Some(s), true) => s.as_mut(),
            _ => &mut silent,
        };
        while sink.wants(now) {
            let lat = sink.latency_us();
            match inn.pull(now, lat)? {
                Some(p) => sink.play(p.seq, &p.samples)?,
                None => sink.play(None, &[0.0; crate::audio::FRAME_SAMPLES])?,
            }
        }
        if now >= last + 1_000_000 {
            let s = inn.stats();
            let bytes = out.stats.payload_bytes;
            let played = s.jitter.played + s.jitter.recovered + s.jitter.concealed;
            let dt = (now - last) as f64 / 1e6;
            let f = VoiceFigures {
                kbps: (bytes - bytes0) as f64 * 8.0 / dt / 1e3,
                delay_ms: inn.target_ms() as f64,
                concealed: (s.jitter.concealed - concealed0) as f64
                    / (played - played0).max(1) as f64,
                level_db: controls.level_db(),
                source: what,
            };
            if let Ok(mut g) = figures.lock() {
                *g = f;
            }
            (last, bytes0, played0, concealed0) = (now, bytes, played, s.jitter.concealed);
            let heard = inn.heard();
            if let Some(l) = loss.update(heard, heard.saturating_sub(s.received)) {
                out.set_loss(l)?;
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(())
}
