//! Displacement-vector interpolation (thesis eqs. 2.4–2.7): vertices whose displacement is
//! known (feature points, DV_f = P_f − V_f) pass it on to the others, nearest first, each
//! taking DV^m = Σ w(d_{m,n}) DV^n over the N = 4 nearest vertices already known (the features
//! and the vertices derived before it), w(d_{m,n}) = d_{m,n'} / Σ d_{m,n} with n' = N + 1 − n:
//! the nearest gets the largest distance's share.
//!
//! Enrollment moves the generic model onto a person with it (ch. 2); adaptation starts the
//! spring mesh's free nodes from it, so the DM and EOM refine a face that already follows its
//! features instead of dragging every node from the rigid pose (ch. 4).

use glam::Vec2;

/// Thesis eq. 2.5's N.
pub const NEAREST: usize = 4;

/// The order and weights for one set of known vertices on one shape; reusable for any
/// displacements of those vertices.
#[derive(Clone, Debug, Default)]
pub struct Plan {
    /// (vertex, its up-to-N sources with weights), in derivation order.
    steps: Vec<(usize, Vec<(usize, f32)>)>,
}

impl Plan {
    pub fn new(points: &[Vec2], known: &[bool]) -> Self {
        let n = points.len();
        let mut known_list: Vec<usize> = (0..n).filter(|&i| known[i]).collect();
        if known_list.is_empty() {
            return Self::default();
        }
        let mut order: Vec<(f32, usize)> = (0..n)
            .filter(|&i| !known[i])
            .map(|i| {
                let d = known_list
                    .iter()
                    .map(|&j| points[i].distance_squared(points[j]))
                    .fold(f32::MAX, f32::min);
                (d, i)
            })
            .collect();
        order.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut steps = Vec::with_capacity(order.len());
        for &(_, m) in &order {
            let mut near: Vec<(f32, usize)> = Vec::with_capacity(NEAREST + 1);
            for &j in &known_list {
                let d = points[m].distance(points[j]);
                if near.len() < NEAREST || d < near[near.len() - 1].0 {
                    let at = near.partition_point(|x| x.0 <= d);
                    near.insert(at, (d, j));
                    near.truncate(NEAREST);
                }
            }
            let total: f32 = near.iter().map(|x| x.0).sum();
            let k = near.len();
            let sources = near
                .iter()
                .enumerate()
                .map(|(i, &(_, j))| {
                    let w = if total > 1e-9 {
                        near[k - 1 - i].0 / total
                    } else {
                        1.0 / k as f32
                    };
                    (j, w)
                })
                .collect();
            steps.push((m, sources));
            known_list.push(m);
        }
        Self { steps }
    }

    /// Fills in the displacements of the vertices that were unknown (the known ones are read).
    pub fn apply(&self, dv: &mut [Vec2]) {
        for (m, sources) in &self.steps {
            dv[*m] = sources.iter().map(|&(j, w)| dv[j] * w).sum();
        }
    }
}

/// `points` moved so that each `targets` vertex lands on its target and the others follow by
/// eqs. 2.5–2.7.
pub fn interpolate(points: &[Vec2], targets: &[(u32, Vec2)]) -> Vec<Vec2> {
    let mut known = vec![false; points.len()];
    let mut dv = vec![Vec2::ZERO; points.len()];
    for &(v, p) in targets {
        if let Some(d) = dv.get_mut(v as usize) {
            *d = p - points[v as usize];
            known[v as usize] = true;
        }
    }
    Plan::new(points, &known).apply(&mut dv);
    points.iter().zip(&dv).map(|(&p, &d)| p + d).collect()
}
