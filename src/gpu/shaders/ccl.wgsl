// Connected components by label propagation. Twin: gpu/cpu/ccl.rs (union-find).
//
// Invariant: a foreground pixel's label is always the linear index of a pixel of its own
// component, and labels only decrease (atomicMin). So labels[l] <= l, pointer jumping is
// safe, and a round in which nothing decreased is a fixed point where every component holds
// one label, which must then be its smallest index: exactly the twin's labels.
// The host repeats rounds until the `changed` flag stays 0, with a hard cap.

struct Params {
    width: u32,
    height: u32,
    // 1: 8-connected, 0: 4-connected.
    eight: u32,
    // Records the compaction pass may write (the root count read back after `stats`).
    capacity: u32,
}

const NO_LABEL: u32 = 0xffffffffu;
// Per-label statistics words: area, sum x (lo, hi), sum y (lo, hi), min x, min y, max x, max y.
const STRIDE: u32 = 9u;
// Compacted record: the label, then its STRIDE statistics words.
const RECORD: u32 = 10u;

@group(0) @binding(0) var<uniform> prm: Params;
@group(0) @binding(1) var<storage, read> mask: array<u32>;
@group(0) @binding(2) var<storage, read_write> labels: array<atomic<u32>>;
// [0]: changed flag, [1]: number of roots, [2]: compaction cursor.
@group(0) @binding(3) var<storage, read_write> ctl: array<atomic<u32>>;
@group(0) @binding(4) var<storage, read_write> stats: array<atomic<u32>>;
@group(0) @binding(5) var<storage, read_write> records: array<u32>;

fn index_of(gid: vec3<u32>) -> u32 {
    return gid.y * prm.width + gid.x;
}

fn in_image(gid: vec3<u32>) -> bool {
    return gid.x < prm.width && gid.y < prm.height;
}

// min(m, label of neighbour (x + dx, y + dy)) when that neighbour is foreground.
fn take(m: u32, x: i32, y: i32, dx: i32, dy: i32) -> u32 {
    let nx = x + dx;
    let ny = y + dy;
    if (nx < 0 || ny < 0 || nx >= i32(prm.width) || ny >= i32(prm.height)) {
        return m;
    }
    let j = u32(ny) * prm.width + u32(nx);
    if (mask[j] == 0u) {
        return m;
    }
    return min(m, atomicLoad(&labels[j]));
}

@compute @workgroup_size(16, 16)
fn init(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (!in_image(gid)) {
        return;
    }
    let i = index_of(gid);
    atomicStore(&labels[i], select(NO_LABEL, i, mask[i] != 0u));
}

@compute @workgroup_size(16, 16)
fn propagate(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (!in_image(gid)) {
        return;
    }
    let i = index_of(gid);
    if (mask[i] == 0u) {
        return;
    }
    let x = i32(gid.x);
    let y = i32(gid.y);
    let cur = atomicLoad(&labels[i]);
    var m = cur;
    m = take(m, x, y, -1, 0);
    m = take(m, x, y, 1, 0);
    m = take(m, x, y, 0, -1);
    m = take(m, x, y, 0, 1);
    if (prm.eight != 0u) {
        m = take(m, x, y, -1, -1);
        m = take(m, x, y, 1, -1);
        m = take(m, x, y, -1, 1);
        m = take(m, x, y, 1, 1);
    }
    // One pointer jump on the way: m is a foreground index, and labels[m] <= m.
    m = min(m, atomicLoad(&labels[m]));
    if (m < cur) {
        // Hook the pixel this one pointed at to m as well (label equivalence, Hawick et al.
        // 2010): cur and m lie in this component, so the invariant holds, and the whole tree
        // under cur moves to m in this round instead of one pixel a round.
        atomicMin(&labels[cur], m);
    }
    let old = atomicMin(&labels[i], m);
    if (m < old) {
        atomicStore(&ctl[0], 1u);
    }
}

// Pointer jumping only: shortens the chains propagation builds, so a component's minimum
// crosses it in far fewer rounds than its diameter.
@compute @workgroup_size(16, 16)
fn jump(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (!in_image(gid)) {
        return;
    }
    let i = index_of(gid);
    if (mask[i] == 0u) {
        return;
    }
    let l = atomicLoad(&labels[i]);
    let ll = atomicLoad(&labels[l]);
    let lll = atomicLoad(&labels[ll]);
    if (lll < l) {
        atomicMin(&labels[i], lll);
    }
}

@compute @workgroup_size(16, 16)
fn stats_init(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (!in_image(gid)) {
        return;
    }
    let b = index_of(gid) * STRIDE;
    for (var k = 0u; k < 5u; k = k + 1u) {
        atomicStore(&stats[b + k], 0u);
    }
    atomicStore(&stats[b + 5u], 0xffffffffu);
    atomicStore(&stats[b + 6u], 0xffffffffu);
    atomicStore(&stats[b + 7u], 0u);
    atomicStore(&stats[b + 8u], 0u);
}

// 64-bit accumulation in two words: the carry goes up exactly when the low add wrapped.
fn add64(lo: u32, v: u32) {
    let old = atomicAdd(&stats[lo], v);
    if (old > 0xffffffffu - v) {
        atomicAdd(&stats[lo + 1u], 1u);
    }
}

@compute @workgroup_size(16, 16)
fn accumulate(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (!in_image(gid)) {
        return;
    }
    let i = index_of(gid);
    if (mask[i] == 0u) {
        return;
    }
    let l = atomicLoad(&labels[i]);
    let b = l * STRIDE;
    atomicAdd(&stats[b], 1u);
    add64(b + 1u, gid.x);
    add64(b + 3u, gid.y);
    atomicMin(&stats[b + 5u], gid.x);
    atomicMin(&stats[b + 6u], gid.y);
    atomicMax(&stats[b + 7u], gid.x);
    atomicMax(&stats[b + 8u], gid.y);
    if (l == i) {
        atomicAdd(&ctl[1], 1u);
    }
}

@compute @workgroup_size(16, 16)
fn compact(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (!in_image(gid)) {
        return;
    }
    let i = index_of(gid);
    if (mask[i] == 0u || atomicLoad(&labels[i]) != i) {
        return;
    }
    let k = atomicAdd(&ctl[2], 1u);
    if (k >= prm.capacity) {
        return;
    }
    let r = k * RECORD;
    let b = i * STRIDE;
    records[r] = i;
    for (var s = 0u; s < STRIDE; s = s + 1u) {
        records[r + 1u + s] = atomicLoad(&stats[b + s]);
    }
}
