//! A small tanh MLP on the CPU (the PPO policy and value nets). At 25 -> 256 -> 256 -> k and
//! minibatches of 64, a GPU dispatch per layer costs more than the math; `matrixmultiply`'s
//! sgemm does each layer in microseconds. Weights are `[out, in]` row-major, as in PyTorch.

use crate::util::rng::Stream;

#[derive(Clone, Debug, PartialEq)]
pub struct Dense {
    pub n_in: usize,
    pub n_out: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    pub layers: Vec<Dense>,
}

/// Activations kept from a forward pass for the backward pass.
pub struct Trace {
    /// Input of each layer (the last entry is the network output).
    acts: Vec<Vec<f32>>,
    n: usize,
}

/// A matrix operand: data and its (row, column) strides.
type Op<'a> = (&'a [f32], isize, isize);

/// c[m, n] = a[m, k] b[k, n] + beta c, row-major c, with strided operands.
fn sgemm(m: usize, k: usize, n: usize, a: Op, b: Op, beta: f32, c: &mut [f32]) {
    let last = |(d, rs, cs): Op, r: usize, cols: usize| {
        d.len() as isize > (r as isize - 1) * rs + (cols as isize - 1) * cs
    };
    assert!(
        last(a, m, k) && last(b, k, n) && c.len() >= m * n,
        "operand shorter than its shape"
    );
    // SAFETY: the asserts above keep every strided access inside the slices.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.0.as_ptr(),
            a.1,
            a.2,
            b.0.as_ptr(),
            b.1,
            b.2,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// c[n, m] (+)= a[n, k] * b^T where b is [m, k] row-major.
fn gemm_abt(n: usize, k: usize, m: usize, a: &[f32], b: &[f32], c: &mut [f32], beta: f32) {
    sgemm(n, k, m, (a, k as isize, 1), (b, 1, k as isize), beta, c);
}

/// c[m, k] += a^T[m, n] * b[n, k] for a [n, m], b [n, k].
fn gemm_atb(n: usize, m: usize, k: usize, a: &[f32], b: &[f32], c: &mut [f32]) {
    sgemm(m, n, k, (a, 1, m as isize), (b, k as isize, 1), 1.0, c);
}

/// c[n, k] = a[n, m] * b[m, k].
fn gemm_ab(n: usize, m: usize, k: usize, a: &[f32], b: &[f32], c: &mut [f32]) {
    sgemm(n, m, k, (a, m as isize, 1), (b, k as isize, 1), 0.0, c);
}

/// An orthogonal matrix [rows, cols] scaled by `gain` (Gram-Schmidt on Gaussian rows or
/// columns, whichever are fewer), the initialisation PPO implementations use.
fn orthogonal(rows: usize, cols: usize, gain: f32, rng: &mut Stream) -> Vec<f32> {
    let (r, c, transpose) = if rows <= cols {
        (rows, cols, false)
    } else {
        (cols, rows, true)
    };
    let mut q: Vec<Vec<f64>> = Vec::with_capacity(r);
    while q.len() < r {
        let mut v: Vec<f64> = (0..c).map(|_| rng.normal()).collect();
        for u in &q {
            let d: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
            v.iter_mut().zip(u).for_each(|(a, b)| *a -= d * b);
        }
        let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        if norm > 1e-6 {
            v.iter_mut().for_each(|a| *a /= norm);
            q.push(v);
        }
    }
    let mut w = vec![0f32; rows * cols];
    for (i, row) in q.iter().enumerate() {
        for (j, &x) in row.iter().enumerate() {
            let (ri, ci) = if transpose { (j, i) } else { (i, j) };
            w[ri * cols + ci] = (x * gain as f64) as f32;
        }
    }
    w
}

impl Mlp {
    /// Layers `sizes[0] -> ... -> sizes[last]`; hidden gains sqrt(2), the last layer `out_gain`,
    /// zero biases.
    pub fn new(sizes: &[usize], out_gain: f32, rng: &mut Stream) -> Mlp {
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, s)| {
                let gain = if i + 2 == sizes.len() {
                    out_gain
                } else {
                    std::f32::consts::SQRT_2
                };
                Dense {
                    n_in: s[0],
                    n_out: s[1],
                    w: orthogonal(s[1], s[0], gain, rng),
                    b: vec![0.0; s[1]],
                }
            })
            .collect();
        Mlp { layers }
    }

    pub fn n_in(&self) -> usize {
        self.layers[0].n_in
    }

    pub fn n_out(&self) -> usize {
        self.layers.last().unwrap().n_out
    }

    pub fn n_params(&self) -> usize {
        self.layers.iter().map(|l| l.w.len() + l.b.len()).sum()
    }

    /// Forward over `n` rows of `x`; tanh after every layer but the last.
    pub fn forward(&self, x: &[f32], n: usize) -> Trace {
        let mut acts = vec![x[..n * self.n_in()].to_vec()];
        for (i, l) in self.layers.iter().enumerate() {
            let mut y = vec![0f32; n * l.n_out];
            for r in 0..n {
                y[r * l.n_out..(r + 1) * l.n_out].copy_from_slice(&l.b);
            }
            gemm_abt(n, l.n_in, l.n_out, acts.last().unwrap(), &l.w, &mut y, 1.0);
            if i + 1 < self.layers.len() {
                y.iter_mut().for_each(|v| *v = v.tanh());
            }
            acts.push(y);
        }
        Trace { acts, n }
    }

    /// Gradients of sum(output * dy) wrt every parameter, in the layout of `self`.
    pub fn backward(&self, t: &Trace, dy: &[f32]) -> Mlp {
        let n = t.n;
        let mut grads = self.clone();
        let mut g = dy.to_vec();
        for i in (0..self.layers.len()).rev() {
            let l = &self.layers[i];
            if i + 1 < self.layers.len() {
                // Through tanh: d/dz = (1 - y^2), y the stored activation.
                g.iter_mut()
                    .zip(&t.acts[i + 1])
                    .for_each(|(gv, y)| *gv *= 1.0 - y * y);
            }
            let gl = &mut grads.layers[i];
            gl.w.iter_mut().for_each(|v| *v = 0.0);
            gemm_atb(n, l.n_out, l.n_in, &g, &t.acts[i], &mut gl.w);
            for (j, b) in gl.b.iter_mut().enumerate() {
                *b = (0..n).map(|r| g[r * l.n_out + j]).sum();
            }
            if i > 0 {
                let mut gx = vec![0f32; n * l.n_in];
                gemm_ab(n, l.n_out, l.n_in, &g, &l.w, &mut gx);
                g = gx;
            }
        }
        grads
    }

    /// Every parameter, layer by layer (weights then bias).
    pub fn params_mut(&mut self) -> impl Iterator<Item = &mut f32> {
        self.layers
            .iter_mut()
            .flat_map(|l| l.w.iter_mut().chain(l.b.iter_mut()))
    }

    /// Every layer's weights, then its biases, as `params_mut` orders them.
    pub fn param_slices_mut(&mut self) -> Vec<&mut [f32]> {
        self.layers
            .iter_mut()
            .flat_map(|l| [&mut l.w[..], &mut l.b[..]])
            .collect()
    }

    pub fn params(&self) -> impl Iterator<Item = &f32> {
        self.layers
            .iter()
            .flat_map(|l| l.w.iter().chain(l.b.iter()))
    }
}

