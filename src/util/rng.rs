//! Named, portable random streams for everything outside the simulator (which reproduces numpy).
//!
//! A stream is PCG64 keyed by a master seed and a path of ids (env, episode, member, ...), so a
//! value depends only on where it is used, never on thread count or scheduling. The draws
//! (uniform, normal, categorical) are written here rather than taken from `rand`'s distributions,
//! whose algorithms may change between versions.

use rand::Rng;
use rand_pcg::Pcg64;

/// SplitMix64's finaliser: a bijective mix of 64 bits.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A 64-bit key for (master, path...), used for seeds handed to other components.
pub fn derive(master: u64, path: &[u64]) -> u64 {
    path.iter()
        .fold(mix64(master), |acc, &p| mix64(acc ^ mix64(p)))
}

pub struct Stream {
    rng: Pcg64,
    spare_normal: Option<f64>,
}

impl Stream {
    pub fn new(master: u64, path: &[u64]) -> Stream {
        let k = derive(master, path);
        let state = ((mix64(k) as u128) << 64) | mix64(k ^ 0xA5A5_A5A5) as u128;
        let stream = ((mix64(k ^ 1) as u128) << 64) | mix64(k ^ 2) as u128;
        Stream {
            rng: Pcg64::new(state, stream),
            spare_normal: None,
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.rng.next_u64()
    }

    /// Uniform in [0, 1) with 53 random bits.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform integer in [0, n) (Lemire's multiply-shift; the bias is below 2^-64 * n).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }

    /// Standard normal by Box-Muller (the pair's second value is kept for the next call).
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        let u1 = 1.0 - self.uniform(); // (0, 1]: ln is finite
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        self.spare_normal = Some(r * s);
        r * c
    }

    /// Index drawn with probability `p[i]` (p need not be exactly normalised).
    pub fn categorical(&mut self, p: &[f32]) -> usize {
        let total: f64 = p.iter().map(|&x| x as f64).sum();
        let mut u = self.uniform() * total;
        for (i, &x) in p.iter().enumerate() {
            u -= x as f64;
            if u < 0.0 {
                return i;
            }
        }
        p.len() - 1
    }

    /// Fisher-Yates shuffle.
    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below(i + 1);
            v.swap(i, j);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_depend_on_path_only() {
        let a: Vec<u64> = (0..4).map(|_| Stream::new(1, &[2, 3]).next_u64()).collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        assert_ne!(
            Stream::new(1, &[2, 3]).next_u64(),
            Stream::new(1, &[3, 2]).next_u64()
        );
        assert_ne!(
            Stream::new(1, &[2]).next_u64(),
            Stream::new(2, &[2]).next_u64()
        );
    }

    #[test]
    fn draws_have_the_right_moments() {
        let mut s = Stream::new(7, &[]);
        let n = 200_000;
        let (mut m, mut v) = (0.0, 0.0);
        for _ in 0..n {
            let z = s.normal();
            m += z;
            v += z * z;
        }
        m /= n as f64;
        v = v / n as f64 - m * m;
        assert!(m.abs() < 0.01 && (v - 1.0).abs() < 0.02, "mean {m} var {v}");
        let mut counts = [0usize; 3];
        for _ in 0..30_000 {
            counts[s.categorical(&[0.2, 0.5, 0.3])] += 1;
        }
        let f: Vec<f64> = counts.iter().map(|&c| c as f64 / 30_000.0).collect();
        assert!(
            (f[0] - 0.2).abs() < 0.01 && (f[1] - 0.5).abs() < 0.01,
            "{f:?}"
        );
        let u: f64 = (0..10_000).map(|_| s.uniform()).sum::<f64>() / 10_000.0;
        assert!((u - 0.5).abs() < 0.01);
        assert!((0..1000).all(|_| s.below(7) < 7));
    }
}
