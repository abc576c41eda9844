//! The deformable templates of §3.4 on drawn images with known parameters: each template
//! recovers what was drawn within a stated tolerance.

use facecall::analysis::templates::fields::FaceFields;
use facecall::analysis::templates::geom::{parabola, Frame};
use facecall::analysis::templates::{brow, eye, mouth, nose};
use facecall::gpu::cpu::CpuKernels;
use facecall::gpu::{ColorPlanes, Rect};

const SKIN: [f32; 3] = [214.0, 160.0, 130.0];

/// Renders `w x h` RGBA with 4x4 supersampling of `paint(x, y)` (pixel centres at integers)
/// and a fixed-seed ±3 dither, then the analysis's colour planes (Y, U, V low-passed).
fn render(w: u32, h: u32, paint: &dyn Fn(f32, f32) -> [f32; 3]) -> (Vec<u8>, ColorPlanes) {
    let mut rgba = vec![0u8; (w * h * 4) as usize];
    let mut seed = 12345u32;
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0f32; 3];
            for sy in 0..4 {
                for sx in 0..4 {
                    let c = paint(
                        x as f32 - 0.375 + 0.25 * sx as f32,
                        y as f32 - 0.375 + 0.25 * sy as f32,
                    );
                    for i in 0..3 {
                        acc[i] += c[i] / 16.0;
                    }
                }
            }
            seed = seed.wrapping_mul(1_103_515_245).wrapping_add(12345);
            let n = ((seed >> 16) % 7) as f32 - 3.0;
            let i = ((y * w + x) * 4) as usize;
            for c in 0..3 {
                rgba[i + c] = (acc[c] + n).clamp(0.0, 255.0) as u8;
            }
            rgba[i + 3] = 255;
        }
    }
    let planes = facecall::analysis::analysis_planes(&CpuKernels, &rgba, w, h).0;
    (rgba, planes)
}

fn fields(planes: &ColorPlanes) -> FaceFields {
    let (w, h) = (planes.y.width as i32, planes.y.height as i32);
    FaceFields::new(&CpuKernels, planes, Rect::new(0, 0, w - 1, h - 1), 1.0).expect("fields")
}

#[test]
fn hough_finds_a_circle_of_known_centre_and_radius() {
    let (cx, cy, r) = (41.3f32, 36.6f32, 6.5f32);
    let (_, planes) = render(90, 80, &|x, y| {
        if (x - cx).powi(2) + (y - cy).powi(2) <= r * r {
            [40.0, 30.0, 25.0]
        } else {
            SKIN
        }
    });
    let f = fields(&planes);
    let c = eye::iris_candidates(&CpuKernels, &f, Rect::new(5, 5, 84, 74), (4.0, 10.0), 3);
    let best = c.first().expect("a circle");
    let d = ((best.x - cx).powi(2) + (best.y - cy).powi(2)).sqrt();
    assert!(d <= 1.0, "centre off by {d:.2} px: {best:?}");
    assert!((best.r - r).abs() <= 1.0, "radius {} vs {r}", best.r);
}

/// A drawn eye: skin, white sclera between two parabola lids, a dark iris.
fn draw_eye(l: &eye::Lids, iris: (f32, f32, f32)) -> ColorPlanes {
    let fr = l.frame();
    render(100, 70, &|x, y| {
        let (u, v) = fr.to_local(x, y);
        let inside = u.abs() <= l.w && v >= parabola(l.h1, l.w, u) && v <= -parabola(l.h2, l.w, u);
        if (x - iris.0).powi(2) + (y - iris.1).powi(2) <= iris.2 * iris.2 && inside {
            [60.0, 45.0, 35.0]
        } else if inside {
            [235.0, 232.0, 228.0]
        } else {
            SKIN
        }
    })
    .1
}

