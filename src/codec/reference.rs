//! Which frame the codec takes as its reference (the texture every frame is synthesised from).
//! The thesis takes the first; a talker's first frame may laugh (franck's does) and then every
//! later frame pays for it. `most_typical` picks the clip's most typical face instead (`pipeline::clip::typical_frame`): the one
//! whose 68 points, aligned by a similarity, lie nearest the clip's mean shape.

use glam::Vec2;

/// Points centred, scaled to unit norm (None: degenerate).
fn normalise(p: &[Vec2]) -> Option<Vec<Vec2>> {
    let c = p.iter().copied().sum::<Vec2>() / p.len() as f32;
    let q: Vec<Vec2> = p.iter().map(|v| *v - c).collect();
    let n = q.iter().map(|v| v.length_squared()).sum::<f32>().sqrt();
    (n > 1e-6).then(|| q.into_iter().map(|v| v / n).collect())
}

/// `p` rotated onto `m` (both normalised): the orthogonal Procrustes rotation in 2-D.
fn rotate_onto(p: &[Vec2], m: &[Vec2]) -> Vec<Vec2> {
    let (mut a, mut b) = (0f32, 0f32);
    for (u, v) in p.iter().zip(m) {
        a += u.dot(*v);
        b += u.perp_dot(*v);
    }
    let r = Vec2::from_angle(b.atan2(a));
    p.iter().map(|u| r.rotate(*u)).collect()
}

/// Index of the shape nearest the mean of all of them after generalised Procrustes alignment
/// (three rounds); None for no shapes.
pub fn most_typical(shapes: &[Vec<Vec2>]) -> Option<usize> {
    let norm: Vec<Vec<Vec2>> = shapes.iter().filter_map(|s| normalise(s)).collect();
    if norm.len() != shapes.len() || norm.is_empty() {
        return None;
    }
    let mut mean = norm[0].clone();
    let mut aligned = norm.clone();
    for _ in 0..3 {
        aligned = norm.iter().map(|s| rotate_onto(s, &mean)).collect();
        let mut m = vec![Vec2::ZERO; mean.len()];
        for s in &aligned {
            for (a, v) in m.iter_mut().zip(s) {
                *a += *v;
            }
        }
        mean = normalise(&m)?;
    }
    let dist = |s: &[Vec2]| -> f32 {
        s.iter()
            .zip(&mean)
            .map(|(a, b)| a.distance_squared(*b))
            .sum()
    };
    (0..aligned.len()).min_by(|&a, &b| dist(&aligned[a]).total_cmp(&dist(&aligned[b])))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shape_nearest_the_mean_is_picked_whatever_its_pose() {
        // Three near-neutral squares and one stretched, each moved, scaled and turned: a neutral
        // one is picked.
        let base = [
            Vec2::new(0.0, 0.0),
            Vec2::new(1.0, 0.0),
            Vec2::new(1.0, 1.0),
            Vec2::new(0.0, 1.0),
        ];
        let pose = |s: f32, a: f32, t: Vec2, stretch: f32| -> Vec<Vec2> {
            let r = Vec2::from_angle(a);
            base.iter()
                .map(|p| t + s * r.rotate(Vec2::new(p.x * stretch, p.y)))
                .collect()
        };
        let shapes = vec![
            pose(1.0, 0.0, Vec2::ZERO, 2.0),
            pose(3.0, 0.4, Vec2::new(5.0, 2.0), 1.0),
            pose(0.5, -0.3, Vec2::new(-2.0, 7.0), 1.1),
            pose(2.0, 1.2, Vec2::new(1.0, 1.0), 1.05),
        ];
        let pick = most_typical(&shapes);
        assert!(matches!(pick, Some(1..=3)), "{pick:?}");
        // Turning every shape alike changes nothing.
        let turned: Vec<Vec<Vec2>> = shapes
            .iter()
            .map(|s| s.iter().map(|p| Vec2::from_angle(0.7).rotate(*p)).collect())
            .collect();
        assert_eq!(most_typical(&turned), pick);
        assert_eq!(most_typical(&[]), None);
        assert_eq!(most_typical(&[vec![Vec2::ONE; 4]]), None);
    }
}
