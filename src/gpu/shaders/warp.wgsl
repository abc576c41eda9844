// Texture normalization (thesis §5.3, eqs. 5.1–5.4). Twin: gpu/cpu/texture.rs `warp_texture`.
// One invocation per sample: the sample's source in frame k is Σ wᵢ·vertices[vᵢ] (the
// triangle's affine map T = P'·P⁻¹ applied to its first-frame position); the frame is sampled
// there bilinearly (pixel centres at integers, clamp-to-edge) and the RGB converted to Y, U, V
// (BT.601 full range). A sample naming a vertex out of range gives (0, 128, 128). The
// arithmetic follows the twin's order term by term.

struct Params {
    width: u32,
    height: u32,
    samples: u32,
    vertices: u32,
}

// Matches `#[repr(C)] WarpSample { v: [u32; 3], w: [f32; 3] }`: 24 bytes, align 4.
struct Sample {
    v0: u32,
    v1: u32,
    v2: u32,
    w0: f32,
    w1: f32,
    w2: f32,
}

@group(0) @binding(0) var<uniform> prm: Params;
// One pixel per word, bytes r, g, b, a from the least significant end (little-endian RGBA8).
@group(0) @binding(1) var<storage, read> rgba: array<u32>;
@group(0) @binding(2) var<storage, read> vertices: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read> samples: array<Sample>;
// Y, U, V of sample i at 3i, 3i + 1, 3i + 2 (flat, so no vec3 padding).
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

const WG: u32 = 64u;

fn pixel(x: i32, y: i32) -> vec3<f32> {
    let px = rgba[u32(y) * prm.width + u32(x)];
    return vec3<f32>(f32(px & 0xffu), f32((px >> 8u) & 0xffu), f32((px >> 16u) & 0xffu));
}

fn sample_rgb(xs: f32, ys: f32) -> vec3<f32> {
    let w = i32(prm.width);
    let h = i32(prm.height);
    let x = clamp(xs, 0.0, f32(w - 1));
    let y = clamp(ys, 0.0, f32(h - 1));
    let x0 = i32(floor(x));
    let y0 = i32(floor(y));
    let x1 = min(x0 + 1, w - 1);
    let y1 = min(y0 + 1, h - 1);
    let fx = x - f32(x0);
    let fy = y - f32(y0);
    let top = pixel(x0, y0) * (1.0 - fx) + pixel(x1, y0) * fx;
    let bottom = pixel(x0, y1) * (1.0 - fx) + pixel(x1, y1) * fx;
    return top * (1.0 - fy) + bottom * fy;
}

// Samples are laid out over a 2-D grid of 1-D workgroups, so tables past the per-dimension
// workgroup limit fit one dispatch.
@compute @workgroup_size(64)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) groups: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = (wid.y * groups.x + wid.x) * WG + lid;
    if (i >= prm.samples) {
        return;
    }
    let s = samples[i];
    var yuv = vec3<f32>(0.0, 128.0, 128.0);
    let n = prm.vertices;
    if (s.v0 < n && s.v1 < n && s.v2 < n) {
        var p = vec2<f32>(0.0, 0.0);
        p = p + s.w0 * vertices[s.v0];
        p = p + s.w1 * vertices[s.v1];
        p = p + s.w2 * vertices[s.v2];
        let c = sample_rgb(p.x, p.y);
        yuv = vec3<f32>(
            0.299 * c.x + 0.587 * c.y + 0.114 * c.z,
            128.0 - 0.168736 * c.x - 0.331264 * c.y + 0.5 * c.z,
            128.0 + 0.5 * c.x - 0.418688 * c.y - 0.081312 * c.z,
        );
    }
    out[3u * i] = yuv.x;
    out[3u * i + 1u] = yuv.y;
    out[3u * i + 2u] = yuv.z;
}
