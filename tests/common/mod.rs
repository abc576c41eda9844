//! A drawn face with known organ positions, for tests with known answers.
#![allow(dead_code)]

pub struct FaceSpec {
    pub cx: f32,
    pub cy: f32,
    /// Face half-width; the face is an ellipse 1.3 times as tall as wide.
    pub rx: f32,
}

pub struct Truth {
    pub eye_l: (f32, f32),
    pub eye_r: (f32, f32),
    pub brow_l: (f32, f32),
    pub brow_r: (f32, f32),
    pub nose: (f32, f32),
    pub mouth: (f32, f32),
    pub face_box: [f32; 4],
}

fn ellipse(x: f32, y: f32, cx: f32, cy: f32, rx: f32, ry: f32) -> bool {
    let (dx, dy) = ((x - cx) / rx, (y - cy) / ry);
    dx * dx + dy * dy <= 1.0
}

/// Draw an RGBA frame `w × h` with a frontal cartoon face; `noise` adds a fixed-seed dither.
pub fn draw_face(w: u32, h: u32, f: &FaceSpec, seed: u32) -> (Vec<u8>, Truth) {
    let rx = f.rx;
    let ry = 1.3 * rx;
    let de = 0.8 * rx; // eye distance
    let t = Truth {
        eye_l: (f.cx - de / 2.0, f.cy - 0.15 * ry),
        eye_r: (f.cx + de / 2.0, f.cy - 0.15 * ry),
        brow_l: (f.cx - de / 2.0, f.cy - 0.15 * ry - 0.28 * de),
        brow_r: (f.cx + de / 2.0, f.cy - 0.15 * ry - 0.28 * de),
        nose: (f.cx, f.cy - 0.15 * ry + 0.6 * de),
        mouth: (f.cx, f.cy - 0.15 * ry + 1.05 * de),
        face_box: [f.cx - rx, f.cy - ry, f.cx + rx, f.cy + ry],
    };
    let mut out = vec![0u8; (w * h * 4) as usize];
    let mut s = seed.wrapping_mul(2654435761).wrapping_add(12345);
    for y in 0..h {
        for x in 0..w {
            let (xf, yf) = (x as f32, y as f32);
            let mut c = [90u8, 110, 140]; // background
            if ellipse(xf, yf, f.cx, f.cy - 0.35 * ry, 1.08 * rx, 0.8 * ry) {
                c = [50, 35, 25]; // hair
            }
            if ellipse(xf, yf, f.cx, f.cy, rx, ry) {
                c = [225, 170, 140]; // skin
            }
            for (ex, ey) in [t.eye_l, t.eye_r] {
                if ellipse(xf, yf, ex, ey, 0.2 * de, 0.09 * de) {
                    c = [235, 235, 230];
                }
                if ellipse(xf, yf, ex, ey, 0.08 * de, 0.08 * de) {
                    c = [40, 30, 30];
                }
            }
            for (bx, by) in [t.brow_l, t.brow_r] {
                if ellipse(xf, yf, bx, by, 0.24 * de, 0.05 * de) {
                    c = [60, 40, 30];
                }
            }
            for sx in [-1.0f32, 1.0] {
                if ellipse(
                    xf,
                    yf,
                    t.nose.0 + sx * 0.1 * de,
                    t.nose.1,
                    0.06 * de,
                    0.04 * de,
                ) {
                    c = [70, 40, 35];
                }
            }
            if ellipse(xf, yf, t.mouth.0, t.mouth.1, 0.32 * de, 0.08 * de) {
                c = [120, 40, 50];
            }
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            let n = (s % 7) as i32 - 3;
            let i = ((y * w + x) * 4) as usize;
            for k in 0..3 {
                out[i + k] = (c[k] as i32 + n).clamp(0, 255) as u8;
            }
            out[i + 3] = 255;
        }
    }
    (out, t)
}

/// A textured generic face rendered at ~200 px across: a smooth colour pattern with features.
pub fn textured_generic() -> (
    facecall::model::FaceModel,
    facecall::model::adapt::Pose,
    image::RgbaImage,
) {
    let mut model = facecall::model::FaceModel::generic();
    model.texture = image::RgbaImage::from_fn(256, 256, |x, y| {
        let (fx, fy) = (x as f32 / 256.0, y as f32 / 256.0);
        let v = 128.0
            + 60.0 * (fx * 23.0).sin() * (fy * 17.0).cos()
            + 40.0 * (fx * 5.0 + fy * 9.0).sin();
        image::Rgba([v as u8, (v * 0.8) as u8, (255.0 - v) as u8, 255])
    });
    let pose = facecall::model::adapt::Pose {
        angle: 0.02,
        sx: 13.0,
        sy: 13.0,
        sz: 13.0,
        tx: 200.0,
        ty: 150.0,
        centre: [0.0, 2.62, 0.0],
    };
    let background = image::RgbaImage::from_pixel(400, 320, image::Rgba([90, 100, 110, 255]));
    (model, pose, background)
}
