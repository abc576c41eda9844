// Background-compensated, thresholded frame difference (thesis eqs. 3.5-3.6).
// Twin: gpu/cpu/frame_diff.rs, whose module doc derives the displacement form used here: it
// returns exactly (px, py) for a still camera, which the plain quotient does not. sin/cos of
// theta come from the host (the twin's f32 sin_cos), so only the per-pixel arithmetic can
// differ, by fused multiply-adds, for pixels within an ulp of the threshold.

struct Params {
    // Size of `cur` (and of the output).
    width: u32,
    height: u32,
    // Size of `prev`, which is sampled in its own bounds.
    prev_width: u32,
    prev_height: u32,
    // alpha == 0 && gamma == 0: the warp is the identity whatever f is (f = 0 included).
    identity: u32,
    f: f32,
    g: f32,
    // alpha * sin(theta), alpha * cos(theta).
    a_s: f32,
    a_c: f32,
    cx: f32,
    cy: f32,
    threshold: f32,
}

@group(0) @binding(0) var<uniform> prm: Params;
@group(0) @binding(1) var<storage, read> prev: array<f32>;
@group(0) @binding(2) var<storage, read> cur: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<u32>;

fn prev_at(x: i32, y: i32) -> f32 {
    let xc = u32(clamp(x, 0, i32(prm.prev_width) - 1));
    let yc = u32(clamp(y, 0, i32(prm.prev_height) - 1));
    return prev[yc * prm.prev_width + xc];
}

// Same expression shape as the twin's `bilinear` (and WGSL's mix), so integer positions
// return the sample exactly.
fn bilinear(x: f32, y: f32) -> f32 {
    let xf = floor(x);
    let yf = floor(y);
    let fx = x - xf;
    let fy = y - yf;
    let x0 = i32(xf);
    let y0 = i32(yf);
    let p00 = prev_at(x0, y0);
    let p10 = prev_at(x0 + 1, y0);
    let p01 = prev_at(x0, y0 + 1);
    let p11 = prev_at(x0 + 1, y0 + 1);
    let top = p00 * (1.0 - fx) + p10 * fx;
    let bot = p01 * (1.0 - fx) + p11 * fx;
    return top * (1.0 - fy) + bot * fy;
}

@compute @workgroup_size(16, 16)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= prm.width || gid.y >= prm.height) {
        return;
    }
    let i = gid.y * prm.width + gid.x;
    let px = f32(gid.x);
    let py = f32(gid.y);
    var sx = px;
    var sy = py;
    if (prm.identity == 0u) {
        let f = prm.f;
        let g = prm.g;
        let a_s = prm.a_s;
        let a_c = prm.a_c;
        let x = px - prm.cx;
        let y = py - prm.cy;
        let den = -a_c * x + g * y + f;
        // Behind the camera (or NaN): no source point, so no difference.
        if (!(den > 0.0)) {
            out[i] = 0u;
            return;
        }
        let dx = (f * a_s * y + f * f * a_c + a_c * x * x - g * x * y) / den;
        let dy = (-f * a_s * x - f * f * g + a_c * x * y - g * y * y) / den;
        sx = px + dx;
        sy = py + dy;
    }
    let inside = sx >= 0.0 && sx <= f32(prm.prev_width) - 1.0 && sy >= 0.0 && sy <= f32(prm.prev_height) - 1.0;
    var hit = 0u;
    if (inside) {
        let s = bilinear(sx, sy);
        hit = select(0u, 1u, abs(cur[i] - s) > prm.threshold);
    }
    out[i] = hit;
}