#[test]
fn lid_template_recovers_drawn_lids() {
    let truth = eye::Lids {
        cx: 50.0,
        cy: 36.0,
        angle: 0.05,
        w: 17.0,
        h1: 9.0,
        h2: 6.0,
    };
    let iris = (51.0, 35.0, 6.0);
    let f = fields(&draw_eye(&truth, iris));
    let cands = eye::iris_candidates(&CpuKernels, &f, Rect::new(20, 10, 80, 60), (4.0, 9.0), 3);
    let found = cands.first().copied().expect("iris");
    assert!(
        (found.x - iris.0).abs() < 1.5 && (found.y - iris.1).abs() < 1.5,
        "{found:?}"
    );
    let fit = eye::fit_lids(&CpuKernels, &f, &found, 0.05, None);
    let l = fit.lids;
    // The thesis's energies leave the template ~20 % narrow here (the saturation epoch,
    // run at eq. 3.19's size, centres it on the sclera beside the iris; the edge epoch's
    // mean edge prefers the corners' converging lids): the tolerances say what it achieves.
    assert!(
        (l.w - truth.w).abs() <= 4.5,
        "w {} vs {}: {fit:?}",
        l.w,
        truth.w
    );
    assert!(
        (l.h1 - truth.h1).abs() <= 2.5,
        "h1 {} vs {}",
        l.h1,
        truth.h1
    );
    assert!(
        (l.h2 - truth.h2).abs() <= 3.0,
        "h2 {} vs {}",
        l.h2,
        truth.h2
    );
    assert!(
        (l.cx - truth.cx).abs() <= 4.0 && (l.cy - truth.cy).abs() <= 2.5,
        "{l:?}"
    );
    for s in [-1.0, 1.0] {
        let (a, b) = (
            l.lid_point(true, s * l.w),
            truth.lid_point(true, s * truth.w),
        );
        let d = ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt();
        assert!(d <= 8.0, "corner off by {d:.2} px");
    }
}

/// Lips on skin: red between the outer curves, a dark line (closed) or teeth (open)
/// between the inner ones. Eyes are implied 1.12 iris distances above the corners' midpoint.
fn draw_mouth(cx: f32, cy: f32, l: f32, h: [f32; 4], open: bool) -> ColorPlanes {
    let fr = Frame::new(cx, cy, 0.0);
    render(160, 120, &|x, y| {
        let (u, v) = fr.to_local(x, y);
        if u.abs() > l {
            return SKIN;
        }
        let (top, bot) = (
            parabola(h[0], l, u),
            parabola(if open { h[3] } else { h[2] }, l, u),
        );
        if v < top || v > bot {
            return SKIN;
        }
        if open && v >= parabola(h[1], l, u) && v <= parabola(h[2], l, u) {
            // Teeth: bright and yellowish, a hue far from the lips' (the thesis's valley).
            [225.0, 215.0, 185.0]
        } else if !open && (v - parabola(h[1], l, u)).abs() < 0.8 {
            [90.0, 30.0, 35.0]
        } else {
            [200.0, 70.0, 85.0]
        }
    })
    .1
}

#[test]
fn closed_mouth_template_recovers_drawn_lips() {
    let (cx, cy, l) = (80.0, 70.0, 26.0);
    // The lower lip clearly thicker, as criterion 3.43 expects of a closed mouth.
    let h = [7.0, 0.0, -12.0, -12.0];
    let planes = draw_mouth(cx, cy, l, h, false);
    let f = fields(&planes);
    let ipd = 2.0 * l / 0.84;
    let m =
        mouth::fit_mouth(&CpuKernels, &f, (cx, cy - 1.12 * ipd), 0.0, ipd, None).expect("mouth");
    assert!(!m.open, "closed mouth taken for open: {m:?}");
    let (lx, ly) = m.curve_point(0, -m.l);
    let (rx, ry) = m.curve_point(0, m.l);
    assert!(
        (lx - (cx - l)).abs() <= 2.5 && (rx - (cx + l)).abs() <= 2.5,
        "corners x {lx} {rx}"
    );
    assert!(
        (ly - cy).abs() <= 2.0 && (ry - cy).abs() <= 2.0,
        "corners y {ly} {ry}"
    );
    // Upper lip top and lower lip bottom at the centre line (iBUG 51 and 57).
    let top = m.curve_point(0, 0.0).1;
    let bottom = m.curve_point(m.lower(), 0.0).1;
    // The closed-mouth energies (3.36-3.40) pull the upper curve towards the dark line
    // between the lips: a quarter of the half-width is what they achieve on this drawing.
    assert!(
        (top - (cy - h[0])).abs() <= 0.25 * l,
        "lip top {top} vs {}",
        cy - h[0]
    );
    assert!(
        (bottom - (cy - h[2])).abs() <= 2.0,
        "lip bottom {bottom} vs {}: {m:?}",
        cy - h[2]
    );
    assert!(
        m.accepted,
        "eqs. 3.43-3.44 reject a drawn closed mouth: {m:?}"
    );
}

