//! What the app remembers between runs (eframe's persistence): the camera, the bitrate, the
//! overlays, the last peer, the sound devices.

use crate::live::Source;

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct Settings {
    pub source: Source,
    pub kbps: f32,
    pub overlays: Overlays,
    /// The last `CODE@HOST:PORT` called.
    pub last_peer: String,
    /// `PORT` or `ADDR:PORT` to listen on.
    pub listen: String,
    /// Face frames the coder learns from before a call or preview codes.
    pub train_frames: usize,
    /// The preview's simulated network.
    pub network: Network,
    pub sound: Sound,
    /// The relay for room calls (`HOST:PORT` of a `facecall relay`), the last room code
    /// joined, and the name the others see.
    pub relay: String,
    pub room_code: String,
    pub name: String,
}

/// The sound devices (None: the system's default) and what a call does with them.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct Sound {
    pub microphone: Option<String>,
    pub speaker: Option<String>,
    pub echo_cancel: bool,
}

impl Default for Sound {
    fn default() -> Self {
        Self {
            microphone: None,
            speaker: None,
            echo_cancel: true,
        }
    }
}

/// The loopback preview's simulated network.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct Network {
    /// Share of packets lost, 0..1.
    pub loss: f32,
    pub delay_ms: f32,
    pub jitter_ms: f32,
}

impl Network {
    pub fn plan(&self) -> crate::net::impair::Impairment {
        crate::net::impair::Impairment {
            loss: self.loss.clamp(0.0, 1.0) as f64,
            delay: std::time::Duration::from_secs_f32(self.delay_ms.clamp(0.0, 5000.0) / 1e3),
            jitter: std::time::Duration::from_secs_f32(self.jitter_ms.clamp(0.0, 5000.0) / 1e3),
            ..Default::default()
        }
    }
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            source: Source::Sample,
            kbps: 8.0,
            overlays: Overlays::default(),
            last_peer: String::new(),
            listen: "7000".into(),
            train_frames: 40,
            network: Network::default(),
            sound: Sound::default(),
            relay: String::new(),
            room_code: String::new(),
            name: String::new(),
        }
    }
}

/// Which of the tracked features the self view draws.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct Overlays {
    /// The head box and the organ windows.
    pub windows: bool,
    pub templates: bool,
    pub fiducials: bool,
    pub mesh: bool,
}

impl Default for Overlays {
    fn default() -> Self {
        Self {
            windows: true,
            templates: true,
            fiducials: true,
            mesh: false,
        }
    }
}
