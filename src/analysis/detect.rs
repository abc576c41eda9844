//! Viola–Jones frontal-face detector evaluating OpenCV's trained Haar cascades.
//!
//! This is the head detector that replaces the skin-colour map (which fails in beige rooms); the
//! thesis's motion silhouette (§3.2) stays beside it. It reads the "new" OpenCV XML format
//! (`<cascade><stageType>BOOST</stageType><featureType>HAAR</featureType>…`) and follows
//! `CascadeClassifier::detectMultiScale`:
//!
//! * integral and squared integral images of the 8-bit luma;
//! * classic Viola–Jones scanning (OpenCV 2.x's `haar.cpp`): the image stays as it is and the
//!   features are scaled by `s = scale_factor^k`, so one integral image serves every scale and a
//!   region of interest costs only the windows inside it. Scaled rectangle edges are rounded and
//!   each weight is compensated for its rectangle's rounded area, so a feature keeps measuring
//!   differences of mean intensities (OpenCV 3+ gets the same by resizing the image);
//! * OpenCV's variance normalisation: a weak classifier compares the weighted rectangle sum of
//!   its feature with `threshold · area · σ`, where σ is the standard deviation of the window
//!   shrunk by one (scaled) pixel on each side (`normrect = (1, 1, w−2, h−2)`) and `area` that
//!   rectangle's area — OpenCV's `value · varianceNormFactor < threshold` with
//!   `varianceNormFactor = 1 / sqrt(area·Σx² − (Σx)²)`;
//! * windows with σ ≤ 10 grey levels are rejected before the first stage (OpenCV 3+);
//! * a stage passes while its sum of leaf values is not below `stageThreshold − 1e-5`
//!   (OpenCV's `THRESHOLD_EPS`);
//! * `groupRectangles(rects, min_neighbours, 0.2)` to merge the raw hits.
//!
//! Checked against OpenCV 4.14 on the same grey images: at scale 1 the raw window hits are
//! identical, at scale 2 they agree but for a few windows right on a stage threshold, and the
//! grouped boxes of `tests/detect.rs` agree within a few pixels.

use std::sync::OnceLock;

/// Why a cascade could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DetectError {
    /// The text is not well-formed XML.
    #[error("cascade XML is malformed: {0}")]
    Xml(String),
    /// Well-formed XML, but not a cascade this detector understands.
    #[error("not a valid Haar cascade: {0}")]
    Format(String),
    /// A cascade kind this detector does not evaluate (LBP/HOG features, tilted Haar features,
    /// non-BOOST stages, the pre-2.4 `opencv-haar-classifier` layout).
    #[error("unsupported cascade: {0}")]
    Unsupported(String),
}

/// OpenCV's `THRESHOLD_EPS`: stage thresholds were written from doubles and are compared with a
/// sum accumulated in a different order, so a window right on the threshold must still pass.
const STAGE_EPS: f64 = 1e-5;

/// OpenCV 3+ (`HaarEvaluator::setWindow`) rejects windows whose standard deviation is at most 10
/// grey levels before running any stage: a face window (eyes, brows, hair line) always has more
/// contrast, and near-flat windows are where the normalised features become noise-driven. It also
/// settles the flat-image case, where σ = 0 would make every normalised threshold 0.
const MIN_WINDOW_STD: f32 = 10.0;

/// Rectangle of a Haar feature in base-window coordinates, with its weight.
#[derive(Clone, Copy, Debug)]
struct HaarRect {
    x: u8,
    y: u8,
    w: u8,
    h: u8,
    weight: f32,
}

#[derive(Clone, Debug)]
struct Feature {
    rects: Vec<HaarRect>,
}

/// One split of a weak classifier's tree (a stump has exactly one).
#[derive(Clone, Copy, Debug)]
struct Node {
    feature: u32,
    threshold: f32,
    /// Child to take when `value < threshold` / otherwise: `> 0` is a node index relative to the
    /// tree's first node, `<= 0` is the leaf `-child` (OpenCV's encoding).
    left: i32,
    right: i32,
}

#[derive(Clone, Copy, Debug)]
struct Weak {
    first_node: u32,
    first_leaf: u32,
    n_nodes: u32,
    n_leaves: u32,
}

#[derive(Clone, Copy, Debug)]
struct Stage {
    first_weak: u32,
    n_weak: u32,
    /// Already lowered by [`STAGE_EPS`].
    threshold: f64,
    /// Stump cascades: how many of the stage's stumps (first in [`Cascade::stump_order`]) have
    /// two-rectangle features; the rest have three.
    n_two: u32,
}

