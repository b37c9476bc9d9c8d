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

    /// One update of `params` by `grads` (both in the same order as at construction).
    pub fn update<'a>(
        &mut self,
        params: impl Iterator<Item = &'a mut f32>,
        grads: impl Iterator<Item = f32>,
    ) {
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        let step_size = self.lr / bc1;
        for (((p, g), m), v) in params.zip(grads).zip(&mut self.m).zip(&mut self.v) {
            *m = self.beta1 * *m + (1.0 - self.beta1) * g;
            *v = self.beta2 * *v + (1.0 - self.beta2) * g * g;
            let denom = (*v).sqrt() / bc2.sqrt() + self.eps;
            *p -= step_size * *m / denom;
        }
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
        adam.update(p.iter_mut(), g.iter().copied());
        // First step: m_hat = g, v_hat = g^2, so p -= lr * sign(g) (up to eps).
        assert!(
            (p[0] - 0.9).abs() < 1e-6 && (p[1] + 1.9).abs() < 1e-6,
            "{p:?}"
        );
        adam.update(p.iter_mut(), g.iter().copied());
        assert!((p[0] - 0.8).abs() < 1e-5, "{p:?}");
    }
}
