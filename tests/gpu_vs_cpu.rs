//! Every GPU kernel against its CPU twin, on lavapipe (`GpuContext::new(true)`), with random
//! and worst-case inputs (1x1, odd sizes, constant images, all-zero / all-one masks, a real
//! frame where `../shared/data` exists, a 1280x720 frame). Skips, without failing, where
//! lavapipe is not installed.
//!
//! Tolerances: colour / Gaussian / Sobel max abs diff <= 1e-3 of the value scale (0..255 or
//! 0..1); projections relative 1e-4; morphology, median, grow and CCL labels exact, CCL
//! centroids 1e-3; frame difference <= 0.1 % differing pixels.

mod require;

use std::fmt::Debug;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use facecall::gpu::cpu::CpuKernels;
use facecall::gpu::{
    CameraMotion, ColorPlanes, Components, GpuContext, GpuKernels, GrowParams, Kernels, Mask,
    Plane, Rect,
};

// ---------------------------------------------------------------------------------------------
// Harness

fn gpu() -> Option<&'static GpuKernels> {
    static GPU: OnceLock<Option<GpuKernels>> = OnceLock::new();
    let k = GPU.get_or_init(|| {
        let ctx = match GpuContext::new(true) {
            Ok(c) => Arc::new(c),
            Err(e) => {
                require::missing(&format!("no software adapter ({e})"));
                return None;
            }
        };
        eprintln!("{}", ctx.describe());
        Some(GpuKernels::new(ctx).expect("pipelines compile on lavapipe"))
    });
    k.as_ref()
}

/// Every comparison is only meaningful if the GPU answered: a silent CPU fallback would
/// compare the twin with itself.
fn assert_no_fallback(k: &GpuKernels) {
    assert_eq!(
        k.fallback_count(),
        0,
        "a GPU call fell back to the CPU twin (see the error log)"
    );
}

/// rav1e check_asm style: compare element-wise, print the first mismatch with its (x, y)
/// and both values, and return how many elements differ.
fn mismatches<T: Copy + Debug>(
    what: &str,
    width: u32,
    gpu: &[T],
    cpu: &[T],
    same: impl Fn(T, T) -> bool,
) -> usize {
    assert_eq!(
        gpu.len(),
        cpu.len(),
        "{what}: length gpu {} vs cpu {}",
        gpu.len(),
        cpu.len()
    );
    let mut count = 0;
    for (i, (&g, &c)) in gpu.iter().zip(cpu).enumerate() {
        if !same(g, c) {
            if count == 0 {
                let w = width.max(1) as usize;
                eprintln!(
                    "{what}: first mismatch at (x {}, y {}): gpu {g:?}, cpu {c:?}",
                    i % w,
                    i / w
                );
            }
            count += 1;
        }
    }
    if count > 0 {
        eprintln!("{what}: {count} of {} elements differ", gpu.len());
    }
    count
}

fn max_abs_diff(gpu: &[f32], cpu: &[f32]) -> f32 {
    gpu.iter()
        .zip(cpu)
        .map(|(g, c)| (g - c).abs())
        .fold(0.0, f32::max)
}

fn assert_close(what: &str, gpu: &Plane, cpu: &Plane, tol: f32) -> f32 {
    assert_eq!(
        (gpu.width, gpu.height),
        (cpu.width, cpu.height),
        "{what}: size"
    );
    let bad = mismatches(what, cpu.width, &gpu.data, &cpu.data, |g, c| {
        (g - c).abs() <= tol
    });
    assert_eq!(bad, 0, "{what}: {bad} values off by more than {tol}");
    max_abs_diff(&gpu.data, &cpu.data)
}

fn assert_mask_eq(what: &str, gpu: &Mask, cpu: &Mask) {
    assert_eq!(
        (gpu.width, gpu.height),
        (cpu.width, cpu.height),
        "{what}: size"
    );
    let bad = mismatches(what, cpu.width, &gpu.data, &cpu.data, |g, c| g == c);
    assert_eq!(bad, 0, "{what}: masks differ");
}

fn assert_bits_eq(what: &str, gpu: &Plane, cpu: &Plane) {
    assert_eq!(
        (gpu.width, gpu.height),
        (cpu.width, cpu.height),
        "{what}: size"
    );
    let bad = mismatches(what, cpu.width, &gpu.data, &cpu.data, |g, c| {
        g.to_bits() == c.to_bits()
    });
    assert_eq!(bad, 0, "{what}: planes differ");
}

/// xorshift64*: deterministic inputs without a dev-dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
    fn byte(&mut self) -> u8 {
        (self.next() >> 56) as u8
    }
}

fn random_plane(rng: &mut Rng, w: u32, h: u32, scale: f32) -> Plane {
    Plane::from_vec(w, h, (0..w * h).map(|_| rng.unit() * scale).collect())
}

/// Smooth-ish content: a bilinear blow-up of a coarse random grid, so warps and Sobel see
/// gradients rather than pure noise.
fn smooth_plane(rng: &mut Rng, w: u32, h: u32) -> Plane {
    let grid = random_plane(rng, w / 8 + 2, h / 8 + 2, 255.0);
    let data = (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .map(|(x, y)| {
            let (gx, gy) = (x as f32 / 8.0, y as f32 / 8.0);
            let (x0, y0) = (gx.floor() as i32, gy.floor() as i32);
            let (fx, fy) = (gx - x0 as f32, gy - y0 as f32);
            let top = grid.get_clamped(x0, y0) * (1.0 - fx) + grid.get_clamped(x0 + 1, y0) * fx;
            let bot =
                grid.get_clamped(x0, y0 + 1) * (1.0 - fx) + grid.get_clamped(x0 + 1, y0 + 1) * fx;
            top * (1.0 - fy) + bot * fy
        })
        .collect();
    Plane::from_vec(w, h, data)
}

fn random_mask(rng: &mut Rng, w: u32, h: u32, density: f32) -> Mask {
    Mask {
        width: w,
        height: h,
        data: (0..w * h).map(|_| (rng.unit() < density) as u8).collect(),
    }
}

fn filled_mask(w: u32, h: u32, v: u8) -> Mask {
    Mask {
        width: w,
        height: h,
        data: vec![v; (w * h) as usize],
    }
}

fn threshold_mask(p: &Plane, t: f32) -> Mask {
    Mask {
        width: p.width,
        height: p.height,
        data: p.data.iter().map(|&v| (v > t) as u8).collect(),
    }
}

/// A one-pixel-wide serpentine: the worst case for label propagation (one component whose
/// geodesic diameter is about half the image).
fn serpentine(w: u32, h: u32) -> Mask {
    let mut m = Mask::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let on = match y % 4 {
                0 | 2 => true,
                1 => x == w - 1,
                _ => x == 0,
            };
            m.set(x, y, on);
        }
    }
    m
}