/// A trained Haar cascade, parsed once and evaluated many times.
#[derive(Clone, Debug)]
pub struct Cascade {
    win_w: u32,
    win_h: u32,
    stages: Vec<Stage>,
    weaks: Vec<Weak>,
    nodes: Vec<Node>,
    leaves: Vec<f32>,
    features: Vec<Feature>,
    /// Every weak classifier is a single split with two leaves (true of all OpenCV's Haar face
    /// cascades but the `_tree` one): enables the linear evaluation path.
    stumps: bool,
    /// Stump cascades: node indices stage by stage, the two-rectangle features of each stage
    /// before its three-rectangle ones. A stage's sum does not depend on the order of its terms,
    /// and grouping them removes an unpredictable branch from the inner loop.
    stump_order: Vec<u32>,
}

/// One face found by [`detect_faces`], in image pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Detection {
    pub x: f32,
    pub y: f32,
    pub w: f32,
    pub h: f32,
    /// How many raw window hits were merged into this box (OpenCV's "neighbours"); a measure of
    /// confidence.
    pub neighbours: u32,
}

/// Search parameters; the defaults are OpenCV's usual face-detection settings.
#[derive(Clone, Debug, PartialEq)]
pub struct DetectParams {
    /// Ratio between successive window sizes (> 1; values ≤ 1 are treated as 1.01).
    pub scale_factor: f32,
    /// A group needs more than this many raw hits (OpenCV's `minNeighbors`); 0 returns the raw
    /// hits ungrouped.
    pub min_neighbours: u32,
    /// Smallest window side in pixels (the cascade's own 24 is the smallest that makes sense).
    pub min_size: u32,
    /// Largest window side in pixels; `None`: up to the image (or roi) size.
    pub max_size: Option<u32>,
    /// Window shift in units of `max(s, 2)` image pixels at scale `s`: 1.0 gives OpenCV 2.x's
    /// classic grid (`ystep = max(2, factor)`), the one the cascade's `min_neighbours = 3` was
    /// tuned on; smaller is denser (more hits per face, slower), larger is sparser. (OpenCV 3+
    /// steps 2 resized pixels, i.e. `2s`, below scale 2: a third fewer windows, fewer
    /// neighbours per face.)
    pub step: f32,
    /// `[left, top, right, bottom]`, inclusive: search only windows lying wholly inside it (for
    /// tracking around the previous face). It is clipped to the image. Set `min_size` and
    /// `max_size` around the previous face's size too: small windows are most of the work.
    pub roi: Option<[i32; 4]>,
}

impl Default for DetectParams {
    fn default() -> Self {
        Self {
            scale_factor: 1.1,
            min_neighbours: 3,
            min_size: 24,
            max_size: None,
            step: 1.0,
            roi: None,
        }
    }
}

fn xml_err(e: roxmltree::Error) -> DetectError {
    DetectError::Xml(e.to_string())
}

fn fmt_err(m: impl Into<String>) -> DetectError {
    DetectError::Format(m.into())
}

/// Element children, skipping text and comments.
fn elems<'a, 'i>(n: roxmltree::Node<'a, 'i>) -> impl Iterator<Item = roxmltree::Node<'a, 'i>> {
    n.children().filter(|c| c.is_element())
}

fn child<'a, 'i>(n: roxmltree::Node<'a, 'i>, name: &str) -> Option<roxmltree::Node<'a, 'i>> {
    elems(n).find(|c| c.has_tag_name(name))
}

fn req_child<'a, 'i>(
    n: roxmltree::Node<'a, 'i>,
    name: &str,
) -> Result<roxmltree::Node<'a, 'i>, DetectError> {
    child(n, name).ok_or_else(|| fmt_err(format!("<{}> has no <{name}>", n.tag_name().name())))
}

fn text_of<'a>(n: roxmltree::Node<'a, '_>) -> &'a str {
    n.text().unwrap_or("").trim()
}

fn parse_num<T: std::str::FromStr>(s: &str, what: &str) -> Result<T, DetectError> {
    s.parse::<T>()
        .map_err(|_| fmt_err(format!("{what}: cannot read number {s:?}")))
}

fn child_num<T: std::str::FromStr>(n: roxmltree::Node, name: &str) -> Result<T, DetectError> {
    parse_num(text_of(req_child(n, name)?), name)
}

fn numbers<T: std::str::FromStr>(n: roxmltree::Node, what: &str) -> Result<Vec<T>, DetectError> {
    text_of(n)
        .split_ascii_whitespace()
        .map(|t| parse_num(t, what))
        .collect()
}

