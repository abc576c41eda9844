//! Scoring `analyze` output against reference landmarks (../shared/data/landmarks) with the
//! bars of the localization issue, and comparing two runs (GPU vs CPU).

use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;

/// Read a JSON-lines file into one `Value` per frame, keyed by its "frame" field.
pub fn read_jsonl(path: &Path) -> anyhow::Result<BTreeMap<u64, Value>> {
    let text =
        std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let mut out = BTreeMap::new();
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let v: Value = serde_json::from_str(line)
            .map_err(|e| anyhow::anyhow!("{}:{}: {e}", path.display(), i + 1))?;
        let f = v
            .get("frame")
            .and_then(Value::as_u64)
            .ok_or_else(|| anyhow::anyhow!("{}:{}: no \"frame\"", path.display(), i + 1))?;
        out.insert(f, v);
    }
    Ok(out)
}

fn rect(v: Option<&Value>) -> Option<[f64; 4]> {
    let a = v?.as_array()?;
    if a.len() != 4 {
        return None;
    }
    Some([
        a[0].as_f64()?,
        a[1].as_f64()?,
        a[2].as_f64()?,
        a[3].as_f64()?,
    ])
}

fn inside(r: &[f64; 4], p: (f64, f64)) -> bool {
    // Reference points are rounded to whole pixels: allow the half pixel.
    p.0 >= r[0] - 0.5 && p.0 <= r[2] + 0.5 && p.1 >= r[1] - 0.5 && p.1 <= r[3] + 0.5
}

pub fn points(v: &Value) -> BTreeMap<u32, (f64, f64)> {
    let mut out = BTreeMap::new();
    if let Some(obj) = v.get("points").and_then(Value::as_object) {
        for (k, p) in obj {
            if let (Ok(i), Some(a)) = (k.parse::<u32>(), p.as_array()) {
                if let (Some(x), Some(y)) = (
                    a.first().and_then(Value::as_f64),
                    a.get(1).and_then(Value::as_f64),
                ) {
                    out.insert(i, (x, y));
                }
            }
        }
    }
    out
}

pub const ORGAN_POINTS: [(&str, std::ops::RangeInclusive<u32>); 4] = [
    ("eye_l", 36..=41),
    ("eye_r", 42..=47),
    ("nose", 31..=35),
    ("mouth", 48..=67),
];

/// The bars of one clip.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ClipScore {
    pub frames: usize,
    pub face_frames: usize,
    pub nonface_frames: usize,
    /// Fraction of reference-face frames we call face.
    pub face_recall: f64,
    /// Fraction of no-face frames we call no face (1 when there are none).
    pub nonface_correct: f64,
    /// Face frames with points: fraction whose head box holds ≥ 95 % of the 68 points.
    pub head_ok: f64,
    pub scored_frames: usize,
    /// The same bar for the motion-silhouette head box alone (frames without one count as misses).
    pub motion_head_ok: f64,
    /// Per organ: fraction of face frames with points whose window holds all the organ's points.
    pub windows_ok: BTreeMap<String, f64>,
}

