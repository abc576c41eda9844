//! Thesis ch. 2 two-view individualization: a known textured head (menpo3d's `james`, BSD)
//! rendered in front and side view, enrolled, and the built model compared with the head's
//! own 3-D landmarks and surface; plus LMCT on synthetic curves and bad inputs.

mod require;

use std::path::Path;
use std::time::Instant;

use facecall::model::enroll::profile::{lmct, Kind};
use facecall::model::enroll::two_view::enroll_two_view;
use facecall::model::obj;
use facecall::render::{rasterize, MeshDraw};
use glam::{Mat3, Vec2, Vec3};
use image::{Rgba, RgbaImage};

const DATA: &str = "../shared/data/meshes/menpo3d";
const BACKGROUND: [u8; 4] = [196, 206, 222, 255];

/// menpo's LJSON for james lists the 68 points by label group (chin, leye, reye, leyebrow,
/// nose, reyebrow, mouth); this is the iBUG-68 index of each of them in file order.
fn ljson_to_ibug() -> Vec<usize> {
    let mut m: Vec<usize> = (0..17).collect();
    m.extend(36..48); // leye, reye
    m.extend(17..22); // leyebrow
    m.extend(27..36); // nose
    m.extend(22..27); // reyebrow
    m.extend(48..68); // mouth
    m
}

struct Head {
    /// Vertices split per (position, texcoord) pair so every vertex has one uv.
    positions: Vec<Vec3>,
    uvs: Vec<Vec2>,
    triangles: Vec<[u32; 3]>,
    texture: RgbaImage,
    /// iBUG-68 order.
    landmarks: Vec<Vec3>,
    /// The original (unsplit) surface vertices.
    surface: Vec<Vec3>,
}

fn load_james() -> Option<Head> {
    let dir = Path::new(DATA);
    if !dir.join("james.obj").exists() {
        require::missing(&format!(
            "{DATA} is absent (the shared test data is not checked out)"
        ));
        return None;
    }
    let text = std::fs::read_to_string(dir.join("james.obj")).expect("james.obj reads");
    let o = obj::parse(&text).expect("james.obj parses");
    // james's texcoords differ between corners of one vertex (seams), so one uv a vertex would
    // smear the texture across them: split vertices per (position, uv) pair.
    let mut map = std::collections::HashMap::new();
    let (mut positions, mut uvs) = (Vec::new(), Vec::new());
    let mut idx = Vec::with_capacity(o.corners.len());
    for &(v, t) in &o.corners {
        let k = (v, t.unwrap_or(u32::MAX));
        let i = *map.entry(k).or_insert_with(|| {
            positions.push(o.positions[v as usize]);
            uvs.push(
                t.and_then(|t| o.texcoords.get(t as usize))
                    .copied()
                    .unwrap_or(Vec2::ZERO),
            );
            positions.len() as u32 - 1
        });
        idx.push(i);
    }
    let triangles = idx.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let texture = image::open(dir.join("james.jpg"))
        .expect("james.jpg")
        .to_rgba8();
    let lj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("james.ljson")).unwrap()).unwrap();
    let pts = lj["groups"]["LJSON"]["landmarks"]["points"]
        .as_array()
        .unwrap();
    let mut landmarks = vec![Vec3::ZERO; 68];
    for (k, &ib) in ljson_to_ibug().iter().enumerate() {
        let p = pts[k].as_array().unwrap();
        let f = |i: usize| p[i].as_f64().unwrap() as f32;
        landmarks[ib] = Vec3::new(f(0), f(1), f(2));
    }
    Some(Head {
        positions,
        uvs,
        triangles,
        texture,
        landmarks,
        surface: o.positions,
    })
}

