// n x n median (n <= 7), window clipped to the image. Twin: gpu/cpu/median.rs.
// The twin orders with f32::total_cmp; sorting the order-preserving u32 key of each float
// (flip all bits of negatives, set the sign bit of positives) reproduces that order exactly,
// -0 < +0 and NaNs included, so the selected sample is bit-identical.

struct Params {
    width: u32,
    height: u32,
    // n / 2, at most 3 (the host runs larger windows on the CPU twin).
    radius: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> prm: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

fn key(v: f32) -> u32 {
    let b = bitcast<u32>(v);
    return select(b | 0x80000000u, ~b, (b & 0x80000000u) != 0u);
}

fn unkey(k: u32) -> f32 {
    return bitcast<f32>(select(~k, k & 0x7fffffffu, (k & 0x80000000u) != 0u));
}

@compute @workgroup_size(16, 16)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= prm.width || gid.y >= prm.height) {
        return;
    }
    let r = min(prm.radius, 3u);
    let x0 = select(gid.x - r, 0u, gid.x < r);
    let x1 = min(gid.x + r, prm.width - 1u);
    let y0 = select(gid.y - r, 0u, gid.y < r);
    let y1 = min(gid.y + r, prm.height - 1u);
    var buf: array<u32, 49>;
    var c = 0u;
    for (var y = y0; y <= y1; y = y + 1u) {
        for (var x = x0; x <= x1; x = x + 1u) {
            // Insertion sort as the samples arrive.
            let k = key(src[y * prm.width + x]);
            var j = c;
            while (j > 0u && buf[j - 1u] > k) {
                buf[j] = buf[j - 1u];
                j = j - 1u;
            }
            buf[j] = k;
            c = c + 1u;
        }
    }
    dst[gid.y * prm.width + gid.x] = unkey(buf[(c - 1u) / 2u]);
}