const ODD_SIZES: [(u32, u32); 6] = [(1, 1), (2, 1), (1, 7), (37, 23), (64, 48), (129, 65)];

// ---------------------------------------------------------------------------------------------
// Real data: luma (and RGB) of the first frames of a y4m clip from ../shared/data.

fn data_dir() -> Option<PathBuf> {
    let d = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/clips");
    d.is_dir().then_some(d)
}

/// Frames of an 8-bit 4:2:0 y4m as (width, height, [Y, U, V planes]); header tags vary, so
/// only W and H are read and each FRAME line is skipped up to its newline.
fn y4m_frames(path: &Path, count: usize) -> Option<(u32, u32, Vec<Vec<u8>>)> {
    let bytes = std::fs::read(path).ok()?;
    let nl = bytes.iter().position(|&b| b == b'\n')?;
    let header = std::str::from_utf8(&bytes[..nl]).ok()?;
    let dim = |tag: char| {
        header
            .split(' ')
            .find_map(|t| t.strip_prefix(tag)?.parse::<u32>().ok())
    };
    let (w, h) = (dim('W')?, dim('H')?);
    let frame_len = (w * h + 2 * w.div_ceil(2) * h.div_ceil(2)) as usize;
    let mut frames = Vec::new();
    let mut pos = nl + 1;
    while frames.len() < count {
        let line = bytes[pos..].iter().position(|&b| b == b'\n')?;
        pos += line + 1;
        frames.push(bytes.get(pos..pos + frame_len)?.to_vec());
        pos += frame_len;
    }
    Some((w, h, frames))
}

fn luma(w: u32, h: u32, frame: &[u8]) -> Plane {
    Plane::from_vec(
        w,
        h,
        frame[..(w * h) as usize]
            .iter()
            .map(|&v| v as f32)
            .collect(),
    )
}

/// BT.601 full-range YUV 4:2:0 to RGBA8, for the colour kernel on real skin tones.
fn rgba_of(w: u32, h: u32, frame: &[u8]) -> Vec<u8> {
    let (cw, ch) = (w.div_ceil(2) as usize, h.div_ceil(2) as usize);
    let (yp, rest) = frame.split_at((w * h) as usize);
    let (up, vp) = rest.split_at(cw * ch);
    let mut out = Vec::with_capacity((w * h * 4) as usize);
    for y in 0..h as usize {
        for x in 0..w as usize {
            let c = (y / 2) * cw + x / 2;
            let (l, u, v) = (
                yp[y * w as usize + x] as f32,
                up[c] as f32 - 128.0,
                vp[c] as f32 - 128.0,
            );
            let px = [
                l + 1.402 * v,
                l - 0.344136 * u - 0.714136 * v,
                l + 1.772 * u,
            ];
            out.extend(px.map(|c| c.round().clamp(0.0, 255.0) as u8));
            out.push(255);
        }
    }
    out
}

fn real_frames(count: usize) -> Option<(u32, u32, Vec<Vec<u8>>)> {
    let Some(dir) = data_dir() else {
        require::missing("../shared/data is absent: the real-frame cases");
        return None;
    };
    y4m_frames(&dir.join("foreman_cif.y4m"), count)
}

// ---------------------------------------------------------------------------------------------
// Context

#[test]
fn hardware_context_never_panics() {
    match GpuContext::new(false) {
        Ok(ctx) => println!("hardware adapter:\n{}", ctx.describe()),
        Err(e) => println!("no hardware adapter: {e}"),
    }
}

#[test]
fn software_context_is_lavapipe() {
    let Some(k) = gpu() else { return };
    let d = k.context().describe();
    assert!(d.to_lowercase().contains("llvmpipe"), "{d}");
    assert!(d.contains("max_storage_buffer_binding_size"), "{d}");
    assert!(k.name().starts_with("gpu:"), "{}", k.name());
}

// ---------------------------------------------------------------------------------------------
// Kernels

fn check_color(k: &GpuKernels, what: &str, rgba: &[u8], w: u32, h: u32) -> [f32; 5] {
    let g = k.color_planes(rgba, w, h);
    let c = CpuKernels.color_planes(rgba, w, h);
    let pairs = |p: &ColorPlanes| {
        [
            p.y.clone(),
            p.u.clone(),
            p.v.clone(),
            p.hue.clone(),
            p.sat.clone(),
        ]
    };
    let names = ["y", "u", "v", "hue", "sat"];
    let tols = [0.255, 0.255, 0.255, 1e-3, 1e-3];
    let mut maxes = [0.0; 5];
    for (i, (gp, cp)) in pairs(&g).iter().zip(pairs(&c).iter()).enumerate() {
        maxes[i] = assert_close(&format!("color {what} {}", names[i]), gp, cp, tols[i]);
    }
    maxes
}

