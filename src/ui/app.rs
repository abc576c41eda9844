//! The window: self view with overlays, the other side's (or the loopback's) face, the call
//! panel, the plots. It owns the UI state only; the sessions in `live` do the work on their
//! own threads and this reads what they hand over, once a frame, without waiting.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use egui::{Color32, RichText};

use super::plots::History;
use super::settings::Settings;
use super::view::{draw_marks, Picture};
use crate::analysis::overlay::Seen;
use crate::live::call::{AppCall, CallConfig, Role};
use crate::live::enroll::{self, Enrollment};
use crate::live::preview::{Preview, PreviewConfig};
use crate::live::room::AppRoom;
use crate::live::{Compute, Event, Sample, SideConfig, Source};
use crate::model::FaceModel;
use crate::net::watch::Phase;

/// What the window opens into.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Start {
    /// The self view, the call panel ready (`facecall` / `facecall app`).
    Home,
    /// The loopback preview (`facecall preview`).
    Preview,
}

/// How the app is started (the command line's options).
#[derive(Clone, Debug)]
pub struct AppOptions {
    pub start: Start,
    /// A clip to use as the camera this run (overrides the remembered source).
    pub input: Option<PathBuf>,
    /// Where the person's model is kept (default: `person.fcm` in the data directory).
    pub model_path: Option<PathBuf>,
    /// Start a call straight away: listen on this, or call this `CODE@HOST:PORT`.
    pub listen: Option<String>,
    pub dial: Option<String>,
    /// Start in a room on this relay: made (None) or joined by its code; with this name.
    pub room: Option<(String, Option<String>)>,
    pub name: Option<String>,
    pub train_frames: Option<usize>,
    pub kbps: Option<f32>,
    /// Save a screenshot here after this many seconds (then quit when `exit_after`).
    pub screenshot: Option<(PathBuf, f64)>,
    pub exit_after: Option<f64>,
    /// Run the analysis on the window's wgpu device (default: when it is a real GPU).
    pub gpu_compute: Option<bool>,
    /// Start the camera picker afresh (ignore remembered settings).
    pub fresh: bool,
    /// Start the self view (or preview) on opening (off: a still window, for snapshots).
    pub autostart: bool,
    /// The QUIC link's settings for calls (impairment, timeouts).
    pub link: crate::net::link::LinkConfig,
    /// When the process started: start-up is counted from here (default: when the app is
    /// built).
    pub launched: Option<Instant>,
    /// The preview's simulated network (overrides the remembered one).
    pub network: Option<super::settings::Network>,
}

impl Default for AppOptions {
    fn default() -> Self {
        Self {
            start: Start::Home,
            input: None,
            model_path: None,
            listen: None,
            dial: None,
            room: None,
            name: None,
            train_frames: None,
            kbps: None,
            screenshot: None,
            exit_after: None,
            gpu_compute: None,
            fresh: false,
            autostart: true,
            link: Default::default(),
            launched: None,
            network: None,
        }
    }
}

enum Session {
    Idle,
    Preview(Preview),
    Call(Box<CallUi>),
    Room(Box<RoomUi>),
    Enroll(Enrollment),
}

/// A room on a relay: the others' tiles, by participant id.
struct RoomUi {
    room: AppRoom,
    pics: std::collections::BTreeMap<u32, Picture>,
}

struct CallUi {
    call: AppCall,
    /// `CODE@IP:PORT` to give the other person, once listening (the outward address looked
    /// up once).
    listening: Option<String>,
    dialled: Option<String>,
    last_sample: f64,
    last_remote: Instant,
    started: Instant,
}

/// How serious a status line is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Level {
    Info,
    Warning,
    Error,
}

pub struct FacecallApp {
    pub settings: Settings,
    opts: AppOptions,
    compute: Compute,
    session: Session,
    self_pic: Picture,
    remote_pic: Picture,
    seen: Option<Seen>,
    /// The model's mesh edges, for the wireframe overlay.
    edges: Arc<Vec<[u32; 2]>>,
    model: FaceModel,
    model_path: Option<PathBuf>,
    /// The status line and how serious it is.
    pub status: (String, Level),
    /// How the last call ended (kept in the call panel; the status line moves on).
    pub last_call: Option<String>,
    /// What went wrong in the running session that it carries on from (a camera gone, a
    /// frame that did not decode); cleared when a session starts.
    pub warning: Option<String>,
    /// A message that stays until dismissed (a failed call, an unreadable model).
    pub alert: Option<String>,
    history: History,
    cameras: Vec<(u32, String)>,
    /// The sound devices cpal lists, and the controls a running call shares (mute, the echo
    /// canceller, the microphone's level).
    sound_devices: crate::audio::device::DeviceList,
    sound: Arc<crate::audio::live::SoundControls>,
    /// The loopback preview's voice (muted unless "hear yourself" is on).
    voice_preview: Option<crate::live::voice_preview::VoicePreview>,
    peer_input: String,
    started: Instant,
    /// Seconds from start to the first self-view frame.
    pub first_frame_s: Option<f64>,
    ui_frames: (Instant, u32),
    pub ui_fps: f64,
    shot_taken: bool,
    ui_total: u64,
    /// The remote view draws decoded scenes with the paint callback on the window's device
    /// (off: the decoded pictures as textures).
    pub paint_faces: bool,
    remote_scene: Option<Arc<crate::render::FaceScene>>,
    remote_frames: u64,
    views_w: f32,
    /// Whether the running preview codes (the loopback) or only tracks.
    looped: bool,
}

