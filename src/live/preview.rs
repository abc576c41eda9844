//! The loopback preview: this side's face analysed, coded at the chosen bitrate, sent through
//! a simulated network (the call's impairment model and its receiver's jitter buffer, no
//! sockets), decoded and scored against the camera frame each picture stands for, all on one
//! thread, so a person sees at a glance what the other side would see at a given bitrate and
//! loss. The same coder, jitter buffer and decoder as a call.

use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Result;
use crossbeam_channel as cb;
use image::RgbaImage;

use super::{Event, Events, Latest, Sample, SideConfig, Source};
use crate::analysis::overlay::Seen;
use crate::capture::spawn_capture;
use crate::codec::decoder::Decoder;
use crate::codec::encoder::EncoderConfig;
use crate::codec::quality::frame_scores;
use crate::codec::score::{luma, mesh_mask};
use crate::net::impair::{Impairment, Rng};
use crate::net::jitter::{JitterBuffer, JitterConfig, Playout};
use crate::pipeline::sender::{Sender, Step};
use crate::render::FaceScene;

/// Packet sizes over the last two seconds: a media rate at the clip's frame rate.
#[derive(Default)]
struct Rate(std::collections::VecDeque<(Instant, usize)>);

impl Rate {
    fn push(&mut self, at: Instant, bytes: usize) {
        self.0.push_back((at, bytes));
        while self
            .0
            .front()
            .is_some_and(|f| at.duration_since(f.0) > Duration::from_secs(2))
        {
            self.0.pop_front();
        }
    }

    /// kbit/s of video: the packets' bytes per coded frame (`frames` of them in the window)
    /// times the clip's frame rate.
    fn kbps(&self, clip_fps: f64, frames: usize) -> f64 {
        if frames == 0 {
            return 0.0;
        }
        let bytes: usize = self.0.iter().map(|r| r.1).sum();
        bytes as f64 * 8.0 * clip_fps / frames as f64 / 1e3
    }
}

#[derive(Clone, Debug)]
pub struct PreviewConfig {
    pub side: SideConfig,
    /// Code and decode (the loopback); without, the self view alone (tracking only).
    pub code: bool,
}

/// A running preview; dropping it stops it.
pub struct Preview {
    pub seen: Latest<Seen>,
    pub decoded: Latest<Arc<RgbaImage>>,
    /// What the decoded frame was drawn from (the window draws it on its own device).
    pub scene: Latest<Arc<FaceScene>>,
    pub events: cb::Receiver<Event>,
    controls: Arc<Controls>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// What the person steers while a preview runs.
struct Controls {
    kbps: AtomicU32,
    stop: AtomicBool,
    /// The simulated network between the coder and the decoder.
    net: Mutex<Impairment>,
}

impl Preview {
    pub fn start(cfg: PreviewConfig) -> Result<Self> {
        let (events, rx) = Events::channel();
        let seen = Latest::default();
        let decoded = Latest::default();
        let scene = Latest::default();
        let controls = Arc::new(Controls {
            kbps: AtomicU32::new(cfg.side.kbps.to_bits()),
            stop: AtomicBool::new(false),
            net: Mutex::new(Impairment::default()),
        });
        let thread = {
            let out = Outputs {
                seen: seen.clone(),
                decoded: decoded.clone(),
                scene: scene.clone(),
            };
            let controls = controls.clone();
            super::spawn("preview", events, move |ev| run(cfg, &out, &controls, ev))?
        };
        Ok(Self {
            seen,
            decoded,
            scene,
            events: rx,
            controls,
            thread: Some(thread),
        })
    }

    pub fn set_kbps(&self, kbps: f32) {
        self.controls.kbps.store(kbps.to_bits(), Ordering::Relaxed);
    }

    /// The simulated network the loopback goes through (loss, delay, jitter, ...).
    pub fn set_network(&self, plan: Impairment) {
        if let Ok(mut n) = self.controls.net.lock() {
            *n = plan;
        }
    }

