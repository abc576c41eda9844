//! The reference mesh in the setup, predicted: the generic model under one 3-D affine map
//! fitted to the mesh (x, y and depth), then each vertex as its step-quantized difference from
//! that prediction; a vertex the refinement inserted is predicted from its edge's two ends as
//! decoded (their mean, plus the generic model's own offset through the map), so only how the
//! adaptation bent the mesh is paid. Exp-Golomb codes, their order picked per kind of value.
//! At 1/16 px this is well under half the planar 16-bit table it replaces (deflated), which was
//! most of a quick setup's bytes.

use anyhow::{bail, Result};
use glam::{Vec2, Vec3};

use super::bits::{BitReader, BitWriter};
use super::packet::{Put, Reader};
use crate::model::FaceMesh;

/// Largest |difference| a vertex may carry, in steps (a bound for hostile setups).
const MAX_STEPS: i32 = 1 << 20;

/// How a vertex is predicted beyond the map: from the decoded vertices it names (their mean
/// difference from the map's), and whether it is an inserted one (its own code orders).
struct Pred {
    vertex: usize,
    from: Vec<usize>,
    inserted: bool,
}

/// Base vertices in index order, each from its base neighbours decoded before it (the
/// adaptation bends the mesh smoothly, so a neighbour's miss is the best guess of its own),
/// then inserted ones from their edge's two ends.
fn order(mesh: &FaceMesh) -> Vec<Pred> {
    let n = mesh.positions.len();
    let mut parent: Vec<Option<(usize, usize)>> = vec![None; n];
    for (&(a, b), &m) in &mesh.splits {
        if let Some(p) = parent.get_mut(m as usize) {
            *p = Some((a as usize, b as usize));
        }
    }
    let mut out = Vec::with_capacity(n);
    for i in (0..n).filter(|&i| parent[i].is_none()) {
        let mut from: Vec<usize> = mesh.neighbours[i]
            .iter()
            .filter_map(|&j| match parent[j as usize] {
                None => Some(j as usize),
                // Across a split edge: the edge's other end.
                Some((a, b)) if a == i => Some(b),
                Some((a, b)) if b == i => Some(a),
                Some(_) => None,
            })
            .filter(|&j| j < i && parent[j].is_none())
            .collect();
        from.sort_unstable();
        from.dedup();
        out.push(Pred {
            vertex: i,
            from,
            inserted: false,
        });
    }
    // Refined once, every insertion's ends are base vertices; a deeper refinement still
    // comes out right as long as each insertion follows its ends in index order.
    out.extend((0..n).filter_map(|i| {
        let (a, b) = parent[i]?;
        (a < i && b < i).then(|| Pred {
            vertex: i,
            from: vec![a, b],
            inserted: true,
        })
    }));
    out
}

/// The generic model's 3-D affine map to (x, y, depth): 3 rows of 4.
pub type Map = [[f32; 4]; 3];

/// Least-squares 3-D affine map from the generic model to (x, y, depth): 3 rows of 4.
fn fit(generic: &[Vec3], points: &[Vec2], depth: &[f32]) -> [[f32; 4]; 3] {
    let mut ata = [[0f64; 4]; 4];
    let mut atb = [[0f64; 3]; 4];
    for (i, g) in generic.iter().enumerate() {
        let a = [g.x as f64, g.y as f64, g.z as f64, 1.0];
        let b = [points[i].x as f64, points[i].y as f64, depth[i] as f64];
        for r in 0..4 {
            for c in 0..4 {
                ata[r][c] += a[r] * a[c];
            }
            for c in 0..3 {
                atb[r][c] += a[r] * b[c];
            }
        }
    }
    let mut out = [[0f32; 4]; 3];
    for (c, row) in out.iter_mut().enumerate() {
        let rhs = [atb[0][c], atb[1][c], atb[2][c], atb[3][c]];
        if let Some(x) = solve4(ata, rhs) {
            for k in 0..4 {
                row[k] = x[k] as f32;
            }
        }
    }
    out
}