impl Cascade {
    /// Parses a cascade in OpenCV's XML format (as written by `opencv_traincascade` and shipped
    /// in `data/haarcascades/`). Only BOOST stages over upright HAAR features are accepted.
    pub fn from_xml(text: &str) -> Result<Self, DetectError> {
        let doc = roxmltree::Document::parse(text).map_err(xml_err)?;
        let root = doc.root_element();
        let cascade = if root.has_tag_name("cascade") {
            root
        } else if let Some(c) = child(root, "cascade") {
            c
        } else if elems(root).any(|c| c.attribute("type_id") == Some("opencv-haar-classifier")) {
            return Err(DetectError::Unsupported(
                "old-style `opencv-haar-classifier` layout; convert it with OpenCV's \
                 traincascade tools to the <cascade> format"
                    .into(),
            ));
        } else {
            return Err(fmt_err("no <cascade> element"));
        };

        let stage_type = text_of(req_child(cascade, "stageType")?);
        if stage_type != "BOOST" {
            return Err(DetectError::Unsupported(format!("stageType {stage_type}")));
        }
        let feature_type = text_of(req_child(cascade, "featureType")?);
        if feature_type != "HAAR" {
            return Err(DetectError::Unsupported(format!(
                "featureType {feature_type} (only HAAR)"
            )));
        }
        let win_w: u32 = child_num(cascade, "width")?;
        let win_h: u32 = child_num(cascade, "height")?;
        // Features are stored as u8 offsets and the normalisation rectangle is the window less
        // one pixel on each side, so the window must be between 3 and 255 pixels.
        if !(3..=255).contains(&win_w) || !(3..=255).contains(&win_h) {
            return Err(fmt_err(format!("window size {win_w}x{win_h}")));
        }

        let mut features = Vec::new();
        for (fi, f) in elems(req_child(cascade, "features")?).enumerate() {
            if let Some(t) = child(f, "tilted") {
                if text_of(t) != "0" {
                    return Err(DetectError::Unsupported(format!(
                        "feature {fi} is tilted (45° Haar features are not evaluated)"
                    )));
                }
            }
            let mut rects = Vec::new();
            for r in elems(req_child(f, "rects")?) {
                let v: Vec<f32> = numbers(r, "rect")?;
                if v.len() != 5 {
                    return Err(fmt_err(format!("feature {fi}: rect needs x y w h weight")));
                }
                let [x, y, w, h] = [v[0], v[1], v[2], v[3]];
                let ok = |a: f32| a >= 0.0 && a.fract() == 0.0;
                if !(ok(x) && ok(y) && ok(w) && ok(h))
                    || w < 1.0
                    || h < 1.0
                    || x + w > win_w as f32
                    || y + h > win_h as f32
                    || !v[4].is_finite()
                {
                    return Err(fmt_err(format!(
                        "feature {fi}: rect {v:?} outside the {win_w}x{win_h} window"
                    )));
                }
                rects.push(HaarRect {
                    x: x as u8,
                    y: y as u8,
                    w: w as u8,
                    h: h as u8,
                    weight: v[4],
                });
            }
            if rects.is_empty() || rects.len() > 3 {
                return Err(fmt_err(format!(
                    "feature {fi}: {} rects (1 to 3 expected)",
                    rects.len()
                )));
            }
            features.push(Feature { rects });
        }

        let mut stages = Vec::new();
        let mut weaks = Vec::new();
        let mut nodes = Vec::new();
        let mut leaves = Vec::new();
        for (si, s) in elems(req_child(cascade, "stages")?).enumerate() {
            let threshold: f64 = child_num(s, "stageThreshold")?;
            let first_weak = weaks.len() as u32;
            for wc in elems(req_child(s, "weakClassifiers")?) {
                let inner: Vec<f64> = numbers(req_child(wc, "internalNodes")?, "internalNodes")?;
                let leaf: Vec<f32> = numbers(req_child(wc, "leafValues")?, "leafValues")?;
                if inner.is_empty() || !inner.len().is_multiple_of(4) {
                    return Err(fmt_err(format!(
                        "stage {si}: internalNodes must be groups of `left right feature threshold`"
                    )));
                }
                let n_nodes = inner.len() / 4;
                let weak = Weak {
                    first_node: nodes.len() as u32,
                    first_leaf: leaves.len() as u32,
                    n_nodes: n_nodes as u32,
                    n_leaves: leaf.len() as u32,
                };
                for q in inner.chunks_exact(4) {
                    let as_int = |v: f64, what: &str| {
                        if v.fract() == 0.0 && v.abs() < 1e9 {
                            Ok(v as i64)
                        } else {
                            Err(fmt_err(format!("stage {si}: {what} {v} is not an integer")))
                        }
                    };
                    let left = as_int(q[0], "left child")?;
                    let right = as_int(q[1], "right child")?;
                    let feature = as_int(q[2], "feature index")?;
                    // Children must point forward inside the tree or at an existing leaf, so
                    // evaluation always terminates and never indexes out of range.
                    for c in [left, right] {
                        let fine = if c > 0 {
                            (c as usize) < n_nodes
                        } else {
                            ((-c) as usize) < leaf.len()
                        };
                        if !fine {
                            return Err(fmt_err(format!(
                                "stage {si}: tree child {c} out of range"
                            )));
                        }
                    }
                    if feature < 0 || feature as usize >= features.len() {
                        return Err(fmt_err(format!(
                            "stage {si}: feature index {feature} out of range"
                        )));
                    }
                    nodes.push(Node {
                        feature: feature as u32,
                        threshold: q[3] as f32,
                        left: left as i32,
                        right: right as i32,
                    });
                }
                // Forward-only children: node k may only point at nodes > k (no cycles).
                for (k, n) in nodes[weak.first_node as usize..].iter().enumerate() {
                    if (n.left > 0 && n.left as usize <= k)
                        || (n.right > 0 && n.right as usize <= k)
                    {
                        return Err(fmt_err(format!("stage {si}: tree is not ordered")));
                    }
                }
                leaves.extend_from_slice(&leaf);
                weaks.push(weak);
            }
            let n_weak = weaks.len() as u32 - first_weak;
            if n_weak == 0 {
                return Err(fmt_err(format!("stage {si} has no weak classifiers")));
            }
            stages.push(Stage {
                first_weak,
                n_weak,
                threshold: threshold - STAGE_EPS,
                n_two: 0,
            });
        }
        if stages.is_empty() {
            return Err(fmt_err("no stages"));
        }
        let stumps = weaks
            .iter()
            .enumerate()
            .all(|(i, w)| w.n_nodes == 1 && w.first_node as usize == i);
        let mut stump_order = Vec::new();
        if stumps {
            for st in &mut stages {
                let range = st.first_weak..st.first_weak + st.n_weak;
                let rects = |i: &u32| features[nodes[*i as usize].feature as usize].rects.len();
                let two: Vec<u32> = range.clone().filter(|i| rects(i) <= 2).collect();
                st.n_two = two.len() as u32;
                stump_order.extend(two);
                stump_order.extend(range.filter(|i| rects(i) == 3));
            }
        }
        Ok(Self {
            stumps,
            stump_order,
            win_w,
            win_h,
            stages,
            weaks,
            nodes,
            leaves,
            features,
        })
    }

