//! `adaplan train diffusion`: the DDPM state model on dataset windows.
//!
//! Each Adam step draws its windows, timesteps and CFG mask from a stream keyed by (seed,
//! step, micro-batch), and its noise from the counter generator keyed by (seed, row, step), so
//! a run resumed from a checkpoint continues bit for bit. The loss is read back every step and
//! a non-finite value stops training with the step number, leaving the last good checkpoint.

use super::change::ChangeScale;
use super::config::{DiffusionConfig, Select};
use super::init::init_values;
use super::micro::{Io, Pass, Rows, Side, record_denoise, record_micro, record_micro_into};
use super::noise::fold_seed;
use super::sample::Prediction;
use super::schedule::Schedule;
use super::validate::{ValRow, Validation};
use super::windows::Windows;
use crate::data::dataset::Dataset;
use crate::data::normalizer::Normalizer;
use crate::gpu::GpuContext;
use crate::nn::checkpoint::ParamSet;
use crate::nn::ops::loss;
use crate::nn::ops::optim::{self, Adam, SetMoments};
use crate::nn::unet::{PARAM_PREFIX, TemporalUnet};
use crate::util::rng::Stream;
use crate::util::safetensors::{Out, StFile};
use anyhow::{Context, Result, bail};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;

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
    /// One row per validation (`diffusion.val_fraction` > 0).
    pub fn val_csv(&self) -> PathBuf {
        self.dir.join("val.csv")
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
    /// The plan space of a `Prediction::Change` model, fitted on `windows`.
    pub change: Option<ChangeScale>,
    /// The held-out episodes' figures, where some are held out.
    pub val: Option<Validation>,
    /// The validation whose EMA weights `model.safetensors` holds (with `select`).
    pub kept: Option<ValRow>,
    pub step: u64,
    io: Io,
    snr: Option<SnrHost>,
    /// The gradients of a step's later micro-batches, each added into `net.grads` in turn.
    part: Option<ParamSet>,
    /// The odd micro-batches' second context (`beside`).
    side: Option<Side<'a>>,
}

/// Min-SNR weighting's host side: each step's weight and the row weights [H, D] it scales.
struct SnrHost {
    per_step: Vec<f64>,
    rows: Vec<f32>,
}

fn meta_common(t: &Trainer) -> HashMap<String, String> {
    let mut meta = HashMap::from([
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
    ]);
    if let Some(c) = &t.change {
        meta.insert("change_scale".to_string(), c.to_meta());
    }
    meta
}

/// Seed tag of the validation rows' noise (apart from every training step's).
const VAL_NOISE: u64 = 0x7A1;

impl<'a> Trainer<'a> {
    /// A fresh model (or, with `resume`, the state in `state_path`) for `ds`.
    pub fn new(
        ctx: &'a GpuContext,
        cfg: &DiffusionConfig,
        seed: u64,
        (ds, norm): (&Dataset, &Normalizer),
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
        // the ensemble's split at the same fraction: its held-out episodes are these
        let (episodes, held) =
            crate::ensemble::train::split_episodes(ds.n_episodes(), cfg.val_fraction, seed);
        let windows = Windows::new(ds, &episodes, cfg.horizon, max_len, cfg.return_gamma);
        if windows.is_empty() {
            bail!(
                "diffusion: no training windows: horizon {} leaves no start in episodes of at most {max_len} steps",
                cfg.horizon
            );
        }
        // Fitted again on resume: the same windows give the same scale.
        let change =
            (cfg.predict == Prediction::Change).then(|| ChangeScale::fit(ds, norm, &windows));
        let val = Validation::new(ds, &held, &windows, cfg, max_len, seed);
        if cfg.val_fraction > 0.0 && val.is_none() {
            bail!(
                "diffusion: `val_fraction` {} holds out no window (episodes: {})",
                cfg.val_fraction,
                ds.n_episodes()
            );
        }
        let specs = ucfg.param_shapes();
        let (net, ema, step, kept) = match resume {
            None => {
                let v = init_values(&ucfg, seed);
                let ema = ParamSet::from_host(ctx, &specs, &v, "ema.")?;
                (TemporalUnet::new(ctx, ucfg, &v)?, ema, 0, None)
            }
            Some(p) => Self::load_state(ctx, &ucfg, p)?,
        };
        let (b, h, d) = (cfg.batch_size, cfg.horizon, ds.obs_dim);
        let schedule = Schedule::cosine(cfg.k);
        let w = loss_weights(h, d, cfg.next_state_weight);
        let min_snr = cfg.min_snr_gamma > 0.0;
        let io = Io::new(ctx, (b, h, d), &w, min_snr, cfg.grad_accum)?;
        let snr = min_snr.then(|| SnrHost {
            per_step: schedule
                .min_snr_weights(cfg.min_snr_gamma as f64, cfg.predict != Prediction::Eps),
            rows: w,
        });
        let part = match cfg.grad_accum > 1 {
            true => Some(ParamSet::zeros(ctx, &specs, "grad_part.")?),
            false => None,
        };
        Ok(Trainer {
            ctx,
            cfg: cfg.clone(),
            seed,
            net,
            ema,
            schedule,
            windows,
            change,
            val,
            kept,
            step,
            io,
            snr,
            part,
            side: None,
        })
    }

