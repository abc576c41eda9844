//! CPU twin of `relax.wgsl`: the spring mesh of thesis §4.3. `dm` is the dynamic mesh
//! (explicit Euler, all nodes at once: the thesis's own scheme, and the GPU's); `eom_coloured`
//! is the energy-oriented mesh as the GPU runs it, one graph colour at a time so no two
//! neighbours move together. The thesis's sequential largest-force EOM is in
//! `model::adapt::eom`, built on the node functions here.

use crate::gpu::types::{DmParams, EomParams, Plane, Relaxed, SpringMesh};

/// Eqs. 4.8–4.11: the pixel square split into triangles ABC (upper left) and BCD, the value
/// linear within each, so a node never sees a value between two pixels it did not come from.
pub fn sample_split(field: &Plane, x: f32, y: f32) -> f32 {
    let (w, h) = (field.width as f32, field.height as f32);
    let x = x.clamp(0.0, w - 1.0);
    let y = y.clamp(0.0, h - 1.0);
    // Non-negative after the clamp: truncation is the floor, without a libm call.
    let (xi, yi) = (x as i32, y as i32);
    let (fx, fy) = (x - xi as f32, y - yi as f32);
    let a = field.get_clamped(xi, yi);
    let b = field.get_clamped(xi + 1, yi);
    let c = field.get_clamped(xi, yi + 1);
    let d = field.get_clamped(xi + 1, yi + 1);
    if fx + fy <= 1.0 {
        a + fx * (b - a) + fy * (c - a)
    } else {
        d + (1.0 - fx) * (c - d) + (1.0 - fy) * (b - d)
    }
}

/// S at an image position (the field is a crop starting at `field_origin`).
pub fn node_value(mesh: &SpringMesh, p: [f32; 2]) -> f32 {
    sample_split(
        &mesh.field,
        p[0] - mesh.field_origin[0],
        p[1] - mesh.field_origin[1],
    )
}

/// Eqs. 4.6–4.7 as a magnitude: k1 + k2 * I with I weighted towards the node nearer the
/// features (the thesis writes C = -(k2 I + k1) with the force's sign folded in).
pub fn stiffness(k1: f32, k2: f32, s_i: f32, s_j: f32, d_i: f32, d_j: f32) -> f32 {
    let sum = d_i + d_j;
    let i = if sum > 1e-6 {
        (d_j * s_i + d_i * s_j) / sum
    } else {
        0.5 * (s_i + s_j)
    };
    k1 + k2 * i
}

/// Eq. 4.5 with the sign of a restoring force (towards j when the spring is stretched) and
/// eq. 4.13, for node i placed at `p` with its neighbours where they are.
pub fn force_energy(
    mesh: &SpringMesh,
    positions: &[[f32; 2]],
    i: usize,
    p: [f32; 2],
    k1: f32,
    k2: f32,
) -> ([f32; 2], f32) {
    let s_i = node_value(mesh, p);
    let d_i = mesh.feature_distance[i];
    let (mut fx, mut fy, mut e) = (0f32, 0f32, 0f32);
    for s in mesh.offsets[i] as usize..mesh.offsets[i + 1] as usize {
        let j = mesh.neighbours[s] as usize;
        let q = positions[j];
        let (rx, ry) = (q[0] - p[0], q[1] - p[1]);
        let len = (rx * rx + ry * ry).sqrt();
        let k = stiffness(
            k1,
            k2,
            s_i,
            node_value(mesh, q),
            d_i,
            mesh.feature_distance[j],
        );
        let stretch = len - mesh.rest[s];
        e += k * stretch * stretch;
        if len > 1e-6 {
            fx += k * stretch * rx / len;
            fy += k * stretch * ry / len;
        }
    }
    // The tie to the head (zero-length spring to the anchor), where the mesh has one.
    let ka = mesh.anchor_stiffness[i];
    if ka > 0.0 {
        let (ax, ay) = (mesh.anchors[i][0] - p[0], mesh.anchors[i][1] - p[1]);
        fx += ka * ax;
        fy += ka * ay;
        e += ka * (ax * ax + ay * ay);
    }
    ([fx, fy], e)
}

