//! A call from the app: listen (and show the pairing code) or dial a `CODE@HOST:PORT`, then
//! the same `net::call::run` as `facecall call`, on a tokio runtime of its own thread, with
//! this side's analysed frames and the other person's decoded ones handed to the UI.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use crossbeam_channel as cb;
use image::RgbaImage;

use super::{Event, Events, Latest, SideConfig, Source};
use crate::analysis::overlay::Seen;
use crate::audio::live::{SoundControls, SpeakerSink};
use crate::codec::encoder::EncoderConfig;
use crate::net::call::{self, CallIo, CallOptions, Media, Screen, Shown};
use crate::net::link::{self, LinkConfig, Listener};
use crate::net::pairing::PairingCode;
use crate::net::watch::{LiveStats, Watch};
use crate::render::FaceScene;

#[derive(Clone, Debug)]
pub enum Role {
    Listen(SocketAddr),
    Dial { code: PairingCode, addr: SocketAddr },
}

#[derive(Clone)]
pub struct CallConfig {
    pub side: SideConfig,
    pub link: LinkConfig,
    /// The sound devices (None: the defaults) and the controls the app shares with the call.
    pub microphone: Option<String>,
    pub speaker: Option<String>,
    pub sound: Arc<SoundControls>,
}

/// A running call; dropping it hangs up.
pub struct AppCall {
    /// This side's analysed frames (the call's sender offers them without waiting).
    seen: cb::Receiver<Seen>,
    pub remote: Latest<Arc<RgbaImage>>,
    pub remote_scene: Latest<Arc<FaceScene>>,
    pub events: cb::Receiver<Event>,
    watch: Arc<Watch>,
    stop: Arc<AtomicBool>,
    started: Instant,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// The other person's frames, to the UI's slots: the scene a frame was drawn from when
/// there is one (the window draws it), else the picture.
struct ToUi {
    pictures: Latest<Arc<RgbaImage>>,
    scenes: Latest<Arc<FaceScene>>,
    scene: bool,
}

impl Screen for ToUi {
    fn show_scene(&mut self, scene: Arc<FaceScene>) {
        self.scenes.put(scene);
        self.scene = true;
    }

    fn show(&mut self, img: &RgbaImage, _: Shown) -> Result<()> {
        if !std::mem::take(&mut self.scene) {
            self.pictures.put(Arc::new(img.clone()));
        }
        Ok(())
    }
}

impl AppCall {
    pub fn start(role: Role, cfg: CallConfig) -> Result<Self> {
        let (events, rx) = Events::channel();
        let remote = Latest::default();
        let remote_scene = Latest::default();
        let (self_tx, seen) = cb::bounded::<Seen>(1);
        let watch = Arc::new(Watch::new(cfg.side.kbps, Some(self_tx)));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let screen = ToUi {
                pictures: remote.clone(),
                scenes: remote_scene.clone(),
                scene: false,
            };
            let (watch, stop) = (watch.clone(), stop.clone());
            super::spawn("call", events, move |ev| {
                let rt = tokio::runtime::Builder::new_multi_thread()
                    .worker_threads(2)
                    .enable_all()
                    .build()?;
                rt.block_on(run(role, cfg, screen, watch, stop, ev))
            })?
        };
        Ok(Self {
            seen,
            remote,
            remote_scene,
            events: rx,
            watch,
            stop,
            started: Instant::now(),
            thread: Some(thread),
        })
    }

    pub fn set_kbps(&self, kbps: f32) {
        self.watch.set_kbps(kbps);
    }

    /// The newest of this side's analysed frames since the last call, if any.
    pub fn take_seen(&self) -> Option<Seen> {
        self.seen.try_iter().last()
    }

    pub fn stats(&self) -> LiveStats {
        self.watch.stats()
    }

