//! YUV4MPEG2 (.y4m) reader and writer.
//!
//! Hand-written rather than built on the `y4m` crate: that crate reports a frame cut short
//! by the end of the file the same way as a clean end of stream (or as a bare I/O error),
//! and its parse errors carry no detail, so it cannot produce the messages a user needs
//! ("clip.y4m: truncated frame 12 (got 3000 of 38016 bytes)") nor tell a damaged clip from a
//! finished one. The format is one text header line, then per frame a `FRAME` line and the
//! raw planes, so a direct parser is short.
//!
//! Colour: BT.601 matrix, limited range unless the header says `XCOLORRANGE=FULL`. Chroma is
//! upsampled by nearest neighbour (each chroma sample covers its 2x2 / 2x1 block): it is
//! exact for flat regions, cheap, and the analysis works at block scale anyway. The chroma
//! siting variants of 4:2:0 (`420jpeg` centred, `420mpeg2` left-cosited, `420paldv` interleaved
//! fields) differ by at most half a chroma sample, which nearest-neighbour upsampling cannot
//! represent, so they are decoded identically.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Read, Write};
use std::path::Path;

use super::{CaptureError, Frame, FrameSource, SourceInfo};

/// Largest accepted width or height: above any camera or clip this crate is meant for, and
/// low enough that a hostile header cannot ask for gigabytes.
pub const MAX_DIMENSION: u32 = 16384;
/// Largest accepted picture area (8K UHD fits); bounds the per-frame allocation
/// (at most 3 bytes/pixel of planes plus 4 of RGBA).
pub const MAX_PIXELS: u64 = 1 << 25;
/// Stream and frame header lines longer than this are not y4m.
const MAX_HEADER_LINE: usize = 4096;
const SIGNATURE: &[u8] = b"YUV4MPEG2";

/// Chroma subsampling of a stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Chroma {
    /// 4:2:0 (`C420jpeg`, `C420mpeg2`, `C420paldv`, `C420` or no C tag).
    C420,
    C422,
    C444,
    /// Luma only (`Cmono`).
    Mono,
}

impl Chroma {
    /// Chroma plane size for a `w` x `h` picture (odd sizes round up).
    pub fn plane_size(self, w: u32, h: u32) -> (u32, u32) {
        match self {
            Chroma::C420 => (w.div_ceil(2), h.div_ceil(2)),
            Chroma::C422 => (w.div_ceil(2), h),
            Chroma::C444 => (w, h),
            Chroma::Mono => (0, 0),
        }
    }

    fn label(self) -> &'static str {
        match self {
            Chroma::C420 => "4:2:0",
            Chroma::C422 => "4:2:2",
            Chroma::C444 => "4:4:4",
            Chroma::Mono => "mono",
        }
    }
}

/// Sample range of the Y'CbCr values.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ColourRange {
    /// Y in 16..=235, Cb/Cr in 16..=240 (the y4m default).
    Limited,
    /// All of 0..=255.
    Full,
}

/// One frame's raw planes, as stored in the file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct YuvFrame {
    pub width: u32,
    pub height: u32,
    pub pts: u64,
    pub chroma: Chroma,
    pub range: ColourRange,
    pub y: Vec<u8>,
    /// Empty for [`Chroma::Mono`]; otherwise `chroma.plane_size()` samples.
    pub u: Vec<u8>,
    pub v: Vec<u8>,
}

impl YuvFrame {
    /// BT.601 conversion to RGBA8 (nearest-neighbour chroma). Fails where the plane lengths
    /// do not match the size and chroma format.
    pub fn to_rgba(&self) -> Result<Frame, CaptureError> {
        let luma = self.width as usize * self.height as usize;
        let (cw, ch) = self.chroma.plane_size(self.width, self.height);
        let c = cw as usize * ch as usize;
        if self.y.len() != luma || self.u.len() != c || self.v.len() != c {
            return Err(CaptureError::InvalidFrame(format!(
                "YUV frame {}: planes of {}/{}/{} bytes do not fit {}x{} {}",
                self.pts,
                self.y.len(),
                self.u.len(),
                self.v.len(),
                self.width,
                self.height,
                self.chroma.label()
            )));
        }
        let mut rgba = vec![0u8; luma * 4];
        yuv_to_rgba(
            self.width,
            self.height,
            self.chroma,
            self.range,
            &self.y,
            &self.u,
            &self.v,
            &mut rgba,
        );
        Ok(Frame {
            width: self.width,
            height: self.height,
            pts: self.pts,
            rgba,
        })
    }
}

