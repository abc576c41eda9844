//! Head tracking (§3.2): compensated frame difference, 9×9 opening, progressive fusion of
//! N = 8 motion masks with the median filter, closing, the largest contour as the silhouette;
//! and beside it a chrominance skin map, since a seated speaker barely moves and the motion
//! silhouette alone misses still heads (see `HeadTracker::step`).

use super::camera::{estimate_rotation, CameraIntrinsics};
use super::detect::{detect_faces, Cascade, DetectParams, Detection};
use crate::gpu::cpu::frame_diff::bilinear;
use crate::gpu::{Blob, CameraMotion, ColorPlanes, Components, Kernels, Mask, Plane, Rect};

/// How the camera rotation between frames is obtained.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum CameraMode {
    /// Still camera: plain frame difference.
    Still,
    /// Known rotation per frame (a pan/tilt unit that reports its angles).
    Known { alpha: f32, gamma: f32 },
    /// Estimated from the frames (webcams).
    Estimate,
}

#[derive(Clone, Debug)]
pub struct HeadConfig {
    pub intrinsics: CameraIntrinsics,
    pub camera: CameraMode,
    /// |ΔY| above this (0..255) is motion.
    pub diff_threshold: f32,
    /// Opening size; the thesis's 9×9, taken to be for 640-pixel frames and scaled with the width.
    pub open_n: u32,
    /// Motion masks fused per block (thesis: 8).
    pub fuse_n: usize,
    pub median_n: u32,
    pub close_n: u32,
}

impl HeadConfig {
    pub fn for_size(width: u32, _height: u32) -> Self {
        let scaled = |n: f32| -> u32 {
            let v = (n * width as f32 / 640.0).round() as u32;
            (v | 1).clamp(3, 15)
        };
        Self {
            intrinsics: CameraIntrinsics::default_for(width),
            camera: CameraMode::Estimate,
            diff_threshold: 10.0,
            open_n: scaled(9.0),
            fuse_n: 8,
            median_n: 3,
            close_n: scaled(9.0),
        }
    }
}

/// What head tracking found in one frame.
#[derive(Clone, Debug)]
pub struct HeadObservation {
    pub camera: CameraMotion,
    /// Opened motion mask m_t (None on the first frame).
    pub motion_mask: Option<Mask>,
    /// Current fused image s_t.
    pub fused: Plane,
    /// Head silhouette from motion (kept from earlier frames while the head is still).
    pub silhouette: Option<Mask>,
    /// Head box from the motion silhouette alone (the thesis's method).
    pub motion_head: Option<Rect>,
    /// Skin map (closed).
    pub skin: Mask,
    /// Head box made from the chosen Viola–Jones face detection.
    pub detected: Option<Rect>,
    /// Milliseconds spent on motion (§3.2), the skin map and the face detector.
    pub times_ms: [f32; 3],
    /// In-plane tilt of the detected face (radians; 0 upright), see `rotate_plane`.
    pub detected_angle: f32,
    /// Head box from the best skin blob (only looked for when nothing was detected).
    pub skin_head: Option<Rect>,
}

pub struct HeadTracker {
    cfg: HeadConfig,
    prev_y: Option<Plane>,
    fused: Option<Plane>,
    block_pos: usize,
    silhouette: Option<Mask>,
    prev_head: Option<Rect>,
}

/// Chai & Ngan's (1999) videophone skin map in YCbCr: Cb ∈ [77, 127], Cr ∈ [133, 173].
pub fn skin_mask(planes: &ColorPlanes) -> Mask {
    let (w, h) = (planes.u.width, planes.u.height);
    let mut m = Mask::new(w, h);
    for (i, (u, v)) in planes.u.data.iter().zip(&planes.v.data).enumerate() {
        let skin = (77.0..=127.0).contains(u) && (133.0..=173.0).contains(v);
        // Near-black and blown-out pixels carry no reliable chrominance.
        let y = planes.y.data[i];
        m.data[i] = (skin && (30.0..=250.0).contains(&y)) as u8;
    }
    m
}

fn largest_blob(c: &Components) -> Option<Blob> {
    c.blobs.iter().copied().max_by_key(|b| b.area)
}

fn iou(a: &Rect, b: &Rect) -> f32 {
    let ix = (a.right.min(b.right) - a.left.max(b.left) + 1).max(0) as f32;
    let iy = (a.bottom.min(b.bottom) - a.top.max(b.top) + 1).max(0) as f32;
    let inter = ix * iy;
    let union = (a.width() * a.height() + b.width() * b.height()) as f32 - inter;
    if union <= 0.0 {
        0.0
    } else {
        inter / union
    }
}