    /// OpenCV's `haarcascade_frontalface_default.xml` (Lienhart's 24×24, 25-stage stump
    /// cascade), bundled with the crate and parsed on first use.
    pub fn frontal_face() -> &'static Cascade {
        static CASCADE: OnceLock<Cascade> = OnceLock::new();
        CASCADE.get_or_init(|| {
            Cascade::from_xml(include_str!(
                "../../assets/haarcascade_frontalface_default.xml"
            ))
            .unwrap_or_else(|e| panic!("bundled assets/haarcascade_frontalface_default.xml: {e}"))
        })
    }

    /// Base window size (width, height) the cascade was trained on.
    pub fn window(&self) -> (u32, u32) {
        (self.win_w, self.win_h)
    }

    /// Number of stages.
    pub fn stage_count(&self) -> usize {
        self.stages.len()
    }
}

/// Integral images of the quantised luma, `(w+1)×(h+1)` with a zero first row and column.
struct Integral {
    stride: usize,
    /// Wrapping u32 sums: a rectangle's sum, taken with wrapping arithmetic, is exact as long as
    /// it is below 2³², i.e. for any rectangle under 16 M pixels, whatever the image size.
    sum: Vec<u32>,
    /// Exact squared sums (they would overflow only past 2⁴⁸ pixels).
    sq: Vec<u64>,
}

impl Integral {
    /// `luma` is the `(x0, y0, w, h)` crop of a `full_w`-wide image.
    fn new(luma: &[f32], full_w: usize, x0: usize, y0: usize, w: usize, h: usize) -> Self {
        let stride = w + 1;
        let mut sum = vec![0u32; stride * (h + 1)];
        let mut sq = vec![0u64; stride * (h + 1)];
        for y in 0..h {
            let row = &luma[(y0 + y) * full_w + x0..][..w];
            let (mut rs, mut rq) = (0u32, 0u64);
            let above = y * stride;
            let here = (y + 1) * stride;
            for (x, &v) in row.iter().enumerate() {
                // OpenCV works on 8-bit images; rounding to integers also makes the sums exact.
                // `as u8` saturates, and maps NaN to 0.
                let p = (v + 0.5) as u8 as u32;
                rs = rs.wrapping_add(p);
                rq += (p * p) as u64;
                sum[here + x + 1] = sum[above + x + 1].wrapping_add(rs);
                sq[here + x + 1] = sq[above + x + 1] + rq;
            }
        }
        Self { stride, sum, sq }
    }
}

