// 3x3 Sobel magnitude normalised by its image maximum. Twin: gpu/cpu/sobel.rs.
// Pass 1 writes the raw magnitude and folds the maximum with atomicMax on the f32 bit
// pattern: for non-negative floats the IEEE bit order is the numeric order, so this is exact.
// Pass 2 divides by that maximum (a flat image keeps its zeros).

struct Params {
    width: u32,
    height: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> prm: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> mag: array<f32>;
@group(0) @binding(3) var<storage, read_write> max_bits: array<atomic<u32>>;

fn at(x: u32, y: u32) -> f32 {
    return src[y * prm.width + x];
}

@compute @workgroup_size(16, 16)
fn magnitude(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= prm.width || gid.y >= prm.height) {
        return;
    }
    let x = gid.x;
    let y = gid.y;
    let xm = select(x - 1u, 0u, x == 0u);
    let xp = min(x + 1u, prm.width - 1u);
    let ym = select(y - 1u, 0u, y == 0u);
    let yp = min(y + 1u, prm.height - 1u);
    let gx = (at(xp, ym) + 2.0 * at(xp, y) + at(xp, yp)) - (at(xm, ym) + 2.0 * at(xm, y) + at(xm, yp));
    let gy = (at(xm, yp) + 2.0 * at(x, yp) + at(xp, yp)) - (at(xm, ym) + 2.0 * at(x, ym) + at(xp, ym));
    let m = sqrt(gx * gx + gy * gy);
    mag[y * prm.width + x] = m;
    // The twin's fold uses f32::max, which skips NaN; so must we (NaN bits sort above +inf).
    if (m == m) {
        atomicMax(&max_bits[0], bitcast<u32>(m));
    }
}

@compute @workgroup_size(16, 16)
fn normalize(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= prm.width || gid.y >= prm.height) {
        return;
    }
    let mx = bitcast<f32>(atomicLoad(&max_bits[0]));
    if (mx > 0.0) {
        let i = gid.y * prm.width + gid.x;
        mag[i] = mag[i] / mx;
    }
}
