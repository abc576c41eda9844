// Separable Gaussian low-pass, clamp-to-edge. Twin: gpu/cpu/gaussian.rs. The host uploads the
// twin's normalised weights (so both use the very same f32 kernel); each pass sums its taps
// from k = -r upwards, as the twin does.

struct Params {
    width: u32,
    height: u32,
    radius: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> prm: Params;
@group(0) @binding(1) var<storage, read> weights: array<f32>;
@group(0) @binding(2) var<storage, read> src: array<f32>;
@group(0) @binding(3) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(16, 16)
fn horizontal(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= prm.width || gid.y >= prm.height) {
        return;
    }
    let w = i32(prm.width);
    let r = i32(prm.radius);
    let row = gid.y * prm.width;
    let x = i32(gid.x);
    var acc = 0.0;
    for (var k = -r; k <= r; k = k + 1) {
        let sx = u32(clamp(x + k, 0, w - 1));
        acc = acc + src[row + sx] * weights[u32(k + r)];
    }
    dst[row + gid.x] = acc;
}

@compute @workgroup_size(16, 16)
fn vertical(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= prm.width || gid.y >= prm.height) {
        return;
    }
    let h = i32(prm.height);
    let r = i32(prm.radius);
    let y = i32(gid.y);
    var acc = 0.0;
    for (var k = -r; k <= r; k = k + 1) {
        let sy = u32(clamp(y + k, 0, h - 1));
        acc = acc + weights[u32(k + r)] * src[sy * prm.width + gid.x];
    }
    dst[gid.y * prm.width + gid.x] = acc;
}