    /// Runs every odd micro-batch of each step on `other` (a second lane), beside the even
    /// ones here; the model comes out the same bits. Does nothing with one micro-batch a step.
    pub fn beside(mut self, other: &'a GpuContext) -> Result<Trainer<'a>> {
        if self.cfg.grad_accum < 2 {
            return Ok(self);
        }
        let net = TemporalUnet::new(
            other,
            self.net.cfg.clone(),
            &self.net.params.read_all(self.ctx)?,
        )?;
        let (h, d) = (self.cfg.horizon, self.net.cfg.obs_dim);
        let w = loss_weights(h, d, self.cfg.next_state_weight);
        let dims = (self.cfg.batch_size, h, d);
        let io = Io::new(other, dims, &w, self.snr.is_some(), self.cfg.grad_accum)?;
        self.side = Some(Side::new(other, net, io));
        Ok(self)
    }

    fn load_state(
        ctx: &GpuContext,
        ucfg: &crate::nn::unet::UnetConfig,
        path: &Path,
    ) -> Result<(TemporalUnet, ParamSet, u64, Option<ValRow>)> {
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
            let moments = SetMoments::from_host(ctx, &net.params, &m, &v)?;
            net.set_moments(moments, step);
        }
        let kept = match f.meta("kept") {
            Ok(j) => Some(
                ValRow::from_meta(j)
                    .with_context(|| format!("{p}: metadata `kept` does not read: {j:?}"))?,
            ),
            Err(_) => None,
        };
        Ok((net, ema, step, kept))
    }

    /// How many contexts each step runs on.
    pub fn lanes(&self) -> usize {
        1 + self.side.is_some() as usize
    }

    /// Micro-batch `micro` of the current step, filled on the host.
    fn micro_rows(&self, ds: &Dataset, norm: &Normalizer, micro: usize) -> Rows {
        let cfg = &self.cfg;
        let mut rng = Stream::new(self.seed, &[0xD1FF, self.step, micro as u64]);
        let rows: Vec<(usize, usize, bool)> = (0..cfg.batch_size)
            .map(|_| {
                let w = rng.below(self.windows.len());
                let t = rng.below(cfg.k);
                (w, t, rng.uniform() >= cfg.cond_drop)
            })
            .collect();
        let first = (micro * cfg.batch_size) as u32;
        let mut out = self.fill_rows(ds, norm, &self.windows, &rows, first);
        out.snr = self.snr.as_ref().map(|s| {
            let ts: Vec<usize> = rows.iter().map(|r| r.1).collect();
            window_weights(&ts, &s.per_step, &s.rows)
        });
        out
    }

    /// `rows` (window of `windows`, timestep, whether the return is kept) as a micro-batch,
    /// request ids from `first`.
    fn fill_rows(
        &self,
        ds: &Dataset,
        norm: &Normalizer,
        windows: &Windows,
        rows: &[(usize, usize, bool)],
        first: u32,
    ) -> Rows {
        let cfg = &self.cfg;
        let hd = cfg.horizon * ds.obs_dim;
        let mut x0 = vec![0f32; rows.len() * hd];
        let (mut coef, mut t, mut ret, mut mask) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (r, &(w, tt, keep)) in rows.iter().enumerate() {
            windows.fill(ds, norm, w, &mut x0[r * hd..(r + 1) * hd]);
            if let Some(c) = &self.change {
                c.encode(&mut x0[r * hd..(r + 1) * hd]);
            }
            t.push(tt as u32);
            coef.push(self.schedule.sqrt_alphas_cumprod[tt] as f32);
            coef.push(self.schedule.sqrt_one_minus_alphas_cumprod[tt] as f32);
            ret.push(windows.returns[w]);
            mask.push(keep as u8 as f32);
        }
        let change = (cfg.predict == Prediction::Residual)
            .then(|| change_from_first_state(&x0, cfg.horizon, ds.obs_dim));
        Rows {
            x0,
            change,
            coef,
            t,
            returns: ret,
            mask,
            request: (0..rows.len() as u32).map(|r| r + first).collect(),
            snr: None,
        }
    }

