// The spring mesh of thesis §4.3 in one workgroup: the whole relaxation (hundreds of Euler
// steps, or EOM colour sweeps) runs inside a single dispatch, with barriers between steps, so
// a frame costs one submission instead of one per step. CPU twin: gpu/cpu/relax.rs.

struct Params {
    n: u32,
    field_w: u32,
    field_h: u32,
    max_rounds: u32,
    origin_x: f32,
    origin_y: f32,
    k1: f32,
    k2: f32,
    mass: f32,
    damping: f32,
    dt: f32,
    v_threshold: f32,
    a_threshold: f32,
    force_threshold: f32,
    max_step: f32,
    colours: u32,
    _pad3: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read_write> pos: array<vec2<f32>>;
@group(0) @binding(2) var<storage, read_write> scratch: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read_write> vel: array<vec2<f32>>;
@group(0) @binding(4) var<storage, read> fixed_: array<u32>;
@group(0) @binding(5) var<storage, read> offsets: array<u32>;
@group(0) @binding(6) var<storage, read> nbr: array<u32>;
@group(0) @binding(7) var<storage, read> rest: array<f32>;
@group(0) @binding(8) var<storage, read> dist: array<f32>;
@group(0) @binding(9) var<storage, read> field: array<f32>;
// EOM: colour_offsets[0..=colours], then the free nodes by colour.
@group(0) @binding(10) var<storage, read> colour_list: array<u32>;
// [iterations, moves]
@group(0) @binding(11) var<storage, read_write> stats: array<u32>;
// Per node: where the rigid head puts it (xy) and the stiffness of its tie there (z).
@group(0) @binding(12) var<storage, read> anchors: array<vec4<f32>>;

const WG: u32 = 256u;

var<workgroup> wg_worst: atomic<u32>;
var<workgroup> wg_moved: atomic<u32>;
var<workgroup> wg_stop: u32;
var<workgroup> wg_before: u32;

fn texel(x: i32, y: i32) -> f32 {
    let cx = clamp(x, 0, i32(P.field_w) - 1);
    let cy = clamp(y, 0, i32(P.field_h) - 1);
    return field[u32(cy) * P.field_w + u32(cx)];
}

// Eqs. 4.8-4.11: two triangles a pixel square, linear within each.
fn node_value(p: vec2<f32>) -> f32 {
    let x = clamp(p.x - P.origin_x, 0.0, f32(P.field_w) - 1.0);
    let y = clamp(p.y - P.origin_y, 0.0, f32(P.field_h) - 1.0);
    let x0 = floor(x);
    let y0 = floor(y);
    let fx = x - x0;
    let fy = y - y0;
    let xi = i32(x0);
    let yi = i32(y0);
    let a = texel(xi, yi);
    let b = texel(xi + 1, yi);
    let c = texel(xi, yi + 1);
    let d = texel(xi + 1, yi + 1);
    if (fx + fy <= 1.0) {
        return a + fx * (b - a) + fy * (c - a);
    }
    return d + (1.0 - fx) * (c - d) + (1.0 - fy) * (b - d);
}

fn stiffness(s_i: f32, s_j: f32, d_i: f32, d_j: f32) -> f32 {
    let sum = d_i + d_j;
    var v = 0.5 * (s_i + s_j);
    if (sum > 1e-6) {
        v = (d_j * s_i + d_i * s_j) / sum;
    }
    return P.k1 + P.k2 * v;
}

struct FE {
    f: vec2<f32>,
    e: f32,
    k: f32,
}

// Eq. 4.5 (restoring sign) and eq. 4.13 for node i at p; k is the sum of its stiffnesses.
fn force_energy(i: u32, p: vec2<f32>) -> FE {
    let s_i = node_value(p);
    let d_i = dist[i];
    var out: FE;
    out.f = vec2<f32>(0.0, 0.0);
    out.e = 0.0;
    out.k = 0.0;
    for (var s = offsets[i]; s < offsets[i + 1u]; s++) {
        let j = nbr[s];
        let q = pos[j];
        let r = q - p;
        let len = sqrt(r.x * r.x + r.y * r.y);
        let k = stiffness(s_i, node_value(q), d_i, dist[j]);
        let stretch = len - rest[s];
        out.e += k * stretch * stretch;
        out.k += k;
        if (len > 1e-6) {
            out.f += k * stretch * r / len;
        }
    }
    let an = anchors[i];
    if (an.z > 0.0) {
        let a = an.xy - p;
        out.f += an.z * a;
        out.e += an.z * (a.x * a.x + a.y * a.y);
        out.k += an.z;
    }
    return out;
}

fn finish(rounds: u32, lid: u32) {
    if (lid == 0u) {
        stats[0] = rounds;
        stats[1] = atomicLoad(&wg_moved);
    }
}

@compute @workgroup_size(256)
fn dm_main(@builtin(local_invocation_index) lid: u32) {
    var rounds = 0u;
    for (var step = 0u; step < P.max_rounds; step++) {
        if (lid == 0u) {
            atomicStore(&wg_worst, 0u);
        }
        workgroupBarrier();
        for (var i = lid; i < P.n; i += WG) {
            var next = pos[i];
            if (fixed_[i] == 0u) {
                let fe = force_energy(i, pos[i]);
                let a = (fe.f - P.damping * vel[i]) / P.mass;
                let v = vel[i] + P.dt * a;
                vel[i] = v;
                next = pos[i] + P.dt * v;
                let worst = max(length(v) / P.v_threshold, length(a) / P.a_threshold);
                // Non-negative floats order like their bits.
                atomicMax(&wg_worst, bitcast<u32>(worst));
            }
            scratch[i] = next;
        }
        storageBarrier();
        workgroupBarrier();
        for (var i = lid; i < P.n; i += WG) {
            pos[i] = scratch[i];
        }
        storageBarrier();
        if (lid == 0u) {
            wg_stop = select(0u, 1u, bitcast<f32>(atomicLoad(&wg_worst)) < 1.0);
        }
        rounds = step + 1u;
        if (workgroupUniformLoad(&wg_stop) == 1u) {
            break;
        }
    }
    finish(rounds, lid);
}

@compute @workgroup_size(256)
fn eom_main(@builtin(local_invocation_index) lid: u32) {
    var rounds = 0u;
    if (lid == 0u) {
        atomicStore(&wg_moved, 0u);
    }
    for (var sweep = 0u; sweep < P.max_rounds; sweep++) {
        if (lid == 0u) {
            atomicStore(&wg_worst, 0u);
            wg_before = atomicLoad(&wg_moved);
        }
        workgroupBarrier();
        for (var c = 0u; c < P.colours; c++) {
            let first = colour_list[c];
            let count = colour_list[c + 1u] - first;
            let base = P.colours + 1u + first;
            // Decide every node of the colour from the same positions, then write.
            for (var k = lid; k < count; k += WG) {
                let i = colour_list[base + k];
                let x = pos[i];
                var dest = x;
                let fe = force_energy(i, x);
                let fl = length(fe.f);
                atomicMax(&wg_worst, bitcast<u32>(fl));
                if (fl >= P.force_threshold) {
                    var step = P.max_step;
                    if (fe.k > 0.0) {
                        step = min(P.max_step, fl / fe.k);
                    }
                    let dir = fe.f / fl;
                    let mid = x + dir * step * 0.5;
                    let end = x + dir * step;
                    let fm = force_energy(i, mid);
                    let fe2 = force_energy(i, end);
                    var q0 = end;
                    var e0 = fe2.e;
                    var g0 = fe2.f;
                    var q1 = mid;
                    var e1 = fm.e;
                    var g1 = fm.f;
                    if (fm.e < fe2.e) {
                        q0 = mid; e0 = fm.e; g0 = fm.f;
                        q1 = end; e1 = fe2.e; g1 = fe2.f;
                    }
                    if (e0 < fe.e && dot(g0, fe.f) > 0.0) {
                        dest = q0;
                    } else if (e1 < fe.e && dot(g1, fe.f) > 0.0) {
                        dest = q1;
                    }
                }
                scratch[i] = dest;
            }
            storageBarrier();
            workgroupBarrier();
            for (var k = lid; k < count; k += WG) {
                let i = colour_list[base + k];
                let q = scratch[i];
                if (q.x != pos[i].x || q.y != pos[i].y) {
                    pos[i] = q;
                    atomicAdd(&wg_moved, 1u);
                }
            }
            storageBarrier();
            workgroupBarrier();
        }
        if (lid == 0u) {
            let moved = atomicLoad(&wg_moved) - wg_before;
            let worst = bitcast<f32>(atomicLoad(&wg_worst));
            wg_stop = select(0u, 1u, moved == 0u || worst < P.force_threshold);
        }
        rounds = sweep + 1u;
        if (workgroupUniformLoad(&wg_stop) == 1u) {
            break;
        }
    }
    finish(rounds, lid);
}
