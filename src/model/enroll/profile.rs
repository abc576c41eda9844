//! LMCT, local maximum curvature tracing (thesis §2.2.1 (1)–(3), Figs. 2.5–2.7): traces a
//! digital curve pixel by pixel with the two proceeding modes, keeps the "weak path" pixels as
//! the nodes of a smoothed polyline, and finds its convex and concave points from the slopes
//! (eq. 2.2) and curvatures (eq. 2.3) of that polyline.
//!
//! The curve is measured in a frame the caller gives: `u` runs along the curve (a profile's
//! downward direction) and `v` across it (towards the nose), so the curve reads as the thesis's
//! `v = f(u)` and "convex" is a bump towards +v.

/// The eight neighbours, clockwise on the screen (image y points down), starting east.
const DIRS: [(i32, i32); 8] = [
    (1, 0),
    (1, 1),
    (0, 1),
    (-1, 1),
    (-1, 0),
    (-1, -1),
    (0, -1),
    (1, -1),
];

/// A slope's magnitude cap: a segment across `u` (du = 0) has an infinite eq. 2.2 slope; the
/// cap keeps eq. 2.3 finite while such a turn still ranks among the sharpest.
const MAX_SLOPE: f32 = 8.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// A bump towards +v: slope sign "+ to −" (thesis 3(a)).
    Convex,
    /// A dent: slope sign "− to +" (thesis 3(b)).
    Concave,
}

#[derive(Clone, Copy, Debug)]
pub struct Corner {
    /// The node (index into `Lmct::nodes`) of the curvature's extreme.
    pub node: usize,
    /// Pixel position (x, y); the middle of a plateau of equal curvature.
    pub pos: [f32; 2],
    /// `|C_n|` of eq. 2.3.
    pub strength: f32,
    pub kind: Kind,
    /// The slope's sign changes across it (thesis 3(a)/(b)).
    pub sign_change: bool,
}

#[derive(Clone, Debug, Default)]
pub struct Lmct {
    /// Every traced pixel, in order.
    pub path: Vec<(i32, i32)>,
    /// The smoothed curve's nodes (pixel x, y): the start, the weak-path pixels, the end.
    pub nodes: Vec<[f32; 2]>,
    /// Each node's index into `path`.
    pub node_path: Vec<usize>,
    /// eq. 2.2: `slopes[n]` is the slope of node n -> n + 1 in the (u, v) frame.
    pub slopes: Vec<f32>,
    /// eq. 2.3 per node (0 where the formula has no neighbours).
    pub curvature: Vec<f32>,
    pub corners: Vec<Corner>,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// PMc: p1 (the leftmost turn) first.
    Clockwise,
    /// PMa: p5 first.
    Anticlockwise,
}

/// The default least arc length between nodes, in pixels.
pub const NODE_GAP: usize = 3;

/// Traces the curve of `edge` (`w × h`, row-major) from `start` with initial `heading` (an
/// index into the clockwise neighbour list, 0 = east, 2 = south) and analyses it in the frame
/// (`axis_u`, `axis_v`). Never panics: a start off the curve gives an empty result.
pub fn lmct(
    edge: &[bool],
    w: usize,
    h: usize,
    start: (i32, i32),
    heading: u8,
    axis_u: [f32; 2],
    axis_v: [f32; 2],
) -> Lmct {
    lmct_with_gap(edge, w, h, start, heading, axis_u, axis_v, NODE_GAP)
}

