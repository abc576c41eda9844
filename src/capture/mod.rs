//! Frame sources: y4m files, image sequences, cameras; the capture thread.
//!
//! Every source yields RGBA8 [`Frame`]s through the one [`FrameSource`] trait so that the
//! analysis never cares where pixels come from. [`open_source`] picks the source from a
//! command-line style spec; [`spawn_capture`] moves a source onto its own thread with a
//! bounded, drop-oldest queue so a slow consumer sees fresh frames rather than a backlog.

mod camera;
mod image_seq;
mod replay;
mod thread;
mod y4m;

use std::fmt;
use std::path::Path;

pub use camera::{list_cameras, CameraSource};
pub use image_seq::{ImageSequence, DEFAULT_FPS};
pub use replay::Replay;
pub use thread::{spawn_capture, CaptureHandle, LiveSource};
pub use y4m::{Chroma, ColourRange, Y4mReader, Y4mWriter, YuvFrame, MAX_DIMENSION, MAX_PIXELS};

/// One decoded picture.
#[derive(Clone, PartialEq, Eq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// Frame index counted from the start of the source (0 for the first frame).
    pub pts: u64,
    /// Row-major RGBA8, `width * height * 4` bytes, alpha always 255.
    pub rgba: Vec<u8>,
}

// The pixel buffer is megabytes long; printing it would drown every assertion message.
impl fmt::Debug for Frame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Frame")
            .field("width", &self.width)
            .field("height", &self.height)
            .field("pts", &self.pts)
            .field("rgba_len", &self.rgba.len())
            .finish()
    }
}

/// What a source delivers, known before the first frame is read.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SourceInfo {
    pub width: u32,
    pub height: u32,
    pub fps_num: u32,
    pub fps_den: u32,
    /// Number of frames, where the source knows it up front (files do, cameras do not).
    pub frames: Option<u64>,
    /// One line for logs and the UI, e.g. "clip.y4m: 352x288 4:2:0 limited, 25/1 fps".
    pub description: String,
}

/// A producer of frames. `next_frame` returns `Ok(None)` at a clean end of stream.
pub trait FrameSource: Send {
    fn info(&self) -> &SourceInfo;
    fn next_frame(&mut self) -> Result<Option<Frame>, CaptureError>;
    /// True for sources that deliver frames at their own pace (cameras); the capture thread
    /// only paces sources for which this is false.
    fn is_live(&self) -> bool {
        false
    }
}

impl FrameSource for Box<dyn FrameSource> {
    fn info(&self) -> &SourceInfo {
        (**self).info()
    }
    fn next_frame(&mut self) -> Result<Option<Frame>, CaptureError> {
        (**self).next_frame()
    }
    fn is_live(&self) -> bool {
        (**self).is_live()
    }
}

/// Everything that can go wrong while opening or reading a source. Each message is one
/// line that names the file (or device) so it can be shown to a user as is.
#[derive(thiserror::Error, Debug)]
pub enum CaptureError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}: no such file or directory")]
    NotFound(String),
    /// A malformed stream or file header.
    #[error("{path}: {reason}")]
    BadHeader { path: String, reason: String },
    #[error("{path}: unsupported colour space {tag} (only 8-bit 4:2:0, 4:2:2, 4:4:4 and mono)")]
    UnsupportedColourSpace { path: String, tag: String },
    #[error("{path}: bad frame header at frame {frame}: {reason}")]
    BadFrameHeader {
        path: String,
        frame: u64,
        reason: String,
    },
    #[error("{path}: truncated frame {frame} (got {got} of {expected} bytes)")]
    Truncated {
        path: String,
        frame: u64,
        got: u64,
        expected: u64,
    },
    #[error("{path}: cannot decode image: {reason}")]
    Image { path: String, reason: String },
    #[error(
        "{path}: image is {got_w}x{got_h} but the sequence is {want_w}x{want_h} (set by {first})"
    )]
    SizeMismatch {
        path: String,
        first: String,
        want_w: u32,
        want_h: u32,
        got_w: u32,
        got_h: u32,
    },
    #[error("{0}")]
    NoFrames(String),
    /// A frame handed to a writer that does not fit it.
    #[error("{0}")]
    InvalidFrame(String),
    #[error("{0}")]
    InvalidSpec(String),
    #[error("no camera found{0}")]
    NoCamera(String),
    #[error("camera error: {0}")]
    Camera(String),
    /// The camera went away after streaming started; holds the cause.
    #[error("camera disconnected: {0}")]
    Disconnected(String),
    #[error("frame source panicked: {0}")]
    SourcePanicked(String),
}

impl CaptureError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        if source.kind() == std::io::ErrorKind::NotFound {
            CaptureError::NotFound(path.display().to_string())
        } else {
            CaptureError::Io {
                path: path.display().to_string(),
                source,
            }
        }
    }
}

/// The embedded default source: `assets/sample_cap12.y4m` beside the working directory or in
/// the crate the binary was built from.
pub fn sample_clip() -> Result<std::path::PathBuf, CaptureError> {
    let rel = std::path::PathBuf::from("assets/sample_cap12.y4m");
    let built = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(&rel);
    [rel, built]
        .into_iter()
        .find(|p| p.exists())
        .ok_or_else(|| CaptureError::NotFound("the sample clip assets/sample_cap12.y4m".into()))
}

/// Opens a source from a spec:
/// - `camera` or `camera:N` (N = device index) -> [`CameraSource`];
/// - a path ending in `.y4m` -> [`Y4mReader`];
/// - a directory, or a glob pattern such as `shots/*.png` -> [`ImageSequence`] at
///   [`DEFAULT_FPS`].
pub fn open_source(spec: &str) -> Result<Box<dyn FrameSource>, CaptureError> {
    if spec == "camera" {
        return Ok(Box::new(CameraSource::open(None)?));
    }
    if let Some(n) = spec.strip_prefix("camera:") {
        let index = n.parse::<u32>().map_err(|_| {
            CaptureError::InvalidSpec(format!(
                "bad camera spec '{spec}': expected camera or camera:N with N a device index"
            ))
        })?;
        return Ok(Box::new(CameraSource::open(Some(index))?));
    }
    let path = Path::new(spec);
    let is_y4m = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("y4m"));
    if is_y4m {
        return Ok(Box::new(Y4mReader::open(path)?));
    }
    if path.is_dir() {
        return Ok(Box::new(ImageSequence::from_dir(path, DEFAULT_FPS)?));
    }
    if spec.contains(['*', '?', '[']) {
        return Ok(Box::new(ImageSequence::from_glob(spec, DEFAULT_FPS)?));
    }
    if !path.exists() {
        return Err(CaptureError::NotFound(spec.to_string()));
    }
    Err(CaptureError::InvalidSpec(format!(
        "cannot open '{spec}': expected a .y4m file, a directory of images, a glob pattern or camera[:N]"
    )))
}