struct Header {
    width: u32,
    height: u32,
    fps_num: u32,
    fps_den: u32,
    chroma: Chroma,
    range: ColourRange,
}

impl Header {
    fn plane_bytes(&self) -> (usize, usize) {
        let luma = self.width as usize * self.height as usize;
        let (cw, ch) = self.chroma.plane_size(self.width, self.height);
        (luma, cw as usize * ch as usize)
    }

    fn frame_bytes(&self) -> usize {
        let (l, c) = self.plane_bytes();
        l + 2 * c
    }
}

/// Reads a y4m stream frame by frame. Implements [`FrameSource`] (RGBA) and offers the raw
/// planes through [`Y4mReader::next_yuv`].
pub struct Y4mReader {
    reader: Box<dyn BufRead + Send>,
    name: String,
    header: Header,
    info: SourceInfo,
    next_index: u64,
    /// Reused between frames so steady-state reading does not allocate.
    buf: Vec<u8>,
}

impl Y4mReader {
    /// Opens a file; its size gives [`SourceInfo::frames`] when the frame headers are the
    /// plain `FRAME` line (the common case; otherwise the count is left unknown).
    pub fn open(path: impl AsRef<Path>) -> Result<Self, CaptureError> {
        let path = path.as_ref();
        let file = File::open(path).map_err(|e| CaptureError::io(path, e))?;
        let len = file.metadata().ok().map(|m| m.len());
        Self::from_reader(file, &path.display().to_string(), len)
    }

    /// Reads from any byte stream; `name` appears in error messages, `total_len` (the whole
    /// stream's length in bytes, if known) lets the frame count be derived.
    pub fn from_reader(
        reader: impl Read + Send + 'static,
        name: &str,
        total_len: Option<u64>,
    ) -> Result<Self, CaptureError> {
        let mut reader: Box<dyn BufRead + Send> =
            Box::new(BufReader::with_capacity(1 << 16, reader));
        let line = match read_line(&mut reader, MAX_HEADER_LINE) {
            Ok(Line::Complete(l)) => l,
            Ok(Line::Eof) => return Err(bad_header(name, "empty file, not a y4m stream")),
            Ok(Line::Partial(l)) if !l.starts_with(SIGNATURE) => {
                return Err(not_y4m(name));
            }
            Ok(Line::Partial(_)) => return Err(bad_header(name, "truncated stream header")),
            Ok(Line::TooLong(l)) if !l.starts_with(SIGNATURE) => return Err(not_y4m(name)),
            Ok(Line::TooLong(_)) => {
                return Err(bad_header(
                    name,
                    &format!("stream header longer than {MAX_HEADER_LINE} bytes"),
                ))
            }
            Err(e) => return Err(CaptureError::io(Path::new(name), e)),
        };
        let header = parse_header(name, &line)?;
        let header_len = line.len() as u64 + 1;
        let frame_bytes = header.frame_bytes() as u64;
        let frames = total_len.and_then(|total| {
            let body = total.checked_sub(header_len)?;
            let per = frame_bytes + 6;
            (body % per == 0).then_some(body / per)
        });
        let range = match header.range {
            ColourRange::Limited => "limited",
            ColourRange::Full => "full",
        };
        let mut description = format!(
            "{name}: {}x{} {} {range}, {}/{} fps",
            header.width,
            header.height,
            header.chroma.label(),
            header.fps_num,
            header.fps_den
        );
        if let Some(n) = frames {
            description.push_str(&format!(", {n} frames"));
        }
        let info = SourceInfo {
            width: header.width,
            height: header.height,
            fps_num: header.fps_num,
            fps_den: header.fps_den,
            frames,
            description,
        };
        Ok(Y4mReader {
            reader,
            name: name.to_string(),
            header,
            info,
            next_index: 0,
            buf: Vec::new(),
        })
    }

