//! Image-sequence source: the PNG/JPEG files of a directory (sorted by name) or of a glob
//! pattern, decoded one at a time with the `image` crate.

use std::path::{Path, PathBuf};

use super::y4m::{MAX_DIMENSION, MAX_PIXELS};
use super::{CaptureError, Frame, FrameSource, SourceInfo};

/// Frame rate assumed for image sequences, which carry no timing of their own.
pub const DEFAULT_FPS: u32 = 25;

const EXTENSIONS: [&str; 3] = ["png", "jpg", "jpeg"];

pub struct ImageSequence {
    paths: Vec<PathBuf>,
    next: usize,
    info: SourceInfo,
    /// The first image is decoded at open time to learn the size; kept to avoid decoding it
    /// twice.
    first: Option<Frame>,
}

fn is_image(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| EXTENSIONS.iter().any(|x| e.eq_ignore_ascii_case(x)))
}

impl ImageSequence {
    /// All `.png`, `.jpg` and `.jpeg` files (any letter case) directly inside `dir`, in
    /// file-name order.
    pub fn from_dir(dir: impl AsRef<Path>, fps: u32) -> Result<Self, CaptureError> {
        let dir = dir.as_ref();
        let entries = std::fs::read_dir(dir).map_err(|e| CaptureError::io(dir, e))?;
        let mut paths = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|e| CaptureError::io(dir, e))?;
            let path = entry.path();
            if is_image(&path) && path.is_file() {
                paths.push(path);
            }
        }
        if paths.is_empty() {
            return Err(CaptureError::NoFrames(format!(
                "{}: no .png/.jpg/.jpeg images in the directory",
                dir.display()
            )));
        }
        paths.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
        Self::from_paths(paths, fps, &dir.display().to_string())
    }

    /// The files matching a glob pattern such as `shots/frame_*.png`, in path order. Every
    /// match is decoded as an image whatever its extension: the pattern already says which
    /// files are wanted.
    pub fn from_glob(pattern: &str, fps: u32) -> Result<Self, CaptureError> {
        let matches = glob::glob(pattern)
            .map_err(|e| CaptureError::InvalidSpec(format!("bad glob pattern '{pattern}': {e}")))?;
        let mut paths = Vec::new();
        for m in matches {
            match m {
                Ok(p) if p.is_file() => paths.push(p),
                Ok(_) => {}
                Err(e) => {
                    let path = e.path().to_path_buf();
                    return Err(CaptureError::io(&path, e.into()));
                }
            }
        }
        if paths.is_empty() {
            return Err(CaptureError::NoFrames(format!(
                "{pattern}: no files match the pattern"
            )));
        }
        paths.sort();
        Self::from_paths(paths, fps, pattern)
    }

    /// An explicit list of files, played in the given order; `name` labels the sequence in
    /// [`SourceInfo::description`]. A zero `fps` is taken as [`DEFAULT_FPS`].
    pub fn from_paths(paths: Vec<PathBuf>, fps: u32, name: &str) -> Result<Self, CaptureError> {
        let Some(first_path) = paths.first() else {
            return Err(CaptureError::NoFrames(format!("{name}: no images")));
        };
        let first = decode(first_path, 0)?;
        let fps = if fps == 0 { DEFAULT_FPS } else { fps };
        let info = SourceInfo {
            width: first.width,
            height: first.height,
            fps_num: fps,
            fps_den: 1,
            frames: Some(paths.len() as u64),
            description: format!(
                "{name}: {} images of {}x{}, {fps} fps",
                paths.len(),
                first.width,
                first.height
            ),
        };
        Ok(ImageSequence {
            paths,
            next: 0,
            info,
            first: Some(first),
        })
    }

    /// Directory or glob pattern, as [`super::open_source`] tells them apart.
    pub fn open(spec: &str, fps: u32) -> Result<Self, CaptureError> {
        if Path::new(spec).is_dir() {
            Self::from_dir(spec, fps)
        } else {
            Self::from_glob(spec, fps)
        }
    }
}

fn decode(path: &Path, pts: u64) -> Result<Frame, CaptureError> {
    let image_err = |reason: String| CaptureError::Image {
        path: path.display().to_string(),
        reason,
    };
    // Sniff the content rather than trust the extension: renamed files are common in
    // hand-made test sets.
    let reader = image::ImageReader::open(path)
        .map_err(|e| CaptureError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| CaptureError::io(path, e))?;
    let (w, h) = reader
        .into_dimensions()
        .map_err(|e| image_err(e.to_string()))?;
    if w == 0
        || h == 0
        || w > MAX_DIMENSION
        || h > MAX_DIMENSION
        || w as u64 * h as u64 > MAX_PIXELS
    {
        return Err(image_err(format!(
            "{w}x{h} is outside the supported sizes (1..={MAX_DIMENSION} a side, {MAX_PIXELS} pixels)"
        )));
    }
    // `into_dimensions` consumed the reader; reopening is cheaper than decoding pixels we
    // would have thrown away for an oversized image.
    let img = image::ImageReader::open(path)
        .map_err(|e| CaptureError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| CaptureError::io(path, e))?
        .decode()
        .map_err(|e| image_err(e.to_string()))?;
    let rgba = img.into_rgba8();
    let (width, height) = rgba.dimensions();
    let mut rgba = rgba.into_raw();
    // The pipeline treats alpha as "always opaque"; a translucent PNG must not smuggle
    // transparency into the blend stages.
    for a in rgba.iter_mut().skip(3).step_by(4) {
        *a = 255;
    }
    Ok(Frame {
        width,
        height,
        pts,
        rgba,
    })
}

impl FrameSource for ImageSequence {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, CaptureError> {
        let index = self.next;
        let Some(path) = self.paths.get(index) else {
            return Ok(None);
        };
        // Advance even when this image fails, so a caller may skip a bad file and go on.
        self.next += 1;
        let frame = match self.first.take() {
            Some(f) if index == 0 => f,
            _ => decode(path, index as u64)?,
        };
        if frame.width != self.info.width || frame.height != self.info.height {
            return Err(CaptureError::SizeMismatch {
                path: path.display().to_string(),
                first: self.paths[0].display().to_string(),
                want_w: self.info.width,
                want_h: self.info.height,
                got_w: frame.width,
                got_h: frame.height,
            });
        }
        Ok(Some(frame))
    }
}