/// Gaussian elimination with partial pivoting; None for a singular system.
fn solve4(mut a: [[f64; 4]; 4], mut b: [f64; 4]) -> Option<[f64; 4]> {
    for col in 0..4 {
        let p = (col..4).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[p][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, p);
        b.swap(col, p);
        let (pivot, pb) = (a[col], b[col]);
        for (row, br) in a.iter_mut().zip(b.iter_mut()).skip(col + 1) {
            let f = row[col] / pivot[col];
            for (v, p) in row.iter_mut().zip(pivot).skip(col) {
                *v -= f * p;
            }
            *br -= f * pb;
        }
    }
    let mut x = [0f64; 4];
    for r in (0..4).rev() {
        let s: f64 = (r + 1..4).map(|c| a[r][c] * x[c]).sum();
        x[r] = (b[r] - s) / a[r][r];
    }
    Some(x)
}

fn apply(m: &[[f32; 4]; 3], g: Vec3) -> [f32; 3] {
    m.map(|r| r[0] * g.x + r[1] * g.y + r[2] * g.z + r[3])
}

/// A vertex's prediction, from the map and the vertices decoded so far.
fn predict(m: &[[f32; 4]; 3], generic: &[Vec3], decoded: &[[f32; 3]], p: &Pred) -> [f32; 3] {
    let own = apply(m, generic[p.vertex]);
    if p.from.is_empty() {
        return own;
    }
    let mut miss = [0f32; 3];
    for &j in &p.from {
        let g = apply(m, generic[j]);
        for c in 0..3 {
            miss[c] += decoded[j][c] - g[c];
        }
    }
    let w = 1.0 / p.from.len() as f32;
    std::array::from_fn(|c| own[c] + w * miss[c])
}

/// The order byte of a kind of value that is zero throughout (none are written).
const ALL_ZERO: u32 = 255;

/// The best Exp-Golomb order for these values (`ALL_ZERO` when all are zero).
fn best_k(values: &[i32]) -> u32 {
    if values.iter().all(|&v| v == 0) {
        return ALL_ZERO;
    }
    (0..12u32)
        .min_by_key(|&k| {
            values
                .iter()
                .map(|&v| {
                    let u = (v.unsigned_abs() as u64) * 2 + (v > 0) as u64;
                    let len = 64 - (u + (1u64 << k)).leading_zeros() as u64;
                    2 * len - 1 - k as u64
                })
                .sum::<u64>()
        })
        .unwrap_or(0)
}

/// Appends the mesh: `step` (px), the map, the orders and the bits (length-prefixed).
/// Returns the positions and depths as the decoder will read them.
/// `map`: the one a read setup came with, so it writes back to the same bytes (None: fitted).
pub fn write(
    out: &mut Vec<u8>,
    points: &[Vec2],
    depth: &[f32],
    step: f32,
    map: Option<&Map>,
) -> (Vec<Vec2>, Vec<f32>) {
    let mesh = FaceMesh::generic();
    let generic = &mesh.positions;
    let m = map.copied().unwrap_or_else(|| fit(generic, points, depth));
    let order = order(&mesh);
    let mut decoded = vec![[0f32; 3]; generic.len()];
    // (class: base or inserted) × coordinate → the quantized differences, in order.
    let mut diffs: [[Vec<i32>; 3]; 2] = Default::default();
    for o in &order {
        let i = o.vertex;
        let p = predict(&m, generic, &decoded, o);
        let actual = [points[i].x, points[i].y, depth[i]];
        let class = o.inserted as usize;
        for c in 0..3 {
            let q = ((actual[c] - p[c]) / step)
                .round()
                .clamp(-MAX_STEPS as f32, MAX_STEPS as f32) as i32;
            diffs[class][c].push(q);
            decoded[i][c] = p[c] + q as f32 * step;
        }
    }
    let ks: [[u32; 3]; 2] =
        std::array::from_fn(|cl| std::array::from_fn(|c| best_k(&diffs[cl][c])));
    let mut w = BitWriter::new();
    let mut at = [[0usize; 3]; 2];
    for o in &order {
        let class = o.inserted as usize;
        for c in 0..3 {
            if ks[class][c] == ALL_ZERO {
                continue;
            }
            w.put_se(diffs[class][c][at[class][c]], ks[class][c]);
            at[class][c] += 1;
        }
    }
    out.f32(step);
    for row in &m {
        for &v in row {
            out.f32(v);
        }
    }
    for k in ks.iter().flatten() {
        out.u8(*k as u8);
    }
    let bits = w.finish();
    out.u32(bits.len() as u32);
    out.extend_from_slice(&bits);
    (
        decoded.iter().map(|d| Vec2::new(d[0], d[1])).collect(),
        decoded.iter().map(|d| d[2]).collect(),
    )
}

