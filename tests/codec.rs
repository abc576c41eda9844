//! The codec end to end on the sample clip (assets/, so CI has it), its packets under damage,
//! and the analysis by synthesis on a frame moved by a known amount.

use std::path::PathBuf;
use std::sync::OnceLock;

use facecall::capture::{open_source, FrameSource};
use facecall::codec::encoder::{self, Analysis, EncoderConfig, TextureMode};
use facecall::codec::fcv;
use facecall::codec::packet::{open_setup, FrameParams};
use facecall::codec::setup::Setup;
use facecall::codec::stream::{decode_stream, drop_packets};
use facecall::codec::toi;
use facecall::gpu::cpu::CpuKernels;

const FRAMES: usize = 14;

fn clip() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/sample_cap12.y4m")
}

fn analysis() -> &'static Analysis {
    static A: OnceLock<Analysis> = OnceLock::new();
    A.get_or_init(|| {
        let spec = clip().to_string_lossy().into_owned();
        let mut src = open_source(&spec).unwrap();
        let model = facecall::model::enroll::video::enroll_video(&CpuKernels, src.as_mut(), 6)
            .unwrap()
            .model;
        let mut src = open_source(&spec).unwrap();
        facecall::pipeline::clip::analyse(&CpuKernels, src.as_mut(), model, Some(FRAMES), 0, false)
            .unwrap()
    })
}

fn encoded(cfg: &EncoderConfig) -> (Vec<u8>, encoder::Encoded) {
    let mut src = open_source(&clip().to_string_lossy()).unwrap();
    let enc = facecall::pipeline::clip::encode(&CpuKernels, analysis(), src.as_mut(), cfg, false)
        .unwrap();
    let mut file = Vec::new();
    fcv::write(&mut file, &enc.setup, &enc.frames).unwrap();
    (file, enc)
}

fn stream_8k() -> &'static (Vec<u8>, encoder::Encoded) {
    static S: OnceLock<(Vec<u8>, encoder::Encoded)> = OnceLock::new();
    S.get_or_init(|| encoded(&EncoderConfig::new(8.0)))
}

/// Decodes and returns the frames' luma and the stats.
fn decode(stream: &fcv::Stream) -> (Vec<Vec<u8>>, facecall::codec::stream::DecodeStats) {
    let mut out = Vec::new();
    let stats = decode_stream(&CpuKernels, None, stream, &mut |img| {
        out.push(facecall::codec::score::luma(img.as_raw()));
        Ok(())
    })
    .unwrap();
    (out, stats)
}

fn face_ssim(decoded: &[Vec<u8>]) -> f64 {
    let an = analysis();
    let masks = facecall::codec::score::face_masks(an, None).unwrap();
    let mut src = open_source(&clip().to_string_lossy()).unwrap();
    let mut acc = facecall::codec::quality::Accumulator::new();
    for (i, d) in decoded.iter().enumerate() {
        let f = src.next_frame().unwrap().unwrap();
        let y = facecall::codec::score::luma(&f.rgba);
        if let Some(Some(m)) = masks.get(i) {
            if let Some(s) =
                facecall::codec::quality::frame_scores(&y, d, f.width, f.height, Some(m))
            {
                acc.push(s);
            }
        }
    }
    acc.mean().unwrap().ssim
}

#[test]
fn a_stream_decodes_to_every_frame_at_the_input_size() {
    let (file, enc) = stream_8k();
    let s = fcv::parse(file).unwrap();
    assert_eq!(s.frames.len(), FRAMES);
    let setup = Setup::from_bytes(&open_setup(&s.setup).unwrap()).unwrap();
    assert_eq!((setup.width, setup.height), (400, 300));
    let (frames, stats) = decode(&s);
    assert_eq!(frames.len(), FRAMES);
    assert_eq!(stats.concealed, 0);
    assert!(frames.iter().all(|f| f.len() == 400 * 300));
    // The rate control spends what it is given, not more (one frame of burst).
    let bits: usize = enc
        .frames
        .iter()
        .map(|f| 8 * fcv::frame_record_len(f.len()))
        .sum();
    let kbps = bits as f64 / (FRAMES as f64 / 25.0) / 1000.0;
    assert!(kbps <= 8.0 * 1.15, "{kbps:.2} kbit/s for 8");
    let ssim = face_ssim(&frames);
    assert!(ssim > 0.7, "face SSIM {ssim:.3}");
}

