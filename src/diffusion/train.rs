//! `adaplan train diffusion`: the DDPM state model on dataset windows.
//!
//! Each Adam step draws its windows, timesteps and CFG mask from a stream keyed by (seed,
//! step, micro-batch), and its noise from the counter generator keyed by (seed, row, step), so
//! a run resumed from a checkpoint continues bit for bit. The loss is read back every step and
//! a non-finite value stops training with the step number, leaving the last good checkpoint.

use super::config::DiffusionConfig;
use super::init::init_values;
use super::noise::fold_seed;
use super::sample::Prediction;
use super::schedule::Schedule;
use super::windows::Windows;
use crate::data::dataset::Dataset;
use crate::data::normalizer::Normalizer;
use crate::gpu::{DType, GpuContext, Tensor};
use crate::nn::checkpoint::ParamSet;
use crate::nn::ops::optim::{self, Adam, Moments};
use crate::nn::ops::{ddpm, loss};
use crate::nn::unet::{Inputs, PARAM_PREFIX, TemporalUnet};
use crate::util::rng::Stream;
use crate::util::safetensors::{Out, StFile};
use anyhow::{Context, Result, bail};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

/// Set by Ctrl-C: the loop writes a checkpoint and stops.
pub static INTERRUPTED: AtomicBool = AtomicBool::new(false);

pub struct DiffusionPaths {
    pub dir: PathBuf,
}

impl DiffusionPaths {
    pub fn new(run_dir: &Path) -> DiffusionPaths {
        DiffusionPaths {
            dir: run_dir.join("diffusion"),
        }
    }
    /// EMA weights with the U-Net config: what sampling loads.
    pub fn model(&self) -> PathBuf {
        self.dir.join("model.safetensors")
    }
    /// Online weights, EMA, Adam moments and the step: what `--resume` loads.
    pub fn state(&self) -> PathBuf {
        self.dir.join("train_state.safetensors")
    }
    pub fn loss_csv(&self) -> PathBuf {
        self.dir.join("loss.csv")
    }
    pub fn normalizer(&self) -> PathBuf {
        self.dir.join("normalizer.safetensors")
    }
}

/// Everything a training run owns on the device.
pub struct Trainer<'a> {
    ctx: &'a GpuContext,
    pub cfg: DiffusionConfig,
    seed: u64,
    pub net: TemporalUnet,
    pub ema: ParamSet,
    schedule: Schedule,
    pub windows: Windows,
    pub step: u64,
    io: Io,
}

/// Per-micro-batch device buffers.
struct Io {
    x0: Tensor,
    /// x0 - s0 per plan step: the target of a `Prediction::Residual` model.
    change: Tensor,
    coef: Tensor,
    request: Tensor,
    t: Tensor,
    returns: Tensor,
    mask: Tensor,
    noise: Tensor,
    x_noisy: Tensor,
    weights: Tensor,
    loss: Vec<Tensor>,
    gy: Tensor,
}

fn meta_common(t: &Trainer) -> HashMap<String, String> {
    HashMap::from([
        ("config".to_string(), t.net.cfg.to_json()),
        (
            "diffusion".to_string(),
            serde_json::to_string(&t.cfg).unwrap_or_default(),
        ),
        (
            "returns_scale".to_string(),
            t.windows.returns_scale.to_string(),
        ),
        ("step".to_string(), t.step.to_string()),
    ])
}