    pub fn chroma(&self) -> Chroma {
        self.header.chroma
    }

    pub fn range(&self) -> ColourRange {
        self.header.range
    }

    /// Reads the next frame's planes into `self.buf`; false at a clean end of stream.
    fn read_raw(&mut self) -> Result<bool, CaptureError> {
        let index = self.next_index;
        let frame_header = |reason: String| CaptureError::BadFrameHeader {
            path: self.name.clone(),
            frame: index,
            reason,
        };
        match read_line(&mut self.reader, MAX_HEADER_LINE)
            .map_err(|e| CaptureError::io(Path::new(&self.name), e))?
        {
            Line::Eof => return Ok(false),
            Line::Complete(l) => {
                let ok = l.starts_with(b"FRAME") && (l.len() == 5 || l[5] == b' ');
                if !ok {
                    return Err(frame_header(format!("expected FRAME, got {}", quote(&l))));
                }
            }
            Line::Partial(l) if b"FRAME".starts_with(&l) || l.starts_with(b"FRAME") => {
                return Err(CaptureError::Truncated {
                    path: self.name.clone(),
                    frame: index,
                    got: 0,
                    expected: self.header.frame_bytes() as u64,
                })
            }
            Line::Partial(l) | Line::TooLong(l) => {
                return Err(frame_header(format!("expected FRAME, got {}", quote(&l))))
            }
        }
        let expected = self.header.frame_bytes();
        self.buf.clear();
        // `take` + `read_to_end` grows the buffer only as data actually arrives, so a header
        // that promises a huge frame in a tiny file costs nothing.
        (&mut self.reader)
            .take(expected as u64)
            .read_to_end(&mut self.buf)
            .map_err(|e| CaptureError::io(Path::new(&self.name), e))?;
        if self.buf.len() < expected {
            return Err(CaptureError::Truncated {
                path: self.name.clone(),
                frame: index,
                got: self.buf.len() as u64,
                expected: expected as u64,
            });
        }
        self.next_index += 1;
        Ok(true)
    }

    /// The next frame's raw planes, without colour conversion.
    pub fn next_yuv(&mut self) -> Result<Option<YuvFrame>, CaptureError> {
        if !self.read_raw()? {
            return Ok(None);
        }
        let (l, c) = self.header.plane_bytes();
        let buf = &self.buf;
        Ok(Some(YuvFrame {
            width: self.header.width,
            height: self.header.height,
            pts: self.next_index - 1,
            chroma: self.header.chroma,
            range: self.header.range,
            y: buf[..l].to_vec(),
            u: buf[l..l + c].to_vec(),
            v: buf[l + c..l + 2 * c].to_vec(),
        }))
    }
}

impl FrameSource for Y4mReader {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, CaptureError> {
        if !self.read_raw()? {
            return Ok(None);
        }
        let h = &self.header;
        let (l, c) = h.plane_bytes();
        let mut rgba = vec![0u8; l * 4];
        yuv_to_rgba(
            h.width,
            h.height,
            h.chroma,
            h.range,
            &self.buf[..l],
            &self.buf[l..l + c],
            &self.buf[l + c..l + 2 * c],
            &mut rgba,
        );
        Ok(Some(Frame {
            width: h.width,
            height: h.height,
            pts: self.next_index - 1,
            rgba,
        }))
    }
}

enum Line {
    /// A line without its `\n`.
    Complete(Vec<u8>),
    /// The stream ended after these bytes, before any `\n`.
    Partial(Vec<u8>),
    /// No `\n` within the limit; holds the first bytes.
    TooLong(Vec<u8>),
    /// The stream ended before any byte.
    Eof,
}

fn read_line(reader: &mut dyn BufRead, limit: usize) -> std::io::Result<Line> {
    let mut line = Vec::new();
    let n = reader.take(limit as u64 + 1).read_until(b'\n', &mut line)?;
    if n == 0 {
        return Ok(Line::Eof);
    }
    if line.last() == Some(&b'\n') {
        line.pop();
        return Ok(Line::Complete(line));
    }
    if line.len() > limit {
        return Ok(Line::TooLong(line));
    }
    Ok(Line::Partial(line))
}

