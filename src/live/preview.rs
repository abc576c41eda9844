//! The loopback preview: this side's face analysed, coded at the chosen bitrate, decoded and
//! scored against the camera's frame, all on one thread, so a person sees at a glance what
//! the other side would see. The same coder and decoder as a call (`codec::encoder`,
//! `codec::decoder`), without the network.

use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use crossbeam_channel as cb;
use image::RgbaImage;

use super::{Event, Events, Latest, Sample, SideConfig, Source};
use crate::analysis::overlay::Seen;
use crate::capture::spawn_capture;
use crate::codec::bench::{luma, mesh_mask};
use crate::codec::decoder::Decoder;
use crate::codec::encoder::{prepare, EncoderConfig, FrameCoder, Tracker};
use crate::codec::quality::frame_scores;
use crate::render::FaceScene;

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
    kbps: Arc<AtomicU32>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Preview {
    pub fn start(cfg: PreviewConfig) -> Result<Self> {
        let (events, rx) = Events::channel();
        let seen = Latest::default();
        let decoded = Latest::default();
        let scene = Latest::default();
        let kbps = Arc::new(AtomicU32::new(cfg.side.kbps.to_bits()));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let out = Outputs {
                seen: seen.clone(),
                decoded: decoded.clone(),
                scene: scene.clone(),
            };
            let (kbps, stop) = (kbps.clone(), stop.clone());
            super::spawn("preview", events, move |ev| {
                run(cfg, &out, &kbps, &stop, ev)
            })?
        };
        Ok(Self {
            seen,
            decoded,
            scene,
            events: rx,
            kbps,
            stop,
            thread: Some(thread),
        })
    }

    pub fn set_kbps(&self, kbps: f32) {
        self.kbps.store(kbps.to_bits(), Ordering::Relaxed);
    }

    pub fn stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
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
fn run(
    cfg: PreviewConfig,
    out: &Outputs,
    kbps: &AtomicU32,
    stop: &AtomicBool,
    ev: &Events,
) -> Result<()> {
    let mut source = cfg.side.source.clone();
    loop {
        match run_source(&cfg, &source, out, kbps, stop, ev) {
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
    kbps: &AtomicU32,
    stop: &AtomicBool,
    ev: &Events,
) -> Result<()> {
    let k = cfg.side.compute.kernels()?;
    let (src, info) = source.open()?;
    let (w, h) = (info.width, info.height);
    let clip_fps = info.fps_num.max(1) as f64 / info.fps_den.max(1) as f64;
    let cap = spawn_capture(src, 2, true);
    let mut tracker = Tracker::new(k.as_ref(), &info, cfg.side.model.clone())?;
    let triangles = cfg.side.model.mesh.triangles.clone();
    let mut coder: Option<(FrameCoder, Decoder)> = None;
    let start = Instant::now();
    let mut coded = 0usize;
    // (when, bytes) of the packets over the last two seconds: the media rate.
    let mut recent: std::collections::VecDeque<(Instant, usize)> = Default::default();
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
        let t0 = Instant::now();
        let mesh = tracker.track(k.as_ref(), &frame.rgba)?;
        let analysis_ms = t0.elapsed().as_secs_f64() * 1e3;
        let image = Arc::new(
            RgbaImage::from_raw(frame.width, frame.height, frame.rgba)
                .ok_or_else(|| anyhow::anyhow!("a frame of a wrong size"))?,
        );
        out.seen.put(Seen {
            index: frame.pts,
            image: image.clone(),
            marks: tracker.marks().clone(),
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
        if !cfg.code {
            tracker.keep = false;
            ev.send(Event::Sample(sample));
            continue;
        }
        let Some((c, d)) = coder.as_mut() else {
            let faces = tracker.kept_faces();
            if faces < cfg.side.train_frames {
                if frame.pts.is_multiple_of(5) {
                    ev.send(Event::Note(if faces == 0 {
                        "no face in view yet: look at the camera".into()
                    } else {
                        format!(
                            "learning your face: {faces} of {} frames",
                            cfg.side.train_frames
                        )
                    }));
                }
                ev.send(Event::Sample(sample));
                continue;
            }
            let an = tracker.take_analysis()?;
            let c = prepare(
                k.as_ref(),
                &an,
                &EncoderConfig::new(f32::from_bits(kbps.load(Ordering::Relaxed))),
            )?;
            let d = Decoder::new(&c.setup_packet, cfg.side.compute.renderer())?;
            ev.send(Event::Note(format!(
                "coding at {:.1} kbit/s (setup {} kB, sent once)",
                c.kbps(),
                c.setup_packet.len() / 1000
            )));
            coder = Some((c, d));
            continue;
        };
        let target = f32::from_bits(kbps.load(Ordering::Relaxed));
        if (target - c.kbps()).abs() > 0.05 {
            c.set_kbps(target);
        }
        let t1 = Instant::now();
        let packet = c.code(k.as_ref(), coded, image.as_raw(), mesh.as_deref())?;
        coded += 1;
        let t2 = Instant::now();
        let picture = match d.frame(k.as_ref(), &packet) {
            Ok((_, img)) => img,
            Err(e) => {
                ev.send(Event::Warning(format!("a frame did not decode: {e:#}")));
                d.hold()
            }
        };
        let t3 = Instant::now();
        recent.push_back((t3, packet.len() + 1));
        while recent.len() > (2.0 * clip_fps) as usize {
            recent.pop_front();
        }
        // Bits a second of video: the packets' sizes at the clip's own frame rate.
        let bytes: usize = recent.iter().map(|r| r.1).sum();
        sample.kbps_sent = bytes as f64 * 8.0 * clip_fps / recent.len() as f64 / 1e3;
        sample.kbps_received = sample.kbps_sent;
        sample.fps_received = fps;
        sample.encode_ms = (t2 - t1).as_secs_f64() * 1e3;
        sample.decode_ms = (t3 - t2).as_secs_f64() * 1e3;
        if let Some(m) = &mesh {
            let mask = mesh_mask(m, &triangles, w, h);
            if let Some(s) = frame_scores(
                &luma(image.as_raw()),
                &luma(picture.as_raw()),
                w,
                h,
                Some(&mask),
            ) {
                sample.psnr = Some(s.psnr);
                sample.ssim = Some(s.ssim);
            }
        }
        if let Some(s) = d.last_scene() {
            out.scene.put(s);
        }
        out.decoded.put(Arc::new(picture));
        ev.send(Event::Sample(sample));
    }
    Ok(())
}
