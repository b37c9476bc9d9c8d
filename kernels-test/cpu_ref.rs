//! Plain-Rust reference loops (f64 accumulation) for the U-Net ops, written from the formulas in
//! kernels-test/fixtures/README.md, independent of the shaders' index tricks.
#![allow(dead_code)]

/// Shape of a 1-D convolution: x [b, ci, l], w [co, ci, k] (Conv1d) or [ci, co, k] (transposed).
#[derive(Clone, Copy, Debug)]
pub struct Conv {
    pub b: usize,
    pub ci: usize,
    pub co: usize,
    pub l: usize,
    pub k: usize,
    pub s: usize,
    pub p: usize,
}

impl Conv {
    pub fn lout(&self) -> usize {
        (self.l + 2 * self.p - self.k) / self.s + 1
    }
    pub fn lout_t(&self) -> usize {
        (self.l - 1) * self.s + self.k - 2 * self.p
    }
    /// Input position read by output l at tap j, if inside the signal.
    fn tap(&self, l: usize, j: usize, len: usize) -> Option<usize> {
        let pos = (l * self.s + j) as isize - self.p as isize;
        (pos >= 0 && (pos as usize) < len).then_some(pos as usize)
    }
}

/// Conv1d: y, and for cotangent gy: (gx, gw, gb).
pub fn conv1d(c: Conv, x: &[f32], w: &[f32], bias: &[f32], gy: &[f32]) -> [Vec<f32>; 4] {
    let lo = c.lout();
    let mut y = vec![0f64; c.b * c.co * lo];
    let mut gx = vec![0f64; c.b * c.ci * c.l];
    let mut gw = vec![0f64; c.co * c.ci * c.k];
    let mut gb = vec![0f64; c.co];
    for b in 0..c.b {
        for o in 0..c.co {
            for l in 0..lo {
                let yi = (b * c.co + o) * lo + l;
                y[yi] += bias[o] as f64;
                gb[o] += gy[yi] as f64;
                for i in 0..c.ci {
                    for j in 0..c.k {
                        if let Some(pos) = c.tap(l, j, c.l) {
                            let xi = (b * c.ci + i) * c.l + pos;
                            let wi = (o * c.ci + i) * c.k + j;
                            y[yi] += w[wi] as f64 * x[xi] as f64;
                            gx[xi] += w[wi] as f64 * gy[yi] as f64;
                            gw[wi] += x[xi] as f64 * gy[yi] as f64;
                        }
                    }
                }
            }
        }
    }
    [y, gx, gw, gb].map(to32)
}

/// ConvTranspose1d (scatter form, w [ci, co, k]): y, and for gy: (gx, gw, gb).
pub fn conv_transpose1d(c: Conv, x: &[f32], w: &[f32], bias: &[f32], gy: &[f32]) -> [Vec<f32>; 4] {
    let lo = c.lout_t();
    let mut y = vec![0f64; c.b * c.co * lo];
    let mut gx = vec![0f64; c.b * c.ci * c.l];
    let mut gw = vec![0f64; c.ci * c.co * c.k];
    let mut gb = vec![0f64; c.co];
    for b in 0..c.b {
        for o in 0..c.co {
            for m in 0..lo {
                let yi = (b * c.co + o) * lo + m;
                y[yi] += bias[o] as f64;
                gb[o] += gy[yi] as f64;
            }
        }
        for i in 0..c.ci {
            for l in 0..c.l {
                let xi = (b * c.ci + i) * c.l + l;
                for o in 0..c.co {
                    for j in 0..c.k {
                        if let Some(m) = c.tap(l, j, lo) {
                            let yi = (b * c.co + o) * lo + m;
                            let wi = (i * c.co + o) * c.k + j;
                            y[yi] += x[xi] as f64 * w[wi] as f64;
                            gx[xi] += gy[yi] as f64 * w[wi] as f64;
                            gw[wi] += gy[yi] as f64 * x[xi] as f64;
                        }
                    }
                }
            }
        }
    }
    [y, gx, gw, gb].map(to32)
}

/// GroupNorm over [b, c, l] with g groups: y, and for gy: (gx, ggamma, gbeta).
#[allow(clippy::too_many_arguments)]
pub fn group_norm(
    b: usize,
    c: usize,
    l: usize,
    g: usize,
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    gy: &[f32],
) -> [Vec<f32>; 4] {
    let cpg = c / g;
    let n = (cpg * l) as f64;
    let mut y = vec![0f64; b * c * l];
    let mut gx = vec![0f64; b * c * l];
    let mut gg = vec![0f64; c];
    let mut gbeta = vec![0f64; c];
    for bi in 0..b {
        for gi in 0..g {
            let r = (bi * c + gi * cpg) * l..(bi * c + (gi + 1) * cpg) * l;
            let mean = x[r.clone()].iter().map(|&v| v as f64).sum::<f64>() / n;
            let var = x[r.clone()]
                .iter()
                .map(|&v| (v as f64 - mean).powi(2))
                .sum::<f64>()
                / n;
            let rstd = 1.0 / (var + 1e-5).sqrt();
            let xhat = |i: usize| (x[i] as f64 - mean) * rstd;
            let ch = |i: usize| (i / l) % c;
            let (mut s1, mut s2) = (0.0, 0.0);
            for i in r.clone() {
                y[i] = xhat(i) * gamma[ch(i)] as f64 + beta[ch(i)] as f64;
                let d = gy[i] as f64 * gamma[ch(i)] as f64;
                s1 += d;
                s2 += d * xhat(i);
                gg[ch(i)] += gy[i] as f64 * xhat(i);
                gbeta[ch(i)] += gy[i] as f64;
            }
            for i in r {
                let d = gy[i] as f64 * gamma[ch(i)] as f64;
                gx[i] = rstd * (d - s1 / n - xhat(i) * s2 / n);
            }
        }
    }
    [y, gx, gg, gbeta].map(to32)
}

/// Mish and its derivative, in f64.
pub fn mish(x: f64) -> (f64, f64) {
    let sp = if x > 20.0 { x } else { x.exp().ln_1p() };
    let t = sp.tanh();
    let sig = 1.0 / (1.0 + (-x).exp());
    (x * t, t + x * (1.0 - t * t) * sig)
}

pub fn to32(v: Vec<f64>) -> Vec<f32> {
    v.into_iter().map(|x| x as f32).collect()
}
