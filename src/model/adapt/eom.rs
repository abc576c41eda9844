//! The thesis's fine adaptation order (§4.3.2, Fig. 4.3): always the free node with the largest
//! nodal force moves; when it cannot (its energy would not fall, or its force would reverse),
//! the next largest tries, until none can or the largest force is under the threshold.
//!
//! A node that failed stays blocked until a neighbour moves (nothing else changes its springs),
//! so the search is a heap of forces instead of the thesis's rescan of every node per move
//! (its own §4.5 names that rescan as the cost).

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use crate::gpu::cpu::relax::{eom_move, force_energy};
use crate::gpu::{EomParams, Relaxed, SpringMesh};

#[derive(PartialEq)]
struct Entry(f32, u32, u32);

impl Eq for Entry {}
impl PartialOrd for Entry {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Entry {
    fn cmp(&self, o: &Self) -> Ordering {
        self.0.total_cmp(&o.0).then(o.1.cmp(&self.1))
    }
}

/// `max_rounds` bounds the moves at `max_rounds * nodes`.
pub fn sequential(mesh: &SpringMesh, start: &[[f32; 2]], p: &EomParams) -> Relaxed {
    let n = mesh.len();
    let mut x = start.to_vec();
    let mut version = vec![0u32; n];
    let mut heap = BinaryHeap::with_capacity(n);
    let force = |x: &[[f32; 2]], i: usize| {
        let (f, _) = force_energy(mesh, x, i, x[i], p.k1, p.k2);
        (f[0] * f[0] + f[1] * f[1]).sqrt()
    };
    for i in 0..n {
        if mesh.fixed[i] == 0 {
            heap.push(Entry(force(&x, i), i as u32, 0));
        }
    }
    let budget = p.max_rounds as u64 * n as u64;
    let mut moves = 0u64;
    while let Some(Entry(fl, i, ver)) = heap.pop() {
        let i = i as usize;
        if ver != version[i] {
            continue;
        }
        if fl < p.force_threshold || moves >= budget {
            break;
        }
        let (to, _) = eom_move(mesh, &x, i, p);
        let Some(q) = to else {
            // Blocked until a neighbour moves.
            version[i] += 1;
            continue;
        };
        x[i] = q;
        moves += 1;
        let nb = &mesh.neighbours[mesh.offsets[i] as usize..mesh.offsets[i + 1] as usize];
        for &j in nb.iter().chain(std::iter::once(&(i as u32))) {
            let j = j as usize;
            if mesh.fixed[j] == 0 {
                version[j] += 1;
                heap.push(Entry(force(&x, j), j as u32, version[j]));
            }
        }
    }
    Relaxed {
        positions: x,
        iterations: moves as u32,
        moves: moves as u32,
    }
}
