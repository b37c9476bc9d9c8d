//! `[diffusion]`: the planner's U-Net, its DDPM, training and sampling. Defaults are the
//! Decision Diffuser / IROS values for highway.

use super::sample::{Prediction, SamplerKind, SamplerSpec};
use crate::nn::unet::UnetConfig;
use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DiffusionConfig {
    /// U-Net base width. Default 128.
    pub dim: usize,
    /// Width multipliers per level. Default [1, 4, 8].
    pub dim_mults: Vec<usize>,
    /// Plan length H (states); divisible by 2^(levels - 1). Default 32.
    pub horizon: usize,
    /// Diffusion steps K. Default 100.
    pub k: usize,
    /// What the U-Net outputs: "eps" (the noise, DD's choice), "x0" (the clean plan, which
    /// few-step chains such as K = 10 need), "residual" (the plan's change from the current
    /// state) or "change" (the plan diffused as per-row scaled changes from the current state;
    /// docs/stages.md, "Diffusion planner"). Default "eps".
    pub predict: Prediction,
    /// Condition on the window's return with classifier-free guidance. Default true.
    pub returns_condition: bool,
    /// CFG: probability of dropping the return embedding in training. Default 0.25.
    pub cond_drop: f64,
    /// CFG guidance weight w at sampling. Default 1.2.
    pub guidance: f32,
    /// Normalised target return at sampling. Default 0.9.
    pub target_return: f32,
    /// Discount of the return-to-go condition. Default 0.99.
    pub return_gamma: f64,
    /// Longest episode in steps (window starts stop at max_path_length - H); 0 = the
    /// dataset's longest episode. Default 0.
    pub max_path_length: usize,
    /// Adam learning rate (the peak, with a schedule). Default 2e-4.
    pub learning_rate: f64,
    /// How the learning rate moves over `steps`: "constant" (DD's), or "cosine" (half a cosine
    /// from `learning_rate` down to 0 at the last step). Default "constant".
    #[serde(skip_serializing_if = "LrSchedule::is_constant")]
    pub lr_schedule: LrSchedule,
    /// Steps of a linear rise from 0 to `learning_rate` before the schedule; 0: none. Default 0.
    #[serde(skip_serializing_if = "is_zero")]
    pub warmup_steps: usize,
    /// Windows per micro-batch. Default 32.
    pub batch_size: usize,
    /// Micro-batches per Adam step. Default 2.
    pub grad_accum: usize,
    /// Adam steps. Default 1000000 (DD / IROS).
    pub steps: usize,
    /// EMA decay. Default 0.995.
    pub ema_decay: f32,
    /// Update the EMA every this many steps. Default 10.
    pub ema_every: usize,
    /// Before this step the EMA is reset to the online weights. Default 2000.
    pub ema_start: usize,
    /// Log a loss row every this many steps. Default 100.
    pub log_every: usize,
    /// Write a checkpoint every this many steps (0: only at the end). Default 10000.
    pub checkpoint_every: usize,
    /// Sampler: "ddpm" or "ddim". Default "ddpm".
    pub sampler: SamplerKind,
    /// Steps of the DDIM sampler. Default 10.
    pub ddim_steps: usize,
    /// Multiplier of the sampling noise (0.5 in the reference code). Default 0.5.
    pub noise_scale: f32,
    /// Planned values within this distance of s_0's (normalised units) are set to s_0's, at
    /// every planned step: the data leaves about half of the next state's values exactly as
    /// they were, and the plans blur them (results/spread-record/). 0: off. Default 0.
    pub still_band: f32,
    /// Loss weight of the plan's first predicted state, row 1 (row 0, the current state, weighs
    /// 0 and rows 2.. weigh 1): what a replan executes first. Default 1.
    pub next_state_weight: f32,
    /// Min-SNR-gamma loss weighting (Hang et al. 2023): each training window's loss weighs
    /// min(SNR_t, gamma) / SNR_t for an eps model, min(SNR_t, gamma) for the x0-type ones (the
    /// same weight in eps terms), scaled to mean 1 over the K steps. 0: every step alike (DD).
    /// Default 0.
    #[serde(skip_serializing_if = "is_zero_f32")]
    pub min_snr_gamma: f32,
    /// Share of the dataset's episodes held out for validation, whole episodes (the same
    /// seeded split as the ensemble's `holdout` at the same fraction). 0: none. Default 0.
    pub val_fraction: f64,
    /// Validate every this many steps (and at the last step). Default 250.
    pub val_every: usize,
    /// Held-out windows the validation loss averages over (rounded up to whole batches; the
    /// same windows, timesteps and noise every time). Default 256.
    pub val_windows: usize,
    /// Held-out states planned from (one plan each, the config's sampler) for the plans'
    /// next-state error against "nothing moves"; 0: none. Default 64.
    pub val_states: usize,
    /// Which EMA weights `model.safetensors` keeps: "last" (the last step's), "val_loss" or
    /// "next_state" (the validation with the lowest of that figure). Default "last".
    pub select: Select,
}