impl Trace {
    pub fn output(&self) -> &[f32] {
        self.acts.last().unwrap()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive_forward(m: &Mlp, x: &[f32]) -> Vec<f32> {
        let mut a = x.to_vec();
        for (i, l) in m.layers.iter().enumerate() {
            let mut y: Vec<f32> = (0..l.n_out)
                .map(|o| l.b[o] + (0..l.n_in).map(|k| l.w[o * l.n_in + k] * a[k]).sum::<f32>())
                .collect();
            if i + 1 < m.layers.len() {
                y.iter_mut().for_each(|v| *v = v.tanh());
            }
            a = y;
        }
        a
    }

    #[test]
    fn forward_matches_naive_loops() {
        let mut rng = Stream::new(3, &[]);
        let m = Mlp::new(&[7, 13, 5, 3], 1.0, &mut rng);
        let x: Vec<f32> = (0..4 * 7).map(|_| rng.normal() as f32).collect();
        let t = m.forward(&x, 4);
        for r in 0..4 {
            let want = naive_forward(&m, &x[r * 7..(r + 1) * 7]);
            for (g, w) in t.output()[r * 3..(r + 1) * 3].iter().zip(&want) {
                assert!((g - w).abs() < 1e-5, "{g} vs {w}");
            }
        }
    }

    #[test]
    fn orthogonal_rows_are_orthonormal() {
        let mut rng = Stream::new(4, &[]);
        let w = orthogonal(6, 10, 1.0, &mut rng);
        for i in 0..6 {
            for j in 0..6 {
                let d: f32 = (0..10).map(|k| w[i * 10 + k] * w[j * 10 + k]).sum();
                assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn backward_matches_finite_differences() {
        let mut rng = Stream::new(5, &[]);
        let m = Mlp::new(&[4, 6, 3], 1.0, &mut rng);
        let n = 3;
        let x: Vec<f32> = (0..n * 4).map(|_| rng.normal() as f32).collect();
        let dy: Vec<f32> = (0..n * 3).map(|_| rng.normal() as f32).collect();
        let g = m.backward(&m.forward(&x, n), &dy);
        let loss = |m: &Mlp| -> f64 {
            let t = m.forward(&x, n);
            t.output()
                .iter()
                .zip(&dy)
                .map(|(a, b)| (*a * *b) as f64)
                .sum()
        };
        let analytic: Vec<f32> = g.params().copied().collect();
        for idx in [0, 5, 23, 24, 27, 30, 40, analytic.len() - 1] {
            let eps = 1e-2f32;
            let mut plus = m.clone();
            *plus.params_mut().nth(idx).unwrap() += eps;
            let mut minus = m.clone();
            *minus.params_mut().nth(idx).unwrap() -= eps;
            let fd = (loss(&plus) - loss(&minus)) / (2.0 * eps as f64);
            assert!(
                (fd - analytic[idx] as f64).abs() < 2e-3 * (1.0 + fd.abs()),
                "param {idx}: fd {fd} analytic {}",
                analytic[idx]
            );
        }
    }
}
