//! Seeded random streams.
//!
//! Every rollout draws from its own stream, seeded from (run seed, task, iteration, sample
//! index), so a run's results do not depend on how many samplers share the work or on timing.
//! The generator is xoshiro256++ seeded through SplitMix64 (both public-domain algorithms by
//! Blackman and Vigna); we keep it in-tree so the streams never change under a crate upgrade.

/// One step of SplitMix64: advances `state` and returns the next output.
pub fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A seed derived from `seed` and the identity `parts`: SplitMix64 of the seed, then of the
/// running value xor each part times the odd `multiplier` (distinct callers pass distinct
/// multipliers, so their streams are unrelated). Distinct identities give unrelated seeds.
pub fn mix_seed(seed: u64, parts: &[u64], multiplier: u64) -> u64 {
    let mut h = seed;
    let mut acc = splitmix64(&mut h);
    for part in parts {
        let mut m = acc ^ part.wrapping_mul(multiplier);
        acc = splitmix64(&mut m);
    }
    acc
}

/// A xoshiro256++ generator with a Gaussian sampler.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rng {
    s: [u64; 4],
}

impl Rng {
    /// A generator seeded from one 64-bit seed.
    pub fn new(seed: u64) -> Self {
        let mut sm = seed;
        let s = [
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
        ];
        Self { s }
    }

    /// The stream of one rollout: a generator seeded from the run seed and the rollout's
    /// identity (task, iteration, sample index). Distinct identities give unrelated streams.
    pub fn for_rollout(run_seed: u64, task: u64, iteration: u64, sample: u64) -> Self {
        Self::new(mix_seed(
            run_seed,
            &[task, iteration, sample],
            0xD6E8_FEB8_6659_FD93,
        ))
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// A uniform draw from [0, 1) with 53 random bits.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// A uniform draw from [lo, hi).
    pub fn uniform_in(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// A uniform index in 0..n (n > 0), by Lemire's multiply-shift (bias < n / 2⁶⁴).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }

    /// A standard normal draw (Box–Muller, one value per call; no cached state so a stream's
    /// values do not depend on how calls interleave).
    pub fn normal(&mut self) -> f64 {
        // 1 - uniform() is in (0, 1], so the log is finite.
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    /// Fills `out` with standard normal draws.
    pub fn fill_normal(&mut self, out: &mut [f64]) {
        for v in out {
            *v = self.normal();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_reference_values() {
        // Published SplitMix64 outputs for seed 1234567 (Vigna's reference implementation).
        let mut s = 1234567u64;
        let got: Vec<u64> = (0..3).map(|_| splitmix64(&mut s)).collect();
        assert_eq!(
            got,
            vec![
                6457827717110365317,
                3203168211198807973,
                9817491932198370423
            ]
        );
    }

    #[test]
    fn normal_moments() {
        let mut r = Rng::new(42);
        let n = 200_000;
        let xs: Vec<f64> = (0..n).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        let kurt = xs.iter().map(|x| (x - mean).powi(4)).sum::<f64>() / n as f64 / (var * var);
        // Standard errors: mean 1/√n ≈ 0.0022, var √(2/n) ≈ 0.0032, kurtosis √(24/n) ≈ 0.011.
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.015, "var {var}");
        assert!((kurt - 3.0).abs() < 0.06, "kurtosis {kurt}");
    }

    #[test]
    fn uniform_range_and_below() {
        let mut r = Rng::new(7);
        let mut counts = [0usize; 5];
        for _ in 0..50_000 {
            let u = r.uniform();
            assert!((0.0..1.0).contains(&u));
            counts[r.below(5)] += 1;
        }
        for c in counts {
            assert!((c as f64 - 10_000.0).abs() < 500.0, "{counts:?}");
        }
    }

    #[test]
    fn rollout_streams_are_reproducible_and_distinct() {
        let a = Rng::for_rollout(1, 2, 3, 4).next_u64();
        assert_eq!(a, Rng::for_rollout(1, 2, 3, 4).next_u64());
        let others = [
            Rng::for_rollout(0, 2, 3, 4).next_u64(),
            Rng::for_rollout(1, 3, 3, 4).next_u64(),
            Rng::for_rollout(1, 2, 4, 4).next_u64(),
            Rng::for_rollout(1, 2, 3, 5).next_u64(),
            Rng::for_rollout(1, 4, 3, 2).next_u64(),
        ];
        for o in others {
            assert_ne!(a, o);
        }
    }
}