/// The head is the top of the silhouette: from the first row that is more than a spur (a
/// third of the widest row) down to 1.35 head widths, the head width being the median width
/// of the rows in the upper part.
pub fn head_from_silhouette(s: &Mask) -> Option<Rect> {
    let (w, h) = (s.width as usize, s.height as usize);
    let rows: Vec<(usize, usize, usize, usize)> = (0..h)
        .filter_map(|y| {
            let row = &s.data[y * w..(y + 1) * w];
            let n = row.iter().filter(|&&v| v != 0).count();
            let l = row.iter().position(|&v| v != 0)?;
            let r = row.iter().rposition(|&v| v != 0)?;
            Some((y, l, r, n))
        })
        .collect();
    let max_n = rows.iter().map(|r| r.3).max()?;
    let top_i = rows.iter().position(|r| r.3 * 3 >= max_n)?;
    let top = rows[top_i].0;
    let mut upper: Vec<usize> = rows[top_i..]
        .iter()
        .take_while(|r| r.0 < top + max_n / 2)
        .map(|r| r.3)
        .collect();
    upper.sort_unstable();
    let head_w = *upper.get(upper.len() / 2)?;
    if head_w < 4 {
        return None;
    }
    let bottom = top + (1.35 * head_w as f32) as usize;
    let band = rows[top_i..].iter().take_while(|r| r.0 <= bottom);
    let (mut left, mut right) = (usize::MAX, 0);
    for r in band.clone().filter(|r| r.3 * 3 >= head_w) {
        left = left.min(r.1);
        right = right.max(r.2);
    }
    if left > right {
        return None;
    }
    Some(
        Rect::new(left as i32, top as i32, right as i32, bottom as i32).clamp_to(s.width, s.height),
    )
}

impl HeadTracker {
    pub fn new(cfg: HeadConfig) -> Self {
        Self {
            cfg,
            prev_y: None,
            fused: None,
            block_pos: 0,
            silhouette: None,
            prev_head: None,
        }
    }

    /// Detections and the in-plane angle of the frame rotation they were found in.
    fn detect_faces(&self, y: &Plane) -> (Vec<Detection>, f32) {
        self.detect_faces_with(y, 16, true)
    }

    /// `detect_faces` with the smallest face a `min_divisor`-th of the frame's short side, and
    /// the two tilted passes only if `tilted`.
    fn detect_faces_with(
        &self,
        y: &Plane,
        min_divisor: u32,
        tilted: bool,
    ) -> (Vec<Detection>, f32) {
        let cascade = Cascade::frontal_face();
        let mut p = DetectParams::default();
        // While tracking, search near the last head at a similar size first.
        if let Some(prev) = self.prev_head {
            let (pw, ph) = (prev.width() as f32, prev.height() as f32);
            let mut local = DetectParams {
                roi: Some([
                    (prev.left as f32 - 0.5 * pw) as i32,
                    (prev.top as f32 - 0.5 * ph) as i32,
                    (prev.right as f32 + 0.5 * pw) as i32,
                    (prev.bottom as f32 + 0.5 * ph) as i32,
                ]),
                ..DetectParams::default()
            };
            local.min_size = ((0.55 * pw) as u32).max(p.min_size);
            local.max_size = Some((1.6 * pw) as u32);
            let found = detect_faces(&y.data, y.width, y.height, cascade, &local);
            if !found.is_empty() {
                return (found, 0.0);
            }
        }
        p.min_size = p.min_size.max(y.width.min(y.height) / min_divisor.max(1));
        let found = detect_faces(&y.data, y.width, y.height, cascade, &p);
        if !found.is_empty() || !tilted {
            return (found, 0.0);
        }
        // The cascade is trained on upright faces; a tilted head (±20°) is found in the frame
        // rotated back, and its box rotated forward again.
        for angle in [0.35f32, -0.35] {
            let rotated = rotate_plane(y, angle);
            let found = detect_faces(&rotated.data, y.width, y.height, cascade, &p);
            if !found.is_empty() {
                return (
                    found
                        .iter()
                        .map(|d| unrotate(d, angle, y.width, y.height))
                        .collect(),
                    angle,
                );
            }
        }
        (Vec::new(), 0.0)
    }