/// `lmct` with the least arc length between two nodes: the thesis keeps every weak-path pixel;
/// on a curve whose slope is a small ratio that is every pixel, and eq. 2.3's four segments then
/// span a few pixels of staircase. Keeping a weak-path pixel only `gap` pixels after the last
/// node is the "smoother" curve the thesis asks of the tracing.
#[allow(clippy::too_many_arguments)]
pub fn lmct_with_gap(
    edge: &[bool],
    w: usize,
    h: usize,
    start: (i32, i32),
    heading: u8,
    axis_u: [f32; 2],
    axis_v: [f32; 2],
    gap: usize,
) -> Lmct {
    let path_nodes = trace(edge, w, h, start, heading, gap.max(1));
    let Some((path, node_idx)) = path_nodes else {
        return Lmct::default();
    };
    let nodes: Vec<[f32; 2]> = node_idx
        .iter()
        .map(|&i| [path[i].0 as f32, path[i].1 as f32])
        .collect();
    let (slopes, curvature) = slopes_and_curvature(&nodes, axis_u, axis_v);
    let corners = corners(&nodes, &slopes, &curvature);
    Lmct {
        path,
        nodes,
        node_path: node_idx,
        slopes,
        curvature,
        corners,
    }
}

/// A traced path and its node indices into it.
type Traced = (Vec<(i32, i32)>, Vec<usize>);

/// Phase 1 (Fig. 2.7, left): the tracing with the proceeding modes of Fig. 2.5. The five
/// potential paths are the neighbours not behind the tracing direction (`heading`, down the
/// image for a profile), p1..p5 clockwise from its left perpendicular to its right one, so the
/// trace never turns back on a curve that is a function `v = f(u)`. PMc tries them p1 first,
/// PMa p5 first; PMc turns into PMa when it had to take p4 or p5 (the curve runs towards that
/// side, keep to it), PMa back into PMc on p1 or p2. Returns the path and its node indices.
fn trace(
    edge: &[bool],
    w: usize,
    h: usize,
    start: (i32, i32),
    heading: u8,
    gap: usize,
) -> Option<Traced> {
    if w == 0 || h == 0 || edge.len() < w * h {
        return None;
    }
    let at = |x: i32, y: i32| x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h;
    let idx = |x: i32, y: i32| y as usize * w + x as usize;
    if !at(start.0, start.1) || !edge[idx(start.0, start.1)] {
        return None;
    }
    let mut visited = vec![false; w * h];
    visited[idx(start.0, start.1)] = true;
    let mut path = vec![start];
    let mut nodes = vec![0usize];
    let mut mode = Mode::Clockwise;
    let dir = (heading % 8) as usize;
    let mut cur = start;
    for _ in 0..w * h {
        let pick = |k: usize| {
            let d = (dir + 6 + k) % 8;
            let (x, y) = (cur.0 + DIRS[d].0, cur.1 + DIRS[d].1);
            (at(x, y) && edge[idx(x, y)] && !visited[idx(x, y)]).then_some((k, (x, y)))
        };
        let found = match mode {
            Mode::Clockwise => (0..5).find_map(pick),
            Mode::Anticlockwise => (0..5).rev().find_map(pick),
        };
        let Some((k, next)) = found else { break };
        let p = k + 1;
        mode = match (mode, p) {
            (Mode::Clockwise, 4 | 5) => Mode::Anticlockwise,
            (Mode::Anticlockwise, 1 | 2) => Mode::Clockwise,
            (m, _) => m,
        };
        visited[idx(next.0, next.1)] = true;
        path.push(next);
        cur = next;
        // The weak paths p2, p4 (45° off the tracing direction) are the smoothed curve's
        // nodes. A p1/p5 move (90° off, a run across the tracing direction) bends the curve
        // more: it makes a node, or, too close to the last one, moves it along, so a run
        // across ends in one node where it bends back.
        let here = path.len() - 1;
        let last = nodes[nodes.len() - 1];
        if p != 3 {
            if here >= last + gap {
                nodes.push(here);
            } else if (p == 1 || p == 5) && nodes.len() > 1 {
                let n = nodes.len();
                nodes[n - 1] = here;
            }
        }
    }
    let last = path.len() - 1;
    if nodes[nodes.len() - 1] != last {
        if last - nodes[nodes.len() - 1] < gap && nodes.len() > 1 {
            nodes.pop();
        }
        nodes.push(last);
    }
    Some((path, nodes))
}

