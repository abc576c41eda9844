//! Shared by the fuzz targets and `examples/seed.rs`: one small, valid setup built by hand
//! (64x48, the generic mesh scaled into the frame, a 3-row motion basis, every area placed with
//! small grids and 2-row texture bases for the image-left areas).

use facecall::codec::motion::{MotionBasis, MotionCoder, POSE};
use facecall::codec::packet::{self, FaceParams, FrameParams, TextureCode};
use facecall::codec::novelty::{Base, Block, Novelty};
use facecall::codec::residual::Residual;
use facecall::codec::pca::Basis;
use facecall::codec::setup::{quantize_vertex, AreaCoder, Setup};
use facecall::codec::toi::{self, Area, Placement, AREAS};
use facecall::gpu::kernels::BlendParams;
use glam::Vec2;

pub const WIDTH: u32 = 64;
pub const HEIGHT: u32 = 48;

/// A deterministic pseudo-random sequence (no `rand` dependency).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// `n` roughly orthonormal rows of dimension `d` (Gram-Schmidt on random rows).
fn rows(n: usize, d: usize, seed: u64) -> Vec<Vec<f32>> {
    let mut rng = Lcg(seed);
    let mut out: Vec<Vec<f32>> = Vec::new();
    for _ in 0..n {
        let mut r: Vec<f32> = (0..d).map(|_| rng.next()).collect();
        for q in &out {
            let dot: f32 = r.iter().zip(q).map(|(a, b)| a * b).sum();
            for (a, b) in r.iter_mut().zip(q) {
                *a -= dot * b;
            }
        }
        let norm = r.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-6);
        r.iter_mut().for_each(|v| *v /= norm);
        out.push(r);
    }
    out
}

fn tiny_jpeg() -> Vec<u8> {
    let mut px = Vec::with_capacity((WIDTH * HEIGHT * 3) as usize);
    for y in 0..HEIGHT {
        for x in 0..WIDTH {
            px.extend_from_slice(&[(x * 4) as u8, (y * 5) as u8, ((x + y) * 2) as u8]);
        }
    }
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 80)
        .encode(&px, WIDTH, HEIGHT, image::ExtendedColorType::Rgb8)
        .expect("encoding a 64x48 JPEG");
    out
}

/// Hand-made placements (used if `toi::place` refuses the scaled mesh): small grids, mirrored
/// pairs of equal size.
fn hand_placements() -> Vec<Placement> {
    AREAS
        .iter()
        .enumerate()
        .map(|(i, &area)| {
            let x0 = 4.0 + (i % 3) as f32 * 18.0;
            let y0 = 4.0 + (i / 3) as f32 * 14.0;
            Placement {
                area,
                rect: [x0, y0, x0 + 12.0, y0 + 8.0],
                size: [6, 4],
            }
        })
        .collect()
}

/// The setup (PCA motion basis), and whether `toi::place` produced its placements.
pub fn setup() -> (Setup, bool) {
    setup_with(MotionBasis::Pca)
}

