//! CPU twin of `shaders/ccl.wgsl`: connected components of a binary mask with per-blob
//! statistics (area, centroid eqs. 3.11–3.12, inclusive bounding box).
//!
//! Union-find over linear pixel indices in one raster scan. Every union links the larger root
//! under the smaller one, so a root is always the smallest index of its set — the label the
//! contract asks for — and every parent index is below its child's. The second raster pass can
//! then resolve `labels[i] = labels[parent[i]]` in O(1), because `parent[i]` was resolved
//! earlier in the same pass. Roots appear in increasing order, so blobs come out sorted by label.

use crate::gpu::types::{Blob, Components, Mask, Rect, NO_LABEL};

/// Running statistics of one blob; sums are exact integers until the final division.
struct Acc {
    label: u32,
    area: u32,
    sx: u64,
    sy: u64,
    bbox: Rect,
}

#[inline]
fn find(parent: &mut [u32], mut i: u32) -> u32 {
    // Path halving: each visited node skips to its grandparent, which keeps parents smaller.
    while parent[i as usize] != i {
        let gp = parent[parent[i as usize] as usize];
        parent[i as usize] = gp;
        i = gp;
    }
    i
}

#[inline]
fn union(parent: &mut [u32], a: u32, b: u32) {
    let ra = find(parent, a);
    let rb = find(parent, b);
    if ra < rb {
        parent[rb as usize] = ra;
    } else if rb < ra {
        parent[ra as usize] = rb;
    }
}