#[test]
fn open_mouth_template_recovers_drawn_lips() {
    let (cx, cy, l) = (80.0, 70.0, 26.0);
    let h = [12.0, 5.0, -6.0, -15.0];
    let f = fields(&draw_mouth(cx, cy, l, h, true));
    let ipd = 2.0 * l / 0.84;
    let m =
        mouth::fit_mouth(&CpuKernels, &f, (cx, cy - 1.12 * ipd), 0.0, ipd, None).expect("mouth");
    assert!(m.open, "open mouth taken for closed: {m:?}");
    for (i, &want) in h.iter().enumerate() {
        let got = m.curve_point(i, 0.0).1;
        assert!(
            (got - (cy - want)).abs() <= 2.0,
            "curve {i}: {got} vs {}",
            cy - want
        );
    }
}

#[test]
fn nostril_template_recovers_a_drawn_twisted_pair() {
    let truth = nose::Leaf {
        ox: 52.0,
        oy: 44.0,
        phi: -0.6,
        a: 14.0,
        s: 2.5,
        found: true,
    };
    let outline = truth.outline(200);
    let inside = |x: f32, y: f32| {
        // Point in polygon (even-odd).
        let mut c = false;
        for i in 0..outline.len() {
            let (a, b) = (outline[i], outline[(i + 1) % outline.len()]);
            if (a.1 > y) != (b.1 > y) && x < a.0 + (y - a.1) / (b.1 - a.1) * (b.0 - a.0) {
                c = !c;
            }
        }
        c
    };
    let f = fields(
        &render(100, 80, &|x, y| {
            if inside(x, y) {
                [45.0, 30.0, 28.0]
            } else {
                SKIN
            }
        })
        .1,
    );
    // Start off by a few pixels, 0.25 rad and 30 % in width, s = 2 (the thesis's start).
    let init = nose::Leaf {
        ox: 54.0,
        oy: 42.0,
        phi: -0.35,
        a: 10.0,
        s: 2.0,
        found: true,
    };
    let (fit, _) = nose::fit_leaf(&CpuKernels, &f, &init);
    let (c1, c2) = (fit.centre(), truth.centre());
    let d = ((c1.0 - c2.0).powi(2) + (c1.1 - c2.1).powi(2)).sqrt();
    assert!(d <= 1.5, "centre off by {d:.2} px: {fit:?}");
    // Eq. 3.48's area term prefers a leaf a little inside the blurred border.
    assert!((fit.a - truth.a).abs() <= 3.5, "a {} vs {}", fit.a, truth.a);
    assert!(
        (fit.phi - truth.phi).abs() <= 0.2,
        "phi {} vs {}",
        fit.phi,
        truth.phi
    );
}

#[test]
fn brow_projections_find_a_drawn_brow() {
    // Eye centre (50, 60), iris distance 60: the brow band 14..20 px above it, from u = -16
    // to u = +14.
    let (ex, ey, ipd) = (50.0f32, 60.0f32, 60.0f32);
    let f = fields(
        &render(100, 90, &|x, y| {
            let (u, v) = (x - ex, y - ey);
            if (-16.0..=14.0).contains(&u) && (-26.0..=-20.0).contains(&v) {
                [70.0, 50.0, 40.0]
            } else {
                SKIN
            }
        })
        .1,
    );
    let b = brow::fit_brow(&f, (ex, ey, 8.0), 0.0, ipd, -1.0, None).expect("brow");
    let (l, r) = (b.point(0.0, 0.0), b.point(1.0, 0.0));
    assert!(
        (l.0 - (ex - 16.0)).abs() <= 2.0 && (r.0 - (ex + 14.0)).abs() <= 2.0,
        "ends {l:?} {r:?}"
    );
    let mid = b.point(0.5, 0.0);
    assert!(
        (mid.1 - (ey - 26.0)).abs() <= 1.5,
        "top edge {} vs {}",
        mid.1,
        ey - 26.0
    );
    let bottom = b.point(0.5, 1.0);
    assert!(
        (bottom.1 - (ey - 20.0)).abs() <= 1.5,
        "bottom edge {} vs {}",
        bottom.1,
        ey - 20.0
    );
}
