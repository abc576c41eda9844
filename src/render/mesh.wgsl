// Textured face mesh, offscreen. Vertices are pulled from storage buffers by index, so the
// mesh needs no vertex-buffer layout; positions are image pixels (centres at integers).

struct Params {
    width: f32,
    height: f32,
    depth_scale: f32,
    _pad: f32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> positions: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> uvs: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read> indices: array<u32>;
@group(0) @binding(4) var tex: texture_2d<f32>;
@group(0) @binding(5) var samp: sampler;

struct VertexOut {
    @builtin(position) position: vec4<f32>,
    @location(0) uv: vec2<f32>,
}

@vertex
fn vs_main(@builtin(vertex_index) i: u32) -> VertexOut {
    let v = indices[i];
    let p = positions[v];
    var out: VertexOut;
    let x = (p.x + 0.5) / params.width * 2.0 - 1.0;
    let y = 1.0 - (p.y + 0.5) / params.height * 2.0;
    let z = clamp(0.5 - p.z * params.depth_scale, 0.0, 1.0);
    out.position = vec4<f32>(x, y, z, 1.0);
    out.uv = uvs[v];
    return out;
}

@fragment
fn fs_main(in: VertexOut) -> @location(0) vec4<f32> {
    let c = textureSampleLevel(tex, samp, in.uv, 0.0);
    // Alpha 1 marks the mesh's footprint; the background is uploaded with alpha 0.
    return vec4<f32>(c.rgb, 1.0);
}