/// Connected components of the nonzero pixels, 8-connected when `eight`, else 4-connected.
pub fn label_components(m: &Mask, eight: bool) -> Components {
    let (w, h) = (m.width as usize, m.height as usize);
    let n = w * h;
    assert!(n < NO_LABEL as usize, "mask too large for u32 labels");
    let fg = |i: usize| m.data[i] != 0;
    let mut parent: Vec<u32> = vec![NO_LABEL; n];

    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if !fg(i) {
                continue;
            }
            parent[i] = i as u32;
            // Already-visited neighbours: left, and the row above (diagonals only when 8-conn).
            let mut link = |j: usize| {
                if parent[i] == i as u32 {
                    // `i` is still a singleton: just hang it under j's root.
                    parent[i] = find(&mut parent, j as u32);
                } else {
                    union(&mut parent, i as u32, j as u32);
                }
            };
            if y > 0 {
                let up = i - w;
                if fg(up) {
                    // In 8-connectivity the up pixel touches left, up-left and up-right, so
                    // they are already in its set (if set at all).
                    link(up);
                    if eight {
                        continue;
                    }
                } else if eight {
                    if x > 0 && fg(up - 1) {
                        link(up - 1);
                    }
                    if x + 1 < w && fg(up + 1) {
                        link(up + 1);
                    }
                }
            }
            if x > 0 && fg(i - 1) {
                link(i - 1);
            }
        }
    }

    // Resolve labels in raster order and gather statistics. `slot[root]` is the blob index;
    // it is only written at roots, which precede all other pixels of their component.
    let mut slot: Vec<u32> = vec![0; n];
    let mut acc: Vec<Acc> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let p = parent[i];
            if p == NO_LABEL {
                continue;
            }
            let root = if p == i as u32 {
                slot[i] = acc.len() as u32;
                acc.push(Acc {
                    label: p,
                    area: 0,
                    sx: 0,
                    sy: 0,
                    bbox: Rect::new(x as i32, y as i32, x as i32, y as i32),
                });
                p
            } else {
                // parent[p] is final: p < i was resolved earlier in this pass.
                let r = parent[p as usize];
                parent[i] = r;
                r
            };
            let a = &mut acc[slot[root as usize] as usize];
            a.area += 1;
            a.sx += x as u64;
            a.sy += y as u64;
            a.bbox.left = a.bbox.left.min(x as i32);
            a.bbox.right = a.bbox.right.max(x as i32);
            a.bbox.bottom = y as i32;
        }
    }

    let blobs = acc
        .into_iter()
        .map(|a| Blob {
            label: a.label,
            area: a.area,
            cx: (a.sx as f64 / a.area as f64) as f32,
            cy: (a.sy as f64 / a.area as f64) as f32,
            bbox: a.bbox,
        })
        .collect();
    Components {
        width: m.width,
        height: m.height,
        labels: parent,
        blobs,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mask(w: u32, h: u32, px: &[(u32, u32)]) -> Mask {
        let mut m = Mask::new(w, h);
        for &(x, y) in px {
            m.set(x, y, true);
        }
        m
    }

    fn rect_px(l: u32, t: u32, r: u32, b: u32) -> Vec<(u32, u32)> {
        (t..=b).flat_map(|y| (l..=r).map(move |x| (x, y))).collect()
    }

    /// Reference labelling by flood fill, labels = smallest index.
    fn flood(m: &Mask, eight: bool) -> Vec<u32> {
        let (w, h) = (m.width as i64, m.height as i64);
        let mut lab = vec![NO_LABEL; m.data.len()];
        for start in 0..m.data.len() {
            if m.data[start] == 0 || lab[start] != NO_LABEL {
                continue;
            }
            lab[start] = start as u32;
            let mut stack = vec![start];
            while let Some(i) = stack.pop() {
                let (x, y) = (i as i64 % w, i as i64 / w);
                for dy in -1..=1i64 {
                    for dx in -1..=1i64 {
                        if (dx == 0 && dy == 0) || (!eight && dx != 0 && dy != 0) {
                            continue;
                        }
                        let (nx, ny) = (x + dx, y + dy);
                        if nx < 0 || ny < 0 || nx >= w || ny >= h {
                            continue;
                        }
                        let j = (ny * w + nx) as usize;
                        if m.data[j] != 0 && lab[j] == NO_LABEL {
                            lab[j] = start as u32;
                            stack.push(j);
                        }
                    }
                }
            }
        }
        lab
    }

    #[test]
    fn two_squares_and_an_l() {
        let w = 20;
        let mut px = rect_px(2, 1, 4, 3); // 3x3 square
        px.extend(rect_px(10, 2, 13, 5)); // 4x4 square
                                          // L: vertical bar x = 3, y = 8..=12, foot y = 12, x = 4..=6 (area 5 + 3).
        px.extend(rect_px(3, 8, 3, 12));
        px.extend(rect_px(4, 12, 6, 12));
        let m = mask(w, 15, &px);
        for eight in [false, true] {
            let c = label_components(&m, eight);
            assert_eq!(c.blobs.len(), 3);
            let [a, b, l] = [c.blobs[0], c.blobs[1], c.blobs[2]];
            assert_eq!(
                a,
                Blob {
                    label: w + 2,
                    area: 9,
                    cx: 3.0,
                    cy: 2.0,
                    bbox: Rect::new(2, 1, 4, 3)
                }
            );
            assert_eq!(
                b,
                Blob {
                    label: 2 * w + 10,
                    area: 16,
                    cx: 11.5,
                    cy: 3.5,
                    bbox: Rect::new(10, 2, 13, 5)
                }
            );
            assert_eq!(l.label, 8 * w + 3);
            assert_eq!(l.area, 8);
            assert_eq!(l.bbox, Rect::new(3, 8, 6, 12));
            assert!((l.cx - (3.0 * 5.0 + 4.0 + 5.0 + 6.0) / 8.0).abs() < 1e-6);
            assert!((l.cy - (8.0 + 9.0 + 10.0 + 11.0 + 12.0 * 4.0) / 8.0).abs() < 1e-6);
            assert_eq!(c.labels[(12 * w + 6) as usize], l.label);
            assert_eq!(c.labels[(5 * w + 13) as usize], b.label);
            assert_eq!(c.labels[0], NO_LABEL);
            assert_eq!(c.labels, flood(&m, eight));
        }
    }

    #[test]
    fn diagonal_pair_depends_on_connectivity() {
        let m = mask(5, 5, &[(2, 1), (1, 2)]); // anti-diagonal: root found via up-right
        let c8 = label_components(&m, true);
        assert_eq!(c8.blobs.len(), 1);
        assert_eq!(
            c8.blobs[0],
            Blob {
                label: 7,
                area: 2,
                cx: 1.5,
                cy: 1.5,
                bbox: Rect::new(1, 1, 2, 2)
            }
        );
        assert_eq!(c8.labels[11], 7);
        let c4 = label_components(&m, false);
        assert_eq!(
            c4.blobs.iter().map(|b| b.label).collect::<Vec<_>>(),
            vec![7, 11]
        );
        assert!(c4.blobs.iter().all(|b| b.area == 1));
    }

    #[test]
    fn u_shape_merges_to_smallest_index() {
        // Two arms start separately and only join at the bottom: the right arm's provisional
        // root must be relabelled to the left arm's index.
        let mut px = rect_px(1, 0, 1, 4);
        px.extend(rect_px(5, 0, 5, 4));
        px.extend(rect_px(1, 4, 5, 4));
        let m = mask(7, 5, &px);
        let c = label_components(&m, false);
        assert_eq!(c.blobs.len(), 1);
        assert_eq!(c.blobs[0].label, 1);
        assert_eq!(c.labels[5], 1);
        assert_eq!(c.blobs[0].area, 13);
    }

    #[test]
    fn matches_flood_fill_on_pseudo_random_masks() {
        let mut s = 12345u32;
        for &(w, h) in &[(1u32, 1u32), (1, 17), (17, 1), (23, 19), (64, 40)] {
            for density in [4u32, 8, 11] {
                let mut m = Mask::new(w, h);
                for v in &mut m.data {
                    s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    *v = ((s >> 28) < density) as u8;
                }
                for eight in [false, true] {
                    let c = label_components(&m, eight);
                    let want = flood(&m, eight);
                    assert_eq!(c.labels, want, "{w}x{h} d={density} eight={eight}");
                    let mut labels: Vec<u32> =
                        want.iter().copied().filter(|&l| l != NO_LABEL).collect();
                    labels.sort_unstable();
                    labels.dedup();
                    assert_eq!(c.blobs.iter().map(|b| b.label).collect::<Vec<_>>(), labels);
                    let total: u32 = c.blobs.iter().map(|b| b.area).sum();
                    assert_eq!(total as usize, m.count());
                }
            }
        }
    }

    #[test]
    fn empty_and_full() {
        let c = label_components(&Mask::new(4, 3), true);
        assert!(c.blobs.is_empty() && c.labels.iter().all(|&l| l == NO_LABEL));
        let mut m = Mask::new(4, 3);
        m.data.fill(1);
        let c = label_components(&m, false);
        assert_eq!(
            c.blobs,
            vec![Blob {
                label: 0,
                area: 12,
                cx: 1.5,
                cy: 1.0,
                bbox: Rect::new(0, 0, 3, 2)
            }]
        );
        let c = label_components(&Mask::new(0, 7), false);
        assert!(c.blobs.is_empty() && c.labels.is_empty());
    }
}
