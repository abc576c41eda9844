//! The other person's face on its way in: the played-out frames decoded and shown (a
//! window, a recording) on their own thread; a lost or damaged frame shows the last good
//! picture, a frame the sender skipped holds it too, so what is shown lines up with the
//! sender's capture.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{anyhow, Result};
use crossbeam_channel as cb;
use image::RgbaImage;
use tokio::sync::mpsc;

use super::report::{us, RecvTimes};
use crate::capture::Y4mWriter;
use crate::codec::decoder::Decoder;
use crate::codec::packet::generation_parity;
use crate::codec::setup::Setup;
use crate::gpu::kernels::Kernels;
use crate::render::MeshRenderer;

/// Where the other person's frames go: a window, a recording, a test's buffer.
pub trait Screen: Send {
    /// The other side's setup arrived (frame size and rate).
    fn start(&mut self, _setup: &Setup) -> Result<()> {
        Ok(())
    }
    fn show(&mut self, img: &RgbaImage, shown: Shown) -> Result<()>;
    /// What a decoded frame was drawn from, just before it is shown (a window draws the
    /// scene itself on its own device; a recording has no use for it).
    fn show_scene(&mut self, _scene: std::sync::Arc<crate::render::FaceScene>) {}
    fn finish(&mut self) -> Result<()> {
        Ok(())
    }
}

#[derive(Clone, Copy, Debug)]
pub struct Shown {
    /// The peer's capture index of this frame (counted from its first sent frame).
    pub index: u64,
    /// Lost or damaged: the last good picture held.
    pub concealed: bool,
    /// A frame the peer's pipeline skipped (too slow): the last picture held.
    pub skipped: bool,
}

/// Records every frame shown, one per capture index of the peer from its first sent frame
/// (held frames included), so the recording lines up with the peer's input.
pub struct Recorder {
    path: std::path::PathBuf,
    out: Option<Y4mWriter>,
    pub frames: u64,
}

impl Recorder {
    pub fn new(path: impl Into<std::path::PathBuf>) -> Self {
        Self {
            path: path.into(),
            out: None,
            frames: 0,
        }
    }
}

impl Screen for Recorder {
    fn start(&mut self, s: &Setup) -> Result<()> {
        if self.out.is_none() {
            self.out = Some(Y4mWriter::create(
                &self.path, s.width, s.height, s.fps_num, s.fps_den,
            )?);
        }
        Ok(())
    }

    fn show(&mut self, img: &RgbaImage, _: Shown) -> Result<()> {
        let out = self
            .out
            .as_mut()
            .ok_or_else(|| anyhow!("a frame before the setup"))?;
        out.write_frame(&crate::capture::Frame {
            width: img.width(),
            height: img.height(),
            pts: self.frames,
            rgba: img.as_raw().clone(),
        })?;
        self.frames += 1;
        Ok(())
    }

    fn finish(&mut self) -> Result<()> {
        match self.out.take() {
            Some(o) => Ok(o.finish()?),
            None => Ok(()),
        }
    }
}

pub enum Inbound {
    Setup(Box<Setup>),
    Play {
        seq: u64,
        index: Option<u64>,
        packet: Option<Vec<u8>>,
        arrived: u64,
        played: u64,
    },
    End,
}

impl Inbound {
    /// A frame (or a loss) the jitter buffer released at `played`, which arrived at `arrived`.
    pub fn played(p: super::jitter::Playout, arrived: u64, played: u64) -> Self {
        let (seq, index, packet) = match p {
            super::jitter::Playout::Frame { seq, index, packet } => {
                (seq, Some(index), Some(packet))
            }
            super::jitter::Playout::Lost { seq } => (seq, None, None),
        };
        Inbound::Play {
            seq,
            index,
            packet,
            arrived,
            played,
        }
    }
}

pub enum FromScreen {
    /// The other side's setup decoded, and its generation (None: a setup that has none).
    Ready(Option<u8>),
    Refresh,
}

