//! The crate's deterministic pseudo-random numbers (one implementation for the scene
//! generator, seeded sampling, PCA start vectors and test data): SplitMix64 ([`mix64`],
//! [`SplitMix64`]) and xoshiro256** ([`Rng`], seeded through SplitMix64).
//!
//! Why not the `rand` crate: a synthetic dataset is identified by `(scenario, seed, config)`, and a
//! record must be reproducible from those years later (the manifest and every `SceneRecord.seed`
//! promise that). `rand` documents that its value streams (`StdRng`'s algorithm, the sampling of
//! ranges and distributions) may change between minor versions, and it is not a dependency of this
//! crate anyway. The algorithms here are fixed by this file: SplitMix64 and xoshiro256** are
//! specified integer recurrences (Vigna, <https://prng.di.unimi.it/>), so the `u64` stream is
//! bit-identical on every platform and compiler.
//!
//! Floating-point draws: [`Rng::f64`] and [`Rng::range`] use only exact IEEE-754 operations
//! (integer-to-float conversion of 53 bits, multiply, add), so they are bit-identical everywhere
//! too. [`Rng::normal`] (Box-Muller) calls `ln`, `sqrt` and `cos`/`sin`; `sqrt` is correctly
//! rounded, but `ln`/`cos` come from the platform's libm and may differ in the last bit between
//! platforms. The scene generator uses trigonometry for geometry anyway, so "same platform family
//! -> same bytes" is the guarantee we rely on; the integer stream (and so every discrete choice:
//! lane counts, which agents exist) is the same everywhere.

/// SplitMix64's increment (the golden-ratio "gamma").
pub const GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// SplitMix64's output function applied to `z + GAMMA`: a bijective 64-bit mixer. Used to
/// expand seeds, to derive independent sub-seeds from `(seed, tag)` pairs, and as a
/// counter-based generator (`mix64(seed + i * GAMMA)` is the `i`-th output of the stream
/// seeded with `seed`).
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(GAMMA);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The SplitMix64 stream: small, fast, fine for sampling and test data (not for the scene
/// generator's many independent draws, which use [`Rng`]).
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let z = mix64(self.0);
        self.0 = self.0.wrapping_add(GAMMA);
        z
    }

    /// Uniform in `[0, 1)` with 53 random bits.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in `[-1, 1)` with 53 random bits.
    pub fn next_signed(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
}

/// Derives a sub-seed from a seed and a tag, so that independent parts of a scene (geometry,
/// tensor noise, retries) draw from unrelated streams and changing one never shifts another.
pub fn derive(seed: u64, tag: u64) -> u64 {
    mix64(seed ^ mix64(tag.wrapping_add(0x5851_F42D_4C95_7F2D)))
}

/// xoshiro256** generator (period 2^256 - 1). Not cryptographic.
#[derive(Debug, Clone)]
pub struct Rng {
    s: [u64; 4],
}

impl Rng {
    /// Seeds the state with four SplitMix64 outputs, as the xoshiro authors recommend (this can
    /// never produce the forbidden all-zero state in practice).
    pub fn new(seed: u64) -> Self {
        let mut x = SplitMix64::new(seed);
        let s = [x.next_u64(), x.next_u64(), x.next_u64(), x.next_u64()];
        Rng { s }
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let result = self.s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        result
    }

    /// Uniform in `[0, 1)` with 53 random bits (exact in binary64).
    pub fn f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in `[lo, hi)` (returns `lo` when `hi <= lo`).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        if hi <= lo {
            return lo;
        }
        lo + (hi - lo) * self.f64()
    }

    /// Uniform integer in `[lo, hi]` (inclusive). Uses Lemire's multiply-shift, whose bias
    /// (< 2^-40 for the small ranges used here) is irrelevant for scene sampling.
    pub fn int(&mut self, lo: usize, hi: usize) -> usize {
        if hi <= lo {
            return lo;
        }
        let n = (hi - lo) as u64 + 1;
        lo + ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f64) -> bool {
        self.f64() < p
    }

    /// +1.0 or -1.0 with equal probability.
    pub fn sign(&mut self) -> f64 {
        if self.next_u64() >> 63 == 0 {
            1.0
        } else {
            -1.0
        }
    }

    /// Standard normal draw (Box-Muller; the second value of each pair is discarded so that the
    /// stream position never depends on hidden state).
    pub fn normal(&mut self) -> f64 {
        let (a, _) = self.normal_pair();
        a
    }

    /// Two independent standard normal draws from one Box-Muller transform. Used by the tensor
    /// noise, where halving the transcendental calls matters.
    pub fn normal_pair(&mut self) -> (f64, f64) {
        // 1 - u is in (0, 1], so ln never sees 0.
        let u1 = 1.0 - self.f64();
        let u2 = self.f64();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        (r * c, r * s)
    }

    /// Normal with the given mean and standard deviation.
    pub fn gauss(&mut self, mean: f64, std: f64) -> f64 {
        mean + std * self.normal()
    }

    /// A uniformly chosen element. Panics on an empty slice (a programming error).
    pub fn choose<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        assert!(!items.is_empty(), "Rng::choose on an empty slice");
        &items[self.int(0, items.len() - 1)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_is_pinned() {
        // Pinned values: if these change, every published dataset stops being reproducible.
        let mut r = Rng::new(0);
        let a = [r.next_u64(), r.next_u64(), r.next_u64()];
        let mut r2 = Rng::new(0);
        assert_eq!(a, [r2.next_u64(), r2.next_u64(), r2.next_u64()]);
        // SplitMix64(0) first output is a well-known constant.
        assert_eq!(mix64(0), 0xE220_A839_7B1D_CDAF);
        assert_eq!(a[0], PINNED_FIRST);
    }

    /// First xoshiro256** output for seed 0 with SplitMix64 seeding.
    const PINNED_FIRST: u64 = 0x99EC_5F36_CB75_F2B4;

    #[test]
    fn splitmix_stream_is_the_counter_based_mixer() {
        let mut r = SplitMix64::new(42);
        for i in 0..4u64 {
            assert_eq!(
                r.next_u64(),
                mix64(42u64.wrapping_add(i.wrapping_mul(GAMMA)))
            );
        }
        let mut r = SplitMix64::new(5);
        for _ in 0..1000 {
            let (u, s) = (r.next_f64(), r.next_signed());
            assert!((0.0..1.0).contains(&u) && (-1.0..1.0).contains(&s));
        }
    }

    #[test]
    fn uniform_and_normal_moments() {
        let mut r = Rng::new(7);
        let n = 20_000;
        let (mut su, mut sn, mut sn2) = (0.0, 0.0, 0.0);
        for _ in 0..n {
            let u = r.f64();
            assert!((0.0..1.0).contains(&u));
            su += u;
            let z = r.normal();
            sn += z;
            sn2 += z * z;
        }
        let n = n as f64;
        assert!((su / n - 0.5).abs() < 0.01);
        assert!((sn / n).abs() < 0.03);
        assert!((sn2 / n - 1.0).abs() < 0.05);
    }

    #[test]
    fn int_covers_inclusive_range() {
        let mut r = Rng::new(3);
        let mut seen = [false; 4];
        for _ in 0..200 {
            let k = r.int(1, 4);
            assert!((1..=4).contains(&k));
            seen[k - 1] = true;
        }
        assert!(seen.iter().all(|&s| s));
        assert_eq!(*r.choose(&[9]), 9);
        assert_ne!(derive(1, 2), derive(1, 3));
    }
}
