// Copies the offscreen face picture into the window's pass, filling the paint callback's
// viewport. The picture holds sRGB-encoded values; an sRGB target would encode them again,
// so for one they are decoded first.

@group(0) @binding(0) var picture: texture_2d<f32>;
@group(0) @binding(1) var smp: sampler;
// x: 1 when the target format is sRGB.
@group(0) @binding(2) var<uniform> params: vec4<f32>;

struct Out {
    @builtin(position) pos: vec4<f32>,
    @location(0) uv: vec2<f32>,
};

// One triangle covering the viewport.
@vertex
fn vs_main(@builtin(vertex_index) i: u32) -> Out {
    let uv = vec2<f32>(f32((i << 1u) & 2u), f32(i & 2u));
    var o: Out;
    o.pos = vec4<f32>(uv.x * 2.0 - 1.0, 1.0 - uv.y * 2.0, 0.0, 1.0);
    o.uv = uv;
    return o;
}

fn to_linear(c: vec3<f32>) -> vec3<f32> {
    let lo = c / 12.92;
    let hi = pow((c + 0.055) / 1.055, vec3<f32>(2.4));
    return select(hi, lo, c <= vec3<f32>(0.04045));
}

@fragment
fn fs_main(v: Out) -> @location(0) vec4<f32> {
    let c = textureSample(picture, smp, v.uv).rgb;
    if params.x > 0.5 {
        return vec4<f32>(to_linear(c), 1.0);
    }
    return vec4<f32>(c, 1.0);
}
