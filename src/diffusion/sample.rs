//! Batched sampling: B plans for B current states in one call, the whole reverse chain recorded
//! into one GPU submission (every step is a U-Net forward and one update kernel, with no
//! readback until the end).

use super::schedule::{Schedule, StepCoefs};
use crate::gpu::{Batch, DType, GpuContext, Tensor};
use crate::nn::ops::ddpm::{self, Noise};
use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

/// The noise model's forward, as the sampler needs it.
pub trait Denoiser {
    /// Horizon H and state dimension D of the trajectories it takes.
    fn shape(&self) -> (usize, usize);
    /// Whether it takes a return condition (and so supports classifier-free guidance).
    fn conditional(&self) -> bool;
    /// Records out = model(x, t) for x [N, H, D] at diffusion index t (the same for all rows):
    /// eps, x0, or x0 - s0 for a model trained with `Prediction::X0` / `Residual` (the spec
    /// says which);
    /// `cond` = (returns [N, 1], keep-mask [N]) when conditional. Returns the tensor that will
    /// hold the output [N, H, D] (valid until the next call).
    fn encode_eps(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        x: &Tensor,
        t: u32,
        cond: Option<(&Tensor, &Tensor)>,
    ) -> Result<Tensor>;
    /// Records, once per sampling call, what the model computes from the step and condition
    /// alone, for every step of `ts` and `n` rows each (the U-Net's time and return
    /// embeddings); the call's `encode_eps` at those steps, with `n` rows and the same
    /// condition (`cond` = host returns [n] and keep-mask [n]), reuse it until `release`.
    /// The default keeps nothing.
    fn prepare(
        &mut self,
        _ctx: &GpuContext,
        _batch: &mut Batch,
        _ts: &[u32],
        _n: usize,
        _cond: Option<(&[f32], &[f32])>,
    ) -> Result<()> {
        Ok(())
    }
    /// Forgets what `prepare` recorded.
    fn release(&mut self) {}
}

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum SamplerKind {
    /// Ancestral DDPM over all K steps.
    Ddpm,
    /// Deterministic DDIM (eta = 0) over an evenly spaced subset of the K steps.
    Ddim,
}

/// What the network is trained to output.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Prediction {
    /// The noise eps (the Decision Diffuser's choice); x0 = (x_t - sqrt(1 - a_t) eps) / sqrt(a_t).
    #[default]
    Eps,
    /// The clean trajectory x0 directly (Diffuser's locomotion choice). Few-step chains need
    /// it: x0 recovered from eps at high noise divides eps's error by sqrt(a_t) ~ 0.
    X0,
    /// The plan's change from the current state, x0 - s0 at every plan step (x0 = s0 + out).
    /// A model that outputs zeros plans "nothing moves", so training starts from that guess
    /// instead of having to carry s0 through the U-Net (docs/stages.md, "Diffusion planner").
    Residual,
    /// The plan in change space (`super::change`): row k >= 1 is its change from s0 divided
    /// per feature by that change's RMS over the training data; the model outputs that plan
    /// (x0 in change space) and the sampler decodes it. Near rows' small changes are then as
    /// large against the noise as far rows'.
    Change,
}

impl StepCoefs {
    /// The coefficients for a model predicting `p`. The update kernel forms
    /// x0 = sqrt_recip_ac * x_t - sqrt_recipm1_ac * out; for an x0 model that must be `out`
    /// itself, so (0, -1) turn the same kernel into x0 = out.
    pub fn for_prediction(self, p: Prediction) -> StepCoefs {
        match p {
            Prediction::Eps => self,
            Prediction::X0 | Prediction::Residual | Prediction::Change => StepCoefs {
                sqrt_recip_ac: 0.0,
                sqrt_recipm1_ac: -1.0,
                ..self
            },
        }
    }
}

