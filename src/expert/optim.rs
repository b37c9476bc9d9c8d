//! Adam on the CPU for the PPO nets (PyTorch's update rule, bias-corrected).

pub struct Adam {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub step: u64,
    m: Vec<f32>,
    v: Vec<f32>,
}

impl Adam {
    pub fn new(n_params: usize, lr: f32, eps: f32) -> Adam {
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps,
            step: 0,
            m: vec![0.0; n_params],
            v: vec![0.0; n_params],
        }
    }

    /// One update of `params` by `grads` (flat, in the order of the slices, as at construction).
    /// Slices rather than one iterator over every float, so the loop vectorises; each element's
    /// arithmetic is the same.
    pub fn update(&mut self, params: Vec<&mut [f32]>, grads: &[f32]) {
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        let step_size = self.lr / bc1;
        let (b1, b2, eps, sq_bc2) = (self.beta1, self.beta2, self.eps, bc2.sqrt());
        let mut off = 0;
        for p in params {
            let n = p.len();
            let (g, m, v) = (
                &grads[off..off + n],
                &mut self.m[off..off + n],
                &mut self.v[off..off + n],
            );
            for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                let denom = (*v).sqrt() / sq_bc2 + eps;
                *p -= step_size * *m / denom;
            }
            off += n;
        }
        assert_eq!(
            off,
            grads.len(),
            "Adam: parameters and gradients differ in length"
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_written_out_formula() {
        let mut p = vec![1.0f32, -2.0];
        let mut adam = Adam::new(2, 0.1, 1e-8);
        let g = [0.5f32, -0.25];
        adam.update(vec![&mut p[..]], &g);
        // First step: m_hat = g, v_hat = g^2, so p -= lr * sign(g) (up to eps).
        assert!(
            (p[0] - 0.9).abs() < 1e-6 && (p[1] + 1.9).abs() < 1e-6,
            "{p:?}"
        );
        adam.update(vec![&mut p[..]], &g);
        assert!((p[0] - 0.8).abs() < 1e-5, "{p:?}");
    }
}
