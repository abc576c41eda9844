//! What the app remembers between runs (eframe's persistence): the camera, the bitrate, the
//! overlays, the last peer.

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