/// A rectangle of the current scale: integral-image offsets (top-left, top-right, bottom-left,
/// bottom-right) relative to the window's top-left corner.
#[derive(Clone, Copy, Default)]
struct ScaledRect {
    o: [u32; 4],
    weight: f32,
}

impl ScaledRect {
    fn new(x0: u32, y0: u32, x1: u32, y1: u32, stride: usize, weight: f32) -> Self {
        let s = stride as u32;
        Self {
            o: [y0 * s + x0, y0 * s + x1, y1 * s + x0, y1 * s + x1],
            weight,
        }
    }

    /// The rectangle's sum from `win`, the integral image from the window's top-left corner
    /// on, at least [`Scaled::span`] long.
    #[inline(always)]
    fn sum<T: Copy>(&self, win: &[T], sub: impl Fn(T, T, T, T) -> T) -> T {
        let [a, b, c, d] = self.o;
        let p = win.as_ptr();
        // SAFETY: every offset of a `Scaled` is below its `span` (see `Cascade::scaled`) and
        // `Cascade::passes`, the only caller, hands in windows exactly `span` long, so all four
        // reads are inside `win`. Unchecked reads make the whole search about 1.4× faster in the
        // dev profile: bounds checks (and `get_unchecked`'s debug-build precondition checks) are
        // half the instructions of the inner loop.
        unsafe {
            sub(
                *p.add(a as usize),
                *p.add(b as usize),
                *p.add(c as usize),
                *p.add(d as usize),
            )
        }
    }
}

#[inline(always)]
fn rect_sum_u32(tl: u32, tr: u32, bl: u32, br: u32) -> u32 {
    br.wrapping_sub(tr).wrapping_sub(bl).wrapping_add(tl)
}

/// A tree node with its feature laid out for the current scale, in evaluation order, so the
/// inner loop walks memory linearly.
#[derive(Clone, Copy)]
struct ScaledNode {
    rects: [ScaledRect; 3],
    threshold: f32,
    left: i32,
    right: i32,
    /// The leaves below / not below the threshold, when the cascade is made of stumps.
    leaf: [f64; 2],
}

impl ScaledNode {
    /// The feature value from its first two rectangles (a one-rectangle feature has a
    /// zero-weight second one).
    #[inline(always)]
    fn value2(&self, win: &[u32]) -> f32 {
        let r = &self.rects;
        // Rectangle sums are exact u32 (see `Integral::sum`); f32 keeps 24 bits of them, as
        // OpenCV's float feature values do.
        r[0].weight * r[0].sum(win, rect_sum_u32) as f32
            + r[1].weight * r[1].sum(win, rect_sum_u32) as f32
    }

    #[inline(always)]
    fn value3(&self, win: &[u32]) -> f32 {
        let r = &self.rects[2];
        self.value2(win) + r.weight * r.sum(win, rect_sum_u32) as f32
    }
}

/// The cascade at one scale.
struct Scaled {
    win: u32,
    nodes: Vec<ScaledNode>,
    /// Normalisation rectangle (window less one scaled pixel each side) and its area.
    norm: ScaledRect,
    norm_area: f32,
    /// `s² · (W−2)(H−2)`: the base normalisation area at this scale; multiplied by σ it is what
    /// OpenCV's `1 / varianceNormFactor` is for the resized image.
    area_scale: f32,
    /// One past the largest integral-image offset any rectangle here reads.
    span: usize,
}

/// Rounds `a · s` for edge coordinates: rounding edges rather than positions and sizes keeps
/// rectangles that share an edge at the base scale adjacent after scaling.
fn edge(a: u32, s: f64) -> u32 {
    (a as f64 * s).round() as u32
}