    pub fn stop(&self) {
        self.controls.stop.store(true, Ordering::Relaxed);
    }
}

impl Drop for Preview {
    fn drop(&mut self) {
        self.stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Where a preview's pictures go.
struct Outputs {
    seen: Latest<Seen>,
    decoded: Latest<Arc<RgbaImage>>,
    scene: Latest<Arc<FaceScene>>,
}

/// The source, then the sample clip when the source fails or goes away.
fn run(cfg: PreviewConfig, out: &Outputs, controls: &Controls, ev: &Events) -> Result<()> {
    let mut source = cfg.side.source.clone();
    loop {
        match run_source(&cfg, &source, out, controls, ev) {
            Ok(()) => {
                ev.send(Event::Ended("preview stopped".into()));
                return Ok(());
            }
            Err(e) if source != Source::Sample => {
                ev.send(Event::Warning(format!(
                    "{}: {e:#}; showing the sample clip instead",
                    source.describe()
                )));
                source = Source::Sample;
            }
            Err(e) => return Err(e),
        }
    }
}

fn run_source(
    cfg: &PreviewConfig,
    source: &Source,
    out: &Outputs,
    controls: &Controls,
    ev: &Events,
) -> Result<()> {
    let (kbps, stop, net) = (&controls.kbps, &controls.stop, &controls.net);
    let k = cfg.side.compute.kernels()?;
    let (src, info) = source.open()?;
    let (w, h) = (info.width, info.height);
    let clip_fps = info.fps_num.max(1) as f64 / info.fps_den.max(1) as f64;
    let cap = spawn_capture(src, 2, true);
    let mut sender = if cfg.code {
        Sender::new(
            k.as_ref(),
            &info,
            cfg.side.model.clone(),
            cfg.side.train_frames,
            EncoderConfig::new(f32::from_bits(kbps.load(Ordering::Relaxed))),
        )?
    } else {
        Sender::view_only(k.as_ref(), &info, cfg.side.model.clone())?
    };
    let triangles = cfg.side.model.mesh.triangles.clone();
    let mut decoder: Option<Decoder> = None;
    let start = Instant::now();
    let mut coded = 0u64;
    let mut sent = Rate::default();
    let mut path = SimulatedPath::new(clip_fps);
    // The originals the shown pictures are scored against.
    let mut originals: std::collections::BTreeMap<u64, (Vec<u8>, Option<Vec<bool>>)> =
        Default::default();
    let mut frame_times: std::collections::VecDeque<Instant> = Default::default();
    ev.send(Event::Note(format!(
        "{}: {w}x{h} at {clip_fps:.1} fps{}",
        source.describe(),
        if cfg.code { "; learning your face" } else { "" }
    )));
    while !stop.load(Ordering::Relaxed) {
        let frame = match cap.frames.recv_timeout(Duration::from_millis(100)) {
            Ok(Ok(f)) => f,
            Ok(Err(e)) => anyhow::bail!("{e}"),
            Err(cb::RecvTimeoutError::Timeout) => continue,
            Err(cb::RecvTimeoutError::Disconnected) => anyhow::bail!("the source ended"),
        };
        sender.set_kbps(f32::from_bits(kbps.load(Ordering::Relaxed)));
        let sent_frame = sender.frame(k.as_ref(), &frame.rgba, true)?;
        let t2 = Instant::now();
        let times = sent_frame.times;
        let analysis_ms = (times.analysis + times.adaptation) as f64;
        let mesh = sent_frame.mesh;
        let image = Arc::new(
            RgbaImage::from_raw(frame.width, frame.height, frame.rgba)
                .ok_or_else(|| anyhow::anyhow!("a frame of a wrong size"))?,
        );
        out.seen.put(Seen {
            index: frame.pts,
            image: image.clone(),
            marks: sender.marks().clone(),
            mesh: mesh.clone(),
        });
        let now = Instant::now();
        frame_times.push_back(now);
        while frame_times
            .front()
            .is_some_and(|t| now.duration_since(*t) > Duration::from_secs(2))
        {
            frame_times.pop_front();
        }
        let fps = if frame_times.len() > 1 {
            (frame_times.len() - 1) as f64
                / now.duration_since(frame_times[0]).as_secs_f64().max(1e-3)
        } else {
            0.0
        };
        let mut sample = Sample {
            t: start.elapsed().as_secs_f64(),
            fps_sent: fps,
            analysis_ms,
            ..Default::default()
        };
        let packet = match sent_frame.step {
            Step::Viewed => {
                ev.send(Event::Sample(sample));
                continue;
            }
            Step::Training { faces } => {
                if frame.pts.is_multiple_of(5) {
                    ev.send(Event::Note(if faces == 0 {
                        "no face in view yet: look at the camera".into()
                    } else {
                        format!(
                            "learning your face: {faces} of {} frames",
                            sender.train_frames()
                        )
                    }));
                }
                ev.send(Event::Sample(sample));
                continue;
            }
            Step::Setup(setup) => {
                decoder = Some(Decoder::new(&setup, cfg.side.compute.renderer())?);
                ev.send(Event::Note(format!(
                    "coding at {:.1} kbit/s (setup {} kB, sent once)",
                    sender.kbps(),
                    setup.len() / 1000
                )));
                continue;
            }
            Step::Packet(p) => p,
            Step::Waiting => continue,
        };
        let Some(d) = decoder.as_mut() else {
            continue;
        };
        let seq = coded;
        coded += 1;
        sent.push(t2, packet.len() + 1);
        let plan = net.lock().map(|p| p.clone()).unwrap_or_default();
        path.send(&plan, start.elapsed(), seq, frame.pts, &packet);
        let mask = mesh.as_ref().map(|m| mesh_mask(m, &triangles, w, h));
        originals.insert(seq, (luma(image.as_raw()), mask));
        while originals.len() > 64 {
            originals.pop_first();
        }
        let shown = path.receive(k.as_ref(), d, start.elapsed(), out, ev);
        let t3 = Instant::now();
        // What arrived, per frame sent: the loss shows in the received rate.
        sample.kbps_sent = sent.kbps(clip_fps, sent.0.len());
        sample.kbps_received = path.received.kbps(clip_fps, sent.0.len());
        sample.fps_received = fps;
        sample.encode_ms = (times.motion + times.textures + times.rate) as f64;
        sample.decode_ms = (t3 - t2).as_secs_f64() * 1e3;
        sample.concealed = path.jitter.stats.lost;
        sample.rtt_ms = 2.0 * (plan.delay.as_secs_f64() * 1e3);
        sample.loss = path.loss();
        if let Some((seq, picture)) = shown {
            // Scored against the frame it stands for: a held picture pays for the loss.
            if let Some((orig, Some(mask))) = originals.get(&seq) {
                if let Some(s) = frame_scores(orig, &luma(picture.as_raw()), w, h, Some(mask)) {
                    sample.psnr = Some(s.psnr);
                    sample.ssim = Some(s.ssim);
                }
            }
            out.decoded.put(Arc::new(picture));
        }
        ev.send(Event::Sample(sample));
    }
    Ok(())
}

/// The preview's network and receiver: each copy of a packet arrives after its simulated
/// delay (or never) into the jitter buffer, which plays frames out to the decoder.
struct SimulatedPath {
    /// Packets on their way: arrival µs, seq, capture index, bytes.
    in_flight: Vec<(u64, u64, u64, Vec<u8>)>,
    jitter: JitterBuffer,
    rng: Rng,
    received: Rate,
    /// Frames played and lost per poll, the last 50.
    recent_fates: std::collections::VecDeque<(u32, u32)>,
}

impl SimulatedPath {
    fn new(fps: f64) -> Self {
        Self {
            in_flight: Vec::new(),
            jitter: JitterBuffer::new(JitterConfig::for_fps(fps)),
            rng: Rng::new(1),
            received: Rate::default(),
            recent_fates: Default::default(),
        }
    }

    fn send(&mut self, plan: &Impairment, now: Duration, seq: u64, index: u64, packet: &[u8]) {
        let now_us = now.as_micros() as u64;
        for delay in plan.fate(now, &mut self.rng) {
            let at = now_us + delay.as_micros() as u64;
            self.in_flight.push((at, seq, index, packet.to_vec()));
        }
    }

    /// What arrived by `now` decoded; the picture shown last, with the frame it stands for.
    fn receive(
        &mut self,
        k: &dyn crate::gpu::Kernels,
        d: &mut Decoder,
        now: Duration,
        out: &Outputs,
        ev: &Events,
    ) -> Option<(u64, RgbaImage)> {
        let now_us = now.as_micros() as u64;
        self.in_flight.sort_by_key(|f| f.0);
        while self.in_flight.first().is_some_and(|f| f.0 <= now_us) {
            let (_, s, index, p) = self.in_flight.remove(0);
            self.received.push(Instant::now(), p.len() + 1);
            self.jitter.push(now_us, s, index, p);
        }
        let mut shown = None;
        let (mut played, mut lost) = (0u32, 0u32);
        for p in self.jitter.poll(now_us) {
            match p {
                Playout::Frame { seq, packet, .. } => {
                    played += 1;
                    let picture = match d.frame(k, &packet) {
                        Ok((_, img)) => {
                            if let Some(s) = d.last_scene() {
                                out.scene.put(s);
                            }
                            img
                        }
                        Err(e) => {
                            ev.send(Event::Warning(format!("a frame did not decode: {e:#}")));
                            d.hold()
                        }
                    };
                    shown = Some((seq, picture));
                }
                // What the other side shows for a lost frame: the last good picture.
                Playout::Lost { seq } => {
                    lost += 1;
                    shown = Some((seq, d.hold()));
                }
            }
        }
        self.recent_fates.push_back((played, lost));
        while self.recent_fates.len() > 50 {
            self.recent_fates.pop_front();
        }
        shown
    }

    /// The share of frames lost over the last 50 polls.
    fn loss(&self) -> f64 {
        let (p, l) = self
            .recent_fates
            .iter()
            .fold((0u32, 0u32), |a, f| (a.0 + f.0, a.1 + f.1));
        if p + l > 0 {
            l as f64 / (p + l) as f64
        } else {
            0.0
        }
    }
}