/// The head's frontal frame from its landmarks (the upright pose a person takes for the
/// front photo): x from the left to the right eye, y up from the chin (8) to the nasion (27),
/// z towards the camera.
fn frontal_frame(lm: &[Vec3]) -> (Mat3, Vec3) {
    let mean = |r: std::ops::Range<usize>| r.clone().map(|i| lm[i]).sum::<Vec3>() / r.len() as f32;
    let (el, er) = (mean(36..42), mean(42..48));
    let x = (er - el).normalize();
    let up = lm[27] - lm[8];
    let y = (up - x * up.dot(x)).normalize();
    let z = x.cross(y);
    (Mat3::from_cols(x, y, z).transpose(), (el + er) * 0.5)
}

/// Orthographic render of the head posed by `rot` (model -> camera, y up) at `scale` px/unit.
fn render(head: &Head, rot: Mat3, centre: Vec3, scale: f32, backdrop: &RgbaImage) -> RgbaImage {
    let (w, h) = backdrop.dimensions();
    let (cx, cy) = (w as f32 * 0.5, h as f32 * 0.5);
    let pos: Vec<Vec3> = head
        .positions
        .iter()
        .map(|&p| {
            let q = rot * (p - centre);
            Vec3::new(cx + q.x * scale, cy - q.y * scale, q.z * scale)
        })
        .collect();
    let bg = backdrop.clone();
    let draw = MeshDraw {
        positions: &pos,
        uvs: &head.uvs,
        triangles: &head.triangles,
    };
    rasterize(&draw, &head.texture, &bg).image
}

/// Least-squares similarity taking `a` onto `b` (Horn's quaternion rotation, then scale).
fn similarity_fit(a: &[Vec3], b: &[Vec3]) -> impl Fn(Vec3) -> Vec3 {
    let n = a.len() as f32;
    let ca = a.iter().copied().sum::<Vec3>() / n;
    let cb = b.iter().copied().sum::<Vec3>() / n;
    let mut m = [[0f64; 3]; 3];
    for (p, q) in a.iter().zip(b) {
        let (pa, qa) = ((*p - ca).to_array(), (*q - cb).to_array());
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] += (pa[i] * qa[j]) as f64;
            }
        }
    }
    let (sxx, sxy, sxz) = (m[0][0], m[0][1], m[0][2]);
    let (syx, syy, syz) = (m[1][0], m[1][1], m[1][2]);
    let (szx, szy, szz) = (m[2][0], m[2][1], m[2][2]);
    let nm = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    // Power iteration on N + cI finds N's largest eigenvector, the rotation quaternion.
    let c: f64 = nm.iter().flatten().map(|v| v.abs()).sum::<f64>() + 1.0;
    let mut q = [1.0f64, 0.1, 0.1, 0.1];
    for _ in 0..2000 {
        let mut r = [0f64; 4];
        for i in 0..4 {
            for j in 0..4 {
                r[i] += (nm[i][j] + if i == j { c } else { 0.0 }) * q[j];
            }
        }
        let l = r.iter().map(|v| v * v).sum::<f64>().sqrt();
        q = r.map(|v| v / l);
    }
    let rot = glam::Quat::from_xyzw(q[1] as f32, q[2] as f32, q[3] as f32, q[0] as f32).normalize();
    let num: f32 = a
        .iter()
        .zip(b)
        .map(|(p, q)| (rot * (*p - ca)).dot(*q - cb))
        .sum();
    let den: f32 = a.iter().map(|p| (*p - ca).length_squared()).sum();
    let s = num / den;
    move |p: Vec3| rot * (p - ca) * s + cb
}

fn similarity_align(a: &[Vec3], b: &[Vec3]) -> Vec<Vec3> {
    let f = similarity_fit(a, b);
    a.iter().map(|&p| f(p)).collect()
}

/// Where the front view's interior points come from.
#[derive(Clone, Copy, PartialEq)]
enum Front {
    Thesis,
    Templates,
    Net,
}