/// The learning-rate schedule (`diffusion.lr_schedule`).
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    #[default]
    Constant,
    Cosine,
}

impl LrSchedule {
    // The defaults stay out of the stage key, so runs from before the keys keep their models.
    fn is_constant(&self) -> bool {
        *self == LrSchedule::Constant
    }
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

fn is_zero_f32(v: &f32) -> bool {
    *v == 0.0
}

/// What the kept model is chosen on (`diffusion.select`).
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Select {
    Last,
    ValLoss,
    NextState,
}

/// `[diffusion]` keys only the sampler reads.
pub const SAMPLING_KEYS: &[&str] = &[
    "guidance",
    "target_return",
    "sampler",
    "ddim_steps",
    "noise_scale",
    "still_band",
];

impl Default for DiffusionConfig {
    fn default() -> Self {
        Self {
            dim: 128,
            dim_mults: vec![1, 4, 8],
            horizon: 32,
            k: 100,
            predict: Prediction::Eps,
            returns_condition: true,
            cond_drop: 0.25,
            guidance: 1.2,
            target_return: 0.9,
            return_gamma: 0.99,
            max_path_length: 0,
            learning_rate: 2e-4,
            lr_schedule: LrSchedule::Constant,
            warmup_steps: 0,
            batch_size: 32,
            grad_accum: 2,
            steps: 1_000_000,
            ema_decay: 0.995,
            ema_every: 10,
            ema_start: 2000,
            log_every: 100,
            checkpoint_every: 10_000,
            sampler: SamplerKind::Ddpm,
            ddim_steps: 10,
            noise_scale: 0.5,
            still_band: 0.0,
            next_state_weight: 1.0,
            min_snr_gamma: 0.0,
            val_fraction: 0.0,
            val_every: 250,
            val_windows: 256,
            val_states: 64,
            select: Select::Last,
        }
    }
}

impl DiffusionConfig {
    pub fn unet(&self, obs_dim: usize) -> UnetConfig {
        UnetConfig {
            obs_dim,
            dim: self.dim,
            dim_mults: self.dim_mults.clone(),
            horizon: self.horizon,
            returns_condition: self.returns_condition,
            kernel_size: crate::nn::unet::KERNEL,
            n_groups: crate::nn::unet::GROUPS,
        }
    }

    /// The learning rate of Adam step `step` (1 for the first) of `steps`.
    pub fn learning_rate_at(&self, step: u64) -> f64 {
        let (s, warm, total) = (step as f64, self.warmup_steps as f64, self.steps as f64);
        let rise = if s < warm { s / warm } else { 1.0 };
        let fall = match self.lr_schedule {
            LrSchedule::Constant => 1.0,
            LrSchedule::Cosine if total <= warm => 1.0,
            LrSchedule::Cosine => {
                let done = ((s - warm) / (total - warm)).clamp(0.0, 1.0);
                0.5 * (1.0 + (std::f64::consts::PI * done).cos())
            }
        };
        self.learning_rate * rise * fall
    }

    pub fn sampler(&self, seed: u64) -> SamplerSpec {
        SamplerSpec {
            kind: self.sampler,
            prediction: self.predict,
            ddim_steps: self.ddim_steps,
            guidance: self.returns_condition.then_some(self.guidance),
            noise_scale: self.noise_scale,
            seed,
        }
    }

    /// The keys training reads, as the diffusion stage's key: the sampling-only keys are left
    /// out, so a run that changes how plans are drawn keeps its trained model, unless the kept
    /// model is chosen on its plans (`select = "next_state"`), which the sampler draws.
    pub fn training_key(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(self).expect("a config serialises");
        if self.select == Select::NextState {
            return v;
        }
        if let Some(m) = v.as_object_mut() {
            for k in SAMPLING_KEYS {
                m.remove(*k);
            }
        }
        v
    }