pub fn score(ours: &BTreeMap<u64, Value>, reference: &BTreeMap<u64, Value>) -> ClipScore {
    let mut s = ClipScore {
        frames: reference.len(),
        ..Default::default()
    };
    let (mut face_hits, mut nonface_hits, mut head_hits) = (0usize, 0usize, 0usize);
    let mut motion_hits = 0usize;
    let mut win_hits: BTreeMap<&str, usize> = BTreeMap::new();
    for (f, r) in reference {
        let ref_face = r.get("face").and_then(Value::as_bool).unwrap_or(false);
        let o = ours.get(f);
        let our_face = o
            .and_then(|o| o.get("face"))
            .and_then(Value::as_bool)
            .unwrap_or(false);
        if !ref_face {
            s.nonface_frames += 1;
            nonface_hits += (!our_face) as usize;
            continue;
        }
        s.face_frames += 1;
        face_hits += our_face as usize;
        let pts = points(r);
        if pts.len() < 68 {
            continue;
        }
        s.scored_frames += 1;
        let holds = |r: &[f64; 4]| {
            let n_in = pts.values().filter(|&&p| inside(r, p)).count();
            n_in as f64 >= 0.95 * pts.len() as f64
        };
        if let Some(mh) = rect(o.and_then(|o| o.get("motion_head"))) {
            motion_hits += holds(&mh) as usize;
        }
        let Some(o) = o.filter(|_| our_face) else {
            continue;
        };
        if let Some(hb) = rect(o.get("head")) {
            let n_in = pts.values().filter(|&&p| inside(&hb, p)).count();
            head_hits += (n_in as f64 >= 0.95 * pts.len() as f64) as usize;
        }
        for (name, range) in ORGAN_POINTS.iter() {
            let win = rect(o.get("windows").and_then(|w| w.get(*name)));
            let ok = win.is_some_and(|wr| {
                range
                    .clone()
                    .all(|i| pts.get(&i).is_some_and(|&p| inside(&wr, p)))
            });
            *win_hits.entry(name).or_default() += ok as usize;
        }
    }
    let frac = |a: usize, b: usize| if b == 0 { 1.0 } else { a as f64 / b as f64 };
    s.face_recall = frac(face_hits, s.face_frames);
    s.nonface_correct = frac(nonface_hits, s.nonface_frames);
    s.head_ok = frac(head_hits, s.scored_frames);
    s.motion_head_ok = frac(motion_hits, s.scored_frames);
    for (name, _) in ORGAN_POINTS.iter() {
        s.windows_ok.insert(
            name.to_string(),
            frac(*win_hits.get(name).unwrap_or(&0), s.scored_frames),
        );
    }
    s
}

/// Largest coordinate difference between the windows, head boxes and template points of two
/// runs, and the number of frames whose face decision (or set of points) differs.
pub fn compare(a: &BTreeMap<u64, Value>, b: &BTreeMap<u64, Value>) -> (f64, usize) {
    let mut max_diff: f64 = 0.0;
    let mut face_diff = 0;
    for (f, va) in a {
        let Some(vb) = b.get(f) else {
            face_diff += 1;
            continue;
        };
        if va.get("face") != vb.get("face") {
            face_diff += 1;
            continue;
        }
        let mut pairs = vec![(rect(va.get("head")), rect(vb.get("head")))];
        for (name, _) in ORGAN_POINTS.iter() {
            pairs.push((
                rect(va.get("windows").and_then(|w| w.get(*name))),
                rect(vb.get("windows").and_then(|w| w.get(*name))),
            ));
        }
        for (ra, rb) in pairs {
            if let (Some(ra), Some(rb)) = (ra, rb) {
                for i in 0..4 {
                    max_diff = max_diff.max((ra[i] - rb[i]).abs());
                }
            }
        }
        // The template points too (a point only one run reports counts as a face difference).
        let (pa, pb) = (points(va), points(vb));
        if pa.len() != pb.len() {
            face_diff += 1;
            continue;
        }
        for (i, a) in &pa {
            if let Some(b) = pb.get(i) {
                max_diff = max_diff.max((a.0 - b.0).abs()).max((a.1 - b.1).abs());
            }
        }
    }
    (max_diff, face_diff)
}

/// The organ groups of the thesis's Table 3.1, as iBUG-68 indices (both sides).
pub const LANDMARK_GROUPS: [(&str, &[u32]); 6] = [
    ("eyes", &[36, 39, 37, 38, 40, 41, 42, 45, 43, 44, 46, 47]),
    ("brows", &[17, 19, 21, 22, 24, 26]),
    ("nose_sides", &[31, 35]),
    ("nostrils", &[32, 33, 34]),
    ("mouth", &[48, 51, 54, 57, 62, 66]),
    ("chin", &[8]),
];

/// Landmark accuracy of one clip against the reference points.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct LandmarkScore {
    /// Frames where the reference has points.
    pub ref_frames: usize,
    /// Of those, frames where we reported points.
    pub scored_frames: usize,
    /// Mean NME (error / reference outer-eye-corner distance 36–45) per group.
    pub nme: BTreeMap<String, f64>,
    /// Mean NME over all points of the groups.
    pub nme_all: f64,
    /// Mean NME over every point we reported.
    pub nme_reported: f64,
    /// Mean error in pixels over the group points (for the thesis's Table 3.1 scale).
    pub px_all: f64,
    /// RMS second difference of the group points' tracks, ours and the reference's, over the
    /// same frame triples, in units of the eye-corner distance.
    pub jitter: f64,
    pub jitter_ref: f64,
}