/// Shows untrusted header bytes in a message: escaped and cut short.
fn quote(bytes: &[u8]) -> String {
    let cut = &bytes[..bytes.len().min(24)];
    let mut s = format!("{:?}", String::from_utf8_lossy(cut));
    if bytes.len() > cut.len() {
        s.push_str("...");
    }
    s
}

fn bad_header(name: &str, reason: &str) -> CaptureError {
    CaptureError::BadHeader {
        path: name.to_string(),
        reason: reason.to_string(),
    }
}

fn not_y4m(name: &str) -> CaptureError {
    bad_header(name, "not a y4m file (no YUV4MPEG2 signature)")
}

fn parse_header(name: &str, line: &[u8]) -> Result<Header, CaptureError> {
    let rest = match line.strip_prefix(SIGNATURE) {
        Some(r) if r.is_empty() || r[0] == b' ' => r,
        _ => return Err(not_y4m(name)),
    };
    let text = std::str::from_utf8(rest)
        .map_err(|_| bad_header(name, "stream header is not ASCII text"))?;
    let mut width = None;
    let mut height = None;
    let mut fps = None;
    let mut chroma = Chroma::C420;
    let mut range = ColourRange::Limited;
    let dim = |tag: &str, what: &str| -> Result<u32, CaptureError> {
        let v = tag[1..]
            .parse::<u64>()
            .map_err(|_| bad_header(name, &format!("bad {what} {tag}")))?;
        if v == 0 {
            return Err(bad_header(name, &format!("zero {what} {tag}")));
        }
        if v > MAX_DIMENSION as u64 {
            return Err(bad_header(
                name,
                &format!("{what} {tag} exceeds the limit of {MAX_DIMENSION}"),
            ));
        }
        Ok(v as u32)
    };
    for tag in text.split(' ').filter(|t| !t.is_empty()) {
        match tag.as_bytes()[0] {
            b'W' => width = Some(dim(tag, "width")?),
            b'H' => height = Some(dim(tag, "height")?),
            b'F' => {
                let bad = || bad_header(name, &format!("bad frame rate {tag}"));
                let (n, d) = tag[1..].split_once(':').ok_or_else(bad)?;
                let n = n.parse::<u32>().map_err(|_| bad())?;
                let d = d.parse::<u32>().map_err(|_| bad())?;
                if n == 0 || d == 0 {
                    return Err(bad());
                }
                fps = Some((n, d));
            }
            b'C' => {
                chroma = match &tag[1..] {
                    "420jpeg" | "420mpeg2" | "420paldv" | "420" => Chroma::C420,
                    "422" => Chroma::C422,
                    "444" => Chroma::C444,
                    "mono" => Chroma::Mono,
                    _ => {
                        return Err(CaptureError::UnsupportedColourSpace {
                            path: name.to_string(),
                            tag: tag.to_string(),
                        })
                    }
                }
            }
            b'X' => {
                if let Some(v) = tag.strip_prefix("XCOLORRANGE=") {
                    range = if v.eq_ignore_ascii_case("FULL") {
                        ColourRange::Full
                    } else if v.eq_ignore_ascii_case("LIMITED") {
                        ColourRange::Limited
                    } else {
                        return Err(bad_header(
                            name,
                            &format!("bad {tag} (expected FULL or LIMITED)"),
                        ));
                    };
                }
            }
            // Interlacing (I) and pixel aspect (A) do not change how the bytes are laid out;
            // the spec says unknown tags are to be skipped.
            _ => {}
        }
    }
    let width = width.ok_or_else(|| bad_header(name, "missing width (W) in stream header"))?;
    let height = height.ok_or_else(|| bad_header(name, "missing height (H) in stream header"))?;
    if width as u64 * height as u64 > MAX_PIXELS {
        return Err(bad_header(
            name,
            &format!("{width}x{height} frames exceed the limit of {MAX_PIXELS} pixels"),
        ));
    }
    // The spec makes F mandatory but some tools omit it; 25 fps is the PAL default.
    let (fps_num, fps_den) = fps.unwrap_or((25, 1));
    Ok(Header {
        width,
        height,
        fps_num,
        fps_den,
        chroma,
        range,
    })
}