impl FacecallApp {
    pub fn new(cc: &eframe::CreationContext<'_>, opts: AppOptions) -> Self {
        let mut settings: Settings = if opts.fresh {
            Settings::default()
        } else {
            cc.storage
                .and_then(|s| eframe::get_value(s, eframe::APP_KEY))
                .unwrap_or_default()
        };
        if let Some(p) = &opts.input {
            settings.source = Source::File(p.clone());
        }
        if let Some(k) = opts.kbps {
            settings.kbps = k;
        }
        if let Some(n) = opts.network {
            settings.network = n;
        }
        if let Some(t) = opts.train_frames {
            settings.train_frames = t.max(1);
        }
        let compute = match &cc.wgpu_render_state {
            Some(rs) => {
                let info = rs.adapter.get_info();
                let real_gpu = info.device_type != wgpu::DeviceType::Cpu;
                if opts.gpu_compute.unwrap_or(real_gpu) {
                    Compute::Shared(Arc::new(crate::gpu::GpuContext::from_parts(
                        rs.device.clone(),
                        rs.queue.clone(),
                        info,
                    )))
                } else {
                    Compute::Cpu
                }
            }
            None => Compute::Cpu,
        };
        let paint_faces = cc.wgpu_render_state.as_ref().is_some_and(|rs| {
            let installed = crate::render::paint::PaintResources::install(
                &rs.device,
                &rs.queue,
                rs.adapter.get_info(),
                rs.target_format,
                &mut rs.renderer.write().callback_resources,
            );
            if let Err(e) = &installed {
                tracing::warn!("the face view draws pictures instead of scenes: {e}");
            }
            installed.is_ok()
        });
        if let Some(rs) = &cc.wgpu_render_state {
            if rs.adapter.get_info().device_type == wgpu::DeviceType::Cpu {
                // On a software rasterizer every anti-aliasing fringe is triangles the CPU
                // sets up, for edges nobody looks at closely on a video call.
                cc.egui_ctx
                    .tessellation_options_mut(|t| t.feathering = false);
                // egui's fragment shader converts colours with pow() per pixel, dear on a
                // CPU: panels left unfilled over the (memset) clear colour halve the frame's
                // shading (18 against 10 UI fps at 1280x800 with the self view running).
                cc.egui_ctx
                    .all_styles_mut(|s| s.visuals.panel_fill = Color32::TRANSPARENT);
            }
        }
        let model_path = opts.model_path.clone().or_else(enroll::model_path);
        let mut app = Self {
            settings,
            compute,
            session: Session::Idle,
            self_pic: Picture::default(),
            remote_pic: Picture::default(),
            seen: None,
            edges: Arc::new(FaceModel::generic().mesh.edges),
            model: FaceModel::generic(),
            model_path,
            status: (String::new(), Level::Info),
            alert: None,
            last_call: None,
            warning: None,
            history: History::default(),
            cameras: crate::capture::list_cameras(),
            sound_devices: crate::audio::device::list_devices(),
            sound: Arc::new(crate::audio::live::SoundControls::default()),
            voice_preview: None,
            peer_input: String::new(),
            started: opts.launched.unwrap_or_else(Instant::now),
            first_frame_s: None,
            ui_frames: (Instant::now(), 0),
            ui_fps: 0.0,
            shot_taken: false,
            looped: false,
            ui_total: 0,
            views_w: f32::INFINITY,
            paint_faces: false,
            remote_scene: None,
            remote_frames: 0,
            opts,
        };
        app.paint_faces = paint_faces;
        app.peer_input = app.settings.last_peer.clone();
        app.load_model();
        if app.settings.source == Source::Sample && app.opts.input.is_none() {
            // A camera when there is one; the sample clip, saying so, when not.
            if let Some((i, _)) = app.cameras.first() {
                app.settings.source = Source::Camera(*i);
            }
        }
        if let Source::Camera(i) = app.settings.source {
            if !app.cameras.iter().any(|c| c.0 == i) {
                app.settings.source = Source::Sample;
            }
        }
        if app.settings.source == Source::Sample {
            app.set_status("no camera found: showing the sample clip", Level::Warning);
        }
        if let Some((relay, code)) = app.opts.room.clone() {
            app.settings.relay = relay;
            if let Some(n) = app.opts.name.clone() {
                app.settings.name = n;
            }
            app.room(code.as_deref());
        } else if let Some(l) = app.opts.listen.clone() {
            app.listen(&l);
        } else if let Some(d) = app.opts.dial.clone() {
            app.peer_input = d.clone();
            app.dial(&d);
        } else if app.opts.autostart {
            app.start_preview(app.opts.start == Start::Preview);
        }
        app
    }

    fn set_status(&mut self, s: impl Into<String>, level: Level) {
        self.status = (s.into(), level);
    }

    fn load_model(&mut self) {
        let Some(path) = self.model_path.clone() else {
            return;
        };
        match enroll::load_person(&path) {
            Ok(Some(m)) => {
                self.edges = Arc::new(m.mesh.edges.clone());
                self.model = m;
            }
            Ok(None) => {}
            Err(e) => {
                self.model = FaceModel::generic();
                self.alert = Some(format!(
                    "Your face model is unusable ({e:#}). Using the generic model; \
                     enroll again from the Session menu."
                ));
            }
        }
    }

    /// Whether a personal model is in use.
    pub fn has_personal_model(&self) -> bool {
        self.model.source != "generic"
    }