fn iod(p: &BTreeMap<u32, (f64, f64)>) -> Option<f64> {
    let (a, b) = (p.get(&36)?, p.get(&45)?);
    let d = ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt();
    (d > 1.0).then_some(d)
}

pub fn score_landmarks(
    ours: &BTreeMap<u64, Value>,
    reference: &BTreeMap<u64, Value>,
) -> LandmarkScore {
    let mut s = LandmarkScore::default();
    let mut group_sum: BTreeMap<&str, (f64, usize)> = BTreeMap::new();
    let (mut all, mut rep, mut px) = ((0.0, 0usize), (0.0, 0usize), 0.0);
    for (f, r) in reference {
        let rp = points(r);
        let Some(d) = iod(&rp) else { continue };
        s.ref_frames += 1;
        let Some(op) = ours.get(f).map(points).filter(|p| !p.is_empty()) else {
            continue;
        };
        s.scored_frames += 1;
        let err = |i: u32| -> Option<f64> {
            let (a, b) = (op.get(&i)?, rp.get(&i)?);
            Some(((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt())
        };
        for (name, idx) in LANDMARK_GROUPS.iter() {
            for &i in idx.iter() {
                if let Some(e) = err(i) {
                    let g = group_sum.entry(name).or_default();
                    g.0 += e / d;
                    g.1 += 1;
                    all.0 += e / d;
                    all.1 += 1;
                    px += e;
                }
            }
        }
        for &i in op.keys() {
            if let Some(e) = err(i) {
                rep.0 += e / d;
                rep.1 += 1;
            }
        }
    }
    let mean = |x: (f64, usize)| if x.1 == 0 { f64::NAN } else { x.0 / x.1 as f64 };
    for (name, _) in LANDMARK_GROUPS.iter() {
        s.nme.insert(
            name.to_string(),
            mean(*group_sum.get(name).unwrap_or(&(0.0, 0))),
        );
    }
    s.nme_all = mean(all);
    s.nme_reported = mean(rep);
    s.px_all = if all.1 == 0 {
        f64::NAN
    } else {
        px / all.1 as f64
    };
    // Jitter over frame triples where both tracks have the point.
    let (mut j_ours, mut j_ref, mut n) = (0.0, 0.0, 0usize);
    let frames: Vec<u64> = reference.keys().cloned().collect();
    for w in frames.windows(3) {
        if w[1] != w[0] + 1 || w[2] != w[1] + 1 {
            continue;
        }
        let rs: Vec<_> = w.iter().map(|f| points(&reference[f])).collect();
        let os: Vec<_> = w
            .iter()
            .map(|f| ours.get(f).map(points).unwrap_or_default())
            .collect();
        let Some(d) = iod(&rs[1]) else { continue };
        for (_, idx) in LANDMARK_GROUPS.iter() {
            for &i in idx.iter() {
                let get = |v: &Vec<BTreeMap<u32, (f64, f64)>>| -> Option<[(f64, f64); 3]> {
                    Some([*v[0].get(&i)?, *v[1].get(&i)?, *v[2].get(&i)?])
                };
                if let (Some(o), Some(r)) = (get(&os), get(&rs)) {
                    let dd = |p: [(f64, f64); 3]| {
                        (p[2].0 - 2.0 * p[1].0 + p[0].0).powi(2)
                            + (p[2].1 - 2.0 * p[1].1 + p[0].1).powi(2)
                    };
                    j_ours += dd(o) / (d * d);
                    j_ref += dd(r) / (d * d);
                    n += 1;
                }
            }
        }
    }
    if n > 0 {
        s.jitter = (j_ours / n as f64).sqrt();
        s.jitter_ref = (j_ref / n as f64).sqrt();
    }
    s
}

/// The records with `points` replaced by another field's points (e.g. "mesh_points"), so the
/// same scoring applies; records without that field lose their points.
pub fn with_points_from(records: &BTreeMap<u64, Value>, field: &str) -> BTreeMap<u64, Value> {
    records
        .iter()
        .map(|(&f, v)| {
            let mut v = v.clone();
            if let Some(obj) = v.as_object_mut() {
                match obj.get(field).cloned() {
                    Some(p) => obj.insert("points".into(), p),
                    None => obj.remove("points"),
                };
            }
            (f, v)
        })
        .collect()
}