/// eq. 2.2 slopes of the node polyline in the (u, v) frame and eq. 2.3 curvatures.
fn slopes_and_curvature(nodes: &[[f32; 2]], au: [f32; 2], av: [f32; 2]) -> (Vec<f32>, Vec<f32>) {
    let uv = |p: [f32; 2]| (p[0] * au[0] + p[1] * au[1], p[0] * av[0] + p[1] * av[1]);
    let slopes: Vec<f32> = nodes
        .windows(2)
        .map(|s| {
            let (u0, v0) = uv(s[0]);
            let (u1, v1) = uv(s[1]);
            let (du, dv) = (u1 - u0, v1 - v0);
            // eq. 2.2, S_n = dv / du, capped where du is (nearly) zero.
            if du.abs() * MAX_SLOPE <= dv.abs() {
                dv.signum() * MAX_SLOPE
            } else {
                dv / du
            }
        })
        .collect();
    let n = nodes.len();
    let mut curvature = vec![0f32; n];
    if slopes.is_empty() {
        return (slopes, curvature);
    }
    let last = slopes.len() - 1;
    for (i, c) in curvature.iter_mut().enumerate().take(last + 1).skip(1) {
        // eq. 2.3: C_n = (S_{n-2} + S_{n-1}) / 2 - (S_n + S_{n+1}) / 2; next to the curve's
        // ends the missing slope repeats its neighbour, so a corner one node from an end still
        // has a curvature.
        let s = |k: isize| slopes[k.clamp(0, last as isize) as usize];
        let i = i as isize;
        *c = (s(i - 2) + s(i - 1)) * 0.5 - (s(i) + s(i + 1)) * 0.5;
    }
    (slopes, curvature)
}

/// Phase 2 (Fig. 2.7, right): the feature points are the local maxima of |C_n| (eq. 2.3), a
/// convex point where C_n > 0 (the slope falls, "+ to −" where the curve crosses its extreme)
/// and a concave one where C_n < 0 ("− to +"). `sign_change` marks those where the slope's
/// sign does change between the segments around it (thesis 3(a)/(b)); a feature on a tilted
/// stretch of curve has the curvature peak without the sign change. A plateau of equal |C_n|
/// is placed at its middle.
fn corners(nodes: &[[f32; 2]], slopes: &[f32], curvature: &[f32]) -> Vec<Corner> {
    const WINDOW: usize = 2;
    const MIN_CURVATURE: f32 = 0.05;
    let n = curvature.len();
    let mut out = Vec::new();
    let mut i = 1;
    while i + 1 < n {
        let c = curvature[i];
        if c.abs() < MIN_CURVATURE {
            i += 1;
            continue;
        }
        // The plateau of equal curvature starting here.
        let mut j = i;
        while j + 1 < n && curvature[j + 1] == c {
            j += 1;
        }
        let lo = i.saturating_sub(WINDOW);
        let hi = (j + WINDOW).min(n - 1);
        let peak = (lo..=hi).all(|k| {
            (k >= i && k <= j)
                || (curvature[k].signum() != c.signum())
                || curvature[k].abs() < c.abs()
        });
        if peak {
            let kind = if c > 0.0 { Kind::Convex } else { Kind::Concave };
            let node = (i + j) / 2;
            let pos = [
                (nodes[i][0] + nodes[j][0]) * 0.5,
                (nodes[i][1] + nodes[j][1]) * 0.5,
            ];
            // The slope's sign before the plateau and after it, skipping zero slopes.
            let before = slopes[..i]
                .iter()
                .rev()
                .find(|s| **s != 0.0)
                .copied()
                .unwrap_or(0.0);
            let after = slopes[j.min(slopes.len())..]
                .iter()
                .find(|s| **s != 0.0)
                .copied()
                .unwrap_or(0.0);
            let sign_change = match kind {
                Kind::Convex => before > 0.0 && after < 0.0,
                Kind::Concave => before < 0.0 && after > 0.0,
            };
            out.push(Corner {
                node,
                pos,
                strength: c.abs(),
                kind,
                sign_change,
            });
        }
        i = j + 1;
    }
    out
}