/// The setup with the given kind of motion basis.
pub fn setup_with(kind: MotionBasis) -> (Setup, bool) {
    let mesh = facecall::model::FaceMesh::generic();
    let (lo, hi) = mesh.positions.iter().fold(
        (
            glam::Vec3::splat(f32::INFINITY),
            glam::Vec3::splat(f32::NEG_INFINITY),
        ),
        |(lo, hi), p| (lo.min(*p), hi.max(*p)),
    );
    let ext = (hi - lo).max(glam::Vec3::splat(1e-6));
    // Fit the mesh into the frame with a margin; image y points down.
    let s = ((WIDTH as f32 - 8.0) / ext.x).min((HEIGHT as f32 - 4.0) / ext.y);
    let cx = WIDTH as f32 / 2.0;
    let cy = HEIGHT as f32 / 2.0;
    let mid = (lo + hi) * 0.5;
    let to_image = |flip_x: bool| -> Vec<Vec2> {
        mesh.positions
            .iter()
            .map(|p| {
                let dx = (p.x - mid.x) * s * if flip_x { -1.0 } else { 1.0 };
                let dy = -(p.y - mid.y) * s;
                Vec2::new(quantize_vertex(cx + dx), quantize_vertex(cy + dy))
            })
            .collect()
    };
    let mut placed = None;
    let mut reference = to_image(false);
    for flip in [false, true] {
        let r = to_image(flip);
        let top = r.iter().map(|p| p.y).fold(f32::INFINITY, f32::min);
        let p = |j: usize| r[mesh.landmarks[j] as usize];
        if let Some(pl) = toi::place(&p, top) {
            placed = Some(pl);
            reference = r;
            break;
        }
    }
    let from_place = placed.is_some();
    let placements = placed.unwrap_or_else(hand_placements);
    let depth: Vec<f32> = mesh
        .positions
        .iter()
        .map(|p| quantize_vertex((p.z - mid.z) * s))
        .collect();
    let nv = reference.len();
    let motion_basis = Basis {
        mean: vec![0.0; 2 * nv],
        rows: rows(3, 2 * nv, 7),
        sigma: vec![4.0, 2.0, 1.0],
    };
    // `train` with no training meshes fills the fields the decoder derives (centre, rigid
    // weights, depth offsets, default steps); the PCA basis is then replaced by ours.
    let mut motion = MotionCoder::train(reference, &depth, &[], 0, 0.5, kind);
    if kind == MotionBasis::Pca {
        motion.basis = motion_basis.quantized().0;
    }
    let areas = placements
        .into_iter()
        .enumerate()
        .map(|(i, placement)| {
            let own = placement.area.mirror_of().is_none();
            // Forehead and glabella stay un-updated; the others (and their mirrors) take 2 rows.
            let coded = !matches!(placement.area, Area::Forehead | Area::Glabella);
            let basis = (own && coded).then(|| {
                let d = placement.dim();
                let n = placement.texels();
                Basis {
                    mean: (0..d).map(|k| if k < n { 120.0 } else { 128.0 }).collect(),
                    rows: rows(2, d, 100 + i as u64),
                    sigma: vec![20.0, 10.0],
                }
                .quantized_with(1.0, 31)
                .0
            });
            AreaCoder {
                placement,
                basis,
                coeffs: if coded { 2 } else { 0 },
            }
        })
        .collect();
    let setup = Setup {
        width: WIDTH,
        height: HEIGHT,
        fps_num: 25,
        fps_den: 1,
        frames: 0,
        reference_jpeg: tiny_jpeg(),
        depth,
        motion,
        areas,
        blend: BlendParams::default(),
        residual: true,
        novelty: true,
        generation: None,
        mesh_step: facecall::codec::setup::VERTEX_STEP,
        mesh_map: None,
    };
    (setup, from_place)
}

/// The sealed setup packet.
pub fn sealed_setup() -> Vec<u8> {
    packet::seal_setup(&setup().0.to_bytes())
}

/// A few novelty blocks of each kind (none without the layer).
fn novelty_blocks(layout: &packet::FrameLayout, which: usize) -> Novelty {
    let Some(grid) = &layout.novelty else {
        return Novelty::default();
    };
    let last = grid.len() as u32 - 1;
    let mut out = vec![Block {
        index: (which as u32).min(last),
        base: Base::Shown,
        residual: None,
    }];
    for (i, base) in [(which as u32 + 2, Base::Synthesis), (last, Base::Shown)] {
        if i > out[out.len() - 1].index && i <= last {
            out.push(Block {
                index: i,
                base,
                residual: Some(Residual {
                    step: which as u8,
                    coeffs: vec![(0, -4), (1, 1), (7, 2)],
                }),
            });
        }
    }
    if which % 2 == 1 {
        // A release to the synthesis.
        let i = out[out.len() - 1].index + 1;
        if i <= last {
            out.push(Block {
                index: i,
                base: Base::Synthesis,
                residual: None,
            });
        }
    }
    Novelty {
        refresh: (which > 1).then(|| which as u32 % grid.rows()),
        blocks: out,
    }
}