/// How plans are drawn.
#[derive(Clone, Debug, PartialEq)]
pub struct SamplerSpec {
    pub kind: SamplerKind,
    /// What the model outputs (eps or x0).
    pub prediction: Prediction,
    /// DDIM steps (ignored for DDPM).
    pub ddim_steps: usize,
    /// Classifier-free guidance weight w; None or 0 runs the unconditional model only.
    pub guidance: Option<f32>,
    /// Multiplies the initial and per-step noise (0.5 in the reference code).
    pub noise_scale: f32,
    pub seed: u64,
}

/// What one call did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SampleStats {
    /// U-Net forwards over the batch (the CFG pair runs as one forward of 2B rows).
    pub nfe: usize,
    /// Forward passes counted per condition (2 per step with CFG).
    pub passes: usize,
}

/// The (t, coefficients, noise on?) of each reverse step, in order.
pub fn steps(schedule: &Schedule, spec: &SamplerSpec) -> Vec<(usize, StepCoefs, bool)> {
    let k = schedule.k;
    match spec.kind {
        SamplerKind::Ddpm => (0..k).rev().map(|t| (t, schedule.step(t), t > 0)).collect(),
        SamplerKind::Ddim => {
            let s = spec.ddim_steps.clamp(1, k);
            // Evenly spaced from K-1 down to 0, inclusive.
            let ts: Vec<usize> = (0..s)
                .map(|i| {
                    if s == 1 {
                        k - 1
                    } else {
                        (i * (k - 1)) / (s - 1)
                    }
                })
                .collect();
            (0..s)
                .rev()
                .map(|i| {
                    let prev = if i == 0 { None } else { Some(ts[i - 1]) };
                    (ts[i], schedule.ddim_step(ts[i], prev), false)
                })
                .collect()
        }
    }
}

/// A chain that starts from given plans instead of noise: `plans` [B, H, D] (normalised)
/// noised to diffusion step `steps` (x = sqrt(a) plan + sqrt(1 - a) scale z with a the
/// cumulative alpha of index `steps` - 1, z the counter noise of step K), then denoised
/// through the last `steps` reverse steps. `steps` = K starts from scale z alone, the cold
/// chain's start, so it draws the cold plan bit for bit.
#[derive(Clone, Copy, Debug)]
pub struct WarmStart<'a> {
    pub plans: &'a [f32],
    pub steps: usize,
}

impl WarmStart<'_> {
    /// Named errors for a warm start the sampler cannot run on [B, H, D] plans.
    fn check(&self, schedule: &Schedule, spec: &SamplerSpec, [b, h, d]: [usize; 3]) -> Result<()> {
        if spec.kind != SamplerKind::Ddpm {
            bail!("sample: warm starts need the DDPM sampler (diffusion.sampler = \"ddpm\")");
        }
        if self.steps == 0 || self.steps > schedule.k {
            bail!(
                "sample: a warm start of {} steps, expected 1 to K = {}",
                self.steps,
                schedule.k
            );
        }
        if self.plans.len() != b * h * d {
            bail!(
                "sample: warm-start plans hold {} values, expected [{b}, {h}, {d}]",
                self.plans.len()
            );
        }
        Ok(())
    }

    /// Records x := the plans (first rows replaced by `s0`) noised to step `steps`, and
    /// returns the tensors the batch reads, to be kept until it has run.
    fn record(
        &self,
        ctx: &GpuContext,
        batch: &mut Batch,
        (s0, req, noise): (&[f32], &Tensor, Noise),
        (schedule, spec): (&Schedule, &SamplerSpec),
        x: &Tensor,
    ) -> Result<Vec<Tensor>> {
        let (b, row) = (req.shape[0], x.shape[1] * x.shape[2]);
        let d = s0.len() / b;
        let mut start = self.plans.to_vec();
        for (r, s) in start.chunks_mut(row).zip(s0.chunks(d)) {
            r[..d].copy_from_slice(s);
        }
        let (ca, cz) = self.coefs(schedule, spec.noise_scale);
        let coef: Vec<f32> = (0..b).flat_map(|_| [ca, cz]).collect();
        let x0 = ctx.upload_f32("warm.start", &x.shape, &start)?;
        let coef = ctx.upload_f32("warm.coef", &[b, 2], &coef)?;
        let z = ctx.zeros("warm.noise", &x.shape, DType::F32)?;
        ddpm::q_sample(ctx, batch, &x0, &coef, req, noise, (&z, x))?;
        Ok(vec![x0, coef, z])
    }

    /// The (plan, noise) coefficients of the re-noising, noise scale included.
    pub fn coefs(&self, schedule: &Schedule, noise_scale: f32) -> (f32, f32) {
        if self.steps >= schedule.k {
            return (0.0, noise_scale);
        }
        let a = schedule.alphas_cumprod[self.steps - 1];
        (a.sqrt() as f32, noise_scale * (1.0 - a).sqrt() as f32)
    }
}