#[test]
fn texture_updates_help_on_the_sample_clip() {
    // Every area a candidate, so a few frames of a calm clip update something.
    let mut cfg = EncoderConfig::new(16.0);
    cfg.thresholds = [1.01; 9];
    let (file_on, enc) = encoded(&cfg);
    assert!(
        enc.report.sent.iter().sum::<usize>() > 0,
        "no texture was sent"
    );
    let mut off = cfg.clone();
    off.textures = TextureMode::Off;
    let (file_off, _) = encoded(&off);
    let on = face_ssim(&decode(&fcv::parse(&file_on).unwrap()).0);
    let none = face_ssim(&decode(&fcv::parse(&file_off).unwrap()).0);
    println!("face SSIM: textures {on:.4}, none {none:.4}");
    assert!(on > none, "textures {on:.4} <= none {none:.4}");
}

#[test]
fn residuals_spend_the_rate_and_help_where_the_thesis_sends_nothing() {
    // The sample clip is calm: the thesis's thresholds find little active, and only the
    // active areas get eigen textures. Residuals need no basis.
    // The area layer alone: the novelty blocks would spend what either leaves.
    let mut cfg = EncoderConfig::new(8.0);
    cfg.novelty = false;
    let (file_on, on) = &encoded(&cfg);
    cfg.residual = false;
    let (file_off, off) = encoded(&cfg);
    let kbps = |e: &encoder::Encoded| {
        let bits: usize = e
            .frames
            .iter()
            .map(|f| 8 * fcv::frame_record_len(f.len()))
            .sum();
        bits as f64 / (FRAMES as f64 / 25.0) / 1000.0
    };
    let (k_on, k_off) = (kbps(on), kbps(&off));
    assert!(on.report.residual_sent.iter().sum::<usize>() > 0);
    assert_eq!(off.report.residual_sent.iter().sum::<usize>(), 0);
    assert!(k_on >= 8.0 * 0.85, "{k_on:.2} kbit/s for 8 with residuals");
    let s_on = face_ssim(&decode(&fcv::parse(file_on).unwrap()).0);
    let s_off = face_ssim(&decode(&fcv::parse(&file_off).unwrap()).0);
    println!(
        "8 kbit/s: residuals {k_on:.2} kbit/s SSIM {s_on:.4}, eigen only {k_off:.2} / {s_off:.4}"
    );
    assert!(s_on > s_off, "residuals {s_on:.4} <= eigen only {s_off:.4}");
}

#[test]
fn the_residuals_base_is_the_reference_warped_through_its_own_mesh() {
    // Both ends sample the reference at the texel centres; the encoder's textures come through
    // the mesh. On the reference frame the two must agree.
    let (file, _) = stream_8k();
    let s = fcv::parse(file).unwrap();
    let setup = Setup::from_bytes(&open_setup(&s.setup).unwrap()).unwrap();
    let reference = facecall::codec::decoder::decode_reference(
        &setup.reference_jpeg,
        setup.width,
        setup.height,
    )
    .unwrap();
    let base = setup.reference_textures(reference.as_raw());
    let pls: Vec<_> = setup.areas.iter().map(|a| a.placement.clone()).collect();
    let mesh = &setup.motion.reference;
    let table = toi::warp_table(&pls, mesh, &facecall::model::FaceMesh::generic().triangles);
    let v: Vec<[f32; 2]> = mesh.iter().map(|p| [p.x, p.y]).collect();
    let warped = toi::extract(
        &CpuKernels,
        &pls,
        &table,
        reference.as_raw(),
        setup.width,
        setup.height,
        &v,
    );
    let worst = base
        .iter()
        .flatten()
        .zip(warped.iter().flatten())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(
        worst < 0.05,
        "sampled and warped differ by {worst} grey levels"
    );
}

