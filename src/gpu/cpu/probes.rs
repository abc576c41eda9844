//! Twin of `shaders/probes.wgsl`: scores a batch of template candidates by sampling the image
//! fields at their probes (bilinear, sub-pixel) and accumulating count, sum and sum of squares
//! per candidate and slot.

use crate::gpu::types::{FieldStack, ProbeBatch, SlotSum};

/// `out[c * slots + s]` for candidate c, slot s. Probes naming a layer the stack lacks, or
/// a slot past `slots`, are skipped (like the shader).
pub fn score_probes(fields: &FieldStack, batch: &ProbeBatch) -> Vec<SlotSum> {
    let slots = batch.slots as usize;
    let n = batch.candidates();
    let mut out = vec![SlotSum::default(); n * slots];
    if fields.width == 0
        || fields.height == 0
        || fields.data.len() != (fields.width * fields.height * fields.layers) as usize
    {
        return out;
    }
    for c in 0..n {
        let (a, b) = (batch.starts[c] as usize, batch.starts[c + 1] as usize);
        let Some(probes) = batch.probes.get(a..b) else {
            continue;
        };
        for p in probes {
            if p.layer >= fields.layers || p.slot as usize >= slots {
                continue;
            }
            let v = fields.sample(p.layer, p.x, p.y);
            let o = &mut out[c * slots + p.slot as usize];
            o.n += 1.0;
            o.sum += v;
            o.sum_sq += v * v;
        }
    }
    out
}