    pub fn session_name(&self) -> &'static str {
        match &self.session {
            Session::Idle => "idle",
            Session::Preview(_) if self.looped => "preview",
            Session::Preview(_) => "self view",
            Session::Call(_) => "call",
            Session::Room(_) => "room",
            Session::Enroll(_) => "enroll",
        }
    }

    /// The pairing target to give the other person while listening.
    pub fn listening_code(&self) -> Option<String> {
        match &self.session {
            Session::Call(c) => c.listening.clone(),
            _ => None,
        }
    }

    /// The room's code while in a room.
    pub fn room_code(&self) -> Option<String> {
        match &self.session {
            Session::Room(r) => Some(r.room.code.clone()),
            _ => None,
        }
    }

    /// The others in the room as its panel lists them.
    pub fn room_members(&self) -> Vec<crate::net::room::call::PeerReport> {
        match &self.session {
            Session::Room(r) => r
                .room
                .roster
                .lock()
                .map(|x| x.members.clone())
                .unwrap_or_default(),
            _ => Vec::new(),
        }
    }

    /// Frames shown in the self view and the remote (or loopback) view so far.
    pub fn frames_shown(&self) -> (u64, u64) {
        (self.self_pic.frames, self.remote_frames)
    }

    pub fn set_peer(&mut self, s: &str) {
        self.peer_input = s.to_string();
    }

    fn stop_session(&mut self) {
        self.voice_preview = None;
        match std::mem::replace(&mut self.session, Session::Idle) {
            // A call winds down with the other side (its Bye, up to seconds on a dead link)
            // and an enrollment finishes its frame: off the UI thread. Both let go of the
            // camera at once; the thread only waits for the rest.
            Session::Call(c) => {
                c.call.hang_up();
                let _ = std::thread::Builder::new()
                    .name("call-wind-down".into())
                    .spawn(move || drop(c));
            }
            Session::Room(r) => {
                r.room.leave();
                let _ = std::thread::Builder::new()
                    .name("room-wind-down".into())
                    .spawn(move || drop(r));
            }
            Session::Enroll(e) => {
                let _ = std::thread::Builder::new()
                    .name("enroll-wind-down".into())
                    .spawn(move || drop(e));
            }
            // A preview stops within a frame.
            other => drop(other),
        }
    }

    fn reset_views(&mut self, scored: bool) {
        self.warning = None;
        self.remote_pic = Picture::default();
        self.remote_scene = None;
        self.history.clear(scored);
    }

    /// The self view, with the loopback (`code`) or alone.
    pub fn start_preview(&mut self, code: bool) {
        self.stop_session();
        self.reset_views(code);
        self.looped = code;
        let cfg = PreviewConfig {
            side: self.side_config(),
            code,
        };
        match Preview::start(cfg) {
            Ok(p) => {
                p.set_network(self.settings.network.plan());
                self.session = Session::Preview(p)
            }
            Err(e) => self.alert = Some(format!("the preview did not start: {e:#}")),
        }
        if code {
            self.start_voice_preview();
        }
    }

    /// The preview's voice: the sample clip's speech track with the sample clip (or a clip's
    /// own beside it), the microphone with a camera.
    fn start_voice_preview(&mut self) {
        use crate::live::voice_preview::{VoiceInput, VoicePreview};
        let input = match self.settings.source.speech_track() {
            Some(t) => VoiceInput::File(t),
            None => VoiceInput::Devices {
                microphone: self.settings.sound.microphone.clone(),
                speaker: self.settings.sound.speaker.clone(),
            },
        };
        match VoicePreview::start(input, self.sound.clone()) {
            Ok(v) => {
                if let Ok(mut n) = v.net.lock() {
                    *n = self.settings.network.plan();
                }
                self.voice_preview = Some(v);
            }
            Err(e) => self.warning = Some(format!("no voice in the preview: {e:#}")),
        }
    }

    fn side_config(&self) -> SideConfig {
        SideConfig {
            source: self.settings.source.clone(),
            kbps: self.settings.kbps,
            train_frames: self.settings.train_frames,
            model: self.model.clone(),
            compute: self.compute.clone(),
        }
    }

    fn call_config(&self) -> CallConfig {
        let s = &self.settings.sound;
        self.sound
            .echo_cancel
            .store(s.echo_cancel, std::sync::atomic::Ordering::Relaxed);
        CallConfig {
            side: self.side_config(),
            link: self.opts.link.clone(),
            microphone: s.microphone.clone(),
            speaker: s.speaker.clone(),
            sound: self.sound.clone(),
        }
    }

    /// Mutes or unmutes this side's voice (the button, the M key).
    pub fn toggle_mute(&mut self) {
        use std::sync::atomic::Ordering::Relaxed;
        let m = !self.sound.muted.load(Relaxed);
        self.sound.muted.store(m, Relaxed);
        self.set_status(
            if m {
                "microphone muted (M to unmute)"
            } else {
                "microphone on"
            },
            Level::Info,
        );
    }

    pub fn muted(&self) -> bool {
        self.sound.muted.load(std::sync::atomic::Ordering::Relaxed)
    }

    pub fn listen(&mut self, spec: &str) {
        let addr = match crate::net::link::parse_listen(spec) {
            Ok(a) => a,
            Err(e) => {
                self.alert = Some(format!("{e:#}"));
                return;
            }
        };
        self.start_call(Role::Listen(addr), None);
    }

    pub fn dial(&mut self, target: &str) {
        match crate::net::link::parse_peer(target) {
            Ok((code, addr)) => {
                self.settings.last_peer = target.trim().to_string();
                self.start_call(Role::Dial { code, addr }, Some(target.trim().to_string()));
            }
            Err(e) => self.alert = Some(format!("{e:#}")),
        }
    }

    fn start_call(&mut self, role: Role, dialled: Option<String>) {
        self.stop_session();
        self.reset_views(false);
        match AppCall::start(role, self.call_config()) {
            Ok(call) => {
                self.session = Session::Call(Box::new(CallUi {
                    call,
                    listening: None,
                    dialled,
                    last_sample: 0.0,
                    last_remote: Instant::now(),
                    started: Instant::now(),
                }))
            }
            Err(e) => self.alert = Some(format!("the call did not start: {e:#}")),
        }
    }

    pub fn hang_up(&mut self) {
        match &self.session {
            Session::Call(c) => {
                c.call.hang_up();
                self.set_status("hanging up", Level::Info);
            }
            Session::Room(r) => {
                r.room.leave();
                self.set_status("leaving the room", Level::Info);
            }
            _ => {}
        }
    }

    /// Makes a room on the relay (`join` None) or joins the room of that code.
    pub fn room(&mut self, join: Option<&str>) {
        use std::net::ToSocketAddrs;
        let relay = self.settings.relay.trim().to_string();
        let addr = match relay.to_socket_addrs().map(|mut a| a.next()) {
            Ok(Some(a)) => a,
            Ok(None) | Err(_) => {
                self.alert = Some(format!(
                    "relay '{relay}': give HOST:PORT of a facecall relay"
                ));
                return;
            }
        };
        let code = match join.map(crate::net::room::RoomCode::parse).transpose() {
            Ok(c) => c,
            Err(e) => {
                self.alert = Some(format!("room code: {e}"));
                return;
            }
        };
        if let Some(c) = join {
            self.settings.room_code = c.trim().to_string();
        }
        self.stop_session();
        self.reset_views(false);
        let name = match self.settings.name.trim() {
            "" => std::env::var("USER").unwrap_or_else(|_| "someone".into()),
            n => n.to_string(),
        };
        match AppRoom::start(addr, code, name, self.call_config()) {
            Ok(room) => {
                self.session = Session::Room(Box::new(RoomUi {
                    room,
                    pics: Default::default(),
                }))
            }
            Err(e) => self.alert = Some(format!("the room did not start: {e:#}")),
        }
    }

    pub fn enroll(&mut self) {
        let Some(path) = self.model_path.clone() else {
            self.alert = Some("this platform has no data directory to keep a model in".into());
            return;
        };
        self.stop_session();
        self.reset_views(true);
        match Enrollment::start(self.settings.source.clone(), self.compute.clone(), path) {
            Ok(e) => self.session = Session::Enroll(e),
            Err(e) => self.alert = Some(format!("enrollment did not start: {e:#}")),
        }
    }

    /// The preview's simulated network (kept for the next preview too).
    pub fn set_network(&mut self, n: super::settings::Network) {
        self.settings.network = n;
        if let Session::Preview(p) = &self.session {
            p.set_network(n.plan());
        }
        if let Some(v) = &self.voice_preview {
            if let Ok(mut m) = v.net.lock() {
                *m = n.plan();
            }
        }
    }

    /// The newest plot point.
    pub fn last_sample(&self) -> Option<Sample> {
        self.history.last().copied()
    }

    fn set_kbps(&mut self, kbps: f32) {
        self.settings.kbps = kbps;
        match &self.session {
            Session::Preview(p) => p.set_kbps(kbps),
            Session::Call(c) => c.call.set_kbps(kbps),
            Session::Room(r) => r.room.set_kbps(kbps),
            _ => {}
        }
    }

    /// Puts a frame of this side's, with its overlays, in the self view.
    pub fn show_seen(&mut self, ctx: &egui::Context, s: Seen) {
        self.self_pic.set(ctx, "self view", &s.image);
        if self.first_frame_s.is_none() {
            let t = self.started.elapsed().as_secs_f64();
            self.first_frame_s = Some(t);
            tracing::info!("first self-view frame {t:.2} s after launch");
        }
        self.seen = Some(s);
    }

    /// Puts the other side's (or the loopback's) picture in the remote view.
    pub fn show_remote(&mut self, ctx: &egui::Context, img: &image::RgbaImage) {
        self.remote_pic.set(ctx, "remote view", img);
        self.remote_scene = None;
        self.remote_shown();
    }

    /// Puts a decoded scene in the remote view, drawn by the paint callback.
    pub fn show_remote_scene(&mut self, scene: Arc<crate::render::FaceScene>) {
        self.remote_scene = Some(scene);
        self.remote_shown();
    }

    fn remote_shown(&mut self) {
        self.remote_frames += 1;
        if let Session::Call(c) = &mut self.session {
            c.last_remote = Instant::now();
        }
    }

    /// Takes what the session handed over since the last frame.
    pub fn pump(&mut self, ctx: &egui::Context) {
        let (events, seen, remote, scene) = match &mut self.session {
            Session::Idle => return,
            Session::Preview(p) => (
                p.events.try_iter().collect::<Vec<_>>(),
                p.seen.take(),
                p.decoded.take(),
                p.scene.take(),
            ),
            Session::Call(c) => (
                c.call.events.try_iter().collect(),
                c.call.take_seen(),
                c.call.remote.take(),
                c.call.remote_scene.take(),
            ),
            Session::Room(r) => {
                // Each other participant's newest picture into its tile.
                let slots: Vec<_> = r
                    .room
                    .tiles
                    .lock()
                    .map(|t| t.iter().map(|(&id, l)| (id, l.clone())).collect())
                    .unwrap_or_default();
                for (id, slot) in slots {
                    if let Some(img) = slot.take() {
                        r.pics.entry(id).or_default().set(
                            ctx,
                            &format!("participant {id:08x}"),
                            &img,
                        );
                    }
                }
                (
                    r.room.events.try_iter().collect(),
                    r.room.take_seen(),
                    None,
                    None,
                )
            }
            Session::Enroll(e) => (e.events.try_iter().collect(), e.seen.take(), None, None),
        };
        if let Some(s) = seen {
            self.show_seen(ctx, s);
        }
        match (scene, remote) {
            (Some(s), _) if self.paint_faces => self.show_remote_scene(s),
            (_, Some(r)) => self.show_remote(ctx, &r),
            _ => {}
        }
        let mut ended = None;
        for e in events {
            match e {
                Event::Note(s) => self.set_status(s, Level::Info),
                Event::Warning(s) => self.warning = Some(s),
                Event::Sample(mut s) => {
                    if let Some(v) = &self.voice_preview {
                        let f = v.figures();
                        if !f.source.is_empty() {
                            s.kbps_voice = Some(f.kbps);
                            s.voice_delay_ms = Some(f.delay_ms);
                            s.voice_concealed = Some(f.concealed);
                        }
                    }
                    self.history.push(s)
                }
                Event::Listening { addr, code } => {
                    if self.opts.listen.is_some() {
                        // A scripted listener: the code for whoever starts the other side.
                        println!(
                            "{}",
                            serde_json::json!({"listening": addr.to_string(), "code": code})
                        );
                    }
                    let host = if addr.ip().is_unspecified() {
                        crate::net::link::outward_ip().unwrap_or(addr.ip())
                    } else {
                        addr.ip()
                    };
                    let target = format!("{code}@{}", std::net::SocketAddr::new(host, addr.port()));
                    eprintln!(
                        "app: waiting for the other person. Give them: facecall call {target}"
                    );
                    if let Session::Call(c) = &mut self.session {
                        c.listening = Some(target);
                    }
                }
                Event::Ended(s) => ended = Some(Ok(Some(s))),
                Event::Failed(s) => ended = Some(Err(s)),
                Event::Enrolled(p) => {
                    self.load_model();
                    self.set_status(format!("enrolled: {}", p.display()), Level::Info);
                    ended = Some(Ok(None));
                }
            }
        }
        if let Session::Call(c) = &mut self.session {
            let t = c.call.elapsed();
            if t - c.last_sample >= 0.5 {
                c.last_sample = t;
                let s = c.call.stats();
                self.history.push(Sample {
                    t,
                    kbps_sent: s.kbps_sent,
                    kbps_received: s.kbps_received,
                    fps_sent: s.fps_sent,
                    fps_received: s.fps_received,
                    analysis_ms: s.analysis_ms,
                    encode_ms: s.encode_ms,
                    decode_ms: s.decode_ms,
                    rtt_ms: s.rtt_ms,
                    loss: s.loss,
                    concealed: s.concealed,
                    dropped: s.dropped,
                    psnr: None,
                    ssim: None,
                    kbps_voice: Some(s.kbps_voice),
                    voice_delay_ms: Some(s.voice_delay_ms),
                    voice_concealed: Some(s.voice_concealed),
                    target_video_kbps: Some(s.target_kbps),
                    target_voice_kbps: Some(s.target_voice_kbps),
                });
            }
        }
        // Ok(Some(how)): ended; Ok(None): enrolled (the status says so); Err(why): failed.
        if let Some(end) = ended {
            let was_call = matches!(self.session, Session::Call(_) | Session::Room(_));
            let ok = end.is_ok();
            self.stop_session();
            match end {
                Ok(Some(msg)) => {
                    if was_call {
                        self.last_call = Some(msg.clone());
                    }
                    self.set_status(msg, Level::Info);
                }
                Ok(None) => {}
                Err(msg) => {
                    if was_call {
                        self.last_call = Some(msg.clone());
                    }
                    self.alert = Some(msg.clone());
                    self.set_status(msg, Level::Error);
                }
            }
            // Back to the self view after a call or an enrollment (a failed preview or
            // enrollment stays stopped: restarting would fail the same way).
            if was_call || ok {
                self.start_preview(false);
            }
        }
    }

    /// The call's state in words.
    pub fn call_state(&self) -> Option<(String, Level)> {
        let Session::Call(c) = &self.session else {
            return None;
        };
        let s = c.call.stats();
        let waited = c.started.elapsed().as_secs_f64();
        Some(match s.phase {
            Phase::Starting if c.listening.is_some() => {
                ("waiting for the other person".into(), Level::Info)
            }
            Phase::Starting => match &c.dialled {
                Some(d) if waited < 1.0 => (format!("calling {d}"), Level::Info),
                _ => ("connecting".into(), Level::Info),
            },
            Phase::Training { faces, needed } => (
                format!("connected: learning your face ({faces} of {needed} frames)"),
                Level::Info,
            ),
            Phase::WaitingForPeer => (
                "connected: waiting for the other person's face model".into(),
                Level::Info,
            ),
            Phase::Connected => {
                let silent = c.last_remote.elapsed();
                if silent > Duration::from_secs(2) {
                    (
                        format!(
                            "no picture from the other person for {:.0} s",
                            silent.as_secs_f64()
                        ),
                        Level::Warning,
                    )
                } else if s.loss > 0.05 {
                    (
                        format!("network poor: {:.0} % loss", 100.0 * s.loss),
                        Level::Warning,
                    )
                } else if s.rtt_ms > 400.0 {
                    (
                        format!("network slow: {:.0} ms round trip", s.rtt_ms),
                        Level::Warning,
                    )
                } else {
                    ("connected".into(), Level::Info)
                }
            }
            Phase::Ended => ("call ended".into(), Level::Info),
        })
    }

    fn count_ui_frame(&mut self) {
        self.ui_frames.1 += 1;
        self.ui_total += 1;
        let dt = self.ui_frames.0.elapsed().as_secs_f64();
        if dt >= 1.0 {
            self.ui_fps = self.ui_frames.1 as f64 / dt;
            self.ui_frames = (Instant::now(), 0);
            let t = match &self.session {
                Session::Idle => None,
                Session::Call(c) => Some(c.call.elapsed()),
                _ => self.history.last().map(|s| s.t),
            };
            if let Some(t) = t {
                self.history.push_ui_fps(t, self.ui_fps);
            }
        }
    }

    fn menu_bar(&mut self, ui: &mut egui::Ui) {
        egui::MenuBar::new().ui(ui, |ui| {
            ui.menu_button("Session", |ui| {
                if ui.button("Loopback preview").clicked() {
                    self.start_preview(true);
                }
                if ui.button("Self view only").clicked() {
                    self.start_preview(false);
                }
                if ui.button("Enroll again").clicked() {
                    self.enroll();
                }
                if ui.button("Stop").clicked() {
                    self.stop_session();
                    self.set_status("stopped", Level::Info);
                }
                ui.separator();
                if ui.button("Quit").clicked() {
                    ui.ctx().send_viewport_cmd(egui::ViewportCommand::Close);
                }
            });
            ui.menu_button("Camera", |ui| {
                let mut chosen = None;
                for (i, name) in &self.cameras {
                    if ui
                        .selectable_label(
                            self.settings.source == Source::Camera(*i),
                            format!("{i}: {name}"),
                        )
                        .clicked()
                    {
                        chosen = Some(Source::Camera(*i));
                    }
                }
                if self.cameras.is_empty() {
                    ui.label("no camera found");
                }
                if ui
                    .selectable_label(self.settings.source == Source::Sample, "Sample clip")
                    .clicked()
                {
                    chosen = Some(Source::Sample);
                }
                if let Some(p) = &self.opts.input {
                    let s = Source::File(p.clone());
                    if ui
                        .selectable_label(self.settings.source == s, p.display().to_string())
                        .clicked()
                    {
                        chosen = Some(s);
                    }
                }
                ui.separator();
                if ui.button("Look for cameras again").clicked() {
                    self.cameras = crate::capture::list_cameras();
                }
                if let Some(s) = chosen {
                    self.settings.source = s;
                    if !matches!(self.session, Session::Call(_)) {
                        self.start_preview(self.looped);
                    }
                }
            });
            ui.menu_button("Sound", |ui| {
                let d = &self.sound_devices;
                let pick =
                    |ui: &mut egui::Ui, what: &str, names: &[String], cur: &mut Option<String>| {
                        ui.label(what);
                        if ui
                            .selectable_label(cur.is_none(), "System default")
                            .clicked()
                        {
                            *cur = None;
                        }
                        for n in names {
                            if ui.selectable_label(cur.as_deref() == Some(n), n).clicked() {
                                *cur = Some(n.clone());
                            }
                        }
                    };
                let snd = &mut self.settings.sound;
                pick(ui, "Microphone", &d.inputs, &mut snd.microphone);
                ui.separator();
                pick(ui, "Loudspeaker", &d.outputs, &mut snd.speaker);
                ui.separator();
                if ui
                    .checkbox(&mut snd.echo_cancel, "Cancel echo (loudspeakers)")
                    .changed()
                {
                    self.sound
                        .echo_cancel
                        .store(snd.echo_cancel, std::sync::atomic::Ordering::Relaxed);
                }
                ui.label(RichText::new("Devices take effect at the next call.").small());
                if ui.button("Look for devices again").clicked() {
                    self.sound_devices = crate::audio::device::list_devices();
                }
            });
            ui.menu_button("Overlays", |ui| {
                let o = &mut self.settings.overlays;
                ui.checkbox(&mut o.windows, "Head box and organ windows");
                ui.checkbox(&mut o.templates, "Feature contours");
                ui.checkbox(&mut o.fiducials, "Fiducial points");
                ui.checkbox(&mut o.mesh, "Adapted mesh");
            });
            ui.separator();
            ui.label(format!(
                "{} · {} · {}",
                self.settings.source.describe(),
                if self.has_personal_model() {
                    "your face model"
                } else {
                    "generic face model (enroll for yours)"
                },
                match self.compute {
                    Compute::Cpu => "analysis on the CPU",
                    Compute::Shared(_) => "analysis on the GPU",
                }
            ));
        });
    }

    /// A room's code, leave button and members; or, outside calls, the way into one.
    fn room_panel(&mut self, ui: &mut egui::Ui) {
        ui.separator();
        ui.label(RichText::new("Room on a relay (2 to 4 people, across NATs)").strong());
        if let Session::Room(r) = &self.session {
            let code = r.room.code.clone();
            ui.label(format!("Room on {} — give the others:", r.room.relay));
            ui.add(
                egui::Label::new(RichText::new(&code).monospace())
                    .selectable(true)
                    .wrap(),
            );
            let mut leave = false;
            ui.horizontal(|ui| {
                if ui.button("Copy").clicked() {
                    ui.ctx().copy_text(code.clone());
                }
                leave = ui.button("Leave").clicked();
            });
            let roster = r.room.roster.lock().map(|x| x.clone()).unwrap_or_default();
            if roster.members.is_empty() {
                ui.label(RichText::new("no one else here yet").small());
            }
            egui::Grid::new("room-members")
                .striped(true)
                .show(ui, |ui| {
                    ui.label(RichText::new("who").small());
                    ui.label(RichText::new("kbit/s").small());
                    ui.label(RichText::new("frames").small());
                    ui.label(RichText::new("lost").small());
                    ui.end_row();
                    for m in &roster.members {
                        ui.label(m.name.clone().unwrap_or_else(|| m.id.clone()));
                        ui.label(format!("{:.1}", m.kbps_wire));
                        ui.label(format!("{}", m.received_frames));
                        let shown = (m.received_frames + m.concealed_frames).max(1);
                        ui.label(format!(
                            "{:.0} %",
                            100.0 * m.concealed_frames as f64 / shown as f64
                        ));
                        ui.end_row();
                    }
                });
            ui.label(
                RichText::new(format!(
                    "RTT to the relay {:.0} ms · sent {} frames · key epoch {}",
                    roster.rtt_ms, roster.sent_frames, roster.key_epoch
                ))
                .small(),
            );
            if leave {
                self.hang_up();
            }
            return;
        }
        if matches!(self.session, Session::Call(_)) {
            return;
        }
        ui.horizontal(|ui| {
            let l = ui.label("Relay");
            ui.add(
                egui::TextEdit::singleline(&mut self.settings.relay)
                    .hint_text("HOST:PORT")
                    .desired_width(140.0),
            )
            .labelled_by(l.id);
        });
        ui.horizontal(|ui| {
            let l = ui.label("Your name");
            ui.add(egui::TextEdit::singleline(&mut self.settings.name).desired_width(120.0))
                .labelled_by(l.id);
        });
        if ui.button("Make a room").clicked() {
            self.room(None);
        }
        let l = ui.label("or join a room's code:");
        ui.add(
            egui::TextEdit::singleline(&mut self.settings.room_code)
                .hint_text("XXXXX-XXXXX-XXXXX-XXXXX-XXXXX")
                .desired_width(f32::INFINITY),
        )
        .labelled_by(l.id);
        if ui.button("Join").clicked() {
            let c = self.settings.room_code.clone();
            self.room(Some(&c));
        }
    }

    fn call_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("Calls");
        let in_call = matches!(self.session, Session::Call(_));
        if let Some((s, level)) = self.call_state() {
            ui.label(colored(&s, level));
        }
        if let (false, Some(last)) = (in_call, &self.last_call) {
            ui.add(egui::Label::new(RichText::new(format!("Last call: {last}")).small()).wrap());
        }
        if let Some(code) = self.listening_code() {
            ui.label("Give the other person:");
            ui.add(
                egui::Label::new(RichText::new(&code).monospace())
                    .selectable(true)
                    .wrap(),
            );
            if ui.button("Copy").clicked() {
                ui.ctx().copy_text(code);
            }
        }
        if in_call {
            ui.horizontal(|ui| {
                if ui.button("Hang up").clicked() {
                    self.hang_up();
                }
                let label = if self.muted() {
                    "Unmute (M)"
                } else {
                    "Mute (M)"
                };
                if ui.button(label).clicked() {
                    self.toggle_mute();
                }
            });
            use std::sync::atomic::Ordering::Relaxed;
            if self.sound.from_file.load(Relaxed) {
                ui.label(RichText::new("voice: the clip's speech track").small());
            } else if self.sound.mic_up.load(Relaxed) {
                // -60..0 dBFS as the bar's length.
                let db = self.sound.level_db();
                let fill = ((db + 60.0) / 60.0).clamp(0.0, 1.0);
                ui.add(
                    egui::ProgressBar::new(if self.muted() { 0.0 } else { fill })
                        .desired_height(8.0)
                        .text(RichText::new(format!("mic {db:.0} dBFS")).small()),
                );
            } else {
                ui.label(colored(
                    "no microphone: the other side does not hear you",
                    Level::Warning,
                ));
            }
            if !self.sound.speaker_up.load(Relaxed) {
                ui.label(colored(
                    "no loudspeaker: the call is silent",
                    Level::Warning,
                ));
            }
        } else if !matches!(self.session, Session::Room(_)) {
            ui.horizontal(|ui| {
                let l = ui.label("Port");
                ui.add(egui::TextEdit::singleline(&mut self.settings.listen).desired_width(60.0))
                    .labelled_by(l.id);
                if ui.button("Listen").clicked() {
                    let l = self.settings.listen.clone();
                    self.listen(&l);
                }
            });
            let l = ui.label("or call a code:");
            ui.add(
                egui::TextEdit::singleline(&mut self.peer_input)
                    .hint_text("CODE@HOST:PORT")
                    .desired_width(f32::INFINITY),
            )
            .labelled_by(l.id);
            if ui.button("Call").clicked() {
                let t = self.peer_input.clone();
                self.dial(&t);
            }
        }
        self.room_panel(ui);
        ui.separator();
        let mut kbps = self.settings.kbps;
        if ui
            .add(
                egui::Slider::new(&mut kbps, 2.0..=32.0)
                    .suffix(" kbit/s")
                    .text("Bitrate"),
            )
            .changed()
        {
            self.set_kbps(kbps);
        }
        if matches!(self.session, Session::Preview(_)) && self.looped {
            ui.separator();
            ui.label("Network (simulated)");
            let mut n = self.settings.network;
            let mut loss = 100.0 * n.loss;
            let mut changed = ui
                .add(
                    egui::Slider::new(&mut loss, 0.0..=50.0)
                        .suffix(" %")
                        .text("loss"),
                )
                .changed();
            n.loss = loss / 100.0;
            changed |= ui
                .add(
                    egui::Slider::new(&mut n.delay_ms, 0.0..=500.0)
                        .suffix(" ms")
                        .text("delay"),
                )
                .changed();
            changed |= ui
                .add(
                    egui::Slider::new(&mut n.jitter_ms, 0.0..=200.0)
                        .suffix(" ms")
                        .text("jitter"),
                )
                .changed();
            if changed {
                self.set_network(n);
            }
        }
        if let Some(v) = &self.voice_preview {
            ui.separator();
            let f = v.figures();
            let mut hear = v.hear.load(std::sync::atomic::Ordering::Relaxed);
            if ui
                .checkbox(&mut hear, "Hear yourself (headphones)")
                .changed()
            {
                v.hear.store(hear, std::sync::atomic::Ordering::Relaxed);
            }
            ui.label(
                RichText::new(format!(
                    "voice from {}: {:.1} kbit/s, {:.0} ms buffer",
                    if f.source.is_empty() { "…" } else { f.source },
                    f.kbps,
                    f.delay_ms
                ))
                .small(),
            );
        }
        ui.separator();
        ui.heading("Now");
        if let Some(s) = self.history.last() {
            egui::Grid::new("now").num_columns(2).show(ui, |ui| {
                let mut row = |k: &str, v: String| {
                    ui.label(k);
                    ui.label(v);
                    ui.end_row();
                };
                row("sent", format!("{:.1} kbit/s", s.kbps_sent));
                row("received", format!("{:.1} kbit/s", s.kbps_received));
                row("pipeline", format!("{:.1} fps", s.fps_sent));
                if let (Some(v), Some(a)) = (s.target_video_kbps, s.target_voice_kbps) {
                    row("targets", format!("face {v:.1}, voice {a:.1} kbit/s"));
                }
                if let (Some(k), Some(d)) = (s.kbps_voice, s.voice_delay_ms) {
                    row("voice", format!("{k:.1} kbit/s, {d:.0} ms"));
                }
                row("UI", format!("{:.0} fps", self.ui_fps));
                row(
                    "analysis / code / decode",
                    format!(
                        "{:.0} / {:.0} / {:.0} ms",
                        s.analysis_ms, s.encode_ms, s.decode_ms
                    ),
                );
                if self.history.scored {
                    if let (Some(p), Some(q)) = (s.psnr, s.ssim) {
                        row("face PSNR / SSIM", format!("{p:.1} dB / {q:.3}"));
                    }
                    row(
                        "lost / concealed",
                        format!("{:.0} % / {}", 100.0 * s.loss, s.concealed),
                    );
                } else {
                    row("RTT", format!("{:.0} ms", s.rtt_ms));
                    row("loss", format!("{:.1} %", 100.0 * s.loss));
                    row(
                        "concealed / dropped",
                        format!("{} / {}", s.concealed, s.dropped),
                    );
                }
            });
        }
    }

    fn views(&mut self, ui: &mut egui::Ui) {
        let remote_title = match &self.session {
            Session::Call(_) => "The other person (as decoded)",
            Session::Enroll(_) => "Enrollment",
            _ => "What they would see (encoded, then decoded)",
        };
        let placeholder = match &self.session {
            Session::Call(_) => "their face comes once both models are through",
            Session::Room(_) => "the others' faces come once their models are through",
            Session::Enroll(_) => "look at the camera and hold still",
            Session::Preview(_) if self.looped => "learning your face…",
            Session::Preview(_) => {
                "Session > Loopback preview shows what they would see; or call someone"
            }
            Session::Idle => "stopped",
        };
        let half = (ui.available_width().min(self.views_w) - 12.0) / 2.0;
        let h = ui.available_height();
        // Each view's picture room: half the width, the height less its title.
        let room = egui::vec2(half, (h - 28.0).max(40.0));
        ui.horizontal(|ui| {
            ui.allocate_ui(egui::vec2(half, h), |ui| {
                ui.vertical(|ui| {
                    ui.add(egui::Label::new(RichText::new("You (tracked)").strong()).truncate());
                    if let Some(at) = self.self_pic.show(ui, "waiting for the camera…", room) {
                        if let Some(s) = &self.seen {
                            let mesh = s.mesh.as_deref().map(|m| (m, self.edges.as_slice()));
                            draw_marks(ui.painter(), at, &s.marks, mesh, self.settings.overlays);
                        }
                    }
                });
            });
            if let Session::Room(r) = &mut self.session {
                ui.allocate_ui(egui::vec2(half, h), |ui| room_grid(ui, r, half, h));
                return;
            }
            ui.allocate_ui(egui::vec2(half, h), |ui| {
                ui.vertical(|ui| {
                    ui.add(egui::Label::new(RichText::new(remote_title).strong()).truncate());
                    match &self.remote_scene {
                        Some(scene) if self.paint_faces => paint_scene(ui, scene, room),
                        _ => {
                            self.remote_pic.show(ui, placeholder, room);
                        }
                    }
                });
            });
        });
    }

    fn screenshot(&mut self, ctx: &egui::Context) {
        let t = self.started.elapsed().as_secs_f64();
        if let Some((path, after)) = self.opts.screenshot.clone() {
            if !self.shot_taken && t >= after {
                self.shot_taken = true;
                ctx.send_viewport_cmd(egui::ViewportCommand::Screenshot(
                    egui::ScreenshotCallback::new(move |img| {
                        let [w, h] = img.size;
                        let px: Vec<u8> = img.pixels.iter().flat_map(|c| c.to_array()).collect();
                        match image::RgbaImage::from_raw(w as u32, h as u32, px) {
                            Some(i) => match i.save(&path) {
                                Ok(()) => eprintln!("app: screenshot {}", path.display()),
                                Err(e) => eprintln!("app: {}: {e}", path.display()),
                            },
                            None => eprintln!("app: the screenshot has a wrong size"),
                        }
                    }),
                ));
            }
        }
        if self.opts.exit_after.is_some_and(|e| t >= e) {
            ctx.send_viewport_cmd(egui::ViewportCommand::Close);
        }
    }

    /// One line for scripts: what the run measured (printed on exit).
    pub fn summary(&self) -> serde_json::Value {
        serde_json::json!({
            "session": self.session_name(),
            "first_self_view_s": self.first_frame_s,
            "ui_fps": self.ui_fps,
            "ui_fps_mean": self.ui_total as f64 / self.started.elapsed().as_secs_f64().max(1e-3),
            "self_frames": self.self_pic.frames,
            "remote_frames": self.remote_frames,
            "pipeline_fps": self.history.last().map(|s| s.fps_sent),
            "status": self.status.0,
        })
    }
}