#[test]
fn a_files_motion_after_its_first_frame_goes_as_its_change() {
    let (file, _) = stream_8k();
    let s = fcv::parse(file).unwrap();
    let dec = facecall::codec::decoder::Decoder::new(&s.setup, None).unwrap();
    let from_last: Vec<bool> = s
        .frames
        .iter()
        .map(|f| {
            let p = FrameParams::read(f, dec.layout()).unwrap();
            p.face.is_some_and(|f| f.from_last)
        })
        .collect();
    assert!(!from_last[0], "the first frame's motion stands alone");
    // The sample clip is shorter than a second: every frame after the first is a change.
    assert!(from_last.len() > 2);
    assert!(from_last[1..from_last.len().min(25)].iter().all(|x| *x));
    if from_last.len() > 25 {
        assert!(!from_last[25]);
    }
}

#[test]
fn lost_and_damaged_packets_are_concealed_without_losing_frames() {
    let (file, _) = stream_8k();
    let s = fcv::parse(file).unwrap();
    let full = decode(&s).0;
    // Drop a third, damage one: every frame still comes out, the first frames equal.
    let mut frames = drop_packets(&s.frames, 0.3, 7);
    let dropped = s.frames.len() - frames.len();
    assert!(dropped > 0);
    let last = frames.len() - 1;
    frames[last][3] ^= 0x55;
    let lossy = fcv::Stream {
        setup: s.setup.clone(),
        frames,
        trailing: 0,
    };
    let (out, stats) = decode(&lossy);
    assert_eq!(out.len(), FRAMES);
    assert!(stats.concealed > dropped, "{} concealed", stats.concealed);
    assert_eq!(stats.damaged, 1);
    let ssim_full = face_ssim(&full);
    let ssim_lossy = face_ssim(&out);
    assert!(
        ssim_lossy > ssim_full - 0.1,
        "{ssim_lossy:.3} vs {ssim_full:.3}"
    );
}

#[test]
fn damaged_streams_are_errors_or_concealed_never_panics() {
    let (file, enc) = stream_8k();
    // The packets carry novelty blocks, so the damage below reaches their fields too.
    assert!(enc.report.novelty_blocks > 0.0, "{:?}", enc.report);
    let s = fcv::parse(file).unwrap();
    let dec = facecall::codec::decoder::Decoder::new(&s.setup, None).unwrap();
    // Every single-byte flip of a frame packet is caught by its checksum or its parser.
    let p = &s.frames[FRAMES / 2];
    for i in 0..p.len() {
        let mut bad = p.clone();
        bad[i] ^= 0x01;
        assert!(
            FrameParams::read(&bad, dec.layout()).is_err(),
            "flip at {i}"
        );
    }
    // Damage behind a valid checksum reaches the bit parser (residual levels included): an
    // error or a frame of the stream's size, never a panic.
    let mut dec = dec;
    let mut seed = 0x9e37_79b9_u32;
    let mut next = move || {
        seed ^= seed << 13;
        seed ^= seed >> 17;
        seed ^= seed << 5;
        seed
    };
    let (mut ok, mut refused) = (0, 0);
    for _ in 0..1000 {
        let p = &s.frames[next() as usize % s.frames.len()];
        let mut bits = facecall::codec::packet::frame_bits(p).unwrap().to_vec();
        match next() % 3 {
            0 if !bits.is_empty() => {
                let n = bits.len();
                bits[next() as usize % n] ^= 1 << (next() % 8);
            }
            1 => bits.truncate(next() as usize % (bits.len() + 1)),
            _ => bits.extend((0..next() % 40).map(|_| next() as u8)),
        }
        let bad = facecall::codec::packet::frame_from_bits(p[1], &bits);
        match dec.frame(&CpuKernels, &bad) {
            Ok((_, img)) => {
                assert_eq!(img.dimensions(), (400, 300));
                ok += 1;
            }
            Err(_) => refused += 1,
        }
    }
    println!("damaged frame packets behind a valid CRC: {ok} decoded, {refused} refused");
    assert!(refused > 0);
    // Truncated and garbage setups are refused with a reason.
    for cut in [0, 1, 9, s.setup.len() / 2, s.setup.len() - 1] {
        assert!(facecall::codec::decoder::Decoder::new(&s.setup[..cut], None).is_err());
    }
    let mut bad = s.setup.clone();
    let mid = bad.len() / 2;
    bad[mid] ^= 0xff;
    assert!(facecall::codec::decoder::Decoder::new(&bad, None).is_err());
    // A file cut in the middle of a frame record keeps what came before.
    let cut = fcv::parse(&file[..file.len() - 2]).unwrap();
    assert!(cut.truncated());
    let (out, _) = decode(&cut);
    assert_eq!(out.len(), FRAMES, "padded to the setup's frame count");
    assert!(fcv::parse(b"not a stream").is_err());
}

