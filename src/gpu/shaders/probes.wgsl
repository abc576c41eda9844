// Batched template energies (thesis §3.4, sampled sub-pixel along the boundaries as §3.6
// suggests). Twin: gpu/cpu/probes.rs. One workgroup per candidate parameter vector: its 64
// invocations stride over the candidate's probes, sample the field stack bilinearly
// (clamp-to-edge, same arithmetic as FieldStack::sample) and accumulate count, sum and sum of
// squares per slot in registers; a tree reduction in workgroup memory then writes one
// (n, sum, sum_sq) triple per slot. Summation order differs from the twin's, so results agree
// to float rounding, not bit for bit.

struct Params {
    width: u32,
    height: u32,
    layers: u32,
    slots: u32,
    candidates: u32,
    // Candidates of earlier submissions (a batch over the dispatch limit is split).
    first: u32,
    _pad0: u32,
    _pad1: u32,
}

struct Probe {
    x: f32,
    y: f32,
    layer: u32,
    slot: u32,
}

@group(0) @binding(0) var<uniform> prm: Params;
@group(0) @binding(1) var<storage, read> fields: array<f32>;
@group(0) @binding(2) var<storage, read> probes: array<Probe>;
@group(0) @binding(3) var<storage, read> starts: array<u32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

const WG: u32 = 64u;
const MAX_SLOTS: u32 = 8u;

var<workgroup> part: array<vec3<f32>, 512>;

fn field(layer: u32, x: i32, y: i32) -> f32 {
    return fields[(layer * prm.height + u32(y)) * prm.width + u32(x)];
}

fn sample(layer: u32, x: f32, y: f32) -> f32 {
    let w = i32(prm.width);
    let h = i32(prm.height);
    let xc = clamp(x, 0.0, f32(w - 1));
    let yc = clamp(y, 0.0, f32(h - 1));
    let x0f = floor(xc);
    let y0f = floor(yc);
    let fx = xc - x0f;
    let fy = yc - y0f;
    let x0 = i32(x0f);
    let y0 = i32(y0f);
    let x1 = min(x0 + 1, w - 1);
    let y1 = min(y0 + 1, h - 1);
    let top = field(layer, x0, y0) + fx * (field(layer, x1, y0) - field(layer, x0, y0));
    let bottom = field(layer, x0, y1) + fx * (field(layer, x1, y1) - field(layer, x0, y1));
    return top + fy * (bottom - top);
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let c = prm.first + wid.x;
    var acc: array<vec3<f32>, 8>;
    for (var s = 0u; s < MAX_SLOTS; s = s + 1u) {
        acc[s] = vec3<f32>(0.0);
    }
    if (c < prm.candidates) {
        let a = starts[c];
        let b = starts[c + 1u];
        for (var i = a + lid; i < b; i = i + WG) {
            let p = probes[i];
            if (p.layer >= prm.layers || p.slot >= prm.slots) {
                continue;
            }
            let v = sample(p.layer, p.x, p.y);
            acc[p.slot] = acc[p.slot] + vec3<f32>(1.0, v, v * v);
        }
    }
    for (var s = 0u; s < MAX_SLOTS; s = s + 1u) {
        part[s * WG + lid] = acc[s];
    }
    workgroupBarrier();
    for (var half = WG / 2u; half > 0u; half = half / 2u) {
        if (lid < half) {
            for (var s = 0u; s < MAX_SLOTS; s = s + 1u) {
                part[s * WG + lid] = part[s * WG + lid] + part[s * WG + lid + half];
            }
        }
        workgroupBarrier();
    }
    if (c < prm.candidates && lid < prm.slots) {
        let t = part[lid * WG];
        let o = (c * prm.slots + lid) * 3u;
        out[o] = t.x;
        out[o + 1u] = t.y;
        out[o + 2u] = t.z;
    }
}
