//! Wavefront OBJ, the subset face models use: `v`, `vt`, and `f` with `v`, `v/vt` or `v/vt/vn`
//! corners (polygons fanned into triangles). Hand-parsed because the OBJ crates renumber
//! vertices by (position, uv) pair, and a face model's vertex order is its topology's identity.

use anyhow::{bail, Result};
use glam::{Vec2, Vec3};

#[derive(Clone, Debug, Default)]
pub struct Obj {
    pub positions: Vec<Vec3>,
    /// Texture coordinates with v pointing down (image rows), i.e. `1 - vt.v`.
    pub texcoords: Vec<Vec2>,
    /// Triangle corners, three a triangle: (position index, texture-coordinate index), 0-based.
    pub corners: Vec<(u32, Option<u32>)>,
}

impl Obj {
    /// One texture coordinate a vertex (the first corner naming the vertex wins); zero where a
    /// vertex has none.
    pub fn vertex_uvs(&self) -> Vec<Vec2> {
        let mut uvs = vec![Vec2::ZERO; self.positions.len()];
        let mut seen = vec![false; self.positions.len()];
        for &(v, t) in &self.corners {
            let v = v as usize;
            if let Some(&uv) = t.and_then(|t| self.texcoords.get(t as usize)) {
                if !seen[v] {
                    uvs[v] = uv;
                    seen[v] = true;
                }
            }
        }
        uvs
    }

    pub fn triangles(&self) -> Vec<[u32; 3]> {
        self.corners
            .chunks_exact(3)
            .map(|c| [c[0].0, c[1].0, c[2].0])
            .collect()
    }
}

pub fn parse(text: &str) -> Result<Obj> {
    let mut obj = Obj::default();
    for (no, line) in text.lines().enumerate() {
        let mut it = line.split_whitespace();
        let bad = || anyhow::anyhow!("OBJ line {}: {:?}", no + 1, line.trim());
        let num = |s: Option<&str>| -> Result<f32> {
            s.and_then(|s| s.parse::<f32>().ok())
                .filter(|v| v.is_finite())
                .ok_or_else(bad)
        };
        match it.next() {
            Some("v") => {
                let p = Vec3::new(num(it.next())?, num(it.next())?, num(it.next())?);
                obj.positions.push(p);
            }
            Some("vt") => {
                let t = Vec2::new(num(it.next())?, 1.0 - num(it.next())?);
                obj.texcoords.push(t);
            }
            Some("f") => {
                let mut poly = Vec::new();
                for r in it {
                    let mut parts = r.split('/');
                    let idx =
                        |s: Option<&str>| s.and_then(|s| s.parse::<u32>().ok()).filter(|&i| i > 0);
                    let v = idx(parts.next()).ok_or_else(bad)? - 1;
                    poly.push((v, idx(parts.next()).map(|t| t - 1)));
                }
                if poly.len() < 3 {
                    return Err(bad());
                }
                for k in 1..poly.len() - 1 {
                    obj.corners.extend([poly[0], poly[k], poly[k + 1]]);
                }
            }
            _ => {}
        }
    }
    let n = obj.positions.len() as u32;
    if obj.corners.iter().any(|&(v, _)| v >= n) {
        bail!("OBJ face names a vertex it does not have");
    }
    Ok(obj)
}