#[test]
fn color_planes_match() {
    let Some(k) = gpu() else { return };
    let mut rng = Rng(1);
    let mut worst = [0.0f32; 5];
    let mut fold = |m: [f32; 5]| worst.iter_mut().zip(m).for_each(|(a, b)| *a = a.max(b));
    for (w, h) in ODD_SIZES {
        let rgba: Vec<u8> = (0..w * h * 4).map(|_| rng.byte()).collect();
        fold(check_color(k, &format!("random {w}x{h}"), &rgba, w, h));
    }
    // Every 8-bit grey plus a coarse sweep of the RGB cube: all hue branches and ties.
    let mut cube = Vec::new();
    for r in (0..=255u32).step_by(15) {
        for g in (0..=255u32).step_by(15) {
            for b in (0..=255u32).step_by(15) {
                cube.extend([r as u8, g as u8, b as u8, 0]);
            }
        }
    }
    for v in 0..=255u8 {
        cube.extend([v, v, v, 255, v, v, 0, 1, v, 0, v, 2]);
    }
    let n = (cube.len() / 4) as u32;
    fold(check_color(k, "cube", &cube, n, 1));
    for v in [0u8, 128, 255] {
        fold(check_color(k, "constant", &vec![v; 37 * 23 * 4], 37, 23));
    }
    // Extra trailing bytes are ignored by the contract.
    fold(check_color(k, "trailing", &[10, 200, 30, 0, 99, 98], 1, 1));
    if let Some((w, h, frames)) = real_frames(1) {
        fold(check_color(k, "foreman", &rgba_of(w, h, &frames[0]), w, h));
    }
    let rgba: Vec<u8> = (0..1280 * 720 * 4).map(|_| rng.byte()).collect();
    fold(check_color(k, "1280x720", &rgba, 1280, 720));
    assert_no_fallback(k);
    println!(
        "color: max |gpu - cpu| y {:.2e} u {:.2e} v {:.2e} hue {:.2e} sat {:.2e}",
        worst[0], worst[1], worst[2], worst[3], worst[4]
    );
}

#[test]
fn gaussian_blur_matches() {
    let Some(k) = gpu() else { return };
    let mut rng = Rng(2);
    let mut planes = random_planes(&mut rng);
    planes.push((
        "constant".into(),
        Plane::from_vec(37, 23, vec![77.25; 37 * 23]),
    ));
    if let Some((w, h, frames)) = real_frames(1) {
        planes.push(("foreman".into(), luma(w, h, &frames[0])));
    }
    let mut worst = 0.0f32;
    for (name, p) in &planes {
        for sigma in [-1.0, 0.0, 0.4, 1.0, 2.3, 7.0] {
            let g = k.gaussian_blur(p, sigma);
            let c = CpuKernels.gaussian_blur(p, sigma);
            worst = worst.max(assert_close(
                &format!("gaussian {name} sigma {sigma}"),
                &g,
                &c,
                0.255,
            ));
        }
    }
    assert_no_fallback(k);
    println!("gaussian: max |gpu - cpu| {worst:.2e} (0..255 scale)");
}

/// One random 0..255 plane of each of the odd sizes.
fn random_planes(rng: &mut Rng) -> Vec<(String, Plane)> {
    ODD_SIZES
        .iter()
        .map(|&(w, h)| (format!("random {w}x{h}"), random_plane(rng, w, h, 255.0)))
        .collect()
}

#[test]
fn sobel_magnitude_matches() {
    let Some(k) = gpu() else { return };
    let mut rng = Rng(3);
    let mut planes = random_planes(&mut rng);
    planes.push(("smooth".into(), smooth_plane(&mut rng, 97, 61)));
    planes.push((
        "constant".into(),
        Plane::from_vec(37, 23, vec![5.0; 37 * 23]),
    ));
    let mut step = Plane::new(37, 23);
    step.data
        .iter_mut()
        .enumerate()
        .for_each(|(i, v)| *v = if i % 37 > 18 { 200.0 } else { 10.0 });
    planes.push(("step".into(), step));
    if let Some((w, h, frames)) = real_frames(1) {
        planes.push(("foreman".into(), luma(w, h, &frames[0])));
    }
    let mut worst = 0.0f32;
    for (name, p) in &planes {
        let g = k.sobel_magnitude(p);
        let c = CpuKernels.sobel_magnitude(p);
        worst = worst.max(assert_close(&format!("sobel {name}"), &g, &c, 1e-3));
    }
    let flat = k.sobel_magnitude(&Plane::from_vec(5, 4, vec![3.0; 20]));
    assert!(
        flat.data.iter().all(|&v| v == 0.0),
        "a flat image has zero gradient"
    );
    assert_no_fallback(k);
    println!("sobel: max |gpu - cpu| {worst:.2e} (0..1 scale)");
}

#[test]
fn morphology_matches_exactly() {
    let Some(k) = gpu() else { return };
    let mut rng = Rng(4);
    let mut masks: Vec<(String, Mask)> = Vec::new();
    for (w, h) in ODD_SIZES {
        for d in [0.3, 0.9] {
            masks.push((
                format!("random {w}x{h} d{d}"),
                random_mask(&mut rng, w, h, d),
            ));
        }
    }
    masks.push(("zeros".into(), filled_mask(37, 23, 0)));
    masks.push(("ones".into(), filled_mask(37, 23, 1)));
    // Nonzero bytes other than 1 count as 1.
    masks.push((
        "bytes".into(),
        Mask {
            width: 5,
            height: 3,
            data: (0..15).map(|i| (i * 37 % 5) as u8).collect(),
        },
    ));
    let mut cases = 0;
    for (name, m) in &masks {
        for n in [0, 1, 2, 3, 5, 9, 31, u32::MAX] {
            let what = |op: &str| format!("{op} {name} n{n}");
            assert_mask_eq(&what("erode"), &k.erode(m, n), &CpuKernels.erode(m, n));
            assert_mask_eq(&what("dilate"), &k.dilate(m, n), &CpuKernels.dilate(m, n));
            assert_mask_eq(&what("open"), &k.open(m, n), &CpuKernels.open(m, n));
            assert_mask_eq(&what("close"), &k.close(m, n), &CpuKernels.close(m, n));
            cases += 4;
        }
    }
    let ones = filled_mask(37, 23, 1);
    assert_eq!(
        k.erode(&ones, 9),
        ones,
        "clipped window: all ones stay all ones"
    );
    assert_no_fallback(k);
    println!("morphology: {cases} cases bit-exact");
}