/// Eqs. 4.2–4.4 for every node from the same state, fixed nodes held (B_i), until every free
/// node's |v| and |a| are under the thresholds.
pub fn dm(mesh: &SpringMesh, p: &DmParams) -> Relaxed {
    let n = mesh.len();
    let mut x = mesh.positions.clone();
    let mut v = vec![[0f32; 2]; n];
    let mut steps = 0;
    while steps < p.max_steps {
        steps += 1;
        let mut next = x.clone();
        let mut worst = 0f32;
        for i in 0..n {
            if mesh.fixed[i] != 0 {
                continue;
            }
            let (f, _) = force_energy(mesh, &x, i, x[i], p.k1, p.k2);
            let a = [
                (f[0] - p.damping * v[i][0]) / p.mass,
                (f[1] - p.damping * v[i][1]) / p.mass,
            ];
            v[i] = [v[i][0] + p.dt * a[0], v[i][1] + p.dt * a[1]];
            next[i] = [x[i][0] + p.dt * v[i][0], x[i][1] + p.dt * v[i][1]];
            let speed = (v[i][0] * v[i][0] + v[i][1] * v[i][1]).sqrt();
            let acc = (a[0] * a[0] + a[1] * a[1]).sqrt();
            worst = worst.max((speed / p.v_threshold).max(acc / p.a_threshold));
        }
        x = next;
        if worst < 1.0 {
            break;
        }
    }
    Relaxed {
        positions: x,
        iterations: steps,
        moves: 0,
    }
}

/// One EOM move attempt for node i (neighbours fixed): along the nodal force, at most
/// `max_step` (and no further than the spring system's own step |F| / sum k), the middle and
/// end positions are tried in order of energy; a position is taken when its energy is below the
/// start's and the force there does not reverse (F_L . F_M > 0). Returns the new position.
pub fn eom_move(
    mesh: &SpringMesh,
    positions: &[[f32; 2]],
    i: usize,
    p: &EomParams,
) -> (Option<[f32; 2]>, f32) {
    let x = positions[i];
    let (f, e0) = force_energy(mesh, positions, i, x, p.k1, p.k2);
    let fl = (f[0] * f[0] + f[1] * f[1]).sqrt();
    if fl < p.force_threshold {
        return (None, fl);
    }
    let k_sum = stiffness_sum(mesh, positions, i, p);
    let step = p
        .max_step
        .min(if k_sum > 0.0 { fl / k_sum } else { p.max_step });
    let dir = [f[0] / fl, f[1] / fl];
    let at = |t: f32| [x[0] + dir[0] * step * t, x[1] + dir[1] * step * t];
    let (mid, end) = (at(0.5), at(1.0));
    let (f_mid, e_mid) = force_energy(mesh, positions, i, mid, p.k1, p.k2);
    let (f_end, e_end) = force_energy(mesh, positions, i, end, p.k1, p.k2);
    let mut tries = [(e_end, end, f_end), (e_mid, mid, f_mid)];
    if e_mid < e_end {
        tries.swap(0, 1);
    }
    for (e, q, fq) in tries {
        if e < e0 && fq[0] * f[0] + fq[1] * f[1] > 0.0 {
            return (Some(q), fl);
        }
    }
    (None, fl)
}

fn stiffness_sum(mesh: &SpringMesh, positions: &[[f32; 2]], i: usize, p: &EomParams) -> f32 {
    let s_i = node_value(mesh, positions[i]);
    mesh.anchor_stiffness[i]
        + (mesh.offsets[i] as usize..mesh.offsets[i + 1] as usize)
            .map(|s| {
                let j = mesh.neighbours[s] as usize;
                stiffness(
                    p.k1,
                    p.k2,
                    s_i,
                    node_value(mesh, positions[j]),
                    mesh.feature_distance[i],
                    mesh.feature_distance[j],
                )
            })
            .sum::<f32>()
}

/// The GPU's EOM: sweeps over the colours (`colour_order[colour_offsets[c]..[c + 1]]` are the
/// free nodes of colour c, no two of them neighbours), every node of a colour attempting its
/// move from the same positions, until a sweep moves nothing or the largest force is under the
/// threshold.
pub fn eom_coloured(
    mesh: &SpringMesh,
    start: &[[f32; 2]],
    colour_offsets: &[u32],
    colour_order: &[u32],
    p: &EomParams,
) -> Relaxed {
    let mut x = start.to_vec();
    let mut sweeps = 0;
    let mut moves = 0;
    while sweeps < p.max_rounds {
        sweeps += 1;
        let mut moved = 0;
        let mut largest = 0f32;
        for c in colour_offsets.windows(2) {
            let nodes = &colour_order[c[0] as usize..c[1] as usize];
            let results: Vec<_> = nodes
                .iter()
                .map(|&i| eom_move(mesh, &x, i as usize, p))
                .collect();
            for (&i, (q, fl)) in nodes.iter().zip(results) {
                largest = largest.max(fl);
                if let Some(q) = q {
                    x[i as usize] = q;
                    moved += 1;
                }
            }
        }
        moves += moved;
        if moved == 0 || largest < p.force_threshold {
            break;
        }
    }
    Relaxed {
        positions: x,
        iterations: sweeps,
        moves,
    }
}

/// Total spring energy (each spring once): what both EOM orders must not raise.
pub fn total_energy(mesh: &SpringMesh, positions: &[[f32; 2]], k1: f32, k2: f32) -> f32 {
    (0..mesh.len())
        .map(|i| force_energy(mesh, positions, i, positions[i], k1, k2).1)
        .sum::<f32>()
        * 0.5
}