/// Fixed-point (16 fractional bits) BT.601 coefficients for one range: luma gain and
/// offset, then the chroma terms Cr->R, Cb->G, Cr->G, Cb->B.
struct Coefs {
    y_gain: i32,
    y_off: i32,
    vr: i32,
    ug: i32,
    vg: i32,
    ub: i32,
}

const fn fix(x: f64) -> i32 {
    (x * 65536.0 + 0.5) as i32
}

const LIMITED: Coefs = Coefs {
    y_gain: fix(255.0 / 219.0),
    y_off: 16,
    vr: fix(1.402 * 255.0 / 224.0),
    ug: fix(0.344_136 * 255.0 / 224.0),
    vg: fix(0.714_136 * 255.0 / 224.0),
    ub: fix(1.772 * 255.0 / 224.0),
};

const FULL: Coefs = Coefs {
    y_gain: fix(1.0),
    y_off: 0,
    vr: fix(1.402),
    ug: fix(0.344_136),
    vg: fix(0.714_136),
    ub: fix(1.772),
};

#[inline]
fn clamp8(x: i32) -> u8 {
    ((x + 32768) >> 16).clamp(0, 255) as u8
}

#[allow(clippy::too_many_arguments)]
fn yuv_to_rgba(
    width: u32,
    height: u32,
    chroma: Chroma,
    range: ColourRange,
    y: &[u8],
    u: &[u8],
    v: &[u8],
    rgba: &mut [u8],
) {
    let c = match range {
        ColourRange::Limited => &LIMITED,
        ColourRange::Full => &FULL,
    };
    let w = width as usize;
    let (cw, _) = chroma.plane_size(width, height);
    let cw = cw as usize;
    for (row, (yrow, out)) in y
        .chunks_exact(w)
        .zip(rgba.chunks_exact_mut(w * 4))
        .enumerate()
    {
        if chroma == Chroma::Mono {
            for (&yy, px) in yrow.iter().zip(out.chunks_exact_mut(4)) {
                let g = clamp8((yy as i32 - c.y_off) * c.y_gain);
                px.copy_from_slice(&[g, g, g, 255]);
            }
            continue;
        }
        let crow = if chroma == Chroma::C420 { row / 2 } else { row };
        let urow = &u[crow * cw..(crow + 1) * cw];
        let vrow = &v[crow * cw..(crow + 1) * cw];
        let shift = usize::from(chroma != Chroma::C444);
        for (x, (&yy, px)) in yrow.iter().zip(out.chunks_exact_mut(4)).enumerate() {
            let cx = x >> shift;
            let yv = (yy as i32 - c.y_off) * c.y_gain;
            let cb = urow[cx] as i32 - 128;
            let cr = vrow[cx] as i32 - 128;
            px.copy_from_slice(&[
                clamp8(yv + c.vr * cr),
                clamp8(yv - c.ug * cb - c.vg * cr),
                clamp8(yv + c.ub * cb),
                255,
            ]);
        }
    }
}

/// Writes RGBA frames as 4:2:0 limited-range BT.601 y4m (`C420mpeg2 XCOLORRANGE=LIMITED`),
/// the form every y4m tool reads. Chroma is the average of each 2x2 block.
pub struct Y4mWriter {
    out: Box<dyn Write + Send>,
    name: String,
    width: u32,
    height: u32,
    y: Vec<u8>,
    u: Vec<u8>,
    v: Vec<u8>,
}

impl Y4mWriter {
    pub fn create(
        path: impl AsRef<Path>,
        width: u32,
        height: u32,
        fps_num: u32,
        fps_den: u32,
    ) -> Result<Self, CaptureError> {
        let path = path.as_ref();
        let file = File::create(path).map_err(|e| CaptureError::io(path, e))?;
        Self::new(
            BufWriter::with_capacity(1 << 16, file),
            &path.display().to_string(),
            width,
            height,
            fps_num,
            fps_den,
        )
    }