#[test]
fn median_matches_exactly() {
    let Some(k) = gpu() else { return };
    let mut rng = Rng(5);
    let mut planes = random_planes(&mut rng);
    // Few distinct values: ties everywhere; signed zeros and negatives for the sort order.
    let q: Vec<f32> = (0..37 * 23)
        .map(|i| [-0.0, 0.0, -3.5, 2.0, 2.0][(rng.next() % 5) as usize] + (i % 2) as f32)
        .collect();
    planes.push(("ties".into(), Plane::from_vec(37, 23, q)));
    planes.push((
        "constant".into(),
        Plane::from_vec(37, 23, vec![9.0; 37 * 23]),
    ));
    if let Some((w, h, frames)) = real_frames(1) {
        planes.push(("foreman".into(), luma(w, h, &frames[0])));
    }
    for (name, p) in &planes {
        for n in [0, 1, 2, 3, 4, 5, 7, 9] {
            assert_bits_eq(
                &format!("median {name} n{n}"),
                &k.median(p, n),
                &CpuKernels.median(p, n),
            );
        }
    }
    assert_no_fallback(k);
    println!(
        "median: bit-exact on {} planes x 8 window sizes",
        planes.len()
    );
}

fn check_diff(
    k: &GpuKernels,
    what: &str,
    prev: &Plane,
    cur: &Plane,
    cam: &CameraMotion,
    t: f32,
) -> (usize, usize) {
    let g = k.frame_difference(prev, cur, cam, t);
    let c = CpuKernels.frame_difference(prev, cur, cam, t);
    assert_eq!((g.width, g.height), (c.width, c.height), "{what}: size");
    let bad = mismatches(what, c.width, &g.data, &c.data, |a, b| a == b);
    let allowed = c.data.len() / 1000;
    assert!(
        bad <= allowed,
        "{what}: {bad} differing pixels, allowed {allowed} (0.1 %)"
    );
    (bad, c.data.len())
}

#[test]
fn frame_difference_matches() {
    let Some(k) = gpu() else { return };
    let mut rng = Rng(6);
    let (w, h) = (97, 61);
    let mut pairs = vec![
        (
            "smooth".to_string(),
            smooth_plane(&mut rng, w, h),
            smooth_plane(&mut rng, w, h),
        ),
        (
            "random".to_string(),
            random_plane(&mut rng, 37, 23, 255.0),
            random_plane(&mut rng, 37, 23, 255.0),
        ),
        (
            "1x1".to_string(),
            Plane::from_vec(1, 1, vec![3.0]),
            Plane::from_vec(1, 1, vec![30.0]),
        ),
        (
            "constant".to_string(),
            Plane::from_vec(37, 23, vec![8.0; 851]),
            Plane::from_vec(37, 23, vec![8.0; 851]),
        ),
        // Different sizes: prev is sampled in its own bounds.
        (
            "sizes".to_string(),
            smooth_plane(&mut rng, 50, 40),
            smooth_plane(&mut rng, 37, 23),
        ),
    ];
    if let Some((fw, fh, frames)) = real_frames(2) {
        pairs.push((
            "foreman".into(),
            luma(fw, fh, &frames[0]),
            luma(fw, fh, &frames[1]),
        ));
    }
    let (mut bad, mut total) = (0, 0);
    for (name, prev, cur) in &pairs {
        let (cx, cy) = (cur.width as f32 / 2.0, cur.height as f32 / 2.0);
        let cams = [
            CameraMotion::default(),
            CameraMotion {
                f: 300.0,
                theta: 0.1,
                alpha: 0.01,
                gamma: -0.005,
                cx,
                cy,
            },
            CameraMotion {
                f: 150.0,
                theta: -0.3,
                alpha: -0.04,
                gamma: 0.03,
                cx: cx + 3.3,
                cy: cy - 1.7,
            },
            // Large rotation: many sources leave the view, some go behind the camera.
            CameraMotion {
                f: 20.0,
                theta: 0.0,
                alpha: 0.9,
                gamma: 0.7,
                cx,
                cy,
            },
            CameraMotion {
                f: 300.0,
                theta: 0.2,
                alpha: 0.0,
                gamma: 0.0,
                cx,
                cy,
            },
        ];
        for (ci, cam) in cams.iter().enumerate() {
            for t in [0.0, 4.0, 25.0] {
                let (b, n) = check_diff(k, &format!("diff {name} cam{ci} t{t}"), prev, cur, cam, t);
                bad += b;
                total += n;
            }
        }
    }
    assert_no_fallback(k);
    println!(
        "frame_difference: {bad} of {total} pixels differ ({:.4} %)",
        100.0 * bad as f64 / total as f64
    );
}