/// A decoded scene, as large as fits, drawn by the paint callback on the window's device.
fn paint_scene(ui: &mut egui::Ui, scene: &Arc<crate::render::FaceScene>, avail: egui::Vec2) {
    let (w, h) = scene.background.dimensions();
    let scale = (avail.x / w.max(1) as f32)
        .min(avail.y / h.max(1) as f32)
        .max(0.05);
    let (outer, _) = ui.allocate_exact_size(avail, egui::Sense::hover());
    let rect = egui::Rect::from_center_size(outer.center(), egui::vec2(w as f32, h as f32) * scale);
    ui.painter().add(egui_wgpu::Callback::new_paint_callback(
        rect,
        crate::render::paint::FacePaint {
            id: 1,
            scene: scene.clone(),
        },
    ));
}

fn colored(s: &str, level: Level) -> RichText {
    let t = RichText::new(s);
    match level {
        Level::Info => t,
        Level::Warning => t.color(Color32::from_rgb(240, 190, 60)),
        Level::Error => t.color(Color32::from_rgb(240, 80, 80)),
    }
}

impl eframe::App for FacecallApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        let ctx = ui.ctx().clone();
        let full = ui.available_size();
        let right_w = if full.x >= 1000.0 { 270.0 } else { 210.0 };
        // The views' width, from the window's: the central panel can report more room than
        // the call panel leaves it.
        self.views_w = full.x - right_w - 24.0;
        self.pump(&ctx);
        self.count_ui_frame();
        if matches!(self.session, Session::Call(_))
            && !ctx.egui_wants_keyboard_input()
            && ctx.input(|i| i.key_pressed(egui::Key::M))
        {
            self.toggle_mute();
        }
        egui::Panel::top("menu").show(ui, |ui| self.menu_bar(ui));
        egui::Panel::bottom("status").show(ui, |ui| {
            ui.horizontal(|ui| {
                if let Some(w) = &self.warning {
                    ui.label(colored(w, Level::Warning));
                    ui.separator();
                }
                let (s, level) = self.status.clone();
                ui.label(colored(&s, level));
            });
        });
        if let Some(a) = self.alert.clone() {
            egui::Panel::top("alert").show(ui, |ui| {
                ui.horizontal(|ui| {
                    ui.label(colored(&a, Level::Error));
                    if ui.button("Dismiss").clicked() {
                        self.alert = None;
                    }
                });
            });
        }
        egui::Panel::bottom("plots")
            .resizable(false)
            .exact_size((full.y * 0.27).clamp(110.0, 200.0))
            .show(ui, |ui| self.history.show(ui));
        egui::Panel::right("call")
            .resizable(false)
            .exact_size(right_w)
            .show(ui, |ui| self.call_panel(ui));
        egui::CentralPanel::default_margins().show(ui, |ui| self.views(ui));
        self.screenshot(&ctx);
        if !matches!(self.session, Session::Idle) || self.opts.screenshot.is_some() {
            // The sessions produce at their own pace; the window looks for news at ~30 Hz.
            ctx.request_repaint_after(Duration::from_millis(33));
        }
    }

    fn save(&mut self, storage: &mut dyn eframe::Storage) {
        eframe::set_value(storage, eframe::APP_KEY, &self.settings);
    }

    /// The panels' grey, opaque (the panels may be left unfilled over it).
    fn clear_color(&self, _visuals: &egui::Visuals) -> [f32; 4] {
        Color32::from_gray(27).to_normalized_gamma_f32()
    }
}