#[derive(Default)]
pub(super) struct ScreenCounters {
    pub(super) first_index: AtomicU64,
    /// When the first picture was shown (µs on the call's clock; 0: none yet).
    pub(super) first_shown_us: AtomicU64,
    pub(super) received: AtomicU64,
    pub(super) concealed: AtomicU64,
    pub(super) damaged: AtomicU64,
    pub(super) skipped: AtomicU64,
    /// The last frame's decode and render time, µs.
    pub(super) decode_us: AtomicU64,
}

/// Whether `new` is a later generation of the progressive setup `current` decodes with (the
/// frames switch to it when they say so), not a setup to start again from.
fn is_upgrade(current: Option<&Decoder>, new: &Decoder) -> bool {
    let (Some(c), Some(g)) = (current, new.setup.generation) else {
        return false;
    };
    c.setup.generation.is_some_and(|h| g > h)
        && (c.setup.width, c.setup.height) == (new.setup.width, new.setup.height)
}

/// Decode → screen, on the calling thread until `End`.
pub(super) fn receiver_pipeline(
    rx: cb::Receiver<Inbound>,
    k: Box<dyn Kernels>,
    renderer: Option<Arc<MeshRenderer>>,
    mut screen: Box<dyn Screen>,
    to_net: mpsc::UnboundedSender<FromScreen>,
    epoch: Instant,
    counters: Arc<ScreenCounters>,
) -> Result<Vec<RecvTimes>> {
    let mut dec: Option<Decoder> = None;
    // A progressive setup's next decoder, until a frame of its generation comes.
    let mut pending: Option<Decoder> = None;
    let mut last_index: Option<u64> = None;
    // The first shown frame's capture index and when it was shown: what later indices are
    // believed against.
    let mut first_shown: Option<(u64, u64)> = None;
    let mut warned_of_jump = false;
    let mut times = Vec::new();
    let mut bad_run = 0u32;
    let mut lead_lost = 0u64;
    while let Ok(m) = rx.recv() {
        match m {
            Inbound::Setup(setup) => match Decoder::from_setup(*setup, renderer.clone()) {
                // A progressive setup's trained half: it decodes the frames that say so.
                Ok(d) if is_upgrade(dec.as_ref(), &d) => {
                    let _ = to_net.send(FromScreen::Ready(d.setup.generation));
                    pending = Some(d);
                }
                Ok(d) => {
                    screen.start(&d.setup)?;
                    let _ = to_net.send(FromScreen::Ready(d.setup.generation));
                    dec = Some(d);
                    pending = None;
                }
                Err(e) => {
                    tracing::warn!("the other side's setup does not decode: {e}; asking again");
                    let _ = to_net.send(FromScreen::Refresh);
                }
            },
            Inbound::Play {
                seq,
                index,
                packet,
                arrived,
                played,
            } => {
                if let (Some(p), Some(bit)) = (
                    pending.as_ref(),
                    packet.as_deref().and_then(generation_parity),
                ) {
                    if p.setup.generation.is_some_and(|g| (g & 1 == 1) == bit) {
                        dec = pending.take();
                    }
                }
                let Some(d) = dec.as_mut() else {
                    continue;
                };
                if index.is_none() && last_index.is_none() {
                    // The stream's first frames lost: their indices come with the first frame.
                    lead_lost += 1;
                    continue;
                }
                let index = index.unwrap_or_else(|| last_index.map_or(0, |l| l + 1));
                if last_index.is_none() && lead_lost > 0 {
                    let first = index.saturating_sub(lead_lost);
                    show_lost(screen.as_mut(), d, first..index, &counters)?;
                    counters.first_index.store(first, Ordering::Relaxed);
                    last_index = Some(index - 1).filter(|_| index > first);
                }
                if let Some(l) = last_index {
                    if index <= l {
                        // Only possible after guessing a lost frame's index: keep the count.
                        continue;
                    }
                    let reach = first_shown.map_or(index, |(f, t)| {
                        reachable_index(f, us(epoch).saturating_sub(t), d.setup.fps())
                    });
                    let held_to = index.min(reach).max(l + 1);
                    if held_to < index && !warned_of_jump {
                        warned_of_jump = true;
                        tracing::warn!(
                            "the other side's capture index jumped to {index}, past the {reach} its clock allows: not held frame by frame"
                        );
                    }
                    for i in l + 1..held_to {
                        counters.skipped.fetch_add(1, Ordering::Relaxed);
                        screen.show(
                            &d.hold(),
                            Shown {
                                index: i,
                                concealed: false,
                                skipped: true,
                            },
                        )?;
                    }
                }
                if last_index.is_none() && lead_lost == 0 {
                    counters.first_index.store(index, Ordering::Relaxed);
                }
                if first_shown.is_none() {
                    first_shown = Some((index, us(epoch)));
                    counters
                        .first_shown_us
                        .store(us(epoch).max(1), Ordering::Relaxed);
                }
                last_index = Some(index);
                let decoding = us(epoch);
                let (img, concealed) = match packet.map(|p| d.frame(k.as_ref(), &p)) {
                    Some(Ok((_, img))) => {
                        bad_run = 0;
                        if let Some(s) = d.last_scene() {
                            screen.show_scene(s);
                        }
                        (img, false)
                    }
                    Some(Err(e)) => {
                        counters.damaged.fetch_add(1, Ordering::Relaxed);
                        bad_run += 1;
                        if bad_run == 25 {
                            tracing::warn!("25 frames in a row do not decode ({e}); asking for the setup again");
                            let _ = to_net.send(FromScreen::Refresh);
                        }
                        (d.hold(), true)
                    }
                    None => (d.hold(), true),
                };
                let decoded = us(epoch);
                counters
                    .decode_us
                    .store(decoded.saturating_sub(decoding), Ordering::Relaxed);
                if concealed {
                    counters.concealed.fetch_add(1, Ordering::Relaxed);
                } else {
                    counters.received.fetch_add(1, Ordering::Relaxed);
                }
                screen.show(
                    &img,
                    Shown {
                        index,
                        concealed,
                        skipped: false,
                    },
                )?;
                if !concealed && times.len() < 1_000_000 {
                    times.push(RecvTimes {
                        seq,
                        arrived,
                        played,
                        decoded,
                        shown: us(epoch),
                    });
                }
            }
            Inbound::End => break,
        }
    }
    // Nothing but losses came: they are shown all the same, one per frame sent.
    if let (None, Some(d)) = (last_index, dec.as_ref()) {
        show_lost(screen.as_mut(), d, 0..lead_lost, &counters)?;
    }
    screen.finish()?;
    Ok(times)
}

