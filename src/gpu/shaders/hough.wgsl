// Gradient-based Hough transform for dark circles (thesis §3.4.1). Twin: gpu/cpu/hough.rs.
// One invocation per window pixel: 3x3 Sobel, and when the magnitude reaches the threshold,
// one vote per radius at the point r pixels against the gradient. Votes are integer atomics,
// so their order does not matter and the counts equal the twin's up to the rounding of
// centres that fall exactly on a half pixel.

struct Params {
    width: u32,
    height: u32,
    left: u32,
    top: u32,
    win_width: u32,
    win_height: u32,
    radii: u32,
    _pad0: u32,
    r_min: f32,
    r_step: f32,
    threshold: f32,
    _pad1: f32,
}

@group(0) @binding(0) var<uniform> prm: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> acc: array<atomic<u32>>;

fn px(x: i32, y: i32) -> f32 {
    let xc = clamp(x, 0, i32(prm.width) - 1);
    let yc = clamp(y, 0, i32(prm.height) - 1);
    return src[u32(yc) * prm.width + u32(xc)];
}

@compute @workgroup_size(16, 16)
fn vote(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= prm.win_width || gid.y >= prm.win_height) {
        return;
    }
    let x = i32(prm.left + gid.x);
    let y = i32(prm.top + gid.y);
    let gx = (px(x + 1, y - 1) + 2.0 * px(x + 1, y) + px(x + 1, y + 1))
        - (px(x - 1, y - 1) + 2.0 * px(x - 1, y) + px(x - 1, y + 1));
    let gy = (px(x - 1, y + 1) + 2.0 * px(x, y + 1) + px(x + 1, y + 1))
        - (px(x - 1, y - 1) + 2.0 * px(x, y - 1) + px(x + 1, y - 1));
    let mag = sqrt(gx * gx + gy * gy);
    if (mag < prm.threshold || mag <= 0.0) {
        return;
    }
    let dx = gx / mag;
    let dy = gy / mag;
    let l = i32(prm.left);
    let t = i32(prm.top);
    let r = l + i32(prm.win_width) - 1;
    let b = t + i32(prm.win_height) - 1;
    for (var i = 0u; i < prm.radii; i = i + 1u) {
        let rad = prm.r_min + f32(i) * prm.r_step;
        let cx = i32(floor(f32(x) - rad * dx + 0.5));
        let cy = i32(floor(f32(y) - rad * dy + 0.5));
        if (cx < l || cx > r || cy < t || cy > b) {
            continue;
        }
        let k = (i * prm.win_height + u32(cy - t)) * prm.win_width + u32(cx - l);
        atomicAdd(&acc[k], 1u);
    }
}