    /// The tracked face if it is still there (largest overlap with the last head), else the
    /// biggest, best-supported detection.
    fn choose_face(&self, faces: &[Detection]) -> Option<Detection> {
        let boxed = |d: &Detection| {
            Rect::new(
                d.x as i32,
                d.y as i32,
                (d.x + d.w) as i32,
                (d.y + d.h) as i32,
            )
        };
        if let Some(prev) = self.prev_head {
            let best = faces
                .iter()
                .max_by(|a, b| iou(&prev, &boxed(a)).total_cmp(&iou(&prev, &boxed(b))));
            let similar = |d: &Detection| {
                let ratio = (d.w * d.h) / (prev.width() * prev.height()).max(1) as f32;
                iou(&prev, &boxed(d)) > 0.2 && (0.35..=2.5).contains(&ratio)
            };
            // Keep the one person: while tracking, another face (or a false detection inside
            // this one) is no substitute; the caller holds the last box instead.
            return best.filter(|b| similar(b)).copied();
        }
        faces.iter().copied().max_by(|a, b| {
            (a.w * a.h * (a.neighbours as f32).sqrt())
                .total_cmp(&(b.w * b.h * (b.neighbours as f32).sqrt()))
        })
    }

    /// The Viola–Jones detector alone on a frame's unfiltered luma: the head box of the chosen
    /// face (near the accepted head while there is one) and its in-plane angle.
    /// `thorough`: faces down to a 16th of the short side and tilted ±20° (a face just lost
    /// is likely still there, perhaps turned); else upright ones from an 8th (a person
    /// sitting down to a call), a fraction of the work.
    pub fn detect(&self, y_raw: &Plane, thorough: bool) -> (Option<Rect>, f32) {
        let (faces, angle) = if thorough {
            self.detect_faces_with(y_raw, 16, true)
        } else {
            self.detect_faces_with(y_raw, 8, false)
        };
        let head = self
            .choose_face(&faces)
            .map(|d| head_from_detection(&d, y_raw.width, y_raw.height));
        (head, angle)
    }

    /// Tell the tracker which head box the analysis finally accepted for this frame.
    pub fn confirm_head(&mut self, head: Option<Rect>) {
        self.prev_head = head;
    }

    /// The head box accepted for the previous frame.
    pub fn tracked_head(&self) -> Option<Rect> {
        self.prev_head
    }

    /// One frame: `y` is the low-passed luma, `planes` the low-passed colour planes.
    pub fn step(
        &mut self,
        k: &dyn Kernels,
        planes: &ColorPlanes,
        y: &Plane,
        y_raw: &Plane,
    ) -> HeadObservation {
        let (w, h) = (y.width, y.height);
        let t0 = std::time::Instant::now();
        let cfg = &self.cfg;
        let mut camera = cfg.intrinsics.motion(w, h, 0.0, 0.0);
        let mut motion_mask = None;
        let mut fused = self.fused.take().unwrap_or_else(|| Plane::new(w, h));
        if let Some(prev) = self
            .prev_y
            .as_ref()
            .filter(|p| p.width == w && p.height == h)
        {
            camera = match cfg.camera {
                CameraMode::Still => camera,
                CameraMode::Known { alpha, gamma } => cfg.intrinsics.motion(w, h, alpha, gamma),
                CameraMode::Estimate => estimate_rotation(prev, y, &cfg.intrinsics),
            };
            let diff = k.frame_difference(prev, y, &camera, cfg.diff_threshold);
            let m = k.open(&diff, cfg.open_n);
            // Progressive fusion: I_t = m_t + s_{t-1}; s_t = Median{I_t}.
            for (a, &b) in fused.data.iter_mut().zip(&m.data) {
                *a += b as f32;
            }
            fused = k.median(&fused, cfg.median_n);
            motion_mask = Some(m);
            self.block_pos += 1;
        }
        // The fused image thresholded at one, closed, and its largest contour.
        let mut moving = Mask::new(w, h);
        for (d, &s) in moving.data.iter_mut().zip(&fused.data) {
            *d = (s >= 1.0) as u8;
        }
        let closed = k.close(&moving, cfg.close_n);
        let comps = k.label_components(&closed, true);
        let min_area = ((w * h) as f32 * 0.004) as u32;
        if let Some(b) = largest_blob(&comps).filter(|b| b.area >= min_area.max(16)) {
            let keep_old = self
                .silhouette
                .as_ref()
                .is_some_and(|s| s.count() as u32 > 2 * b.area)
                && self.block_pos < cfg.fuse_n;
            if !keep_old {
                self.silhouette = Some(comps.mask_of(b.label));
            }
        }
        if self.block_pos >= cfg.fuse_n {
            self.block_pos = 0;
            fused = Plane::new(w, h);
        }
        self.fused = Some(fused.clone());
        self.prev_y = Some(y.clone());
        let motion_head = self.silhouette.as_ref().and_then(head_from_silhouette);

        let motion_ms = t0.elapsed().as_secs_f32() * 1e3;
        let t2 = std::time::Instant::now();
        let (faces, detected_angle) = self.detect_faces(y_raw);
        let detected = self
            .choose_face(&faces)
            .map(|d| head_from_detection(&d, w, h));
        let detect_ms = t2.elapsed().as_secs_f32() * 1e3;
        // Skin: the map always (the analysis checks held boxes against it); its blobs, a
        // whole-frame labelling, only when the detector found nothing.
        let t1 = std::time::Instant::now();
        let skin = k.close(&k.open(&skin_mask(planes), 3), 5);
        let mut skin_head = None;
        if detected.is_none() {
            let sc = k.label_components(&skin, true);
            let min_skin = ((w * h) as f32 * 0.003).max(64.0) as u32;
            let skin_blobs: Vec<Blob> = sc
                .blobs
                .iter()
                .copied()
                .filter(|b| {
                    let aspect = b.bbox.height() as f32 / b.bbox.width().max(1) as f32;
                    b.area >= min_skin && (0.6..=3.5).contains(&aspect)
                })
                .collect();
            // Blobs that moved (inside the silhouette) are likelier the speaker.
            let score = |b: &Blob| -> f32 {
                let mut s = b.area as f32;
                if let Some(sil) = &self.silhouette {
                    let inside = sc
                        .labels
                        .iter()
                        .zip(&sil.data)
                        .filter(|(&l, &m)| l == b.label && m != 0)
                        .count();
                    s *= 1.0 + 2.0 * inside as f32 / b.area as f32;
                }
                s
            };
            let best = skin_blobs
                .iter()
                .max_by(|a, b| score(a).total_cmp(&score(b)));
            skin_head = best.map(|b| head_from_skin(&b.bbox, w, h));
        }
        let skin_ms = t1.elapsed().as_secs_f32() * 1e3;
        HeadObservation {
            camera,
            motion_mask,
            fused,
            silhouette: self.silhouette.clone(),
            motion_head,
            skin,
            detected,
            detected_angle,
            times_ms: [motion_ms, skin_ms, detect_ms],
            skin_head,
        }
    }
}