    /// Writes to any byte sink; `name` appears in error messages.
    pub fn new(
        out: impl Write + Send + 'static,
        name: &str,
        width: u32,
        height: u32,
        fps_num: u32,
        fps_den: u32,
    ) -> Result<Self, CaptureError> {
        let invalid = |what: String| CaptureError::InvalidFrame(format!("{name}: {what}"));
        if width == 0 || height == 0 || width > MAX_DIMENSION || height > MAX_DIMENSION {
            return Err(invalid(format!(
                "cannot write {width}x{height} frames (each side must be 1..={MAX_DIMENSION})"
            )));
        }
        if fps_num == 0 || fps_den == 0 {
            return Err(invalid(format!("bad frame rate {fps_num}/{fps_den}")));
        }
        let mut w = Y4mWriter {
            out: Box::new(out),
            name: name.to_string(),
            width,
            height,
            y: Vec::new(),
            u: Vec::new(),
            v: Vec::new(),
        };
        let header = format!(
            "YUV4MPEG2 W{width} H{height} F{fps_num}:{fps_den} Ip A1:1 C420mpeg2 XCOLORRANGE=LIMITED\n"
        );
        w.write_all(header.as_bytes())?;
        Ok(w)
    }

    fn write_all(&mut self, bytes: &[u8]) -> Result<(), CaptureError> {
        self.out
            .write_all(bytes)
            .map_err(|e| CaptureError::io(Path::new(&self.name), e))
    }

    pub fn write_frame(&mut self, frame: &Frame) -> Result<(), CaptureError> {
        let (w, h) = (self.width as usize, self.height as usize);
        if frame.width != self.width || frame.height != self.height || frame.rgba.len() != w * h * 4
        {
            return Err(CaptureError::InvalidFrame(format!(
                "{}: frame {} is {}x{} with {} bytes, the stream is {}x{} RGBA",
                self.name,
                frame.pts,
                frame.width,
                frame.height,
                frame.rgba.len(),
                self.width,
                self.height
            )));
        }
        let (cw, ch) = Chroma::C420.plane_size(self.width, self.height);
        let (cw, ch) = (cw as usize, ch as usize);
        self.y.resize(w * h, 0);
        self.u.clear();
        self.u.resize(cw * ch, 0);
        self.v.clear();
        self.v.resize(cw * ch, 0);
        // Accumulate per-pixel Cb/Cr (times 65536) into each chroma sample, then divide by the
        // number of pixels the block really has (edge blocks of odd sizes have fewer).
        let mut acc_u = vec![0i64; cw * ch];
        let mut acc_v = vec![0i64; cw * ch];
        for (row, (src, yrow)) in frame
            .rgba
            .chunks_exact(w * 4)
            .zip(self.y.chunks_exact_mut(w))
            .enumerate()
        {
            let crow = row / 2;
            for (x, (px, yy)) in src.chunks_exact(4).zip(yrow.iter_mut()).enumerate() {
                let (r, g, b) = (px[0] as i64, px[1] as i64, px[2] as i64);
                // BT.601 limited range: Y' = 16 + 219 * luma, Cb/Cr = 128 + 224 * colour difference.
                let yl = 16 * 65536 + (16_829 * r + 33_039 * g + 6_416 * b);
                *yy = ((yl + 32768) >> 16).clamp(0, 255) as u8;
                let i = crow * cw + x / 2;
                acc_u[i] += -9_714 * r - 19_070 * g + 28_784 * b;
                acc_v[i] += 28_784 * r - 24_103 * g - 4_681 * b;
            }
        }
        for (i, (u, v)) in self.u.iter_mut().zip(self.v.iter_mut()).enumerate() {
            let (cx, cy) = (i % cw, i / cw);
            let n = ((w - 2 * cx).min(2) * (h - 2 * cy).min(2)) as i64;
            let to8 = |a: i64| {
                ((128 * 65536 * n + a + n * 32768).div_euclid(n * 65536)).clamp(0, 255) as u8
            };
            *u = to8(acc_u[i]);
            *v = to8(acc_v[i]);
        }
        let name = &self.name;
        let io = |e| CaptureError::io(Path::new(name), e);
        self.out.write_all(b"FRAME\n").map_err(io)?;
        self.out.write_all(&self.y).map_err(io)?;
        self.out.write_all(&self.u).map_err(io)?;
        self.out.write_all(&self.v).map_err(io)
    }