impl Cascade {
    fn scaled(&self, s: f64, stride: usize) -> Scaled {
        let win = (self.win_w as f64 * s).round() as u32;
        let win_h = (self.win_h as f64 * s).round() as u32;
        let mut nodes: Vec<ScaledNode> = self
            .nodes
            .iter()
            .map(|n| {
                let f = &self.features[n.feature as usize];
                let mut rects = [ScaledRect::default(); 3];
                for (k, r) in f.rects.iter().enumerate() {
                    let x0 = edge(r.x as u32, s).min(win);
                    let y0 = edge(r.y as u32, s).min(win_h);
                    let x1 = edge((r.x + r.w) as u32, s).clamp(x0 + 1, win);
                    let y1 = edge((r.y + r.h) as u32, s).clamp(y0 + 1, win_h);
                    // Each rectangle stands for its mean intensity: compensate the rounding of
                    // its area so that the weights keep summing to zero over a flat patch and the
                    // feature value scales exactly with s², like the normalisation below.
                    let ideal = r.w as f64 * r.h as f64 * s * s;
                    let actual = ((x1 - x0) * (y1 - y0)) as f64;
                    let weight = (r.weight as f64 * ideal / actual) as f32;
                    rects[k] = ScaledRect::new(x0, y0, x1, y1, stride, weight);
                }
                ScaledNode {
                    rects,
                    threshold: n.threshold,
                    left: n.left,
                    right: n.right,
                    leaf: [0.0; 2],
                }
            })
            .collect();
        if self.stumps {
            for (nd, wk) in nodes.iter_mut().zip(&self.weaks) {
                let leaf = |c: i32| self.leaves[(wk.first_leaf as i32 - c) as usize] as f64;
                nd.leaf = [leaf(nd.left), leaf(nd.right)];
            }
            nodes = self
                .stump_order
                .iter()
                .map(|&i| nodes[i as usize])
                .collect();
        }
        let (nx0, ny0) = (edge(1, s), edge(1, s));
        let nx1 = edge(self.win_w - 1, s).clamp(nx0 + 1, win);
        let ny1 = edge(self.win_h - 1, s).clamp(ny0 + 1, win_h);
        let norm = ScaledRect::new(nx0, ny0, nx1, ny1, stride, 1.0);
        let span = nodes
            .iter()
            .flat_map(|n| n.rects.iter())
            .chain([&norm])
            .flat_map(|r| r.o)
            .max()
            .unwrap_or(0) as usize
            + 1;
        Scaled {
            win,
            nodes,
            span,
            norm,
            norm_area: ((nx1 - nx0) * (ny1 - ny0)) as f32,
            area_scale: (s * s) as f32 * ((self.win_w - 2) * (self.win_h - 2)) as f32,
        }
    }

    /// Runs the cascade on the window whose top-left integral index is `base`.
    #[inline]
    fn passes(&self, sc: &Scaled, ii: &Integral, base: usize) -> bool {
        // The scan only asks for windows inside the image, so these never fail; they are what
        // makes the unchecked reads in `ScaledRect::sum` sound whatever the caller does.
        let (Some(sum_ii), Some(sq_ii)) = (
            ii.sum.get(base..base + sc.span),
            ii.sq.get(base..base + sc.span),
        ) else {
            return false;
        };
        let n = sc.norm_area as f64;
        let s = sc.norm.sum(sum_ii, rect_sum_u32) as f64;
        let q = sc.norm.sum(sq_ii, |tl, tr, bl, br| {
            br.wrapping_sub(tr).wrapping_sub(bl).wrapping_add(tl)
        }) as f64;
        let mean = s / n;
        let var = (q / n - mean * mean) as f32;
        // σ ≤ MIN_WINDOW_STD is OpenCV 3+'s early rejection; NaN (incomparable) is rejected too.
        if var.partial_cmp(&(MIN_WINDOW_STD * MIN_WINDOW_STD)) != Some(std::cmp::Ordering::Greater)
        {
            return false;
        }
        let norm = sc.area_scale * var.sqrt();
        if self.stumps {
            // Every weak classifier is one split: node i belongs to weak classifier i, and its
            // two leaves sit in the node, so a stage is one linear pass over its nodes.
            for st in &self.stages {
                let nodes = &sc.nodes[st.first_weak as usize..][..st.n_weak as usize];
                let (two, three) = nodes.split_at(st.n_two as usize);
                let mut total = 0.0f64;
                for nd in two {
                    let below = nd.value2(sum_ii) < nd.threshold * norm;
                    total += nd.leaf[usize::from(!below)];
                }
                for nd in three {
                    let below = nd.value3(sum_ii) < nd.threshold * norm;
                    total += nd.leaf[usize::from(!below)];
                }
                if total < st.threshold {
                    return false;
                }
            }
            return true;
        }
        for st in &self.stages {
            let mut total = 0.0f64;
            let weaks = &self.weaks[st.first_weak as usize..][..st.n_weak as usize];
            for wk in weaks {
                let tree = &sc.nodes[wk.first_node as usize..][..wk.n_nodes as usize];
                let leaves = &self.leaves[wk.first_leaf as usize..][..wk.n_leaves as usize];
                let mut k = 0usize;
                loop {
                    let nd = &tree[k];
                    let child = if nd.value3(sum_ii) < nd.threshold * norm {
                        nd.left
                    } else {
                        nd.right
                    };
                    if child > 0 {
                        k = child as usize;
                    } else {
                        total += leaves[(-child) as usize] as f64;
                        break;
                    }
                }
            }
            if total < st.threshold {
                return false;
            }
        }
        true
    }
}