/// `p` rotated by `angle` (radians) about the frame centre: out(x) = p(R(-angle)·x).
fn rotate_plane(p: &Plane, angle: f32) -> Plane {
    let (w, h) = (p.width, p.height);
    let (cx, cy) = ((w as f32 - 1.0) * 0.5, (h as f32 - 1.0) * 0.5);
    let mut out = Plane::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let (sx, sy) = rotate_point(x as f32, y as f32, angle, cx, cy);
            out.data[(y * w + x) as usize] = bilinear(p, sx, sy);
        }
    }
    out
}

/// A detection in the frame rotated by `angle` mapped back: same size, centre rotated back.
fn unrotate(d: &Detection, angle: f32, w: u32, h: u32) -> Detection {
    let (ox, oy) = rotate_point(
        d.x + 0.5 * d.w,
        d.y + 0.5 * d.h,
        angle,
        (w as f32 - 1.0) * 0.5,
        (h as f32 - 1.0) * 0.5,
    );
    Detection {
        x: ox - 0.5 * d.w,
        y: oy - 0.5 * d.h,
        ..*d
    }
}

/// Where a point of the frame rotated by `angle` about (cx, cy) lies in the original frame.
pub fn rotate_point(x: f32, y: f32, angle: f32, cx: f32, cy: f32) -> (f32, f32) {
    let (s, c) = angle.sin_cos();
    let (dx, dy) = (x - cx, y - cy);
    (c * dx + s * dy + cx, -s * dx + c * dy + cy)
}

/// The cascade's box runs from the brows to the lower lip or chin; the 68 landmarks reach
/// the jaw line and the chin below it.
pub fn head_from_detection(d: &Detection, w: u32, h: u32) -> Rect {
    Rect::new(
        (d.x - 0.06 * d.w) as i32,
        (d.y - 0.08 * d.h) as i32,
        (d.x + 1.06 * d.w) as i32,
        (d.y + 1.18 * d.h) as i32,
    )
    .clamp_to(w, h)
}

/// A face's skin blob runs from the hairline to the chin and often down the neck: keep at most
/// 1.5 widths of it, and pad for the forehead, the jaw line and the brows.
pub fn head_from_skin(b: &Rect, w: u32, h: u32) -> Rect {
    let bw = b.width() as f32;
    let bottom = (b.top as f32 + 1.5 * bw).min(b.bottom as f32);
    Rect::new(
        (b.left as f32 - 0.08 * bw) as i32,
        (b.top as f32 - 0.2 * bw) as i32,
        (b.right as f32 + 0.08 * bw) as i32,
        (bottom + 0.06 * bw) as i32,
    )
    .clamp_to(w, h)
}