#[test]
fn the_setup_round_trips_exactly() {
    let (file, _) = stream_8k();
    let s = fcv::parse(file).unwrap();
    let body = open_setup(&s.setup).unwrap();
    let setup = Setup::from_bytes(&body).unwrap();
    assert_eq!(setup.to_bytes(), body);
    let rows = setup.motion.basis.rows.len();
    assert_eq!(rows, 4, "the four action units");
    for a in &setup.motion.basis.rows {
        for b in &setup.motion.basis.rows {
            let d: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            assert!((d - if std::ptr::eq(a, b) { 1.0 } else { 0.0 }).abs() < 1e-3);
        }
    }
}

#[test]
fn analysis_by_synthesis_finds_a_known_shift() {
    // The decoded reference, moved 3 px right and 2 px up: the fitter must find t = (3, -2)
    // from a start 2 px off, with no deformation.
    let (file, _) = stream_8k();
    let s = fcv::parse(file).unwrap();
    let dec = facecall::codec::decoder::Decoder::new(&s.setup, None).unwrap();
    let reference = dec.reference();
    let (w, h) = reference.dimensions();
    let mut moved = vec![0u8; (w * h * 4) as usize];
    for y in 0..h as i32 {
        for x in 0..w as i32 {
            let (sx, sy) = (
                (x - 3).clamp(0, w as i32 - 1),
                (y + 2).clamp(0, h as i32 - 1),
            );
            let p = reference.get_pixel(sx as u32, sy as u32).0;
            moved[((y as u32 * w + x as u32) * 4) as usize..][..4].copy_from_slice(&p);
        }
    }
    let coder = &dec.setup.motion;
    let fitter = facecall::codec::refine::Fitter::new(
        coder,
        &facecall::model::FaceMesh::generic().triangles,
        reference.as_raw(),
        w,
        h,
        2,
    );
    let mut start = vec![1.0f32, -0.5, 0.0, 0.0, 0.0, 0.0];
    start.extend(vec![0.0; coder.basis.rows.len()]);
    let theta = fitter.refine(&CpuKernels, coder, &moved, w, h, &start);
    assert!(
        (theta[0] - 3.0).abs() < 0.3 && (theta[1] + 2.0).abs() < 0.3,
        "found t = ({:.2}, {:.2})",
        theta[0],
        theta[1]
    );
    // No scale, roll or turn was applied.
    assert!(theta[2..6].iter().all(|v| v.abs() < 0.02), "{theta:?}");
}

#[test]
fn the_reference_is_the_most_typical_face_both_ways() {
    // A file's pre-scan (`clip::typical_frame`) and a call's kept window
    // (`Tracker::typical_in_window`) choose the same frame of the same clip.
    let spec = clip().to_string_lossy().into_owned();
    let n = 24;
    let mut src = open_source(&spec).unwrap();
    let scanned = facecall::pipeline::clip::typical_frame(&CpuKernels, src.as_mut(), Some(n))
        .unwrap()
        .expect("the sample has faces");
    let mut src = open_source(&spec).unwrap();
    let info = src.info().clone();
    let mut t = facecall::pipeline::sender::Tracker::new(
        &CpuKernels,
        &info,
        facecall::model::FaceModel::generic(),
    )
    .unwrap();
    t.typical_in_window();
    for _ in 0..n {
        let f = src.next_frame().unwrap().unwrap();
        t.track(&CpuKernels, &f.rgba).unwrap();
    }
    let an = t.take_analysis().unwrap();
    eprintln!("reference: frame {scanned} of {n}");
    assert_eq!(an.reference_index, scanned);
    // Every kept face has its textures through the moved reference's placements.
    for i in 0..an.frames {
        assert_eq!(
            an.meshes[i].is_some(),
            an.textures[i].is_some(),
            "frame {i}"
        );
    }
    assert!(an.textures[an.reference_index].is_some());
}

