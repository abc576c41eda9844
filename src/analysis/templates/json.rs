//! The JSON of `analyze` for the templates: `shapes` (parameters and confidences per
//! organ), `points` (iBUG-68), `iris` and `fiducials`, image coordinates rounded to 0.01 px.

use super::FeatureSet;
use serde_json::{json, Map, Value};

fn r2(v: f32) -> f64 {
    ((v as f64) * 100.0).round() / 100.0
}

fn pt(p: (f32, f32)) -> Value {
    json!([r2(p.0), r2(p.1)])
}

pub fn shapes(s: &FeatureSet) -> Value {
    let mut m = Map::new();
    for (e, name) in ["eye_l", "eye_r"].iter().enumerate() {
        let f = &s.eyes[e];
        let l = &f.lids;
        m.insert(
            name.to_string(),
            json!({
                "centre": pt((l.cx, l.cy)), "angle": r2(l.angle), "w": r2(l.w),
                "h1": r2(l.h1), "h2": r2(l.h2),
                "iris": [r2(f.iris.x), r2(f.iris.y), r2(f.iris.r)],
                "hough": r2(f.iris.votes), "edge": r2(f.edge), "sclera": r2(f.sclera),
                "confidence": r2(f.edge.clamp(0.0, 1.0)),
            }),
        );
    }
    for (b, name) in ["brow_l", "brow_r"].iter().enumerate() {
        if let Some(br) = &s.brows[b] {
            m.insert(
                name.to_string(),
                json!({
                    "ends": [pt(br.point(0.0, 0.0)), pt(br.point(1.0, 0.0))],
                    "width_ok": br.width_ok,
                    "confidence": if br.width_ok { 1.0 } else { 0.5 },
                }),
            );
        }
    }
    if let Some(mo) = &s.mouth {
        let n = if mo.open { 4 } else { 3 };
        m.insert(
            "mouth".into(),
            json!({
                "open": mo.open,
                "corners": [pt(mo.curve_point(0, -mo.l)), pt(mo.curve_point(0, mo.l))],
                "h": mo.h[..n].iter().map(|&h| r2(h)).collect::<Vec<_>>(),
                "angle": r2(mo.frame.angle()),
                "accepted": mo.accepted,
                "e_region": r2(mo.e_region), "e_edge": r2(mo.e_edge),
                "confidence": if mo.accepted { 1.0 } else { 0.0 },
            }),
        );
    }
    for (i, name) in ["nostril_l", "nostril_r"].iter().enumerate() {
        if let Some(n) = &s.nostrils[i] {
            m.insert(
                name.to_string(),
                json!({
                    "origin": pt((n.ox, n.oy)), "phi": r2(n.phi), "a": r2(n.a), "s": r2(n.s),
                    "found": n.found, "confidence": if n.found { 1.0 } else { 0.5 },
                }),
            );
        }
    }
    for (i, name) in ["nose_side_l", "nose_side_r"].iter().enumerate() {
        if let Some(n) = &s.sides[i] {
            m.insert(
                name.to_string(),
                json!({ "ns1": pt(n.ns1), "ns2": pt(n.point(1.0)), "h": r2(n.h) }),
            );
        }
    }
    if let Some(c) = &s.chin {
        m.insert(
            "chin".into(),
            json!({
                "b_l": pt(c.point(-1.0, 1.0)), "b_r": pt(c.point(1.0, 1.0)),
                "a": pt(c.point(1.0, 0.0)), "energy": r2(c.energy),
            }),
        );
    }
    m.insert("tracked".into(), json!(s.tracked));
    m.insert("cost".into(), json!(s.stats));
    Value::Object(m)
}

pub fn points(s: &FeatureSet) -> Value {
    point_map(&s.points)
}

/// `{"36": [x, y], ...}`.
pub fn point_map(points: &std::collections::BTreeMap<u32, (f32, f32)>) -> Value {
    let mut m = Map::new();
    for (&i, &p) in points {
        m.insert(i.to_string(), pt(p));
    }
    Value::Object(m)
}

pub fn iris(s: &FeatureSet) -> Value {
    let i = |e: usize| {
        let r = &s.eyes[e].iris;
        json!([r2(r.x), r2(r.y), r2(r.r)])
    };
    json!({"left": i(0), "right": i(1)})
}

/// `{"left": [x, y, r], "right": [x, y, r]}` from two irises found elsewhere (None unless both
/// were).
pub fn iris_pair(i: [Option<[f32; 3]>; 2]) -> Option<Value> {
    let [Some(l), Some(r)] = i else { return None };
    let v = |c: [f32; 3]| json!([r2(c[0]), r2(c[1]), r2(c[2])]);
    Some(json!({"left": v(l), "right": v(r)}))
}

pub fn fiducials(s: &FeatureSet) -> Value {
    fiducial_list(&s.fiducial_points)
}

/// `[[x, y] | null, ...]`.
pub fn fiducial_list(points: &[Option<(f32, f32)>]) -> Value {
    Value::Array(points.iter().map(|p| p.map_or(Value::Null, pt)).collect())
}