#[test]
fn integral_projections_match() {
    let Some(k) = gpu() else { return };
    let mut rng = Rng(7);
    let mut planes = vec![
        random_plane(&mut rng, 37, 23, 255.0),
        random_plane(&mut rng, 1, 1, 255.0),
    ];
    planes.push(Plane::from_vec(37, 23, vec![1.0 / 3.0; 851]));
    planes.push(random_plane(&mut rng, 1280, 720, 255.0));
    if let Some((w, h, frames)) = real_frames(1) {
        planes.push(luma(w, h, &frames[0]));
    }
    let mut worst = 0.0f64;
    for p in &planes {
        let (w, h) = (p.width as i32, p.height as i32);
        let windows = [
            Rect::new(0, 0, w - 1, h - 1),
            Rect::new(3, 2, w / 2, h / 2),
            Rect::new(-10, -5, 5, 4),
            Rect::new(w - 3, h - 2, w + 20, h + 20),
            Rect::new(5, 5, 4, 9),
            Rect::new(w + 1, 0, w + 5, 3),
            Rect::new(0, 0, 0, 0),
        ];
        for r in windows {
            let what = format!("projections {}x{} {:?}", p.width, p.height, r.to_array());
            let (gr, gc) = k.integral_projections(p, r);
            let (cr, cc) = CpuKernels.integral_projections(p, r);
            for (name, g, c) in [("rows", &gr, &cr), ("cols", &gc, &cc)] {
                let ok = |g: f32, c: f32| (g - c).abs() as f64 <= 1e-4 * (c.abs() as f64).max(1.0);
                assert_eq!(
                    mismatches(&format!("{what} {name}"), 1, g, c, ok),
                    0,
                    "{what} {name}"
                );
                for (a, b) in g.iter().zip(c.iter()) {
                    worst = worst.max((a - b).abs() as f64 / (b.abs() as f64).max(1.0));
                }
            }
        }
    }
    assert_no_fallback(k);
    println!("projections: max relative diff {worst:.2e}");
}

#[test]
fn grow_mask_matches_exactly() {
    let Some(k) = gpu() else { return };
    let mut rng = Rng(8);
    let mut images: Vec<(String, u32, u32, Vec<u8>)> = ODD_SIZES
        .iter()
        .map(|&(w, h)| {
            (
                format!("random {w}x{h}"),
                w,
                h,
                (0..w * h * 4).map(|_| rng.byte()).collect(),
            )
        })
        .collect();
    if let Some((w, h, frames)) = real_frames(1) {
        images.push(("foreman".into(), w, h, rgba_of(w, h, &frames[0])));
    }
    let mut cases = 0;
    for (name, w, h, rgba) in &images {
        let planes = CpuKernels.color_planes(rgba, *w, *h);
        let mid = ((h / 2) * w + w / 2) as usize;
        let seed = [planes.y.data[mid], planes.u.data[mid], planes.v.data[mid]];
        let rois = [
            None,
            Some(random_mask(&mut rng, *w, *h, 0.5)),
            Some(filled_mask(*w, *h, 0)),
            Some(filled_mask(*w, *h, 1)),
            // Mismatched ROI (too short): missing pixels count as 0, as in the twin.
            Some(Mask {
                width: *w,
                height: 1,
                data: vec![1; *w as usize],
            }),
        ];
        for roi in &rois {
            if roi.as_ref().is_some_and(|r| r.height != *h) && cfg!(debug_assertions) {
                // The twin debug-asserts on a mismatched ROI; only release builds compare it.
                continue;
            }
            for threshold in [0.0, 10.0, 40.0, 1000.0] {
                for weights in [[0.25, 1.0, 1.0], [1.0, 0.0, 2.0]] {
                    let params = GrowParams {
                        seed,
                        weights,
                        threshold,
                    };
                    let g = k.grow_mask(&planes, &params, roi.as_ref());
                    let c = CpuKernels.grow_mask(&planes, &params, roi.as_ref());
                    assert_mask_eq(
                        &format!("grow {name} t{threshold} roi {}", roi.is_some()),
                        &g,
                        &c,
                    );
                    cases += 1;
                }
            }
        }
    }
    assert_no_fallback(k);
    println!("grow_mask: {cases} cases bit-exact");
}

fn check_ccl(k: &GpuKernels, what: &str, m: &Mask, eight: bool) -> usize {
    let g: Components = k.label_components(m, eight);
    let c: Components = CpuKernels.label_components(m, eight);
    let what = format!("ccl {what} eight={eight}");
    assert_eq!((g.width, g.height), (c.width, c.height), "{what}: size");
    assert_eq!(
        mismatches(
            &format!("{what} labels"),
            m.width,
            &g.labels,
            &c.labels,
            |a, b| a == b
        ),
        0,
        "{what}"
    );
    assert_eq!(g.blobs.len(), c.blobs.len(), "{what}: blob count");
    for (gb, cb) in g.blobs.iter().zip(&c.blobs) {
        assert_eq!(
            (gb.label, gb.area, gb.bbox),
            (cb.label, cb.area, cb.bbox),
            "{what}: blob"
        );
        assert!(
            (gb.cx - cb.cx).abs() <= 1e-3 && (gb.cy - cb.cy).abs() <= 1e-3,
            "{what}: centroid {gb:?} vs {cb:?}"
        );
    }
    c.blobs.len()
}

#[test]
fn label_components_match_exactly() {
    let Some(k) = gpu() else { return };
    let mut rng = Rng(9);
    let mut masks: Vec<(String, Mask)> = Vec::new();
    for (w, h) in ODD_SIZES {
        for d in [0.1, 0.45, 0.6, 0.9] {
            masks.push((
                format!("random {w}x{h} d{d}"),
                random_mask(&mut rng, w, h, d),
            ));
        }
    }
    masks.push(("zeros".into(), filled_mask(37, 23, 0)));
    masks.push(("ones".into(), filled_mask(37, 23, 1)));
    masks.push(("1x1 zero".into(), filled_mask(1, 1, 0)));
    masks.push(("1x1 one".into(), filled_mask(1, 1, 7)));
    let checker = Mask {
        width: 37,
        height: 23,
        data: (0..37 * 23)
            .map(|i| ((i % 37 + i / 37) % 2) as u8)
            .collect(),
    };
    masks.push(("checkerboard".into(), checker));
    masks.push(("serpentine".into(), serpentine(64, 64)));
    if let Some((w, h, frames)) = real_frames(1) {
        masks.push((
            "foreman luma>128".into(),
            threshold_mask(&luma(w, h, &frames[0]), 128.0),
        ));
    }
    masks.push((
        "random 1280x720".into(),
        random_mask(&mut rng, 1280, 720, 0.55),
    ));
    let mut blobs = 0;
    for (name, m) in &masks {
        for eight in [false, true] {
            blobs += check_ccl(k, name, m, eight);
        }
    }
    assert_no_fallback(k);
    println!(
        "label_components: {} masks x 2 connectivities, {blobs} blobs, labels exact",
        masks.len()
    );
}