    pub fn validate(&self) -> Result<()> {
        let levels = self.dim_mults.len();
        if levels == 0 || self.dim_mults.contains(&0) {
            bail!(
                "key `diffusion.dim_mults`: needs one or more positive multipliers, got {:?}",
                self.dim_mults
            );
        }
        if self.dim == 0 || !self.dim.is_multiple_of(crate::nn::unet::GROUPS) {
            bail!(
                "key `diffusion.dim`: must be a positive multiple of {} (GroupNorm groups), got {}",
                crate::nn::unet::GROUPS,
                self.dim
            );
        }
        // Checked: a long dim_mults list must be an error, not a shift overflow.
        let div = 1usize.checked_shl(levels as u32 - 1).unwrap_or(usize::MAX);
        if self.horizon == 0 || !self.horizon.is_multiple_of(div) {
            bail!(
                "key `diffusion.horizon`: {} is not divisible by 2^(levels - 1) = {div} for dim_mults {:?}",
                self.horizon,
                self.dim_mults
            );
        }
        if self.horizon < 2 {
            bail!(
                "key `diffusion.horizon`: a plan needs at least 2 states, got {}",
                self.horizon
            );
        }
        for (k, v) in [
            ("k", self.k),
            ("batch_size", self.batch_size),
            ("grad_accum", self.grad_accum),
            ("steps", self.steps),
            ("ema_every", self.ema_every),
            ("log_every", self.log_every),
            ("ddim_steps", self.ddim_steps),
            ("val_every", self.val_every),
            ("val_windows", self.val_windows),
        ] {
            if v == 0 {
                bail!("key `diffusion.{k}`: must be at least 1");
            }
        }
        let k_max = crate::nn::ops::embed::TIME_STEPS_MAX;
        if self.k > k_max {
            bail!(
                "key `diffusion.k`: at most {k_max} diffusion steps (the U-Net's time-embedding table), got {}",
                self.k
            );
        }
        if !(0.0..1.0).contains(&self.cond_drop) {
            bail!(
                "key `diffusion.cond_drop`: must be in [0, 1), got {}",
                self.cond_drop
            );
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            bail!(
                "key `diffusion.learning_rate`: must be a positive number, got {}",
                self.learning_rate
            );
        }
        if self.warmup_steps > self.steps {
            bail!(
                "key `diffusion.warmup_steps`: {} is more than the {} training steps",
                self.warmup_steps,
                self.steps
            );
        }
        if !(self.next_state_weight.is_finite() && self.next_state_weight >= 0.0) {
            bail!(
                "key `diffusion.next_state_weight`: must be a number >= 0, got {}",
                self.next_state_weight
            );
        }
        if !(self.min_snr_gamma.is_finite() && self.min_snr_gamma >= 0.0) {
            bail!(
                "key `diffusion.min_snr_gamma`: must be a number >= 0 (0: off), got {}",
                self.min_snr_gamma
            );
        }
        if !(0.0..1.0).contains(&self.val_fraction) {
            bail!(
                "key `diffusion.val_fraction`: must be in [0, 1), got {}",
                self.val_fraction
            );
        }
        if self.select != Select::Last && self.val_fraction == 0.0 {
            bail!(
                "key `diffusion.select`: {:?} needs held-out episodes (set `diffusion.val_fraction` above 0)",
                self.select
            );
        }
        if self.select == Select::NextState && self.val_states == 0 {
            bail!("key `diffusion.select`: \"next_state\" needs `diffusion.val_states` above 0");
        }
        if !(0.0..=1.0).contains(&self.ema_decay) {
            bail!(
                "key `diffusion.ema_decay`: must be in [0, 1], got {}",
                self.ema_decay
            );
        }
        for (k, v) in [
            ("guidance", self.guidance),
            ("target_return", self.target_return),
            ("noise_scale", self.noise_scale),
        ] {
            if !v.is_finite() {
                bail!("key `diffusion.{k}`: must be a finite number, got {v}");
            }
        }
        if !(self.still_band.is_finite() && self.still_band >= 0.0) {
            bail!(
                "key `diffusion.still_band`: must be a finite number >= 0, got {}",
                self.still_band
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_training_key_drops_exactly_the_sampling_keys() {
        let c = DiffusionConfig::default();
        let all = serde_json::to_value(&c).unwrap();
        let all = all.as_object().unwrap();
        for k in SAMPLING_KEYS {
            assert!(all.contains_key(*k), "`{k}` is not a [diffusion] key");
        }
        let kept = c.training_key();
        assert_eq!(
            kept.as_object().unwrap().len(),
            all.len() - SAMPLING_KEYS.len()
        );
        assert!(kept.get("guidance").is_none() && kept.get("steps").is_some());
    }

    #[test]
    fn the_learning_rate_warms_up_then_follows_its_schedule() {
        let mut c = DiffusionConfig {
            learning_rate: 1e-3,
            steps: 1000,
            ..DiffusionConfig::default()
        };
        assert_eq!(c.learning_rate_at(1), 1e-3);
        assert_eq!(c.learning_rate_at(1000), 1e-3);
        c.lr_schedule = LrSchedule::Cosine;
        assert_eq!(c.learning_rate_at(0), 1e-3);
        assert!((c.learning_rate_at(500) - 0.5e-3).abs() < 1e-12);
        assert!(c.learning_rate_at(1000).abs() < 1e-12);
        c.warmup_steps = 100;
        assert!((c.learning_rate_at(10) - 1e-4).abs() < 1e-12);
        assert_eq!(c.learning_rate_at(100), 1e-3);
        assert!((c.learning_rate_at(550) - 0.5e-3).abs() < 1e-12);
        assert!(c.learning_rate_at(1000).abs() < 1e-12);
        // the defaults leave the stage key as it was; a schedule enters it
        let key = |c: &DiffusionConfig| c.training_key().as_object().unwrap().clone();
        let plain = key(&DiffusionConfig::default());
        assert!(!plain.contains_key("lr_schedule") && !plain.contains_key("warmup_steps"));
        assert_eq!(key(&c)["lr_schedule"], "cosine");
        assert_eq!(key(&c)["warmup_steps"], 100);
        c.warmup_steps = 1001;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("diffusion.warmup_steps"), "{e}");
    }
}