/// Raw window hits `(x, y, size)` in image pixels, before grouping.
fn scan(
    luma: &[f32],
    width: usize,
    height: usize,
    cascade: &Cascade,
    p: &DetectParams,
) -> Vec<[f32; 4]> {
    // The searched region, clipped to the image.
    let (l, t, r, b) = match p.roi {
        None => (0i64, 0i64, width as i64 - 1, height as i64 - 1),
        Some([l, t, r, b]) => (
            (l as i64).max(0),
            (t as i64).max(0),
            (r as i64).min(width as i64 - 1),
            (b as i64).min(height as i64 - 1),
        ),
    };
    if r < l || b < t {
        return Vec::new();
    }
    let (x0, y0) = (l as usize, t as usize);
    let (rw, rh) = ((r - l + 1) as usize, (b - t + 1) as usize);
    let (cw, ch) = (cascade.win_w as usize, cascade.win_h as usize);
    if rw < cw || rh < ch {
        return Vec::new();
    }
    // Only the region's pixels matter: windows must lie wholly inside it.
    let ii = Integral::new(luma, width, x0, y0, rw, rh);
    let factor = if p.scale_factor.is_finite() {
        (p.scale_factor as f64).max(1.01)
    } else {
        1.1
    };
    let step = if p.step.is_finite() && p.step > 0.0 {
        p.step as f64
    } else {
        1.0
    };
    let max_size = p.max_size.unwrap_or(u32::MAX) as f64;

    let mut hits = Vec::new();
    let mut s = 1.0f64;
    loop {
        let win_w = (cw as f64 * s).round();
        let win_h = (ch as f64 * s).round();
        if win_w > rw as f64 || win_h > rh as f64 || win_w.max(win_h) > max_size {
            break;
        }
        if win_w.min(win_h) >= p.min_size as f64 {
            let sc = cascade.scaled(s, ii.stride);
            let (ww, wh) = (win_w as usize, win_h as usize);
            let shift = (step * s.max(2.0)).max(1.0);
            // `k · shift ≤ M` for an integer M implies `round(k · shift) ≤ M`: every window
            // lies inside the region, and none is visited twice.
            let ny = ((rh - wh) as f64 / shift).floor() as usize + 1;
            let nx = ((rw - ww) as f64 / shift).floor() as usize + 1;
            for iy in 0..ny {
                let y = (iy as f64 * shift).round() as usize;
                for ix in 0..nx {
                    let x = (ix as f64 * shift).round() as usize;
                    if cascade.passes(&sc, &ii, y * ii.stride + x) {
                        hits.push([
                            (x + x0) as f32,
                            (y + y0) as f32,
                            sc.win as f32,
                            win_h as f32,
                        ]);
                    }
                }
            }
        }
        s *= factor;
    }
    hits
}

/// OpenCV's `SimilarRects`: all four edges within `eps · mean of the smaller sides`.
fn similar(a: &[f32; 4], b: &[f32; 4], eps: f32) -> bool {
    let delta = eps * (a[2].min(b[2]) + a[3].min(b[3])) * 0.5;
    (a[0] - b[0]).abs() <= delta
        && (a[1] - b[1]).abs() <= delta
        && (a[0] + a[2] - b[0] - b[2]).abs() <= delta
        && (a[1] + a[3] - b[1] - b[3]).abs() <= delta
}

fn find(parent: &mut [usize], mut i: usize) -> usize {
    while parent[i] != i {
        parent[i] = parent[parent[i]];
        i = parent[i];
    }
    i
}

