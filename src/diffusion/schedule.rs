//! The cosine noise schedule (Nichol & Dhariwal: s = 0.008, betas clipped at 0.999) and the
//! per-step coefficients of the reverse process. Built in f64 and rounded once to f32 where the
//! GPU needs them.

/// Every per-step quantity of a K-step schedule, indexed by the diffusion index t in 0..K.
#[derive(Clone, Debug, PartialEq)]
pub struct Schedule {
    pub k: usize,
    pub betas: Vec<f64>,
    pub alphas: Vec<f64>,
    pub alphas_cumprod: Vec<f64>,
    pub alphas_cumprod_prev: Vec<f64>,
    pub sqrt_alphas_cumprod: Vec<f64>,
    pub sqrt_one_minus_alphas_cumprod: Vec<f64>,
    pub sqrt_recip_alphas_cumprod: Vec<f64>,
    pub sqrt_recipm1_alphas_cumprod: Vec<f64>,
    pub posterior_variance: Vec<f64>,
    pub posterior_log_variance_clipped: Vec<f64>,
    pub posterior_mean_coef1: Vec<f64>,
    pub posterior_mean_coef2: Vec<f64>,
}

/// What one reverse step at t needs, rounded to f32 for a kernel's uniform block.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepCoefs {
    pub sqrt_recip_ac: f32,
    pub sqrt_recipm1_ac: f32,
    pub c1: f32,
    pub c2: f32,
    /// exp(0.5 * clipped log variance); the caller scales the noise by it (0 noise at t = 0).
    pub std: f32,
}