/// The stream's setup with its frame count replaced and its checksum re-sealed, as anyone can.
fn resealed(s: &fcv::Stream, edit: impl FnOnce(&mut Vec<u8>)) -> fcv::Stream {
    let mut body = open_setup(&s.setup).unwrap();
    edit(&mut body);
    fcv::Stream {
        setup: facecall::codec::packet::seal_setup(&body),
        frames: s.frames.clone(),
        trailing: 0,
    }
}

/// The setup body's frame count: after the size (2 × u16) and the rate (2 × u32).
const FRAMES_AT: usize = 12;

#[test]
fn a_resealed_frame_count_cannot_make_the_decoder_write_without_end() {
    use facecall::codec::stream::{describe_end, TAIL_SECONDS};
    let (file, _) = stream_8k();
    let s = fcv::parse(file).unwrap();
    let fps = Setup::from_bytes(&open_setup(&s.setup).unwrap())
        .unwrap()
        .fps();
    let tail = (TAIL_SECONDS * fps).ceil() as usize;
    let claim = resealed(&s, |b| {
        b[FRAMES_AT..FRAMES_AT + 4].copy_from_slice(&2000u32.to_le_bytes())
    });
    let (out, stats) = decode(&claim);
    assert_eq!(out.len(), FRAMES + tail, "the packets' frames and the tail");
    assert_eq!((stats.tail, stats.missing()), (tail, 2000 - FRAMES - tail));
    let note = describe_end(&claim, &stats).unwrap();
    assert!(
        note.contains("counts 2000 frames") && note.contains(&format!("reach {FRAMES}")),
        "{note}"
    );
    // A count past a day of frames is refused with the reason.
    let absurd = resealed(&s, |b| {
        b[FRAMES_AT..FRAMES_AT + 4].copy_from_slice(&u32::MAX.to_le_bytes())
    });
    let e = decode_stream(&CpuKernels, None, &absurd, &mut |_| Ok(()))
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(e.contains("4294967295 frames") && e.contains("days"), "{e}");
    // A frame rate that would make the tail itself huge is refused too.
    let fast = resealed(&s, |b| {
        b[4..12].copy_from_slice(&[255, 255, 255, 255, 1, 0, 0, 0])
    });
    assert!(decode_stream(&CpuKernels, None, &fast, &mut |_| Ok(())).is_err());
}

#[test]
fn bytes_appended_to_a_whole_stream_are_named_as_such() {
    use facecall::codec::stream::describe_end;
    let (file, _) = stream_8k();
    let mut long = file.clone();
    long.extend_from_slice(b"\xff\xff\xff garbage after the end");
    let s = fcv::parse(&long).unwrap();
    assert!(s.truncated());
    let (out, stats) = decode(&s);
    assert_eq!(out.len(), FRAMES);
    let note = describe_end(&s, &stats).unwrap();
    assert!(
        note.contains("not part of the stream") && !note.contains("cut short"),
        "{note}"
    );
    // The whole stream has nothing to say; a cut one says it is cut.
    assert!(describe_end(&fcv::parse(file).unwrap(), &stats).is_none());
    let cut = fcv::parse(&file[..file.len() - 2]).unwrap();
    let (_, stats) = decode(&cut);
    let note = describe_end(&cut, &stats).unwrap();
    assert!(note.contains("cut short"), "{note}");
}

