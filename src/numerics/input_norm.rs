//! NUMERICS.md §13, input normalisation: a channel's pixels mapped to mean 128 and spread 48 by
//! a 256-entry table made from that channel's exact sums. The rule is the same in the int8
//! engine, the f32 reference (which calls this) and `tools/train/input_norm.py`.

use super::isqrt_u128;

/// §13's target spread `T`, in grey levels.
pub const INPUT_NORM_TARGET: u64 = 48;
/// §13's floor `σ_min` of the standard deviation, in grey levels: a flat picture is not
/// stretched into noise.
pub const INPUT_NORM_MIN_STD: u64 = 8;

/// The exact sums of one channel's pixels over the set §13 normalises by: `n` pixels,
/// `S1 = Σp`, `S2 = Σp²`. In u64 for any picture up to 2²⁸ pixels (`S2 < 2⁴⁴`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ChannelSums {
    /// Number of pixels.
    pub n: u64,
    /// Sum of the pixel values.
    pub s1: u64,
    /// Sum of their squares.
    pub s2: u64,
}

impl ChannelSums {
    /// Adds one pixel value.
    #[inline]
    pub fn add(&mut self, p: u8) {
        let p = u64::from(p);
        self.n += 1;
        self.s1 += p;
        self.s2 += p * p;
    }

    /// The divisor `r = max(isqrt(n·S2 − S1²), σ_min·n)` (`n·σ` with the set's standard
    /// deviation σ, at least 8 grey levels). `n·S2 ≥ S1²` for real sums; sums that violate it
    /// count as a flat channel.
    pub fn spread(&self) -> u64 {
        let (n, s1, s2) = (u128::from(self.n), u128::from(self.s1), u128::from(self.s2));
        let root = isqrt_u128((n * s2).saturating_sub(s1 * s1));
        // ≤ 2⁶⁴ − 1 for any u64 sums: the root of a u128 is below 2⁶⁴.
        (root as u64).max(INPUT_NORM_MIN_STD.saturating_mul(self.n))
    }
}

/// §13's table for one channel: `p' = clamp(128 + round(T·(p·n − S1) / r), 0, 255)` for every
/// `p`, the division rounded half away from zero, `r` = [`ChannelSums::spread`]. An empty set
/// (`n = 0`) gives the identity table.
pub fn input_norm_table(sums: &ChannelSums) -> [u8; 256] {
    let mut table = [0u8; 256];
    let r = sums.spread();
    for (p, out) in table.iter_mut().enumerate() {
        *out = if r == 0 {
            p as u8
        } else {
            // |p·n − S1| < 2⁷², so for any u64 sums every product below is exact in i128.
            let a = i128::from(INPUT_NORM_TARGET)
                * (p as i128 * i128::from(sums.n) - i128::from(sums.s1));
            let r = i128::from(r);
            let mag = (2 * a.abs() + r) / (2 * r);
            (128 + a.signum() * mag).clamp(0, 255) as u8
        };
    }
    table
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sums(values: &[u8]) -> ChannelSums {
        let mut s = ChannelSums::default();
        values.iter().for_each(|&p| s.add(p));
        s
    }

    #[test]
    fn table_maps_mean_to_128_and_one_sigma_to_48_levels() {
        // Mean 100, standard deviation 20 (a two-valued set): 80 → 80, 120 → 176.
        let s = sums(&[80, 120, 80, 120]);
        let t = input_norm_table(&s);
        assert_eq!((t[100], t[80], t[120]), (128, 80, 176));
        assert_eq!((t[0], t[255]), (0, 255));
    }

    #[test]
    fn flat_pictures_use_the_floor_and_empty_sets_the_identity() {
        // σ = 0 → σ_min = 8: p − μ = 4 maps to 128 + 24.
        let t = input_norm_table(&sums(&[50; 10]));
        assert_eq!((t[50], t[54], t[46]), (128, 152, 104));
        let id = input_norm_table(&ChannelSums::default());
        assert!(id.iter().enumerate().all(|(p, &v)| usize::from(v) == p));
    }

    #[test]
    fn rounding_is_half_away_from_zero() {
        // μ = 1, σ_min = 8 (n = 2, S1 = 2 → r = 16): a = 48·(p·2 − 2) = 96·(p − 1);
        // p = 0: −96/16 = −6 exactly; with n = 2 every quotient is a multiple of 6.
        let s = ChannelSums { n: 2, s1: 2, s2: 2 };
        assert_eq!(s.spread(), 16);
        let t = input_norm_table(&s);
        assert_eq!((t[0], t[1], t[2]), (122, 128, 134));
        // A half: r = 32 (σ_min·n with n = 4), a = 48·(4p − S1); S1 = 5, p = 1: a = −48,
        // −48/32 = −1.5 → −2; p = 2: a = 144, 4.5 → 5.
        let s = ChannelSums { n: 4, s1: 5, s2: 7 };
        let t = input_norm_table(&s);
        assert_eq!((t[1], t[2]), (126, 133));
    }

    #[test]
    fn sums_of_the_largest_picture_do_not_overflow() {
        let n = 16384u64 * 16384;
        let s = ChannelSums {
            n,
            s1: 255 * n / 2,
            s2: 255 * 255 * n / 2,
        };
        let t = input_norm_table(&s);
        assert_eq!((t[0], t[255]), (80, 176));
        assert!(t.windows(2).all(|w| w[0] <= w[1]));
        let odd = ChannelSums {
            n: 1,
            s1: 0,
            s2: u64::MAX,
        };
        assert!(odd.spread() >= 8);
    }
}