#[test]
fn oversized_frame_falls_back_to_cpu() {
    if gpu().is_none() {
        return;
    }
    // Own device, so the fallback this test provokes does not show in the other tests' counts.
    let ctx = Arc::new(GpuContext::new(true).expect("lavapipe opened once already"));
    let limit = ctx.limits.max_storage_buffer_binding_size;
    if limit > 256 << 20 {
        println!("note: storage bindings up to {limit} B, no cheap oversized case");
        return;
    }
    let k = GpuKernels::new(ctx).expect("pipelines");
    // CCL keeps 9 words of statistics a pixel: the first kernel to exceed the binding limit.
    let n = limit / 36 + 1;
    let (w, h) = (2048u32, n.div_ceil(2048) as u32);
    let mut m = filled_mask(w, h, 0);
    m.set(7, 3, true);
    let got = k.label_components(&m, true);
    assert_eq!(got, CpuKernels.label_components(&m, true));
    assert_eq!(
        k.fallback_count(),
        1,
        "the oversized call went to the CPU twin"
    );
    // Small frames still run on the GPU afterwards.
    let small = filled_mask(5, 5, 1);
    assert_eq!(
        k.label_components(&small, false),
        CpuKernels.label_components(&small, false)
    );
    assert_eq!(k.fallback_count(), 1);
    println!("oversized {w}x{h}: CPU fallback, result equal");
}

#[test]
fn hough_circles_match() {
    use facecall::gpu::HoughRadii;
    let Some(k) = gpu() else { return };
    let mut rng = Rng(21);
    // A dark disc on a textured background, plus pure noise and a real frame.
    let mut planes = vec![Plane::from_vec(
        96,
        80,
        (0..96 * 80)
            .map(|i| {
                let (x, y) = ((i % 96) as f32, (i / 96) as f32);
                let d = ((x - 40.3).powi(2) + (y - 37.6).powi(2)).sqrt();
                (if d < 9.0 { 40.0 } else { 190.0 }) + 10.0 * rng.unit()
            })
            .collect(),
    )];
    planes.push(random_plane(&mut rng, 61, 47, 255.0));
    let radii = HoughRadii {
        r_min: 4.0,
        r_step: 0.75,
        count: 12,
    };
    for p in &planes {
        let (w, h) = (p.width as i32, p.height as i32);
        for r in [
            Rect::new(0, 0, w - 1, h - 1),
            Rect::new(5, 3, w / 2 + 7, h / 2 + 4),
        ] {
            let g = k.hough_circles(p, r, radii, 60.0);
            let c = CpuKernels.hough_circles(p, r, radii, 60.0);
            assert_eq!(g.len(), c.len());
            // Integer atomics: equal except where a centre rounds on an exact half pixel
            // (FMA contraction may differ); allow 0.5 % of the votes.
            let total: u64 = c.iter().map(|&v| v as u64).sum();
            let diff: u64 = g
                .iter()
                .zip(&c)
                .map(|(&a, &b)| (a as i64 - b as i64).unsigned_abs())
                .sum();
            assert!(
                diff as f64 <= 0.005 * total as f64 + 2.0,
                "hough {}x{} {:?}: {diff} of {total} votes differ",
                p.width,
                p.height,
                r.to_array()
            );
            let argmax = |a: &[u32]| a.iter().enumerate().max_by_key(|(_, &v)| v).map(|(i, _)| i);
            if c.iter().any(|&v| v > 0)
                && c.iter()
                    .filter(|&&v| v == *c.iter().max().unwrap_or(&0))
                    .count()
                    == 1
            {
                assert_eq!(argmax(&g), argmax(&c), "hough peak moved");
            }
        }
    }
    assert_no_fallback(k);
}

#[test]
fn score_probes_match() {
    use facecall::gpu::{FieldStack, ProbeBatch};
    let Some(k) = gpu() else { return };
    let mut rng = Rng(22);
    let layers: Vec<Plane> = (0..4).map(|_| smooth_plane(&mut rng, 83, 61)).collect();
    let refs: Vec<&Plane> = layers.iter().collect();
    let fields = FieldStack::from_planes(&refs).expect("same sizes");
    // 300 candidates of 0..400 probes over 7 slots, some outside the image (clamped), some
    // naming a missing layer or slot (skipped), one candidate empty.
    let mut batch = ProbeBatch::new(7);
    for c in 0..300 {
        let n = if c == 17 {
            0
        } else {
            (rng.unit() * 400.0) as usize
        };
        for _ in 0..n {
            let x = rng.unit() * 95.0 - 6.0;
            let y = rng.unit() * 73.0 - 6.0;
            let layer = (rng.unit() * 4.2) as u32;
            let slot = (rng.unit() * 7.0) as u32;
            batch.push(x, y, layer, slot);
        }
        batch.end_candidate();
    }
    let g = k.score_probes(&fields, &batch);
    let c = CpuKernels.score_probes(&fields, &batch);
    assert_eq!(g.len(), 300 * 7);
    assert_eq!(g.len(), c.len());
    let mut worst = 0.0f32;
    for (i, (a, b)) in g.iter().zip(&c).enumerate() {
        assert_eq!(a.n, b.n, "count of candidate {} slot {}", i / 7, i % 7);
        for (x, y) in [(a.sum, b.sum), (a.sum_sq, b.sum_sq)] {
            let rel = (x - y).abs() / y.abs().max(1.0);
            worst = worst.max(rel);
            assert!(
                rel <= 1e-4,
                "candidate {} slot {}: {x} vs {y}",
                i / 7,
                i % 7
            );
        }
    }
    assert_no_fallback(k);
    println!("score_probes: max relative diff {worst:.2e}");
}