/// Seconds of frames a peer's capture index may run ahead of the time since its first frame
/// was shown here (its frames' jitter, a burst after a stall).
const INDEX_SLACK_S: f64 = 2.0;

/// The highest capture index a peer can have reached `elapsed_us` after its frame `first`
/// was shown, capturing at most `fps` frames a second. A gap past it is no run of frames the
/// sender skipped but a claim (a hostile or broken packet), and is not held frame by frame:
/// a recording never runs ahead of the clock by more than the slack.
pub(super) fn reachable_index(first: u64, elapsed_us: u64, fps: f64) -> u64 {
    let frames = (elapsed_us as f64 / 1e6 + INDEX_SLACK_S) * fps.max(0.0);
    first.saturating_add(frames.ceil().min(u64::MAX as f64) as u64)
}

/// Frames that never came, at capture indices `range`: the last good picture, counted.
fn show_lost(
    screen: &mut dyn Screen,
    d: &Decoder,
    range: std::ops::Range<u64>,
    counters: &ScreenCounters,
) -> Result<()> {
    for index in range {
        counters.concealed.fetch_add(1, Ordering::Relaxed);
        screen.show(
            &d.hold(),
            Shown {
                index,
                concealed: true,
                skipped: false,
            },
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_capture_index_is_believed_only_as_far_as_the_clock_reaches() {
        // 25 fps, 4 s after frame 100 was shown: 6 s of frames at most.
        assert_eq!(reachable_index(100, 4_000_000, 25.0), 250);
        assert_eq!(reachable_index(0, 0, 25.0), 50, "the slack alone");
        assert_eq!(reachable_index(u64::MAX - 3, u64::MAX, 1000.0), u64::MAX);
    }
}
