//! Counter-based Gaussian noise: a value is a pure function of (seed, request, step, element),
//! so a plan's noise does not depend on which other requests share its batch or on dispatch
//! shape. `shaders/ddpm.wgsl` computes the same function; this is its CPU reference.

/// Chris Wellons' `lowbias32` integer hash.
pub fn hash32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    x
}

/// The two hashed words behind one normal value.
pub fn words(seed: u32, request: u32, step: u32, element: u32) -> (u32, u32) {
    let base = hash32(seed ^ hash32(request ^ hash32(step ^ hash32(element))));
    (hash32(base ^ 0x68e3_1da4), hash32(base ^ 0xb529_7a4d))
}

/// A standard normal by Box-Muller from 24-bit uniforms (u1 in (0, 1], so the log is finite),
/// evaluated in f64 and rounded once: the truth the kernel's own log / cos approximate.
pub fn normal(seed: u32, request: u32, step: u32, element: u32) -> f32 {
    let (a, b) = words(seed, request, step, element);
    let u1 = ((a >> 8) + 1) as f64 / 16_777_216.0;
    let u2 = (b >> 8) as f64 / 16_777_216.0;
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// Folds a 64-bit seed into the 32 bits the kernel takes.
pub fn fold_seed(seed: u64) -> u32 {
    hash32((seed as u32) ^ hash32((seed >> 32) as u32))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_moments_and_independence() {
        let n = 100_000u32;
        let z: Vec<f64> = (0..n).map(|e| normal(7, 3, 11, e) as f64).collect();
        let mean = z.iter().sum::<f64>() / n as f64;
        let var = z.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(
            mean.abs() < 0.01 && (var - 1.0).abs() < 0.02,
            "{mean} {var}"
        );
        // Neighbouring counters are uncorrelated.
        let c: f64 = z.windows(2).map(|w| w[0] * w[1]).sum::<f64>() / n as f64;
        assert!(c.abs() < 0.01, "lag-1 correlation {c}");
        assert_ne!(normal(7, 3, 11, 0), normal(7, 4, 11, 0));
        assert_ne!(normal(7, 3, 11, 0), normal(7, 3, 12, 0));
        assert_ne!(normal(7, 3, 11, 0), normal(8, 3, 11, 0));
    }
}