/// OpenCV's `groupRectangles(rects, threshold, eps)`: partition by similarity (transitively),
/// average each class, keep classes with more than `threshold` members, then drop a class lying
/// inside a bigger, better-supported one.
fn group(rects: &[[f32; 4]], threshold: u32, eps: f32) -> Vec<Detection> {
    if threshold == 0 {
        return rects
            .iter()
            .map(|r| Detection {
                x: r[0],
                y: r[1],
                w: r[2],
                h: r[3],
                neighbours: 1,
            })
            .collect();
    }
    let n = rects.len();
    let mut parent: Vec<usize> = (0..n).collect();
    for i in 0..n {
        for j in i + 1..n {
            if similar(&rects[i], &rects[j], eps) {
                let (a, b) = (find(&mut parent, i), find(&mut parent, j));
                if a != b {
                    parent[a] = b;
                }
            }
        }
    }
    let mut class_of = vec![usize::MAX; n];
    let mut acc: Vec<([f64; 4], u32)> = Vec::new();
    for (i, r) in rects.iter().enumerate() {
        let root = find(&mut parent, i);
        if class_of[root] == usize::MAX {
            class_of[root] = acc.len();
            acc.push(([0.0; 4], 0));
        }
        let c = &mut acc[class_of[root]];
        for (sum, &v) in c.0.iter_mut().zip(r) {
            *sum += v as f64;
        }
        c.1 += 1;
    }
    let classes: Vec<([f32; 4], u32)> = acc
        .iter()
        .map(|&(s, count)| {
            let m = count as f64;
            (
                [
                    (s[0] / m) as f32,
                    (s[1] / m) as f32,
                    (s[2] / m) as f32,
                    (s[3] / m) as f32,
                ],
                count,
            )
        })
        .collect();
    let mut out = Vec::new();
    for (i, (r1, n1)) in classes.iter().enumerate() {
        if *n1 <= threshold {
            continue;
        }
        let inside_better = classes.iter().enumerate().any(|(j, (r2, n2))| {
            if j == i || *n2 <= threshold {
                return false;
            }
            let dx = r2[2] * eps;
            let dy = r2[3] * eps;
            r1[0] >= r2[0] - dx
                && r1[1] >= r2[1] - dy
                && r1[0] + r1[2] <= r2[0] + r2[2] + dx
                && r1[1] + r1[3] <= r2[1] + r2[3] + dy
                && (*n2 > (*n1).max(3) || *n1 < 3)
        });
        if !inside_better {
            out.push(Detection {
                x: r1[0],
                y: r1[1],
                w: r1[2],
                h: r1[3],
                neighbours: *n1,
            });
        }
    }
    out
}

/// OpenCV's `GROUP_EPS` for `detectMultiScale`.
const GROUP_EPS: f32 = 0.2;

/// Finds faces in an 8-bit-range luma image (`0..=255`, row-major, `width × height`).
///
/// Returns the grouped detections, most-supported first, then largest first. An image (or roi)
/// smaller than the cascade window, or a `luma` shorter than `width × height`, gives none.
pub fn detect_faces(
    luma: &[f32],
    width: u32,
    height: u32,
    cascade: &Cascade,
    p: &DetectParams,
) -> Vec<Detection> {
    let (w, h) = (width as usize, height as usize);
    if w == 0 || h == 0 || luma.len() < w.saturating_mul(h) {
        return Vec::new();
    }
    let hits = scan(luma, w, h, cascade, p);
    let mut dets = group(&hits, p.min_neighbours, GROUP_EPS);
    dets.sort_by(|a, b| {
        b.neighbours
            .cmp(&a.neighbours)
            .then((b.w * b.h).total_cmp(&(a.w * a.h)))
    });
    dets
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bundled_cascade_parses() {
        let c = Cascade::frontal_face();
        assert_eq!(c.window(), (24, 24));
        assert_eq!(c.stage_count(), 25);
        assert_eq!(c.features.len(), 2913);
        assert_eq!(c.nodes.len(), 2913);
    }

    #[test]
    fn scaled_rects_stay_zero_sum() {
        let c = Cascade::frontal_face();
        for s in [1.0, 1.1, 1.21, 1.7, 3.3] {
            let sc = c.scaled(s, 100);
            // The bundled cascade is made of stumps, so `sc.nodes` follows `stump_order`.
            assert!(c.stumps);
            for (node, &i) in sc.nodes.iter().zip(&c.stump_order) {
                let f = &c.features[c.nodes[i as usize].feature as usize];
                let (mut total, mut magnitude) = (0.0f64, 0.0f64);
                for sr in &node.rects[..f.rects.len()] {
                    let [tl, tr, bl, _] = sr.o;
                    let area = ((tr - tl) * ((bl - tl) / 100)) as f64;
                    total += sr.weight as f64 * area;
                    magnitude += (sr.weight as f64 * area).abs();
                }
                assert!(
                    total.abs() < 1e-5 * magnitude,
                    "{total} of {magnitude} at {s}"
                );
            }
        }
    }

    #[test]
    fn grouping_needs_more_than_threshold() {
        let r = [10.0, 10.0, 30.0, 30.0];
        let hits = vec![r, [11.0, 10.0, 30.0, 30.0], [10.0, 12.0, 31.0, 31.0]];
        assert!(group(&hits, 3, 0.2).is_empty());
        let mut four = hits.clone();
        four.push([12.0, 11.0, 30.0, 30.0]);
        let g = group(&four, 3, 0.2);
        assert_eq!(g.len(), 1);
        assert_eq!(g[0].neighbours, 4);
    }
}