/// Draws one plan per row of `s0` ([B, D], normalised). `requests` [B] key each row's noise;
/// `returns` [B] are the target returns when guidance is on (w != 0). Returns [B, H, D].
pub fn sample(
    ctx: &GpuContext,
    model: &mut dyn Denoiser,
    schedule: &Schedule,
    spec: &SamplerSpec,
    s0: &[f32],
    requests: &[u32],
    returns: Option<&[f32]>,
) -> Result<(Vec<f32>, SampleStats)> {
    sample_from(ctx, model, (schedule, spec), s0, requests, returns, None)
}

/// `sample`, or with `warm` a chain that starts from the given plans (`WarmStart`).
pub fn sample_from(
    ctx: &GpuContext,
    model: &mut dyn Denoiser,
    (schedule, spec): (&Schedule, &SamplerSpec),
    s0: &[f32],
    requests: &[u32],
    returns: Option<&[f32]>,
    warm: Option<WarmStart>,
) -> Result<(Vec<f32>, SampleStats)> {
    let (h, d) = model.shape();
    let b = requests.len();
    if b == 0 || s0.len() != b * d {
        bail!(
            "sample: {} state values for {b} requests of dimension {d}",
            s0.len()
        );
    }
    if let Some(w) = &warm {
        w.check(schedule, spec, [b, h, d])?;
    }
    // At w = 0 guidance keeps only the unconditional half (eu + 0 (ec - eu) = eu), so that half
    // runs alone: b rows with the return masked out, the same plans at half the cost.
    let conditional = model.conditional();
    let cfg = spec.guidance.filter(|&w| conditional && w != 0.0);
    if cfg.is_some() && returns.is_none() {
        bail!("sample: a conditional model with guidance needs one target return per request");
    }
    if let Some(r) = returns.filter(|r| r.len() != b) {
        bail!("sample: {} returns for {b} requests", r.len());
    }
    let seed = crate::diffusion::noise::fold_seed(spec.seed);
    let x = ctx.zeros("plan", &[b, h, d], DType::F32)?;
    let s0_t = ctx.upload_f32("s0", &[b, d], s0)?;
    let req = ctx.upload_u32("requests", &[b], requests)?;
    // With guidance the model sees [x; x] with the return kept in the first half only.
    // Without it a conditional model still takes returns, all masked.
    let cond_host = match (cfg, returns) {
        (Some(_), Some(r)) => {
            let mask: Vec<f32> = (0..2 * b).map(|i| (i < b) as u8 as f32).collect();
            Some(([r, r].concat(), mask))
        }
        _ if conditional => Some((returns.map_or(vec![0.0; b], <[f32]>::to_vec), vec![0.0; b])),
        _ => None,
    };
    let rows = if cfg.is_some() { 2 * b } else { b };
    let cond_up = match &cond_host {
        Some((r, mask)) => Some((
            ctx.upload_f32("returns.cfg", &[rows, 1], r)?,
            ctx.upload_f32("cfg_mask", &[rows], mask)?,
        )),
        None => None,
    };
    let cond_t = cond_up.as_ref().map(|(r, m)| (r, m));
    let x2 = match cfg {
        Some(_) => Some(ctx.zeros("plan2", &[2 * b, h, d], DType::F32)?),
        None => None,
    };
    let mut batch = ctx.batch("sample");
    let k = schedule.k as u32;
    let init_noise = Noise::Counter { seed, step: k };
    // Held until the batch has run.
    let warm_tensors = match &warm {
        None => {
            ddpm::init(
                ctx,
                &mut batch,
                &x,
                &s0_t,
                &req,
                init_noise,
                spec.noise_scale,
            )?;
            Vec::new()
        }
        Some(w) => w.record(
            ctx,
            &mut batch,
            (s0, &req, init_noise),
            (schedule, spec),
            &x,
        )?,
    };
    let mut plan = steps(schedule, spec);
    if let Some(w) = &warm {
        plan.retain(|&(t, _, _)| t < w.steps);
    }
    let ts: Vec<u32> = plan.iter().map(|s| s.0 as u32).collect();
    let cond = cond_host.as_ref().map(|(r, m)| (&r[..], &m[..]));
    model.prepare(ctx, &mut batch, &ts, rows, cond)?;
    for &(t, coefs, noisy) in &plan {
        let input = match &x2 {
            Some(x2) => {
                ddpm::fan_out(ctx, &mut batch, &x, x2)?;
                x2
            }
            None => &x,
        };
        let eps = model.encode_eps(ctx, &mut batch, input, t as u32, cond_t)?;
        let noise = if noisy {
            Noise::Counter {
                seed,
                step: t as u32,
            }
        } else {
            Noise::None
        };
        let st = ddpm::Step {
            coefs,
            guidance: cfg,
            noise,
            noise_scale: spec.noise_scale,
            prediction: spec.prediction,
        };
        ddpm::step(ctx, &mut batch, &x, &eps, &s0_t, &req, &st)?;
    }
    let ran = batch.run();
    model.release();
    ran?;
    drop(warm_tensors);
    let out = ctx.read_f32(&x)?;
    let passes = if cfg.is_some() { 2 } else { 1 };
    Ok((
        out,
        SampleStats {
            nfe: plan.len(),
            passes: plan.len() * passes,
        },
    ))
}