    /// The EMA weights' mean denoising loss on the validation rows (the unconditional pass:
    /// what sampling at w 0 runs, and half of every guided step), the same rows and noise
    /// every time.
    pub fn val_loss(&mut self, ds: &Dataset, norm: &Normalizer) -> Result<f64> {
        let Some(val) = self.val.take() else {
            bail!("diffusion: no episodes are held out for validation");
        };
        std::mem::swap(&mut self.net.params, &mut self.ema);
        let r = self.val_loss_of(ds, norm, &val);
        std::mem::swap(&mut self.net.params, &mut self.ema);
        self.val = Some(val);
        r
    }

    fn val_loss_of(&mut self, ds: &Dataset, norm: &Normalizer, val: &Validation) -> Result<f64> {
        let ctx = self.ctx;
        let seed = fold_seed(crate::util::rng::derive(self.seed, &[VAL_NOISE]));
        let mut total = 0.0;
        let chunks = val.rows.chunks_exact(self.cfg.batch_size);
        let n = chunks.len();
        for (j, chunk) in chunks.enumerate() {
            let rows: Vec<_> = chunk.iter().map(|&(w, t)| (w, t, false)).collect();
            self.fill_rows(ds, norm, &val.windows, &rows, 0)
                .upload(ctx, &self.io)?;
            let mut batch = ctx.batch("diffusion validation");
            let lane = (ctx, &mut self.net, &self.io);
            let (y, target) = record_denoise(lane, &mut batch, (seed, j as u32), self.cfg.predict)?;
            let io = &self.io;
            loss::mse_forward(ctx, &mut batch, &y, &target, &io.weights, &io.loss[0])?;
            batch.run()?;
            total += ctx.read_f32(&io.loss[0])?[0] as f64;
        }
        Ok(total / n.max(1) as f64)
    }

    /// The EMA weights' plans from the validation states: (next-state error, persistence's),
    /// NaN without states.
    pub fn val_plans(&self, norm: &Normalizer) -> Result<(f64, f64)> {
        let Some(val) = self.val.as_ref().filter(|v| v.states > 0) else {
            return Ok((f64::NAN, f64::NAN));
        };
        let ctx = self.ctx;
        let net = TemporalUnet::new(ctx, self.net.cfg.clone(), &self.ema.read_all(ctx)?)?;
        let mut plans = crate::plan::sources::DiffusionSource {
            ctx,
            model: super::denoiser::UnetDenoiser::new(net),
            schedule: self.schedule.clone(),
            spec: self
                .cfg
                .sampler(crate::util::rng::derive(self.seed, &[VAL_NOISE, 1])),
            target_return: self.cfg.target_return,
            change: self.change.clone(),
            still_band: self.cfg.still_band,
            last: Default::default(),
            beside: Vec::new(),
        };
        super::validate::next_state_errors(&mut plans, norm, val, self.seed)
    }

    /// Both validation figures at the current step.
    pub fn validate(&mut self, ds: &Dataset, norm: &Normalizer) -> Result<ValRow> {
        let loss = self.val_loss(ds, norm)?;
        let (next_state, persistence) = self.val_plans(norm)?;
        Ok(ValRow {
            step: self.step,
            loss,
            next_state,
            persistence,
        })
    }

