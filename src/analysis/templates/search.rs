//! Energy minimisation over a template's parameters by a batched pattern search: every
//! iteration scores the whole 3^k neighbourhood of the current vector (each active parameter
//! at -step, 0, +step) in one `score_probes` call — hundreds of candidates a dispatch — moves
//! to the best, and halves the steps when the centre wins. The thesis minimised with the
//! Numerical Recipes routines one parameter vector at a time; a grid batch suits a GPU and
//! does not depend on a gradient of the (piecewise-constant in pixels) region energies.

use crate::gpu::{FieldStack, Kernels, ProbeBatch, SlotSum};
use std::cell::Cell;

thread_local! {
    /// (score_probes calls, candidates, probes) on this thread since the last `take_counts`.
    static COUNTS: Cell<(usize, usize, usize)> = const { Cell::new((0, 0, 0)) };
}

/// The scoring calls, candidates and probes of this thread since the last call (the
/// per-frame dispatch count of the templates).
pub fn take_counts() -> (usize, usize, usize) {
    COUNTS.with(|c| c.replace((0, 0, 0)))
}

fn count(candidates: usize, probes: usize) {
    COUNTS.with(|c| {
        let (a, b, p) = c.get();
        c.set((a + 1, b + candidates, p + probes));
    });
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Range {
    pub lo: f32,
    pub hi: f32,
    /// First step; 0 = the parameter is held.
    pub step: f32,
}

impl Range {
    pub fn new(lo: f32, hi: f32, step: f32) -> Self {
        Self { lo, hi, step }
    }
    pub fn fixed(v: f32) -> Self {
        Self {
            lo: v,
            hi: v,
            step: 0.0,
        }
    }
}

pub struct SearchResult {
    pub params: Vec<f32>,
    pub energy: f32,
    /// The slot sums of the result (so a caller needs no second dispatch to read them).
    pub sums: Vec<SlotSum>,
}

/// Minimises `energy(params, slot_sums)` from `x0`. `build` pushes one candidate's probes
/// (it must not call `end_candidate`); `energy` gets that candidate's `slots` sums and returns
/// f32::INFINITY for invalid geometry. Steps halve (when the centre wins) down to 1/8 of their start, or `max_iters` rounds.
#[allow(clippy::too_many_arguments)]
pub fn pattern_search(
    k: &dyn Kernels,
    fields: &FieldStack,
    slots: u32,
    x0: &[f32],
    ranges: &[Range],
    max_iters: usize,
    build: &dyn Fn(&[f32], &mut ProbeBatch),
    energy: &dyn Fn(&[f32], &[SlotSum]) -> f32,
) -> SearchResult {
    let active: Vec<usize> = (0..ranges.len())
        .filter(|&i| ranges[i].step > 0.0)
        .collect();
    let clamp = |x: &mut Vec<f32>| {
        for (v, r) in x.iter_mut().zip(ranges) {
            *v = v.clamp(r.lo, r.hi);
        }
    };
    let mut x = x0.to_vec();
    clamp(&mut x);
    let mut steps: Vec<f32> = ranges.iter().map(|r| r.step).collect();
    let mut best_e = f32::INFINITY;
    let mut best_sums = vec![SlotSum::default(); slots as usize];
    let combos = 3usize.pow(active.len() as u32);
    for _ in 0..max_iters.max(1) {
        let mut cands: Vec<Vec<f32>> = Vec::with_capacity(combos);
        for c in 0..combos {
            let mut p = x.clone();
            let mut code = c;
            for &i in &active {
                let d = (code % 3) as f32 - 1.0;
                code /= 3;
                p[i] += d * steps[i];
            }
            clamp(&mut p);
            cands.push(p);
        }
        let mut batch = ProbeBatch::new(slots);
        for p in &cands {
            build(p, &mut batch);
            batch.end_candidate();
        }
        let sums = k.score_probes(fields, &batch);
        count(cands.len(), batch.probes.len());
        let s = slots as usize;
        // The centre (all offsets 0) is candidate (3^k - 1) / 2; ties keep it.
        let centre = (combos - 1) / 2;
        let mut best = centre;
        let mut be = energy(&cands[centre], &sums[centre * s..(centre + 1) * s]);
        for (c, p) in cands.iter().enumerate() {
            let e = energy(p, &sums[c * s..(c + 1) * s]);
            if e < be - 1e-7 {
                be = e;
                best = c;
            }
        }
        best_e = be;
        best_sums = sums[best * s..(best + 1) * s].to_vec();
        if best == centre {
            let mut any = false;
            for &i in &active {
                if steps[i] > ranges[i].step / 8.0 {
                    steps[i] *= 0.5;
                    any = true;
                }
            }
            if !any {
                break;
            }
        } else {
            x = cands[best].clone();
        }
    }
    SearchResult {
        params: x,
        energy: best_e,
        sums: best_sums,
    }
}