/// Seeded mutations of the setup body, re-sealed so they pass the checksum: the counts, the
/// rate and random bytes. Each decode is an error or ends with a bounded output.
#[test]
fn resealed_mutated_setups_decode_boundedly_or_are_refused() {
    use facecall::codec::stream::TAIL_SECONDS;
    let (file, _) = stream_8k();
    let full = fcv::parse(file).unwrap();
    // Three packets are enough to reach every count; more would only cost decode time.
    let s = fcv::Stream {
        setup: full.setup.clone(),
        frames: full.frames[..3].to_vec(),
        trailing: 0,
    };
    let body_len = open_setup(&s.setup).unwrap().len();
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let max_tail = (TAIL_SECONDS * facecall::codec::setup::MAX_FPS).ceil() as usize;
    let (mut decoded, mut refused) = (0, 0);
    for i in 0..120 {
        let m = resealed(&s, |b| match i % 4 {
            // The frame count, the rate's numerator or denominator: any u32.
            0 => b[FRAMES_AT..FRAMES_AT + 4].copy_from_slice(&(next() as u32).to_le_bytes()),
            1 => b[4..8].copy_from_slice(&(next() as u32).to_le_bytes()),
            2 => b[8..12].copy_from_slice(&(next() as u32).to_le_bytes()),
            _ => {
                for _ in 0..1 + next() % 4 {
                    let at = next() as usize % body_len;
                    b[at] ^= 1 << (next() % 8);
                }
            }
        });
        let mut written = 0usize;
        match decode_stream(&CpuKernels, None, &m, &mut |_| {
            written += 1;
            Ok(())
        }) {
            Ok(stats) => {
                decoded += 1;
                assert_eq!(stats.frames, written);
                assert!(
                    written <= 3 * 128 + max_tail,
                    "mutation {i}: {written} frames from 3 packets"
                );
            }
            Err(e) => {
                refused += 1;
                assert!(!e.to_string().is_empty());
            }
        }
    }
    println!("re-sealed mutated setups: {decoded} decoded, {refused} refused");
    assert!(decoded > 0 && refused > 0);
}

/// The sample clip's frames with a hand-like object (skin-coloured, textured) raised over the
/// mouth from frame 4 on, where the tracked mesh still sees the face: what the model cannot
/// explain.
struct Painted {
    info: facecall::capture::SourceInfo,
    frames: std::vec::IntoIter<facecall::capture::Frame>,
}

impl FrameSource for Painted {
    fn info(&self) -> &facecall::capture::SourceInfo {
        &self.info
    }
    fn next_frame(
        &mut self,
    ) -> Result<Option<facecall::capture::Frame>, facecall::capture::CaptureError> {
        Ok(self.frames.next())
    }
}

/// The painted frames, and per frame the hand's pixels.
fn painted() -> (Vec<facecall::capture::Frame>, Vec<Vec<bool>>) {
    let an = analysis();
    let mut src = open_source(&clip().to_string_lossy()).unwrap();
    let (mut frames, mut hands) = (Vec::new(), Vec::new());
    for i in 0..FRAMES {
        let mut f = src.next_frame().unwrap().unwrap();
        let mut hand = vec![false; (f.width * f.height) as usize];
        if let (true, Some(m)) = (i >= 4, an.meshes[i].as_ref()) {
            let lo = m.iter().fold(glam::Vec2::MAX, |a, p| a.min(*p));
            let hi = m.iter().fold(glam::Vec2::MIN, |a, p| a.max(*p));
            let (c, r) = (
                glam::Vec2::new(0.5 * (lo.x + hi.x), lo.y + 0.8 * (hi.y - lo.y)),
                glam::Vec2::new(0.3 * (hi.x - lo.x), 0.25 * (hi.y - lo.y)),
            );
            for y in 0..f.height {
                for x in 0..f.width {
                    let d = (glam::Vec2::new(x as f32, y as f32) - c) / r;
                    if d.length() < 1.0 {
                        let k = ((y * f.width + x) * 4) as usize;
                        let crease = if (x / 3) % 2 == 0 { 12 } else { 0 };
                        f.rgba[k..k + 3].copy_from_slice(&[205 + crease, 150 + crease, 120]);
                        hand[(y * f.width + x) as usize] = true;
                    }
                }
            }
        }
        frames.push(f);
        hands.push(hand);
    }
    (frames, hands)
}