impl<'a> Trainer<'a> {
    /// A fresh model (or, with `resume`, the state in `state_path`) for `ds`.
    pub fn new(
        ctx: &'a GpuContext,
        cfg: &DiffusionConfig,
        seed: u64,
        ds: &Dataset,
        resume: Option<&Path>,
    ) -> Result<Trainer<'a>> {
        cfg.validate()?;
        let ucfg = cfg.unet(ds.obs_dim);
        let max_len = if cfg.max_path_length > 0 {
            cfg.max_path_length
        } else {
            (0..ds.n_episodes())
                .map(|e| ds.episode(e).len())
                .max()
                .unwrap_or(0)
        };
        let episodes: Vec<usize> = (0..ds.n_episodes()).collect();
        let windows = Windows::new(ds, &episodes, cfg.horizon, max_len, cfg.return_gamma);
        if windows.is_empty() {
            bail!(
                "diffusion: no training windows: horizon {} leaves no start in episodes of at most {max_len} steps",
                cfg.horizon
            );
        }
        let specs = ucfg.param_shapes();
        let (net, ema, step) = match resume {
            None => {
                let v = init_values(&ucfg, seed);
                let ema = ParamSet::from_host(ctx, &specs, &v, "ema.")?;
                (TemporalUnet::new(ctx, ucfg, &v)?, ema, 0)
            }
            Some(p) => Self::load_state(ctx, &ucfg, p)?,
        };
        let (b, h, d) = (cfg.batch_size, cfg.horizon, ds.obs_dim);
        let z = |n: &str, s: &[usize]| ctx.zeros(n, s, DType::F32);
        let mut w = vec![1f32; h * d];
        w[..d].iter_mut().for_each(|v| *v = 0.0);
        let io = Io {
            x0: z("train.x0", &[b, h, d])?,
            change: z("train.change", &[b, h, d])?,
            coef: z("train.coef", &[b, 2])?,
            request: ctx.zeros("train.request", &[b], DType::U32)?,
            t: ctx.zeros("train.t", &[b], DType::U32)?,
            returns: z("train.returns", &[b, 1])?,
            mask: z("train.mask", &[b])?,
            noise: z("train.noise", &[b, h, d])?,
            x_noisy: z("train.x_noisy", &[b, h, d])?,
            weights: ctx.upload_f32("train.loss_weights", &[h, d], &w)?,
            loss: (0..cfg.grad_accum)
                .map(|i| z(&format!("train.loss{i}"), &[1]))
                .collect::<Result<_>>()?,
            gy: z("train.gy", &[b, h, d])?,
        };
        Ok(Trainer {
            ctx,
            cfg: cfg.clone(),
            seed,
            net,
            ema,
            schedule: Schedule::cosine(cfg.k),
            windows,
            step,
            io,
        })
    }

    fn load_state(
        ctx: &GpuContext,
        ucfg: &crate::nn::unet::UnetConfig,
        path: &Path,
    ) -> Result<(TemporalUnet, ParamSet, u64)> {
        let f = StFile::open(path)?;
        let p = path.display();
        let specs = ucfg.param_shapes();
        // Shapes first: they say which tensor a changed config breaks.
        crate::nn::checkpoint::check_shapes(&f, PARAM_PREFIX, &specs, "the config's [diffusion]")
            .map_err(|e| anyhow::anyhow!("{e}; resume only with the config it was trained with"))?;
        let saved = crate::nn::unet::UnetConfig::from_json(f.meta("config")?, &p.to_string())?;
        if &saved != ucfg {
            bail!("{p}: checkpoint U-Net {saved:?} does not match the config's {ucfg:?}");
        }
        let load = |prefix: &str| crate::nn::checkpoint::load_values(&f, prefix, &specs);
        let mut net = TemporalUnet::new(ctx, ucfg.clone(), &load(PARAM_PREFIX)?)?;
        let ema = ParamSet::from_host(ctx, &specs, &load("ema.")?, "ema.")?;
        let step: u64 = f
            .meta("step")?
            .parse()
            .with_context(|| format!("{p}: metadata `step`"))?;
        if step > 0 {
            let (m, v) = (load("adam_m.")?, load("adam_v.")?);
            let moments = specs
                .iter()
                .zip(m.iter().zip(&v))
                .map(|((name, shape), (m, v))| {
                    Ok(Moments {
                        m: ctx.upload_f32(&format!("adam_m.{name}"), shape, m)?,
                        v: ctx.upload_f32(&format!("adam_v.{name}"), shape, v)?,
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            net.set_moments(moments, step);
        }
        Ok((net, ema, step))
    }

    /// Fills micro-batch `micro` of the current step on the host and uploads it.
    fn upload_micro(&mut self, ds: &Dataset, norm: &Normalizer, micro: usize) -> Result<()> {
        let cfg = &self.cfg;
        let (b, hd) = (cfg.batch_size, cfg.horizon * ds.obs_dim);
        let mut rng = Stream::new(self.seed, &[0xD1FF, self.step, micro as u64]);
        let mut x0 = vec![0f32; b * hd];
        let (mut coef, mut t, mut ret, mut mask) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for r in 0..b {
            let w = rng.below(self.windows.len());
            self.windows
                .fill(ds, norm, w, &mut x0[r * hd..(r + 1) * hd]);
            let tt = rng.below(cfg.k);
            t.push(tt as u32);
            coef.push(self.schedule.sqrt_alphas_cumprod[tt] as f32);
            coef.push(self.schedule.sqrt_one_minus_alphas_cumprod[tt] as f32);
            ret.push(self.windows.returns[w]);
            mask.push((rng.uniform() >= cfg.cond_drop) as u8 as f32);
        }
        let ctx = self.ctx;
        let io = &self.io;
        ctx.write_f32(&io.x0, &x0)?;
        if cfg.predict == Prediction::Residual {
            ctx.write_f32(
                &io.change,
                &change_from_first_state(&x0, cfg.horizon, ds.obs_dim),
            )?;
        }
        ctx.write_f32(&io.coef, &coef)?;
        ctx.write_f32(&io.returns, &ret)?;
        ctx.write_f32(&io.mask, &mask)?;
        ctx.queue
            .write_buffer(&io.t.buffer, 0, bytemuck::cast_slice(&t));
        let req: Vec<u32> = (0..b as u32).map(|r| r + (micro * b) as u32).collect();
        ctx.queue
            .write_buffer(&io.request.buffer, 0, bytemuck::cast_slice(&req));
        Ok(())
    }

    /// One Adam step (all micro-batches); returns the mean loss.
    pub fn train_step(&mut self, ds: &Dataset, norm: &Normalizer) -> Result<f64> {
        self.step += 1;
        let ctx = self.ctx;
        let accum = self.cfg.grad_accum;
        for micro in 0..accum {
            self.upload_micro(ds, norm, micro)?;
            let mut batch = ctx.batch("diffusion train");
            let io = &self.io;
            let seed = fold_seed(self.seed);
            let noise = ddpm::Noise::Counter {
                seed,
                step: self.step as u32,
            };
            let out = (&io.noise, &io.x_noisy);
            ddpm::q_sample(ctx, &mut batch, &io.x0, &io.coef, &io.request, noise, out)?;
            let returns = self.net.cfg.returns_condition.then_some(&io.returns);
            let mask = returns.map(|_| &io.mask);
            let inp = Inputs {
                x: &io.x_noisy,
                t: &io.t,
                returns,
                mask,
            };
            let y = self.net.record_forward(ctx, &mut batch, &inp)?;
            let target = match self.cfg.predict {
                Prediction::Eps => &io.noise,
                Prediction::X0 => &io.x0,
                Prediction::Residual => &io.change,
            };
            loss::mse_forward(ctx, &mut batch, &y, target, &io.weights, &io.loss[micro])?;
            let share = 1.0 / accum as f32;
            loss::mse_grad(ctx, &mut batch, &y, target, &io.weights, share, &io.gy)?;
            // Micro-batches after the first add into the gradients; each carries 1/accum.
            self.net.accumulate_grads = micro > 0;
            self.net.record_backward(ctx, &mut batch, &io.gy)?;
            batch.submit()?;
        }
        let mut batch = ctx.batch("diffusion update");
        let opt = Adam {
            lr: self.cfg.learning_rate,
            ..Adam::default()
        };
        self.net.record_adam(ctx, &mut batch, &opt)?;
        if self.step.is_multiple_of(self.cfg.ema_every as u64) {
            // Before ema_start the EMA follows the online weights exactly.
            let decay = if self.step < self.cfg.ema_start as u64 {
                0.0
            } else {
                self.cfg.ema_decay
            };
            for (e, p) in self.ema.tensors.iter().zip(&self.net.params.tensors) {
                optim::ema(ctx, &mut batch, decay, e, p)?;
            }
        }
        batch.run()?;
        let mut total = 0.0;
        for l in &self.io.loss {
            total += ctx.read_f32(l)?[0] as f64;
        }
        let mean = total / accum as f64;
        if !mean.is_finite() {
            bail!(
                "diffusion: loss is {mean} at step {}; stopped, the last checkpoint is kept",
                self.step
            );
        }
        Ok(mean)
    }

    /// Writes the resumable state and the EMA model (atomically, each).
    pub fn checkpoint(&self, paths: &DiffusionPaths, norm: &Normalizer) -> Result<()> {
        let ctx = self.ctx;
        let specs = self.net.cfg.param_shapes();
        let online = self.net.params.read_all(ctx)?;
        let ema = self.ema.read_all(ctx)?;
        let moments: Vec<(Vec<f32>, Vec<f32>)> = self
            .net
            .moments()
            .iter()
            .map(|m| Ok((ctx.read_f32(&m.m)?, ctx.read_f32(&m.v)?)))
            .collect::<Result<_>>()?;
        let names: Vec<[String; 4]> = specs
            .iter()
            .map(|(n, _)| {
                [
                    format!("{PARAM_PREFIX}{n}"),
                    format!("ema.{n}"),
                    format!("adam_m.{n}"),
                    format!("adam_v.{n}"),
                ]
            })
            .collect();
        let mut outs = Vec::new();
        for (i, (_, shape)) in specs.iter().enumerate() {
            outs.push(Out::F32(&names[i][0], shape.clone(), &online[i]));
            outs.push(Out::F32(&names[i][1], shape.clone(), &ema[i]));
            if let Some((m, v)) = moments.get(i) {
                outs.push(Out::F32(&names[i][2], shape.clone(), m));
                outs.push(Out::F32(&names[i][3], shape.clone(), v));
            }
        }
        let mut meta = meta_common(self);
        meta.insert("kind".into(), "diffusion_train_state".into());
        crate::util::safetensors::write(&paths.state(), &outs, meta)?;
        let model: Vec<Out> = specs
            .iter()
            .enumerate()
            .map(|(i, (_, s))| Out::F32(&names[i][0], s.clone(), &ema[i]))
            .collect();
        let mut meta = meta_common(self);
        meta.insert("kind".into(), "temporal_unet".into());
        crate::util::safetensors::write(&paths.model(), &model, meta)?;
        norm.save(&paths.normalizer())
    }
}

/// Runs training to `cfg.steps`, logging, checkpointing and honouring Ctrl-C.
pub fn run(
    trainer: &mut Trainer,
    ds: &Dataset,
    norm: &Normalizer,
    paths: &DiffusionPaths,
    mut on_log: impl FnMut(u64, f64, f64),
) -> Result<()> {
    std::fs::create_dir_all(&paths.dir)?;
    let mut csv = match std::fs::read_to_string(paths.loss_csv()) {
        // Keep the rows up to the resumed step.
        Ok(old) if trainer.step > 0 => old
            .lines()
            .filter(|l| {
                l.split(',')
                    .next()
                    .and_then(|s| s.parse::<u64>().ok())
                    .is_none_or(|s| s <= trainer.step)
            })
            .map(|l| format!("{l}\n"))
            .collect(),
        _ => "step,loss,steps_per_s\n".to_string(),
    };
    let total = trainer.cfg.steps as u64;
    let mut t0 = std::time::Instant::now();
    let mut since = 0u64;
    while trainer.step < total {
        let loss = trainer.train_step(ds, norm)?;
        since += 1;
        let s = trainer.step;
        if s.is_multiple_of(trainer.cfg.log_every as u64) || s == total {
            let rate = since as f64 / t0.elapsed().as_secs_f64();
            csv += &format!("{s},{loss:.6},{rate:.2}\n");
            on_log(s, loss, rate);
            t0 = std::time::Instant::now();
            since = 0;
        }
        let every = trainer.cfg.checkpoint_every as u64;
        let stop = INTERRUPTED.load(Ordering::SeqCst);
        if (every > 0 && s.is_multiple_of(every)) || s == total || stop {
            trainer.checkpoint(paths, norm)?;
            crate::util::fsx::write_atomic(&paths.loss_csv(), csv.as_bytes())?;
        }
        if stop {
            bail!(
                "interrupted at step {s}: checkpoint written to {}; continue with --resume",
                paths.state().display()
            );
        }
    }
    Ok(())
}

/// Windows [B, H, D] as their change from their first state: every state minus row 0 of its
/// window (row 0 becomes zeros, which the loss weights 0 anyway).
fn change_from_first_state(x0: &[f32], h: usize, d: usize) -> Vec<f32> {
    x0.chunks_exact(h * d)
        .flat_map(|w| w.iter().enumerate().map(move |(e, v)| v - w[e % d]))
        .collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn change_from_first_state_subtracts_each_windows_row_0() {
        // two windows of H 3, D 2
        let x0 = [
            1.0, 2.0, 1.5, 2.5, 0.0, -1.0, -1.0, 0.5, -0.5, 0.5, 1.0, 1.0,
        ];
        let got = super::change_from_first_state(&x0, 3, 2);
        let want = [0.0, 0.0, 0.5, 0.5, -1.0, -3.0, 0.0, 0.0, 0.5, 0.0, 2.0, 0.5];
        assert_eq!(got, want);
    }
}