// ---------------------------------------------------------------------------------------------
// Spring mesh (thesis §4.3): relax.wgsl against gpu/cpu/relax.rs

/// The generic face mesh at ~180 px across over a smooth random image, its fixed nodes (feature
/// contours, outline) pushed by up to 3 px, the free ones at the pose's positions.
fn spring_case(rng: &mut Rng) -> (facecall::gpu::SpringMesh, Vec<u32>) {
    use facecall::model::adapt::{Adapter, EomOrder, Pose};
    use facecall::model::FaceModel;
    let model = FaceModel::generic();
    let colours = model.mesh.colouring();
    let adapter = Adapter::new(model, EomOrder::Coloured);
    let pose = Pose {
        angle: 0.05,
        sx: 12.0,
        sy: 12.5,
        sz: 12.2,
        tx: 200.0,
        ty: 140.0,
        centre: [0.0, 2.6, 0.0],
    };
    let global: Vec<glam::Vec2> = adapter
        .model
        .positions
        .iter()
        .map(|&p| pose.project(p).truncate())
        .collect();
    let fixed = adapter.fixed().to_vec();
    let start: Vec<glam::Vec2> = global
        .iter()
        .zip(&fixed)
        .map(|(p, &f)| {
            if f {
                *p + glam::Vec2::new(rng.unit() - 0.5, rng.unit() - 0.5) * 6.0
            } else {
                *p
            }
        })
        .collect();
    let luma = smooth_plane(rng, 400, 300);
    let mesh = adapter
        .spring_mesh(&CpuKernels, &luma, &pose, &global, &start, &fixed)
        .expect("mesh inside the image");
    (mesh, colours)
}

#[test]
fn relax_dm_matches() {
    let Some(g) = gpu() else { return };
    let mut rng = Rng(0x5eed_0042);
    let (mesh, _) = spring_case(&mut rng);
    for threshold in [60.0, 0.5] {
        let p = facecall::gpu::DmParams {
            v_threshold: threshold,
            a_threshold: threshold,
            ..facecall::model::adapt::DM
        };
        let cpu = CpuKernels.relax_dm(&mesh, &p);
        let gpu = g.relax_dm(&mesh, &p);
        assert_no_fallback(g);
        let worst = cpu
            .positions
            .iter()
            .zip(&gpu.positions)
            .map(|(a, b)| (a[0] - b[0]).abs().max((a[1] - b[1]).abs()))
            .fold(0f32, f32::max);
        println!(
            "DM threshold {threshold}: cpu {} steps, gpu {} steps, max diff {worst:.2e} px",
            cpu.iterations, gpu.iterations
        );
        assert!(cpu.iterations.abs_diff(gpu.iterations) <= 1, "steps differ");
        assert!(worst < 1e-2, "DM positions differ by {worst} px");
    }
}

#[test]
fn relax_eom_matches_and_both_orders_lower_the_energy() {
    use facecall::gpu::cpu::relax::total_energy;
    use facecall::model::adapt::{colour_sets, eom, EOM};
    let Some(g) = gpu() else { return };
    let mut rng = Rng(0x5eed_0043);
    let (mesh, colours) = spring_case(&mut rng);
    let start = CpuKernels
        .relax_dm(&mesh, &facecall::model::adapt::DM)
        .positions;
    let sets = colour_sets(&colours, &mesh.fixed);
    let cpu = CpuKernels.relax_eom(&mesh, &start, &sets, &EOM);
    let gpu = g.relax_eom(&mesh, &start, &sets, &EOM);
    assert_no_fallback(g);
    let seq = eom::sequential(&mesh, &start, &EOM);
    let e = |p: &[[f32; 2]]| total_energy(&mesh, p, EOM.k1, EOM.k2);
    let (e0, ec, eg, es) = (
        e(&start),
        e(&cpu.positions),
        e(&gpu.positions),
        e(&seq.positions),
    );
    let close = cpu
        .positions
        .iter()
        .zip(&gpu.positions)
        .filter(|(a, b)| (a[0] - b[0]).abs().max((a[1] - b[1]).abs()) < 0.05)
        .count();
    println!(
        "EOM energy: start {e0:.1}, coloured cpu {ec:.1} ({} sweeps), gpu {eg:.1} ({} sweeps), sequential {es:.1} ({} moves); {close}/{} nodes within 0.05 px",
        cpu.iterations,
        gpu.iterations,
        seq.moves,
        mesh.len()
    );
    assert!(
        ec < e0 && eg < e0 && es < e0,
        "every order lowers the energy"
    );
    // The parallel order converges to the sequential order's energy (or lower), within 2 %.
    assert!(eg <= es * 1.02, "coloured GPU {eg} vs sequential {es}");
    assert!(
        (eg - ec).abs() <= 0.01 * ec,
        "GPU {eg} vs its CPU twin {ec}"
    );
    assert!(
        close * 100 >= mesh.len() * 99,
        "GPU and CPU twin positions differ"
    );
}

// ---------------------------------------------------------------------------------------------
// Textures (thesis §5.3, §5.5): warp.wgsl and blend.wgsl against gpu/cpu/texture.rs

/// A gradient plus noise in every channel, random alpha.
fn textured_rgba(rng: &mut Rng, w: u32, h: u32) -> Vec<u8> {
    let mut out = Vec::with_capacity((w * h * 4) as usize);
    for y in 0..h {
        for x in 0..w {
            let (fx, fy) = (x as f32 / w as f32, y as f32 / h as f32);
            for base in [200.0 * fx + 20.0, 230.0 * fy, 120.0 * (fx + fy)] {
                out.push((base + 35.0 * rng.unit()).clamp(0.0, 255.0) as u8);
            }
            out.push(rng.byte());
        }
    }
    out
}