    /// One Adam step (all micro-batches); returns the mean loss.
    pub fn train_step(&mut self, ds: &Dataset, norm: &Normalizer) -> Result<f64> {
        self.step += 1;
        let ctx = self.ctx;
        let accum = self.cfg.grad_accum;
        let rows: Vec<Rows> = (0..accum).map(|m| self.micro_rows(ds, norm, m)).collect();
        let pass = Pass {
            seed: fold_seed(self.seed),
            step: self.step as u32,
            predict: self.cfg.predict,
            share: 1.0 / accum as f32,
        };
        let mut losses = vec![f32::NAN; accum];
        let Trainer {
            net,
            io,
            part,
            side,
            ..
        } = self;
        let two = side.is_some();
        let on_side = |m: usize| two && m % 2 == 1;
        let theirs: Vec<(usize, &Rows)> = (0..accum)
            .filter(|&m| on_side(m))
            .map(|m| (m, &rows[m]))
            .collect();
        std::thread::scope(|s| -> Result<()> {
            let (tx, rx) = mpsc::channel();
            let helper = side
                .as_mut()
                .map(|side| s.spawn(move || side.run(&theirs, pass, tx)));
            let mut lane0 = || -> Result<()> {
                for (m, r) in rows.iter().enumerate() {
                    let mut batch = ctx.batch("diffusion train");
                    match (m, part.as_mut()) {
                        (0, _) => {
                            r.upload(ctx, io)?;
                            record_micro((ctx, net, io), &mut batch, pass, m)?;
                        }
                        (_, None) => bail!("diffusion: micro-batch {m} has no spare gradients"),
                        // later micro-batches fill the spare set, then it is added in
                        (_, Some(part)) => {
                            if on_side(m) {
                                let done = rx.recv().map_err(|_| {
                                    anyhow::anyhow!("diffusion: the second lane stopped")
                                })?;
                                part.write_flats(ctx, &done.grads)?;
                                losses[m] = done.loss;
                            } else {
                                r.upload(ctx, io)?;
                                record_micro_into((ctx, net, io), part, &mut batch, pass, m)?;
                            }
                            net.grads.record_add(ctx, &mut batch, part)?;
                        }
                    }
                    batch.submit()?;
                }
                Ok(())
            };
            let mine = lane0();
            let theirs = match helper {
                Some(h) => h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)),
                None => Ok(()),
            };
            // the second lane's own error says more than the first lane's "stopped"
            theirs.and(mine)
        })?;
        let mut batch = ctx.batch("diffusion update");
        let opt = Adam {
            lr: self.cfg.learning_rate_at(self.net.step + 1),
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
            optim::ema_set(ctx, &mut batch, decay, &self.ema, &self.net.params)?;
        }
        batch.run()?;
        if let Some(side) = &self.side {
            self.net.params.copy_to(ctx, (side.ctx, &side.net.params))?;
        }
        let mut total = 0.0;
        for (m, l) in losses.iter().enumerate() {
            let loss = match self.side.is_some() && m % 2 == 1 {
                true => *l,
                false => ctx.read_f32(&self.io.loss[m])?[0],
            };
            total += loss as f64;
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
        let (m, v) = match self.net.moments() {
            Some(mo) => (mo.m.read_all(ctx)?, mo.v.read_all(ctx)?),
            None => (Vec::new(), Vec::new()),
        };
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
            if let (Some(m), Some(v)) = (m.get(i), v.get(i)) {
                outs.push(Out::F32(&names[i][2], shape.clone(), m));
                outs.push(Out::F32(&names[i][3], shape.clone(), v));
            }
        }
        let mut meta = meta_common(self);
        meta.insert("kind".into(), "diffusion_train_state".into());
        if let Some(k) = &self.kept {
            meta.insert("kept".into(), k.to_meta());
        }
        crate::util::safetensors::write(&paths.state(), &outs, meta)?;
        if self.cfg.select == Select::Last {
            self.write_model(paths, norm, &ema, None)?;
        }
        Ok(())
    }

    /// Writes `ema` as the model sampling loads (with the validation it was chosen on).
    fn write_model(
        &self,
        paths: &DiffusionPaths,
        norm: &Normalizer,
        ema: &[Vec<f32>],
        chosen: Option<&ValRow>,
    ) -> Result<()> {
        let specs = self.net.cfg.param_shapes();
        let names: Vec<String> = specs
            .iter()
            .map(|(n, _)| format!("{PARAM_PREFIX}{n}"))
            .collect();
        let model: Vec<Out> = specs
            .iter()
            .enumerate()
            .map(|(i, (_, s))| Out::F32(&names[i], s.clone(), &ema[i]))
            .collect();
        let mut meta = meta_common(self);
        meta.insert("kind".into(), "temporal_unet".into());
        if let Some(v) = chosen {
            meta.insert("step".into(), v.step.to_string());
            meta.insert("validation".into(), serde_json::to_string(v)?);
        }
        crate::util::safetensors::write(&paths.model(), &model, meta)?;
        norm.save(&paths.normalizer())
    }

    /// Validates, and with `select` keeps the EMA weights as the model when they beat the kept
    /// ones; returns the row and whether it was kept.
    fn validate_and_keep(
        &mut self,
        ds: &Dataset,
        norm: &Normalizer,
        paths: &DiffusionPaths,
    ) -> Result<(ValRow, bool)> {
        let row = self.validate(ds, norm)?;
        let select = self.cfg.select;
        let better = match (row.metric(select), self.kept.and_then(|k| k.metric(select))) {
            (None, _) => false,
            (Some(m), Some(best)) => m < best,
            (Some(m), None) => !m.is_nan(),
        };
        if better {
            self.kept = Some(row);
            let ema = self.ema.read_all(self.ctx)?;
            self.write_model(paths, norm, &ema, Some(&row))?;
        }
        Ok((row, better))
    }
}