/// One share of a split sampling call: a context and the model's copy on it.
pub type Part<'c, 'm> = (&'c GpuContext, &'m mut (dyn Denoiser + Send));

/// `sample_from` with the rows cut into contiguous shares, one per part, drawn at once (the
/// first share on this thread, each other on its own). Every row's noise is keyed by its
/// request, so a row's plan is the one a single call draws wherever the model's forward gives
/// a row the same values in any batch (tested in tests/planners.rs). A software adapter runs
/// one call on about one core (docs/kernels.md, "Lanes"); shares on two contexts fill two.
pub fn sample_split(
    parts: &mut [Part],
    how: (&Schedule, &SamplerSpec),
    s0: &[f32],
    requests: &[u32],
    returns: Option<&[f32]>,
    warm: Option<WarmStart>,
) -> Result<(Vec<f32>, SampleStats)> {
    let b = requests.len();
    let share = b.div_ceil(parts.len().max(1)).max(1);
    if parts.len() < 2 || b < 2 {
        let Some((ctx, model)) = parts.first_mut() else {
            bail!("sample: no context to draw on");
        };
        return sample_from(ctx, &mut **model, how, s0, requests, returns, warm);
    }
    let whole = |n: usize| n.is_multiple_of(b);
    if !whole(s0.len()) || returns.is_some_and(|r| r.len() != b) {
        bail!(
            "sample: {} state values and {} returns for {b} requests",
            s0.len(),
            returns.map_or(0, <[f32]>::len)
        );
    }
    if let Some(w) = warm.filter(|w| !whole(w.plans.len())) {
        bail!(
            "sample: {} warm-start values for {b} requests",
            w.plans.len()
        );
    }
    let (d, hd) = (s0.len() / b, warm.map_or(0, |w| w.plans.len() / b));
    // Share i's states, requests, returns and warm-start plans.
    let share_of = |i: usize| {
        let r = i * share..((i + 1) * share).min(b);
        let w = warm.map(|w| WarmStart {
            plans: &w.plans[r.start * hd..r.end * hd],
            steps: w.steps,
        });
        let ret = returns.map(|x| &x[r.clone()]);
        (&s0[r.start * d..r.end * d], &requests[r], ret, w)
    };
    let drawn = std::thread::scope(|scope| {
        let (head, tail) = parts.split_at_mut(1);
        let others: Vec<_> = tail
            .iter_mut()
            .zip(1..)
            .take_while(|(_, i)| i * share < b)
            .map(|((ctx, model), i)| {
                let (s, q, ret, w) = share_of(i);
                scope.spawn(move || sample_from(ctx, &mut **model, how, s, q, ret, w))
            })
            .collect();
        let (ctx, model) = &mut head[0];
        let (s, q, ret, w) = share_of(0);
        let mut all = vec![sample_from(ctx, &mut **model, how, s, q, ret, w)];
        for h in others {
            all.push(h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)));
        }
        all
    });
    let mut plans = Vec::with_capacity(b * hd.max(d));
    let mut stats = SampleStats::default();
    for part in drawn {
        let (p, st) = part?;
        plans.extend(p);
        stats = st;
    }
    Ok((plans, stats))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ddim_step_moves_a_noised_sample_along_its_own_noise() {
        // With the true eps, DDIM (eta = 0) maps sqrt(a_t) x0 + sqrt(1-a_t) eps to
        // sqrt(a_p) x0 + sqrt(1-a_p) eps.
        let s = Schedule::cosine(100);
        let (x0, e) = (0.3f64, -1.1f64);
        for (t, p) in [(99, Some(80)), (50, Some(49)), (10, None)] {
            let c = s.ddim_step(t, p);
            let ac = s.alphas_cumprod[t];
            let xt = ac.sqrt() * x0 + (1.0 - ac).sqrt() * e;
            let x0_hat = c.sqrt_recip_ac as f64 * xt - c.sqrt_recipm1_ac as f64 * e;
            let got = c.c1 as f64 * x0_hat + c.c2 as f64 * xt;
            let ap = p.map_or(1.0, |p| s.alphas_cumprod[p]);
            let want = ap.sqrt() * x0 + (1.0 - ap).sqrt() * e;
            assert!((got - want).abs() < 1e-5, "t {t}: {got} vs {want}");
        }
    }

    #[test]
    fn an_x0_model_given_the_true_x0_steps_like_an_eps_model_given_the_true_eps() {
        let s = Schedule::cosine(10);
        let (x0, e) = (0.3f64, -1.1f64);
        for t in [9, 5, 0] {
            let ac = s.alphas_cumprod[t];
            let xt = (ac.sqrt() * x0 + (1.0 - ac).sqrt() * e) as f32;
            // the kernel's update, clamp aside
            let update = |c: StepCoefs, out: f32| {
                let x0_hat = c.sqrt_recip_ac * xt - c.sqrt_recipm1_ac * out;
                c.c1 * x0_hat + c.c2 * xt
            };
            let c = s.step(t);
            let by_eps = update(c.for_prediction(Prediction::Eps), e as f32);
            let by_x0 = update(c.for_prediction(Prediction::X0), x0 as f32);
            assert!((by_eps - by_x0).abs() < 1e-4, "t {t}: {by_eps} vs {by_x0}");
            assert_eq!(c.for_prediction(Prediction::Eps), c);
        }
    }

    #[test]
    fn ddim_visits_evenly_spaced_steps_down_to_zero() {
        let s = Schedule::cosine(100);
        let spec = SamplerSpec {
            kind: SamplerKind::Ddim,
            prediction: Prediction::Eps,
            ddim_steps: 5,
            guidance: None,
            noise_scale: 0.5,
            seed: 0,
        };
        let ts: Vec<usize> = steps(&s, &spec).iter().map(|(t, _, _)| *t).collect();
        assert_eq!(ts, vec![99, 74, 49, 24, 0]);
    }
}