#[test]
fn warp_texture_matches() {
    use facecall::gpu::kernels::WarpSample;
    let Some(k) = gpu() else { return };
    let mut rng = Rng(0x7e47);
    let (w, h) = (97u32, 61u32);
    let frame = textured_rgba(&mut rng, w, h);
    // Vertices partly outside the frame (clamp-to-edge), samples naming out-of-range vertices
    // (blank) and weights outside [0, 1] (the extended affine map).
    let vertices: Vec<[f32; 2]> = (0..40)
        .map(|_| [rng.unit() * 117.0 - 10.0, rng.unit() * 81.0 - 10.0])
        .collect();
    let samples: Vec<WarpSample> = (0..5000)
        .map(|_| {
            let v = [0; 3].map(|_: u32| (rng.unit() * 43.0) as u32);
            let w0 = rng.unit() * 2.0 - 0.5;
            let w1 = rng.unit() * 2.0 - 0.5;
            WarpSample {
                v,
                w: [w0, w1, 1.0 - w0 - w1 + (rng.unit() - 0.5) * 0.2],
            }
        })
        .collect();
    let blanks = samples
        .iter()
        .filter(|s| s.v.iter().any(|&v| v >= 40))
        .count();
    assert!(
        blanks > 100 && blanks < 2000,
        "{blanks} out-of-range samples"
    );
    let mut worst = 0.0f32;
    for (what, verts, table) in [
        ("random", &vertices[..], &samples[..]),
        ("one sample", &vertices[..], &samples[..1]),
        ("no vertices", &[][..], &samples[..100]),
    ] {
        let g = k.warp_texture(&frame, w, h, verts, table);
        let c = CpuKernels.warp_texture(&frame, w, h, verts, table);
        assert_eq!(g.len(), table.len(), "{what}");
        let (gf, cf) = (g.concat(), c.concat());
        let bad = mismatches(what, 3, &gf, &cf, |a, b| (a - b).abs() <= 1e-2);
        assert_eq!(bad, 0, "warp {what}: {bad} values off by more than 1e-2");
        worst = worst.max(max_abs_diff(&gf, &cf));
    }
    assert_no_fallback(k);
    println!("warp_texture: max abs diff {worst:.2e}");
}

#[test]
fn blend_patches_matches() {
    use facecall::gpu::kernels::{BlendParams, Patch};
    let Some(k) = gpu() else { return };
    let mut rng = Rng(0xb1e4d);
    let (w, h) = (97u32, 61u32);
    let base = textured_rgba(&mut rng, w, h);
    let mut patch = |rect: [f32; 4], size: [u32; 2], texels: usize| Patch {
        rect,
        size,
        // Some texels beyond 0..255, so the clamp is exercised.
        rgb: (0..texels)
            .map(|i| {
                let t = i as f32 / texels as f32;
                [
                    280.0 * t - 10.0 + 20.0 * rng.unit(),
                    255.0 * (1.0 - t) + 10.0 * rng.unit(),
                    128.0 + 60.0 * rng.unit(),
                ]
            })
            .collect(),
    };
    let patches = vec![
        patch([10.3, 5.7, 60.2, 40.1], [30, 20], 600),
        // Overlaps the first; skipped for its texel count.
        patch([20.0, 10.0, 50.0, 50.0], [12, 12], 143),
        patch([40.5, 20.5, 90.5, 58.5], [25, 19], 475),
        // Crosses the image's corner.
        patch([-6.2, -4.9, 18.4, 14.6], [16, 12], 192),
    ];
    let modes = [
        ("gaussian+smooth", BlendParams::default()),
        (
            "gaussian",
            BlendParams {
                smooth_border: false,
                ..Default::default()
            },
        ),
        (
            "wide gaussian+smooth",
            BlendParams {
                sigma: 2.0,
                c: 0.1,
                band: 5.0,
                ..Default::default()
            },
        ),
        (
            "hard",
            BlendParams {
                gaussian: false,
                ..Default::default()
            },
        ),
        (
            "hard+spread",
            BlendParams {
                gaussian: false,
                smooth_border: false,
                spread: 3.0,
                ..Default::default()
            },
        ),
        ("seam (the codec's default)", BlendParams::seam()),
        (
            "gaussian+smooth+spread",
            BlendParams {
                spread: 1.5,
                ..Default::default()
            },
        ),
    ];
    let mut worst = 0u8;
    // Also one small patch inside the frame: the GPU then runs over its reach box only.
    let small = vec![patch([30.6, 22.3, 47.9, 36.1], [10, 8], 80)];
    let cases = modes
        .iter()
        .map(|(what, p)| (what.to_string(), p, &patches))
        .chain(
            modes
                .iter()
                .map(|(what, p)| (format!("{what}, small patch"), p, &small)),
        );
    for (what, params, patches) in cases {
        let what = what.as_str();
        let g = k.blend_patches(&base, w, h, patches, params);
        let c = CpuKernels.blend_patches(&base, w, h, patches, params);
        assert_eq!(g.len(), c.len(), "{what}");
        let alpha_same = g.iter().zip(&c).step_by(4).all(|(a, b)| a == b);
        assert!(alpha_same, "{what}: alpha changed");
        let off = mismatches(what, w * 4, &g, &c, |a, b| a == b);
        let far = mismatches(what, w * 4, &g, &c, |a, b| a.abs_diff(b) <= 1);
        let m = g
            .iter()
            .zip(&c)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap_or(0);
        worst = worst.max(m);
        println!("blend {what}: {off} of {} bytes differ, max {m}", g.len());
        assert_eq!(far, 0, "{what}: values off by more than one level");
        assert!(off * 1000 <= g.len(), "{what}: {off} bytes differ");
        // The patches did change the image.
        assert!(g != base, "{what}: nothing blended");
    }
    // The bad patch alone: nothing to blend, the base comes back.
    let only_bad = &patches[1..2];
    assert_eq!(
        k.blend_patches(&base, w, h, only_bad, &BlendParams::default()),
        base
    );
    assert_no_fallback(k);
    println!("blend_patches: max diff {worst} level(s)");
}