/// `path`'s rows up to step `step` when resuming (its header and rows whose first column is a
/// step at most `step`), else `header` alone.
fn resumed_csv(path: &Path, step: u64, header: &str) -> String {
    match std::fs::read_to_string(path) {
        Ok(old) if step > 0 => old
            .lines()
            .filter(|l| {
                l.split(',')
                    .next()
                    .and_then(|s| s.parse::<u64>().ok())
                    .is_none_or(|s| s <= step)
            })
            .map(|l| format!("{l}\n"))
            .collect(),
        _ => format!("{header}\n"),
    }
}

/// Runs training to `cfg.steps`, logging, validating, checkpointing and honouring Ctrl-C.
/// `on_log` gets (step, loss, steps/s); `on_val` each validation row and whether it was kept.
pub fn run(
    trainer: &mut Trainer,
    ds: &Dataset,
    norm: &Normalizer,
    paths: &DiffusionPaths,
    mut on_log: impl FnMut(u64, f64, f64),
    mut on_val: impl FnMut(&ValRow, bool),
) -> Result<()> {
    std::fs::create_dir_all(&paths.dir)?;
    let mut csv = resumed_csv(&paths.loss_csv(), trainer.step, "step,loss,steps_per_s");
    let validating = trainer.val.is_some();
    let mut val_csv = resumed_csv(&paths.val_csv(), trainer.step, ValRow::CSV_HEADER);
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
        if validating && (s.is_multiple_of(trainer.cfg.val_every as u64) || s == total) {
            let (row, kept) = trainer.validate_and_keep(ds, norm, paths)?;
            val_csv += &row.csv(kept);
            on_val(&row, kept);
            // validation time is not training speed
            t0 = std::time::Instant::now();
        }
        let every = trainer.cfg.checkpoint_every as u64;
        let stop = INTERRUPTED.load(Ordering::SeqCst);
        if (every > 0 && s.is_multiple_of(every)) || s == total || stop {
            trainer.checkpoint(paths, norm)?;
            crate::util::fsx::write_atomic(&paths.loss_csv(), csv.as_bytes())?;
            if validating {
                crate::util::fsx::write_atomic(&paths.val_csv(), val_csv.as_bytes())?;
            }
        }
        if stop {
            bail!(
                "interrupted at step {s}: checkpoint written to {}; continue with --resume",
                paths.state().display()
            );
        }
    }
    if trainer.cfg.select != Select::Last && trainer.kept.is_none() {
        bail!(
            "diffusion: `select` {:?} kept no model: no validation gave a number to rank by (see {})",
            trainer.cfg.select,
            paths.val_csv().display()
        );
    }
    Ok(())
}

/// The loss weight of every plan value [H, D]: 0 for row 0 (the current state, given),
/// `next` for row 1, 1 after.
fn loss_weights(h: usize, d: usize, next: f32) -> Vec<f32> {
    (0..h * d)
        .map(|e| match e / d {
            0 => 0.0,
            1 => next,
            _ => 1.0,
        })
        .collect()
}

/// The loss weights [B, H, D] of windows drawn at steps `ts`: each window's row weights
/// [H, D] times its step's weight.
fn window_weights(ts: &[usize], per_step: &[f64], rows: &[f32]) -> Vec<f32> {
    ts.iter()
        .flat_map(|&t| rows.iter().map(move |r| r * per_step[t] as f32))
        .collect()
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
    fn loss_weights_give_row_0_nothing_and_row_1_its_own_weight() {
        assert_eq!(
            super::loss_weights(3, 2, 4.0),
            [0.0, 0.0, 4.0, 4.0, 1.0, 1.0]
        );
        assert_eq!(super::loss_weights(2, 1, 1.0), [0.0, 1.0]);
    }

    #[test]
    fn window_weights_scale_each_windows_rows_by_its_step() {
        let rows = [0.0, 0.0, 2.0, 2.0, 1.0, 1.0];
        let got = super::window_weights(&[2, 0], &[0.5, 1.0, 3.0], &rows);
        assert_eq!(
            got,
            [0.0, 0.0, 6.0, 6.0, 3.0, 3.0, 0.0, 0.0, 1.0, 1.0, 0.5, 0.5]
        );
    }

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