    /// Flushes buffered output; call it to see write errors that dropping would swallow.
    pub fn finish(mut self) -> Result<(), CaptureError> {
        self.out
            .flush()
            .map_err(|e| CaptureError::io(Path::new(&self.name), e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    fn reader(bytes: Vec<u8>) -> Result<Y4mReader, CaptureError> {
        let len = bytes.len() as u64;
        Y4mReader::from_reader(Cursor::new(bytes), "mem.y4m", Some(len))
    }

    fn stream(header: &str, frames: &[&[u8]]) -> Vec<u8> {
        let mut v = header.as_bytes().to_vec();
        v.push(b'\n');
        for f in frames {
            v.extend_from_slice(b"FRAME\n");
            v.extend_from_slice(f);
        }
        v
    }

    #[test]
    fn limited_range_extremes_map_to_black_and_white() {
        let mut r = reader(stream(
            "YUV4MPEG2 W2 H1 F25:1 C444",
            &[&[16, 235, 128, 128, 128, 128]],
        ))
        .unwrap();
        let f = r.next_frame().unwrap().unwrap();
        assert_eq!(f.rgba, vec![0, 0, 0, 255, 255, 255, 255, 255]);
        assert!(r.next_frame().unwrap().is_none());
    }

    #[test]
    fn full_range_keeps_values() {
        let mut r = reader(stream(
            "YUV4MPEG2 W1 H1 F25:1 Cmono XCOLORRANGE=FULL",
            &[&[100]],
        ))
        .unwrap();
        assert_eq!(
            r.next_frame().unwrap().unwrap().rgba,
            vec![100, 100, 100, 255]
        );
    }

    #[test]
    fn odd_sizes_use_rounded_up_chroma() {
        // 3x3 4:2:0 -> 2x2 chroma planes: 9 + 4 + 4 bytes.
        let mut planes = vec![128u8; 9];
        planes.extend([128u8; 8]);
        let mut r = reader(stream("YUV4MPEG2 W3 H3", &[&planes])).unwrap();
        assert_eq!(r.info().frames, Some(1));
        assert_eq!(r.next_frame().unwrap().unwrap().rgba.len(), 36);
    }

    #[test]
    fn frame_header_params_are_accepted_and_garbage_is_not() {
        let mut v = stream("YUV4MPEG2 W1 H1 Cmono", &[]);
        v.extend_from_slice(b"FRAME Ixyz\n\x10FRAMX\n\x10");
        let mut r = reader(v).unwrap();
        assert!(r.next_frame().unwrap().is_some());
        let e = r.next_frame().unwrap_err().to_string();
        assert!(e.contains("bad frame header at frame 1"), "{e}");
    }

    #[test]
    fn truncated_frame_header_is_an_error() {
        let mut v = stream("YUV4MPEG2 W1 H1 Cmono", &[&[16]]);
        v.extend_from_slice(b"FRA");
        let mut r = reader(v).unwrap();
        assert!(r.next_frame().unwrap().is_some());
        let e = r.next_frame().unwrap_err().to_string();
        assert!(e.contains("truncated frame 1"), "{e}");
    }

    #[test]
    fn hostile_size_is_rejected_before_allocating() {
        let e = reader(stream("YUV4MPEG2 W16384 H16384", &[]))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("pixels"), "{e}");
        // Allowed by the limits but the data is missing: must fail as truncated, not allocate.
        let mut r = reader(stream("YUV4MPEG2 W8192 H4096 C444", &[b"abc"])).unwrap();
        let e = r.next_frame().unwrap_err().to_string();
        assert!(e.contains("got 3 of 100663296 bytes"), "{e}");
    }

    #[test]
    fn writer_rejects_wrong_frames() {
        let mut w = Y4mWriter::new(Vec::new(), "out.y4m", 2, 2, 25, 1).unwrap();
        let f = Frame {
            width: 2,
            height: 2,
            pts: 0,
            rgba: vec![0; 15],
        };
        assert!(w.write_frame(&f).is_err());
        assert!(Y4mWriter::new(Vec::new(), "out.y4m", 0, 2, 25, 1).is_err());
    }
}