#[test]
fn a_hand_over_the_face_is_drawn_by_the_novelty_layer_and_not_by_the_model() {
    let (frames, hands) = painted();
    let code = |novelty: bool, textures: TextureMode| {
        let mut cfg = EncoderConfig::new(32.0);
        cfg.novelty = novelty;
        cfg.textures = textures;
        let mut src = Painted {
            info: open_source(&clip().to_string_lossy())
                .unwrap()
                .info()
                .clone(),
            frames: frames.clone().into_iter(),
        };
        let enc = facecall::pipeline::clip::encode(&CpuKernels, analysis(), &mut src, &cfg, false)
            .unwrap();
        let mut file = Vec::new();
        fcv::write(&mut file, &enc.setup, &enc.frames).unwrap();
        (decode(&fcv::parse(&file).unwrap()).0, enc.report)
    };
    // Mean absolute luma error over the hand in the last frames (it came in at frame 4).
    let hand_error = |decoded: &[Vec<u8>]| {
        let (mut sum, mut n) = (0.0, 0usize);
        for i in FRAMES - 3..FRAMES {
            let y = facecall::codec::score::luma(&frames[i].rgba);
            for (k, _) in hands[i].iter().enumerate().filter(|(_, h)| **h) {
                sum += (y[k] as f64 - decoded[i][k] as f64).abs();
                n += 1;
            }
        }
        sum / n.max(1) as f64
    };
    let (with, report) = code(true, TextureMode::Seam);
    let (without, _) = code(false, TextureMode::Seam);
    let (alone, _) = code(true, TextureMode::Off);
    let (e_with, e_without, e_alone) =
        (hand_error(&with), hand_error(&without), hand_error(&alone));
    println!(
        "hand: mean |error| {e_with:.1} with the novelty layer ({:.1} blocks a frame, {:.0} bits), {e_without:.1} without, {e_alone:.1} with it alone (no area textures)",
        report.novelty_blocks, report.novelty_bits
    );
    assert!(report.novelty_blocks > 0.0 && report.novelty_bits > 0.0);
    // Alone, the blocks draw the hand; beside the areas' textures, which take most of the
    // bits (their gain is reckoned per frame, the blocks' is held), less of it.
    assert!(
        e_alone < 0.3 * e_without,
        "{e_alone:.1} alone, {e_without:.1} without"
    );
    assert!(
        e_with < 0.75 * e_without,
        "{e_with:.1} with, {e_without:.1} without"
    );
}

#[test]
fn a_quick_setup_is_small_decodes_and_refuses_mutations_without_a_panic() {
    // A progressive call's first setup: from the first face, reference at a quarter size
    // without its JPEG tables, the mesh predicted at 1/4 px, generation 0.
    let mut cfg = EncoderConfig::new(8.0).quick(true);
    cfg.train_frames = Some(1);
    let (file, enc) = encoded(&cfg);
    assert!(enc.setup.len() < 2_400, "{} bytes", enc.setup.len());
    let s = fcv::parse(&file).unwrap();
    let body = open_setup(&s.setup).unwrap();
    let setup = Setup::from_bytes(&body).unwrap();
    assert_eq!(setup.generation, Some(0));
    assert_eq!(
        setup.to_bytes(),
        body,
        "a read quick setup writes back to its bytes"
    );
    let (frames, stats) = decode(&s);
    assert_eq!(stats.damaged, 0);
    let ssim = face_ssim(&frames);
    println!(
        "quick setup: {} bytes, face SSIM {ssim:.4}",
        enc.setup.len()
    );
    assert!(ssim > 0.8, "{ssim}");
    // On a path that shows no queue: the reference at half size, a larger setup that the
    // frames start from sharper.
    let mut wide = EncoderConfig::new(8.0).quick(false);
    wide.train_frames = Some(1);
    let (wide_file, wide_enc) = encoded(&wide);
    let (wide_frames, _) = decode(&fcv::parse(&wide_file).unwrap());
    let wide_ssim = face_ssim(&wide_frames);
    println!(
        "wide path's quick setup: {} bytes, face SSIM {wide_ssim:.4}",
        wide_enc.setup.len()
    );
    assert!(
        wide_enc.setup.len() > enc.setup.len() && wide_enc.setup.len() < 3 * enc.setup.len(),
        "{} bytes",
        wide_enc.setup.len()
    );
    assert!(wide_ssim > ssim, "{wide_ssim} against {ssim}");
    // Flipped bytes anywhere in the body: an error or a setup, never a panic.
    let mut seed = 0x2545_f491_u32;
    let mut next = || {
        seed ^= seed << 13;
        seed ^= seed >> 17;
        seed ^= seed << 5;
        seed
    };
    let mut refused = 0;
    for _ in 0..1000 {
        let mut b = body.clone();
        for _ in 0..1 + next() % 3 {
            let i = next() as usize % b.len();
            b[i] ^= 1 << (next() % 8);
        }
        if Setup::from_bytes(&b)
            .and_then(|s| facecall::codec::decoder::Decoder::from_setup(s, None))
            .is_err()
        {
            refused += 1;
        }
    }
    println!("mutated quick setups refused: {refused} of 1000");
}