/// A few valid frame packets for `layout`.
pub fn frames(layout: &packet::FrameLayout) -> Vec<Vec<u8>> {
    let n_areas = layout.area_coeffs.len();
    let mut out = vec![FrameParams::default()
        .write(layout)
        .expect("empty frame")];
    let variants: [([i32; 6], i32, usize); 4] = [
        ([0, 0, 0, 0, 0, 0], 0, 0),
        ([8, -4, 3, -2, 5, -5], 3, 1),
        ([-20, 12, -10, 6, -9, 9], -5, 2),
        ([1, 1, 1, 1, 1, 1], 1, 3),
    ];
    for (i, (base, m, which)) in variants.into_iter().enumerate() {
        let pose: [i32; POSE] = std::array::from_fn(|k| base[k % base.len()]);
        let textures = layout
            .area_coeffs
            .iter()
            .enumerate()
            .map(|(a, &c)| {
                if c > 0 && (a + which) % 2 == 0 {
                    Some(TextureCode::Eigen(
                        (0..c.min(1 + which as u8))
                            .map(|k| 16 + k * 5 + which as u8)
                            .collect(),
                    ))
                } else if layout.residual && (a + which) % 3 == 0 {
                    // A few low-frequency residual levels (the scan's first positions).
                    Some(TextureCode::Residual(Residual {
                        step: which as u8,
                        coeffs: vec![(0, 3), (2, -1), (5 + a as u32, 1)],
                    }))
                } else {
                    None
                }
            })
            .collect::<Vec<Option<TextureCode>>>();
        debug_assert_eq!(textures.len(), n_areas);
        let motion = (0..layout.motion_k.len())
            .map(|k| m * (k as i32 + 1))
            .collect();
        out.push(
            FrameParams {
                // Frame i is sequence number i, as in a file (the empty frame is 0).
                seq: i as u8 + 1,
                face: Some(FaceParams {
                    pose,
                    motion,
                    textures,
                    // Every other frame's motion as the change from the one before's.
                    from_last: i % 2 == 1,
                }),
                novelty: novelty_blocks(layout, which),
            }
            .write(layout)
            .expect("valid frame"),
        );
    }
    out
}

/// Recomputes a frame packet's kind byte and trailing CRC-16, so the fuzzer reaches the bit
/// parser and the synthesis instead of stopping at the checksum.
pub fn fix_frame(data: &[u8]) -> Vec<u8> {
    let mut p = data.to_vec();
    if p.len() < packet::FRAME_OVERHEAD {
        p.resize(packet::FRAME_OVERHEAD, 0);
    }
    p[0] = (packet::VERSION << 4) | packet::KIND_FRAME;
    let n = p.len() - 2;
    let crc = facecall_crc16(&p[..n]);
    p[n..].copy_from_slice(&crc.to_le_bytes());
    p
}

/// Recomputes a setup packet's kind byte and trailing CRC-32 (the zlib body stays as fuzzed).
pub fn fix_setup(data: &[u8]) -> Vec<u8> {
    let mut p = data.to_vec();
    if p.len() < 9 {
        p.resize(9, 0);
    }
    p[0] = (packet::VERSION << 4) | packet::KIND_SETUP;
    let n = p.len() - 4;
    let crc = crc32(&p[..n]);
    p[n..].copy_from_slice(&crc.to_le_bytes());
    p
}

fn facecall_crc16(b: &[u8]) -> u16 {
    crc32(b) as u16
}

/// CRC-32, as the packets use it.
pub fn crc32(bytes: &[u8]) -> u32 {
    crc32fast::hash(bytes)
}
