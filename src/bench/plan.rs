//! What `adaplan bench all` runs, by size class: the GPU-sized cases (the paper's network), the
//! cases a software adapter can time in minutes, and `--small` (a smoke run of every case).

use super::flops;
use crate::nn::unet::UnetConfig;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Size {
    /// A real GPU: the Decision-Diffuser U-Net, K = 100.
    Gpu,
    /// A software adapter (lavapipe): a small U-Net, K = 20.
    Software,
    /// `--small`: tiny shapes, every case end to end in about a minute.
    Small,
}

/// Simulator case sizes: policy steps per environment per repetition.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SimPlan {
    pub presets: Vec<String>,
    /// adaplan's steps per environment per repetition, per preset (same order).
    pub steps: Vec<usize>,
    /// highway-env's (about 0.2-0.5 steps/s at `paper`, so only a few).
    pub ref_steps: Vec<usize>,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct Plan {
    pub size: Size,
    pub unet: UnetConfig,
    /// Diffusion steps of a sampling call, and the CFG weight.
    pub k: usize,
    pub guidance: f32,
    pub forward_batches: Vec<usize>,
    pub train_batch: usize,
    pub sample_batches: Vec<usize>,
    pub sim: SimPlan,
    /// Action ensemble: members, state pairs, obs dim, hidden width, classes.
    pub ensemble: [usize; 5],
    pub warmup: usize,
    pub reps: usize,
    /// Said in the report where the sizes are not the paper's.
    pub note: String,
}

fn unet(dim: usize, mults: &[usize], horizon: usize) -> UnetConfig {
    UnetConfig {
        obs_dim: 25,
        dim,
        dim_mults: mults.to_vec(),
        horizon,
        returns_condition: true,
        kernel_size: crate::nn::unet::KERNEL,
        n_groups: crate::nn::unet::GROUPS,
    }
}

impl Plan {
    pub fn new(size: Size) -> Plan {
        let presets = vec!["paper".to_string(), "highway-v0".to_string()];
        let (sim_steps, ref_steps) = match size {
            Size::Small => (vec![5, 10], vec![1, 2]),
            _ => (vec![50, 100], vec![1, 5]),
        };
        let (unet, k, note) = match size {
            Size::Gpu => (
                unet(128, &[1, 4, 8], 32),
                100,
                "the paper's U-Net (dim 128, mults 1/4/8, H 32) and K = 100".to_string(),
            ),
            Size::Software => {
                let (small, paper) = (unet(32, &[1, 2, 4], 32), unet(128, &[1, 4, 8], 32));
                let params: usize = small
                    .param_shapes()
                    .iter()
                    .map(|(_, s)| s.iter().product::<usize>())
                    .sum();
                let ratio = flops::unet_forward(&paper, 1) / flops::unet_forward(&small, 1);
                let note = format!(
                    "software adapter: a small U-Net (dim 32, mults 1/2/4, H 32, {:.2} M \
                     parameters, {ratio:.0}x fewer FLOPs per forward than the paper's dim 128 / \
                     mults 1/4/8) and K = 20 instead of K = 100",
                    params as f64 / 1e6
                );
                (small, 20, note)
            }
            Size::Small => (
                unet(8, &[1, 2], 8),
                5,
                "--small: a tiny U-Net (dim 8, mults 1/2, H 8) and K = 5, a smoke run".to_string(),
            ),
        };
        Plan {
            size,
            unet,
            k,
            guidance: 1.2,
            forward_batches: vec![1, 8, 64],
            train_batch: 64,
            sample_batches: vec![1, 16, 64],
            sim: SimPlan {
                presets,
                steps: sim_steps,
                ref_steps,
            },
            ensemble: [5, 4096, 25, 256, 5],
            warmup: 1,
            reps: match size {
                Size::Gpu => 5,
                Size::Software => 3,
                Size::Small => 2,
            },
            note,
        }
    }
}

impl Plan {
    /// The U-Net cases at `cfg`'s sizes (named `source` in the report): its network (dim,
    /// mults, horizon, return conditioning, observation width), K, guidance weight, training
    /// batch (the windows of a step: `diffusion.batch_size` x `grad_accum`, timed as one batch
    /// on one context) and sampling batch (`eval.n_envs`, also the largest
    /// forward batch). The sampler's arithmetic stays the eps form on both sides: a residual
    /// or x0 model costs the same network evaluations.
    pub fn with_config(mut self, cfg: &crate::config::Config, source: &str) -> Plan {
        let d = &cfg.diffusion;
        let obs = &cfg.env.observation;
        self.unet = d.unet(obs.vehicles_count * obs.features.len());
        self.k = d.k;
        self.guidance = if d.returns_condition { d.guidance } else { 0.0 };
        self.train_batch = d.batch_size * d.grad_accum;
        let n = cfg.eval.n_envs;
        self.forward_batches = vec![1, 8.min(n), n];
        self.forward_batches.dedup();
        self.sample_batches = vec![n];
        let u = &self.unet;
        self.note = format!(
            "{source}'s U-Net (dim {}, mults {:?}, H {}, obs {}, return-conditioned: {}), K {}, \
             guidance w {}, training batch {}, sampling batch {}",
            u.dim,
            u.dim_mults,
            u.horizon,
            u.obs_dim,
            u.returns_condition,
            self.k,
            self.guidance,
            self.train_batch,
            n
        );
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_config_sets_the_unet_cases_sizes() {
        let cfg = crate::config::Config::load(
            Some(std::path::Path::new("configs/quick.toml")),
            &["eval.n_envs=24".into()],
        )
        .unwrap();
        let p = Plan::new(Size::Software).with_config(&cfg, "configs/quick.toml");
        let u = &p.unet;
        assert_eq!(
            (u.dim, &u.dim_mults[..], u.horizon),
            (48, &[1, 1, 1][..], 16)
        );
        assert_eq!((u.obs_dim, u.returns_condition), (25, true));
        assert_eq!((p.k, p.guidance, p.train_batch), (10, 0.0, 32));
        assert_eq!(
            (&p.forward_batches[..], &p.sample_batches[..]),
            (&[1, 8, 24][..], &[24][..])
        );
        assert!(
            p.note.starts_with("configs/quick.toml's U-Net (dim 48"),
            "{}",
            p.note
        );
        // the size class's cases stay where no config is given
        assert_eq!(Plan::new(Size::Software).unet.dim, 32);
    }
}