/// james posed upright and rendered from the front and from either side.
struct Scene {
    rot: Mat3,
    centre: Vec3,
    scale: f32,
    w: u32,
    h: u32,
    front: RgbaImage,
    side_r: RgbaImage,
    side_l: RgbaImage,
    /// Facing left, taken from further away: the head at `FAR` of the front photo's size.
    side_far: RgbaImage,
}

const FAR: f32 = 0.8;

/// The backdrop: the flat colour of a studio wall, or a photo's: a warmer grey, lit
/// unevenly (a vertical gradient) and with sensor noise.
fn backdrop(w: u32, h: u32, photo: bool) -> RgbaImage {
    if !photo {
        return RgbaImage::from_pixel(w, h, Rgba(BACKGROUND));
    }
    let mut s = 2024u32;
    RgbaImage::from_fn(w, h, |_, y| {
        let mut px = [255u8; 4];
        for (i, c) in [178.0f32, 170.0, 160.0].into_iter().enumerate() {
            s = s.wrapping_mul(1664525).wrapping_add(1013904223);
            let n = ((s >> 8) % 13) as f32 - 6.0;
            px[i] = (c - 30.0 * y as f32 / h as f32 + n).clamp(0.0, 255.0) as u8;
        }
        Rgba(px)
    })
}

fn scene(head: &Head) -> Scene {
    scene_on(head, false)
}

fn scene_on(head: &Head, photo: bool) -> Scene {
    let (rot, centre) = frontal_frame(&head.landmarks);
    // The scan (hair to collar) fills ~80 % of the image height, centred.
    let (lo, hi) = head
        .surface
        .iter()
        .map(|&p| rot * (p - centre))
        .fold((Vec3::MAX, Vec3::MIN), |(a, b), p| (a.min(p), b.max(p)));
    let (w, h) = (560, 600);
    let scale = 0.8 * h as f32 / (hi.y - lo.y);
    let centre = centre + rot.transpose() * Vec3::new(0.0, (lo.y + hi.y) * 0.5, 0.0);
    // Side views: the head turned 90 degrees about the vertical, facing right, then left.
    let turn = |a: f32| Mat3::from_rotation_y(a) * rot;
    let quarter = std::f32::consts::FRAC_PI_2;
    Scene {
        rot,
        centre,
        scale,
        w,
        h,
        front: render(head, rot, centre, scale, &backdrop(w, h, photo)),
        side_r: render(head, turn(quarter), centre, scale, &backdrop(w, h, photo)),
        side_l: render(head, turn(-quarter), centre, scale, &backdrop(w, h, photo)),
        side_far: render(
            head,
            turn(-quarter),
            centre,
            FAR * scale,
            &backdrop(w, h, photo),
        ),
    }
}