    /// Seconds since the call was started (the plots' clock).
    pub fn elapsed(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    pub fn hang_up(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

impl Drop for AppCall {
    fn drop(&mut self) {
        self.hang_up();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// What a live call or room sends and plays through: the camera (or the sample clip when
/// it cannot be opened), the microphone (or a clip's speech track) and the loudspeaker.
pub(super) fn live_ends(
    cfg: &CallConfig,
    ev: &Events,
) -> Result<(Media, Box<dyn crate::audio::io::VoiceSource>, SpeakerSink)> {
    let (source, codec_info) = match cfg.side.source.open() {
        Ok(s) => s,
        Err(e) if cfg.side.source != Source::Sample => {
            ev.send(Event::Warning(format!(
                "{}: {e:#}; sending the sample clip instead",
                cfg.side.source.describe()
            )));
            Source::Sample.open()?
        }
        Err(e) => return Err(e),
    };
    // Sound: a device missing now or lost later leaves the call silent that way, with a
    // warning, until it is back.
    let (mic, speaker, missing) = crate::audio::live::open(
        cfg.microphone.clone(),
        cfg.speaker.clone(),
        cfg.sound.clone(),
    );
    // A clip sent as the camera sends its speech track as the microphone.
    let track = cfg
        .side
        .source
        .speech_track()
        .and_then(|t| crate::audio::io::SpeechFile::open(&t, true).ok());
    cfg.sound
        .from_file
        .store(track.is_some(), Ordering::Relaxed);
    let voice_source: Box<dyn crate::audio::io::VoiceSource> = match track {
        Some(t) => {
            if !cfg.sound.speaker_up.load(Ordering::Relaxed) {
                ev.send(Event::Warning(
                    "no loudspeaker: you do not hear the other side until one is plugged in".into(),
                ));
            }
            Box::new(t)
        }
        None => {
            if !missing.is_empty() {
                ev.send(Event::Warning(missing.join("; ")));
            }
            Box::new(mic)
        }
    };
    let media = Media::Live {
        source,
        codec_info,
        kernels: cfg.side.compute.kernels()?,
        model: Box::new(cfg.side.model.clone()),
    };
    Ok((media, voice_source, speaker))
}

async fn stopped(stop: &AtomicBool) {
    while !stop.load(Ordering::Relaxed) {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn run(
    role: Role,
    cfg: CallConfig,
    screen: ToUi,
    watch: Arc<Watch>,
    stop: Arc<AtomicBool>,
    ev: &Events,
) -> Result<()> {
    let session = match role {
        Role::Listen(addr) => {
            let l = Listener::bind(addr, &cfg.link)?;
            ev.send(Event::Listening {
                addr: l.addr,
                code: l.code.to_string(),
            });
            tokio::select! {
                s = l.accept() => s?,
                _ = stopped(&stop) => {
                    ev.send(Event::Ended("stopped listening".into()));
                    return Ok(());
                }
            }
        }
        Role::Dial { code, addr } => {
            ev.send(Event::Note(format!("calling {addr}")));
            tokio::select! {
                s = link::connect(&code, addr, &cfg.link) => s?,
                _ = stopped(&stop) => {
                    ev.send(Event::Ended("call cancelled".into()));
                    return Ok(());
                }
            }
        }
    };
    ev.send(Event::Note("connected: learning your face".into()));
    let (media, voice_source, speaker) = live_ends(&cfg, ev)?;
    let io = CallIo {
        media,
        decode_kernels: cfg.side.compute.kernels()?,
        renderer: cfg.side.compute.renderer(),
        screen: Box::new(screen),
        voice_source: Some(voice_source),
        voice_sink: Box::new(speaker),
    };
    let opts = CallOptions {
        encoder: EncoderConfig::new(cfg.side.kbps),
        voice_kbps: crate::audio::voice::DEFAULT_KBPS,
        train_frames: cfg.side.train_frames,
        max_frames: None,
        epoch: Instant::now(),
        stop,
        bundle: crate::net::headless::DEFAULT_BUNDLE,
        watch: Some(watch),
        progressive: true,
    };
    let r = call::run(session, io, opts).await?;
    ev.send(Event::Ended(format!(
        "{} after {:.0} s: {} frames sent, {} received ({:.1} % lost), {:.1} kbit/s on the wire",
        r.ended,
        r.seconds,
        r.sent_frames,
        r.received_frames,
        100.0 * r.loss,
        r.kbps_wire
    )));
    Ok(())
}
