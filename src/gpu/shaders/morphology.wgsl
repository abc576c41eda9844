// Binary erosion / dilation with an n x n square, window clipped to the image.
// Twin: gpu/cpu/morphology.rs. A clipped square is the product of two clipped intervals, so
// min (erode) or max (dilate) over it splits exactly into a row pass and a column pass.
// Pixels are 0/1 words; the host maps any nonzero byte to 1, as the twin does.

struct Params {
    width: u32,
    height: u32,
    // Half-width n / 2 (integer division): even n behaves like n + 1, n = 0 like n = 1.
    radius: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> prm: Params;
@group(0) @binding(1) var<storage, read> src: array<u32>;
@group(0) @binding(2) var<storage, read_write> dst: array<u32>;

struct Span {
    lo: u32,
    hi: u32,
}

fn span(c: u32, len: u32) -> Span {
    let lo = select(c - prm.radius, 0u, c < prm.radius);
    // n can be as large as u32 allows, so c + radius may wrap: compare with the room left.
    let room = len - 1u - c;
    let hi = select(c + prm.radius, len - 1u, prm.radius >= room);
    return Span(lo, hi);
}

fn row_fold(gid: vec3<u32>, is_max: bool) {
    if (gid.x >= prm.width || gid.y >= prm.height) {
        return;
    }
    let s = span(gid.x, prm.width);
    let row = gid.y * prm.width;
    var acc = select(1u, 0u, is_max);
    for (var x = s.lo; x <= s.hi; x = x + 1u) {
        let v = src[row + x];
        if (is_max) {
            acc = max(acc, v);
        } else {
            acc = min(acc, v);
        }
    }
    dst[row + gid.x] = acc;
}

fn col_fold(gid: vec3<u32>, is_max: bool) {
    if (gid.x >= prm.width || gid.y >= prm.height) {
        return;
    }
    let s = span(gid.y, prm.height);
    var acc = select(1u, 0u, is_max);
    for (var y = s.lo; y <= s.hi; y = y + 1u) {
        let v = src[y * prm.width + gid.x];
        if (is_max) {
            acc = max(acc, v);
        } else {
            acc = min(acc, v);
        }
    }
    dst[gid.y * prm.width + gid.x] = acc;
}

@compute @workgroup_size(16, 16)
fn erode_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    row_fold(gid, false);
}

@compute @workgroup_size(16, 16)
fn erode_cols(@builtin(global_invocation_id) gid: vec3<u32>) {
    col_fold(gid, false);
}

@compute @workgroup_size(16, 16)
fn dilate_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    row_fold(gid, true);
}

@compute @workgroup_size(16, 16)
fn dilate_cols(@builtin(global_invocation_id) gid: vec3<u32>) {
    col_fold(gid, true);
}
