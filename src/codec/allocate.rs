//! The rate control's allocation: units (an area's texture, a block of the frame) each offer
//! options, a cost in bits and the squared error they remove; within the bits there are, the
//! change of one unit's option that removes the most error per added bit is taken, again and
//! again. The error is in one unit everywhere (squared 8-bit levels of the eq. 5.6 vector,
//! weighted to the frame's pixels it covers), so areas and blocks compete on one scale.

/// `options[u]`: unit u's (bits, error removed, what it sends), the first sending nothing
/// (0, 0, _); `chosen[u]`:
/// the option taken, updated. Only units `eligible` admits change, and only by a ratio of at
/// least `floor` error a bit. Returns the bits left and the lowest ratio taken (infinite if
/// nothing was).
pub fn greedy<T>(
    options: &[Vec<(f64, f64, T)>],
    chosen: &mut [usize],
    mut left: f64,
    eligible: impl Fn(usize) -> bool,
    floor: f64,
) -> (f64, f64) {
    let mut lowest = f64::INFINITY;
    loop {
        let mut best: Option<(f64, usize, usize)> = None;
        for (u, opts) in options.iter().enumerate().filter(|(u, _)| eligible(*u)) {
            let (c0, g0) = (opts[chosen[u]].0, opts[chosen[u]].1);
            for (o, &(c, g, _)) in opts.iter().enumerate() {
                let (dc, dg) = (c - c0, g - g0);
                if dc > left || dg <= 0.0 {
                    continue;
                }
                // Less error for no more bits beats any trade.
                let ratio = if dc <= 0.0 { f64::INFINITY } else { dg / dc };
                if ratio >= floor && best.is_none_or(|b| ratio > b.0) {
                    best = Some((ratio, u, o));
                }
            }
        }
        let Some((ratio, u, o)) = best else {
            return (left, lowest);
        };
        left -= options[u][o].0 - options[u][chosen[u]].0;
        lowest = lowest.min(ratio);
        chosen[u] = o;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_best_error_per_bit_goes_first_within_the_bits_and_the_floor() {
        // Unit 0: 10 bits remove 100, 20 remove 120. Unit 1: 10 bits remove 50.
        let options = vec![
            vec![(0.0, 0.0, ()), (10.0, 100.0, ()), (20.0, 120.0, ())],
            vec![(0.0, 0.0, ()), (10.0, 50.0, ())],
        ];
        let mut chosen = vec![0, 0];
        let (left, lowest) = greedy(&options, &mut chosen, 20.0, |_| true, 0.0);
        // 10 → unit 0 (10/bit), then unit 1 (5/bit) beats unit 0's step (2/bit).
        assert_eq!(chosen, vec![1, 1]);
        assert_eq!((left, lowest), (0.0, 5.0));
        let mut chosen = vec![0, 0];
        let (left, _) = greedy(&options, &mut chosen, 30.0, |_| true, 6.0);
        assert_eq!((chosen, left), (vec![1, 0], 20.0));
        let mut chosen = vec![0, 0];
        greedy(&options, &mut chosen, 30.0, |u| u == 1, 0.0);
        assert_eq!(chosen, vec![0, 1]);
    }
}