/// `facecall enroll --front --side` as a user runs it: a model file that loads, and the
/// overlay of both photos; a damaged photo is a one-line error.
#[test]
fn enroll_cli_builds_a_model_from_two_photos() {
    let Some(head) = load_james() else { return };
    let sc = scene(&head);
    let dir = std::env::temp_dir().join(format!("facecall_two_view_cli_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (f, s) = (dir.join("front.png"), dir.join("side.png"));
    sc.front.save(&f).unwrap();
    sc.side_l.save(&s).unwrap();
    let (model, overlay) = (dir.join("james.fcm"), dir.join("overlay.png"));
    let run = |side: &Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_facecall"))
            .arg("enroll")
            .arg("--front")
            .arg(&f)
            .arg("--side")
            .arg(side)
            .arg("-o")
            .arg(&model)
            .arg("--overlay")
            .arg(&overlay)
            .arg("--cpu")
            .output()
            .expect("facecall runs")
    };
    let out = run(&s);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m = facecall::model::FaceModel::load(&model).expect("the model loads");
    assert_eq!(m.positions.len(), m.mesh.positions.len());
    assert!(m.positions.iter().all(|p| p.is_finite()));
    let o = image::open(&overlay).expect("the overlay").to_rgba8();
    assert_eq!(o.dimensions(), (2 * sc.w, sc.h));
    // The wireframe is drawn over both photos.
    let green = |x0: u32, x1: u32| {
        (x0..x1)
            .flat_map(|x| (0..sc.h).map(move |y| (x, y)))
            .filter(|&(x, y)| o.get_pixel(x, y).0 == [0, 255, 0, 255])
            .count()
    };
    assert!(green(0, sc.w) > 1000 && green(sc.w, 2 * sc.w) > 1000);
    // The front photo given as the side one: refused, with the reason.
    let _ = std::fs::remove_file(&model);
    let out = run(&f);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("profile"), "{err}");
    assert!(!model.exists());
    // A truncated photo: an error that names it, no panic, no model written.
    let bad = dir.join("bad.png");
    let bytes = std::fs::read(&s).unwrap();
    std::fs::write(&bad, &bytes[..bytes.len() / 3]).unwrap();
    let _ = std::fs::remove_file(&model);
    let out = run(&bad);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("bad.png"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(!model.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn james_two_view_enrollment_error() {
    let Some(head) = load_james() else { return };
    let Scene {
        rot,
        centre,
        scale,
        w,
        h,
        front,
        side_r,
        side_l,
        side_far,
    } = scene(&head);
    let posed: Vec<Vec3> = head.landmarks.iter().map(|&p| rot * (p - centre)).collect();
    let surface_tris: Vec<[Vec3; 3]> = head
        .triangles
        .iter()
        .map(|t| t.map(|i| rot * (head.positions[i as usize] - centre)))
        .collect();
    let out = Path::new("/tmp/two_view");
    let _ = std::fs::create_dir_all(out);
    let _ = front.save(out.join("front.png"));
    let _ = side_r.save(out.join("side_right.png"));
    let _ = side_l.save(out.join("side_left.png"));

    // Ground truth in the posed frame; face width: the jaw's ends at the eye line (0, 16).
    let face_width = posed[0].distance(posed[16]);
    // The same head on a photo's noisy, unevenly lit backdrop.
    let photo = scene_on(&head, true);
    let _ = photo.side_l.save(out.join("side_left_photo.png"));
    let _ = side_far.save(out.join("side_left_far.png"));
    let cases = [
        ("facing right", &front, &side_r, Front::Thesis, 1.0),
        ("facing left", &front, &side_l, Front::Thesis, 1.0),
        (
            "facing right, template points",
            &front,
            &side_r,
            Front::Templates,
            1.0,
        ),
        (
            "facing left, template points",
            &front,
            &side_l,
            Front::Templates,
            1.0,
        ),
        ("facing right, net", &front, &side_r, Front::Net, 1.0),
        ("facing left, net", &front, &side_l, Front::Net, 1.0),
        (
            "photo backdrop, facing left",
            &photo.front,
            &photo.side_l,
            Front::Thesis,
            1.0,
        ),
        (
            "photo backdrop, facing left, net",
            &photo.front,
            &photo.side_l,
            Front::Net,
            1.0,
        ),
        // The thesis assumes one scale; the net's rows measure the side's framing.
        (
            "side photo from further away, net",
            &front,
            &side_far,
            Front::Net,
            FAR,
        ),
    ];
    let face_width_px = face_width * scale;
    let mut seen: [Option<(f32, f32)>; 3] = [None; 3];
    for (name, front, side, kind, zoom) in cases {
        let t0 = Instant::now();
        let k = &facecall::gpu::cpu::CpuKernels;
        use facecall::model::enroll::two_view as tv;
        let res = match kind {
            Front::Templates => tv::enroll_two_view_templates(k, front, side),
            Front::Net => tv::enroll_two_view_net(k, front, side),
            Front::Thesis => enroll_two_view(front, side),
        };
        let res = match res {
            Ok(r) => r,
            Err(e) => panic!("enroll_two_view ({name}) failed: {e:#}"),
        };
        let dt = t0.elapsed();
        let fmt = |v: &[(String, [f32; 2])]| {
            v.iter()
                .map(|(n, p)| format!("{n}=({:.0},{:.0})", p[0], p[1]))
                .collect::<Vec<_>>()
                .join(" ")
        };
        println!("side points ({name}): {}", fmt(&res.side_points));
        println!("front points: {}", fmt(&res.front_points));
        let model = &res.model;
        let _ = model
            .texture
            .save(out.join(format!("texture_{}.png", name.replace([' ', ','], "_"))));
        // Overlay: detected (red) and james's landmarks projected (green).
        let proj_f: Vec<(String, [f32; 2])> = posed
            .iter()
            .map(|p| {
                (
                    String::new(),
                    [w as f32 * 0.5 + p.x * scale, h as f32 * 0.5 - p.y * scale],
                )
            })
            .collect();
        dump_points(front, &res.front_points, &out.join("front_points.png"));
        let fp = image::open(out.join("front_points.png"))
            .map(|i| i.to_rgba8())
            .unwrap_or(front.clone());
        dump_points_c(
            &fp,
            &proj_f,
            &out.join("front_points.png"),
            [0, 255, 0, 255],
        );
        dump_points(
            side,
            &res.side_points,
            &out.join(format!("side_points_{}.png", name.replace([' ', ','], "_"))),
        );
        // (a) Landmarks: the model's iBUG vertices, similarity-aligned onto james's.
        let built: Vec<Vec3> = (0..68)
            .map(|i| model.positions[model.mesh.landmarks[i] as usize])
            .collect();
        let aligned = similarity_align(&built, &posed);
        let errs: Vec<f32> = aligned
            .iter()
            .zip(&posed)
            .map(|(a, b)| a.distance(*b))
            .collect();
        let lm_err = errs.iter().sum::<f32>() / 68.0 / face_width * 100.0;
        let mut worst: Vec<usize> = (0..68).collect();
        worst.sort_by(|&a, &b| errs[b].total_cmp(&errs[a]));
        let fw = face_width / 100.0;
        println!(
            "  worst: {}",
            worst[..12]
                .iter()
                .map(|&i| {
                    let d = (aligned[i] - posed[i]) / fw;
                    format!("{i}:({:.1},{:.1},{:.1})", d.x, d.y, d.z)
                })
                .collect::<Vec<_>>()
                .join(" ")
        );
        let group = |r: std::ops::Range<usize>| {
            r.clone().map(|i| errs[i]).sum::<f32>() / r.len() as f32 / face_width * 100.0
        };
        // The generic model before enrollment, aligned the same way: the baseline.
        let g = facecall::model::FaceMesh::generic();
        let gen: Vec<Vec3> = (0..68)
            .map(|i| g.positions[g.landmarks[i] as usize])
            .collect();
        let gen_al = similarity_align(&gen, &posed);
        let gen_errs: Vec<f32> = gen_al
            .iter()
            .zip(&posed)
            .map(|(a, b)| a.distance(*b))
            .collect();
        let gen_err = gen_errs.iter().sum::<f32>() / 68.0 / face_width * 100.0;
        let ggroup = |r: std::ops::Range<usize>| {
            r.clone().map(|i| gen_errs[i]).sum::<f32>() / r.len() as f32 / face_width * 100.0
        };
        println!(
            "  generic per group: jaw {:.2} brows {:.2} nose {:.2} eyes {:.2} mouth {:.2} (%)",
            ggroup(0..17),
            ggroup(17..27),
            ggroup(27..36),
            ggroup(36..48),
            ggroup(48..68)
        );
        // (b) Surface: every built vertex inside the face outline, by the same similarity,
        // to the nearest point of james's surface (its triangles, not just its vertices).
        let sim = similarity_fit(&built, &posed);
        let outline: std::collections::HashSet<u32> = model.mesh.oval.iter().copied().collect();
        let mut sum = 0.0;
        let mut n = 0;
        for (i, &p) in model.positions.iter().enumerate() {
            if outline.contains(&(i as u32)) {
                continue;
            }
            let q = sim(p);
            let d = surface_tris
                .iter()
                .map(|t| closest_on_triangle(q, t).distance_squared(q))
                .fold(f32::MAX, f32::min)
                .sqrt();
            sum += d;
            n += 1;
        }
        let surf_err = sum / n as f32 / face_width * 100.0;
        // (c) The interior landmarks (brows, eyes, nose, mouth: 17..68), aligned on
        // themselves. The jaw's 17 points are left out: james's jaw points lie on the
        // surface where its annotators saw the outline, the mesh's jaw vertices are fixed
        // ones (the generic model's own jaw error is ~6.8 %), so they measure the
        // correspondence more than the model.
        let interior = |pts: &[Vec3]| -> f32 {
            let al = similarity_align(&pts[17..], &posed[17..]);
            al.iter()
                .zip(&posed[17..])
                .map(|(a, b)| a.distance(*b))
                .sum::<f32>()
                / 51.0
                / face_width
                * 100.0
        };
        let (in_err, in_gen) = (interior(&built), interior(&gen));
        println!(
            "two-view ({name}): landmark error {lm_err:.2} % of face width (generic model {gen_err:.2} %), \
             interior landmarks {in_err:.2} % (generic {in_gen:.2} %), surface error {surf_err:.2} %, \
             enroll_two_view {:.0} ms",
            dt.as_secs_f64() * 1e3
        );
        println!(
            "  per group: jaw {:.2} brows {:.2} nose {:.2} eyes {:.2} mouth {:.2} (%)",
            group(0..17),
            group(17..27),
            group(27..36),
            group(36..48),
            group(48..68)
        );
        // The bar: the built model's vertices within 2 % of the face width of james's surface,
        // on average, whichever front points are used.
        assert!(surf_err <= 2.0, "surface error {surf_err:.2} %");
        assert!(lm_err <= 6.5, "landmark error {lm_err:.2} %");
        if kind == Front::Net {
            // The net's front shape beats the generic model on the interior landmarks.
            assert!(surf_err <= 1.5, "surface error {surf_err:.2} %");
            assert!(
                in_err < in_gen,
                "interior {in_err:.2} % vs generic {in_gen:.2} %"
            );
            assert!(lm_err <= 4.5, "landmark error {lm_err:.2} %");
        }
        // The profile's points against james's own: s1 the nasion (27), s2 the nose tip (30),
        // the chin's bottom the menton (8), in side-photo rows (`zoom` for the one taken from
        // further away, scaled about the image centre).
        let side_row = |n: &str| {
            res.side_points
                .iter()
                .find(|(k, _)| k == n)
                .map(|(_, p)| p[1])
                .expect("profile point")
        };
        for (n, lm) in [("s1", 27), ("s2", 30), ("chin bottom", 8)] {
            let truth = h as f32 * 0.5 - posed[lm].y * scale * zoom;
            let d = (side_row(n) - truth).abs() / (face_width_px * zoom) * 100.0;
            assert!(d <= 3.0, "{n} is {d:.1} % of the face width off ({name})");
        }
        // Facing left is facing right mirrored: the same model within a rounding.
        let key = kind as usize;
        if let Some((l0, s0)) = seen[key].filter(|_| name.starts_with("facing")) {
            assert!(
                (lm_err - l0).abs() <= 0.2 && (surf_err - s0).abs() <= 0.2,
                "{name}: {lm_err:.2} / {surf_err:.2} % against {l0:.2} / {s0:.2} % facing right"
            );
        }
        seen[key] = Some((lm_err, surf_err));
        assert!(dt.as_secs_f64() < 5.0, "enroll_two_view took {dt:?}");
    }
}

/// The point of triangle `t` nearest `p` (Ericson, Real-Time Collision Detection, 5.1.5).
fn closest_on_triangle(p: Vec3, t: &[Vec3; 3]) -> Vec3 {
    let [a, b, c] = *t;
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * (d1 / (d1 - d3));
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * (d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let den = 1.0 / (va + vb + vc);
    a + ab * (vb * den) + ac * (vc * den)
}

#[test]
fn closest_point_on_a_triangle() {
    let t = [Vec3::ZERO, Vec3::X, Vec3::Y];
    let near = |p: Vec3, q: Vec3| assert!(closest_on_triangle(p, &t).distance(q) < 1e-6);
    near(Vec3::new(0.2, 0.2, 3.0), Vec3::new(0.2, 0.2, 0.0)); // above the face
    near(Vec3::new(-1.0, -1.0, 0.5), Vec3::ZERO); // a vertex's region
    near(Vec3::new(0.5, -2.0, 0.0), Vec3::new(0.5, 0.0, 0.0)); // an edge's
    near(Vec3::new(1.0, 1.0, 0.0), Vec3::new(0.5, 0.5, 0.0)); // the hypotenuse
}

fn dump_points(img: &RgbaImage, pts: &[(String, [f32; 2])], path: &Path) {
    dump_points_c(img, pts, path, [255, 0, 0, 255]);
}

fn dump_points_c(img: &RgbaImage, pts: &[(String, [f32; 2])], path: &Path, c: [u8; 4]) {
    let mut im = img.clone();
    for (_, p) in pts {
        for dy in -1i32..=1 {
            for dx in -1i32..=1 {
                let (x, y) = (p[0].round() as i32 + dx, p[1].round() as i32 + dy);
                if x >= 0 && y >= 0 && (x as u32) < im.width() && (y as u32) < im.height() {
                    im.put_pixel(x as u32, y as u32, Rgba(c));
                }
            }
        }
    }
    let _ = im.save(path);
}

/// Bresenham's 8-connected line, without its last pixel.
fn line(a: (i32, i32), b: (i32, i32), out: &mut Vec<(i32, i32)>) {
    let (dx, dy) = ((b.0 - a.0).abs(), -(b.1 - a.1).abs());
    let (sx, sy) = (
        if a.0 < b.0 { 1 } else { -1 },
        if a.1 < b.1 { 1 } else { -1 },
    );
    let (mut x, mut y, mut err) = (a.0, a.1, dx + dy);
    while (x, y) != b {
        out.push((x, y));
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

#[test]
fn lmct_finds_the_corners_of_a_rasterized_polyline() {
    // A profile-like zig-zag running down the image; v (protrusion) is +x.
    let verts = [
        (100, 10),
        (140, 70),
        (112, 110),
        (150, 160),
        (118, 215),
        (128, 260),
    ];
    let mut px = Vec::new();
    for w in verts.windows(2) {
        line(w[0], w[1], &mut px);
    }
    px.push(*verts.last().unwrap());
    let (w, h) = (200usize, 280usize);
    let mut edge = vec![false; w * h];
    for &(x, y) in &px {
        edge[y as usize * w + x as usize] = true;
    }
    let r = lmct(&edge, w, h, verts[0], 2, [0.0, 1.0], [1.0, 0.0]);
    println!("nodes {} corners {:?}", r.nodes.len(), r.corners);
    let expect = [
        (verts[1], Kind::Convex),
        (verts[2], Kind::Concave),
        (verts[3], Kind::Convex),
        (verts[4], Kind::Concave),
    ];
    for (v, kind) in expect {
        let best = r
            .corners
            .iter()
            .filter(|c| c.kind == kind)
            .map(|c| ((c.pos[0] - v.0 as f32).hypot(c.pos[1] - v.1 as f32), c))
            .min_by(|a, b| a.0.total_cmp(&b.0));
        let Some((d, c)) = best else {
            panic!("no {kind:?} corner near {v:?}")
        };
        assert!(
            d <= 2.0,
            "{kind:?} corner {v:?} found at {:?} ({d:.1} px)",
            c.pos
        );
        // The corner is among the strongest: no spurious corner of similar strength nearby.
        assert!(c.strength > 0.0);
    }
    // The four true corners are the four strongest.
    let mut s: Vec<_> = r.corners.iter().collect();
    s.sort_by(|a, b| b.strength.total_cmp(&a.strength));
    for c in s.iter().take(4) {
        let near = expect
            .iter()
            .any(|(v, _)| (c.pos[0] - v.0 as f32).hypot(c.pos[1] - v.1 as f32) <= 2.0);
        assert!(near, "strong corner {:?} is not a polyline vertex", c.pos);
    }
}

#[test]
fn no_head_and_degenerate_images_are_errors_not_panics() {
    let uniform = RgbaImage::from_pixel(300, 400, Rgba(BACKGROUND));
    let e = enroll_two_view(&uniform, &uniform)
        .err()
        .expect("uniform image must fail");
    println!("uniform: {e:#}");
    for (w, h) in [(0, 0), (1, 1), (3, 200), (200, 3), (12, 12)] {
        let im = RgbaImage::new(w, h);
        assert!(enroll_two_view(&im, &im).is_err());
    }
    // Noise without a head: no single large blob against a plain border.
    let mut noise = RgbaImage::from_pixel(200, 200, Rgba(BACKGROUND));
    let mut s = 12345u32;
    for p in noise.pixels_mut() {
        s = s.wrapping_mul(1103515245).wrapping_add(12345);
        if (s >> 16).is_multiple_of(7) {
            *p = Rgba([(s >> 8) as u8, (s >> 12) as u8, (s >> 4) as u8, 255]);
        }
    }
    assert!(enroll_two_view(&noise, &noise).is_err());
    // A disc (a "head" with no profile features) must not panic either way.
    let mut disc = RgbaImage::from_pixel(240, 240, Rgba(BACKGROUND));
    for (x, y, p) in disc.enumerate_pixels_mut() {
        let (dx, dy) = (x as f32 - 120.0, y as f32 - 110.0);
        if dx * dx + dy * dy < 80.0 * 80.0 {
            *p = Rgba([200, 150, 120, 255]);
        }
    }
    let _ = enroll_two_view(&disc, &disc);
}

#[test]
fn a_v_shape_has_one_convex_corner() {
    // Down-right 20 px then down-left 20 px: a bump towards +x at (20, 20).
    let (w, h) = (40usize, 50usize);
    let mut e = vec![false; w * h];
    for i in 0..=20 {
        e[i * w + i] = true;
        e[(20 + i) * w + (20 - i)] = true;
    }
    // Traced down the image (heading south), both legs are weak paths (p2, p4).
    let r = lmct(&e, w, h, (0, 0), 2, [0.0, 1.0], [1.0, 0.0]);
    assert_eq!(r.path.len(), 41);
    let c: Vec<_> = r.corners.iter().filter(|c| c.strength > 0.5).collect();
    assert_eq!(c.len(), 1, "{:?}", r.corners);
    assert_eq!(c[0].kind, Kind::Convex);
    assert!((c[0].pos[0] - 20.0).abs() <= 2.0 && (c[0].pos[1] - 20.0).abs() <= 2.0);
}

#[test]
fn off_curve_start_is_empty() {
    let e = vec![false; 100];
    assert!(lmct(&e, 10, 10, (3, 3), 2, [0.0, 1.0], [1.0, 0.0])
        .path
        .is_empty());
    assert!(lmct(&e, 10, 10, (-3, 30), 2, [0.0, 1.0], [1.0, 0.0])
        .path
        .is_empty());
    assert!(lmct(&[], 0, 0, (0, 0), 2, [0.0, 1.0], [1.0, 0.0])
        .path
        .is_empty());
}