pub fn read(r: &mut Reader) -> Result<(Vec<Vec2>, Vec<f32>, f32, Map)> {
    let step = r.f32()?;
    if !(step.is_finite() && (1.0 / 1024.0..=4.0).contains(&step)) {
        bail!("setup: a mesh step of {step} px");
    }
    let mut m = [[0f32; 4]; 3];
    for row in m.iter_mut() {
        for v in row.iter_mut() {
            *v = r.f32()?;
            if !v.is_finite() || v.abs() > 1e6 {
                bail!("setup: the mesh's map holds {v}");
            }
        }
    }
    let mut ks = [[0u32; 3]; 2];
    for k in ks.iter_mut().flatten() {
        *k = r.u8()? as u32;
        if *k > 16 && *k != ALL_ZERO {
            bail!("setup: a mesh code of order {k}");
        }
    }
    let n = r.u32()? as usize;
    let bits = r.take(n)?;
    let mesh = FaceMesh::generic();
    let generic = &mesh.positions;
    let mut decoded = vec![[0f32; 3]; generic.len()];
    let mut br = BitReader::new(bits);
    let order = order(&mesh);
    if order.len() != generic.len() {
        bail!("the generic model's refinement is out of order");
    }
    for o in &order {
        let i = o.vertex;
        let p = predict(&m, generic, &decoded, o);
        let class = o.inserted as usize;
        for c in 0..3 {
            if ks[class][c] == ALL_ZERO {
                decoded[i][c] = p[c];
                continue;
            }
            let q = br
                .get_se(ks[class][c])
                .map_err(|_| anyhow::anyhow!("setup: the mesh is cut off"))?;
            if q.abs() > MAX_STEPS {
                bail!("setup: a mesh vertex {q} steps off its prediction");
            }
            decoded[i][c] = p[c] + q as f32 * step;
        }
    }
    Ok((
        decoded.iter().map(|d| Vec2::new(d[0], d[1])).collect(),
        decoded.iter().map(|d| d[2]).collect(),
        step,
        m,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The generic model posed in a frame and bent smoothly, as an adaptation would.
    fn posed() -> (Vec<Vec2>, Vec<f32>) {
        let g = FaceMesh::generic();
        let pts = g
            .positions
            .iter()
            .map(|p| {
                Vec2::new(
                    180.0 + 90.0 * p.x + 3.0 * (p.y * 2.0).sin(),
                    140.0 - 95.0 * p.y,
                )
            })
            .collect();
        let depth = g.positions.iter().map(|p| 80.0 * p.z + 2.0 * p.x).collect();
        (pts, depth)
    }

    #[test]
    fn a_mesh_comes_back_within_half_a_step_and_smaller_than_the_table() {
        let (pts, depth) = posed();
        let step = 1.0 / 16.0;
        let mut out = Vec::new();
        let (dp, dd) = write(&mut out, &pts, &depth, step, None);
        let (rp, rd, s, m) = read(&mut Reader::new(&out)).unwrap();
        assert_eq!(s, step);
        let mut again = Vec::new();
        write(&mut again, &rp, &rd, s, Some(&m));
        assert_eq!(again, out, "a read mesh writes back to its bytes");
        assert_eq!(
            (rp.clone(), rd.clone()),
            (dp, dd),
            "the writer's copy is the reader's"
        );
        for i in 0..pts.len() {
            assert!(
                (rp[i] - pts[i]).abs().max_element() <= 0.5 * step + 1e-3,
                "vertex {i}"
            );
            assert!((rd[i] - depth[i]).abs() <= 0.5 * step + 1e-3, "depth {i}");
        }
        let table = pts.len() * 6;
        assert!(
            out.len() * 2 < table,
            "{} bytes against a {table}-byte table",
            out.len()
        );
    }

    #[test]
    fn a_cut_or_hostile_mesh_code_is_an_error() {
        let (pts, depth) = posed();
        let mut out = Vec::new();
        write(&mut out, &pts, &depth, 0.25, None);
        for cut in [0, 10, 60, out.len() - 1] {
            assert!(read(&mut Reader::new(&out[..cut])).is_err(), "cut at {cut}");
        }
        let mut bad = out.clone();
        bad[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(read(&mut Reader::new(&bad)).is_err());
    }
}