/// The others in a room, in a grid of as many columns as a square of them needs, each tile
/// with its name.
fn room_grid(ui: &mut egui::Ui, r: &mut RoomUi, w: f32, h: f32) {
    let roster = r.room.roster.lock().map(|x| x.clone()).unwrap_or_default();
    let ids: Vec<u32> = r.pics.keys().copied().collect();
    ui.vertical(|ui| {
        if ids.is_empty() {
            ui.add(egui::Label::new(RichText::new("The room").strong()).truncate());
            ui.label("the others' faces come once they are in and their models are through");
            return;
        }
        let cols = (ids.len() as f32).sqrt().ceil().max(1.0) as usize;
        let rows = ids.len().div_ceil(cols);
        let tile = egui::vec2(w / cols as f32 - 6.0, h / rows as f32 - 26.0);
        egui::Grid::new("room-grid").show(ui, |ui| {
            for (i, id) in ids.iter().enumerate() {
                let name = roster
                    .members
                    .iter()
                    .find(|m| m.id == crate::net::room::link::participant_name(*id))
                    .and_then(|m| m.name.clone())
                    .unwrap_or_else(|| format!("{id:08x}"));
                ui.vertical(|ui| {
                    ui.add(egui::Label::new(RichText::new(name).strong()).truncate());
                    if let Some(p) = r.pics.get_mut(id) {
                        p.show(ui, "joining…", tile);
                    }
                });
                if (i + 1) % cols == 0 {
                    ui.end_row();
                }
            }
        });
    });
}
