// RGBA8 -> Y, U, V (BT.601 full range, 0..255), HSV hue [0,1) and saturation [0,1].
// Twin: gpu/cpu/color.rs. The arithmetic follows the twin's order term by term so the two
// agree to a few ulps; the hue branch order (red, green, blue) decides ties the same way.

struct Params {
    width: u32,
    height: u32,
    n: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> prm: Params;
// One pixel per word, bytes r, g, b, a from the least significant end (little-endian RGBA8).
@group(0) @binding(1) var<storage, read> rgba: array<u32>;
// Five planes back to back: y, u, v, hue, sat, each n = width * height long.
@group(0) @binding(2) var<storage, read_write> planes: array<f32>;

fn hue_sat(r: f32, g: f32, b: f32) -> vec2<f32> {
    let mx = max(max(r, g), b);
    let mn = min(min(r, g), b);
    let d = mx - mn;
    var sat = 0.0;
    if (mx != 0.0) {
        sat = d / mx;
    }
    var t = 0.0;
    if (d == 0.0) {
        t = 0.0;
    } else if (mx == r) {
        t = (g - b) / d;
        if (t < 0.0) {
            t = t + 6.0;
        }
    } else if (mx == g) {
        t = (b - r) / d + 2.0;
    } else {
        t = (r - g) / d + 4.0;
    }
    var h = t / 6.0;
    // 6 - tiny rounds to 6 in f32; without this wrap hue could reach 1.
    if (h >= 1.0) {
        h = h - 1.0;
    }
    return vec2<f32>(h, sat);
}

@compute @workgroup_size(16, 16)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= prm.width || gid.y >= prm.height) {
        return;
    }
    let i = gid.y * prm.width + gid.x;
    let px = rgba[i];
    let r = f32(px & 0xffu);
    let g = f32((px >> 8u) & 0xffu);
    let b = f32((px >> 16u) & 0xffu);
    let n = prm.n;
    planes[i] = 0.299 * r + 0.587 * g + 0.114 * b;
    planes[n + i] = 128.0 + (-0.168736 * r - 0.331264 * g + 0.5 * b);
    planes[2u * n + i] = 128.0 + (0.5 * r - 0.418688 * g - 0.081312 * b);
    let hs = hue_sat(r / 255.0, g / 255.0, b / 255.0);
    planes[3u * n + i] = hs.x;
    planes[4u * n + i] = hs.y;
}