impl Schedule {
    pub fn cosine(k: usize) -> Schedule {
        assert!(k >= 1, "K must be at least 1 (validated in the config)");
        let s = 0.008;
        let f = |i: usize| {
            let x = i as f64 / k as f64;
            ((x + s) / (1.0 + s) * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        let f0 = f(0);
        let acp: Vec<f64> = (0..=k).map(|i| f(i) / f0).collect();
        let betas: Vec<f64> = (0..k)
            .map(|i| (1.0 - acp[i + 1] / acp[i]).clamp(0.0, 0.999))
            .collect();
        let alphas: Vec<f64> = betas.iter().map(|b| 1.0 - b).collect();
        let mut alphas_cumprod = Vec::with_capacity(k);
        let mut p = 1.0;
        for a in &alphas {
            p *= a;
            alphas_cumprod.push(p);
        }
        let mut alphas_cumprod_prev = vec![1.0];
        alphas_cumprod_prev.extend_from_slice(&alphas_cumprod[..k - 1]);
        let map = |f: &dyn Fn(usize) -> f64| -> Vec<f64> { (0..k).map(f).collect() };
        let (ac, acp_) = (&alphas_cumprod, &alphas_cumprod_prev);
        let posterior_variance = map(&|i| betas[i] * (1.0 - acp_[i]) / (1.0 - ac[i]));
        Schedule {
            k,
            sqrt_alphas_cumprod: map(&|i| ac[i].sqrt()),
            sqrt_one_minus_alphas_cumprod: map(&|i| (1.0 - ac[i]).sqrt()),
            sqrt_recip_alphas_cumprod: map(&|i| (1.0 / ac[i]).sqrt()),
            sqrt_recipm1_alphas_cumprod: map(&|i| (1.0 / ac[i] - 1.0).sqrt()),
            posterior_log_variance_clipped: posterior_variance
                .iter()
                .map(|v| v.max(1e-20).ln())
                .collect(),
            posterior_mean_coef1: map(&|i| betas[i] * acp_[i].sqrt() / (1.0 - ac[i])),
            posterior_mean_coef2: map(&|i| (1.0 - acp_[i]) * alphas[i].sqrt() / (1.0 - ac[i])),
            posterior_variance,
            betas,
            alphas,
            alphas_cumprod: alphas_cumprod.clone(),
            alphas_cumprod_prev: alphas_cumprod_prev.clone(),
        }
    }

    pub fn step(&self, t: usize) -> StepCoefs {
        StepCoefs {
            sqrt_recip_ac: self.sqrt_recip_alphas_cumprod[t] as f32,
            sqrt_recipm1_ac: self.sqrt_recipm1_alphas_cumprod[t] as f32,
            c1: self.posterior_mean_coef1[t] as f32,
            c2: self.posterior_mean_coef2[t] as f32,
            std: (0.5 * self.posterior_log_variance_clipped[t]).exp() as f32,
        }
    }

    /// The named vectors, in the fixtures' names.
    pub fn named(&self) -> [(&'static str, &[f64]); 12] {
        [
            ("betas", &self.betas),
            ("alphas", &self.alphas),
            ("alphas_cumprod", &self.alphas_cumprod),
            ("alphas_cumprod_prev", &self.alphas_cumprod_prev),
            ("sqrt_alphas_cumprod", &self.sqrt_alphas_cumprod),
            (
                "sqrt_one_minus_alphas_cumprod",
                &self.sqrt_one_minus_alphas_cumprod,
            ),
            ("sqrt_recip_alphas_cumprod", &self.sqrt_recip_alphas_cumprod),
            (
                "sqrt_recipm1_alphas_cumprod",
                &self.sqrt_recipm1_alphas_cumprod,
            ),
            ("posterior_variance", &self.posterior_variance),
            (
                "posterior_log_variance_clipped",
                &self.posterior_log_variance_clipped,
            ),
            ("posterior_mean_coef1", &self.posterior_mean_coef1),
            ("posterior_mean_coef2", &self.posterior_mean_coef2),
        ]
    }
}

impl Schedule {
    /// Min-SNR-gamma loss weights per diffusion index t, scaled to mean 1 over the K steps:
    /// min(SNR_t, gamma) / SNR_t for a model trained on eps, min(SNR_t, gamma) for one trained
    /// on x0 (or a change of it), whose squared error is the eps error over SNR_t.
    pub fn min_snr_weights(&self, gamma: f64, x0_target: bool) -> Vec<f64> {
        let w: Vec<f64> = self
            .alphas_cumprod
            .iter()
            .map(|&ac| {
                let snr = ac / (1.0 - ac);
                match x0_target {
                    true => snr.min(gamma),
                    false => snr.min(gamma) / snr,
                }
            })
            .collect();
        let mean = w.iter().sum::<f64>() / w.len() as f64;
        w.iter().map(|v| v / mean).collect()
    }

    /// DDIM (eta = 0) from t to `prev` (None: to the clean sample), written in the DDPM
    /// step's form x' = c1 x0 + c2 x_t so the same kernel runs it.
    pub fn ddim_step(&self, t: usize, prev: Option<usize>) -> StepCoefs {
        let ac = self.alphas_cumprod[t];
        let ap = prev.map_or(1.0, |p| self.alphas_cumprod[p]);
        let c2 = ((1.0 - ap) / (1.0 - ac)).sqrt();
        StepCoefs {
            sqrt_recip_ac: self.sqrt_recip_alphas_cumprod[t] as f32,
            sqrt_recipm1_ac: self.sqrt_recipm1_alphas_cumprod[t] as f32,
            c1: (ap.sqrt() - c2 * ac.sqrt()) as f32,
            c2: c2 as f32,
            std: 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Schedule;

    #[test]
    fn min_snr_weights_cap_the_snr_and_have_mean_1() {
        let s = Schedule::cosine(10);
        let snr: Vec<f64> = s.alphas_cumprod.iter().map(|a| a / (1.0 - a)).collect();
        // the cosine schedule at K 10: SNR falls from about 35 to 0 across the steps
        assert!(snr[0] > 30.0 && snr[9] < 1e-2 && snr.windows(2).all(|w| w[0] > w[1]));
        for (x0, gamma) in [(true, 5.0), (false, 5.0), (true, 1e9)] {
            let w = s.min_snr_weights(gamma, x0);
            let mean = w.iter().sum::<f64>() / 10.0;
            assert!((mean - 1.0).abs() < 1e-12, "{w:?}");
            // before scaling: min(SNR, gamma) (over SNR for eps); the ratios are the scaled ones'
            let raw: Vec<f64> = snr
                .iter()
                .map(|&r| if x0 { r.min(gamma) } else { r.min(gamma) / r })
                .collect();
            for t in 1..10 {
                assert!((w[t] / w[0] - raw[t] / raw[0]).abs() < 1e-9, "t {t}: {w:?}");
            }
        }
        // eps: steps below gamma weigh alike, the two above it less
        let w = s.min_snr_weights(5.0, false);
        assert!(snr[1] > 5.0 && snr[2] < 5.0);
        assert!(w[0] < w[1] && w[1] < w[2] && (w[2] - w[9]).abs() < 1e-12);
    }
}
