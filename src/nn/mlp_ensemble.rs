//! The action-model ensemble: M MLPs `2*obs -> h -> h -> classes` with ReLU on
//! `concat(s, s_next)`, evaluated and trained with every member in the same dispatches (the
//! weights carry a leading member axis).
//!
//! Parameters are named as in the `invdyn` fixture: `lin{j}.weight [M, out, in]`,
//! `lin{j}.bias [M, out]`, member m at index m. Checkpoints are safetensors with those names and
//! the metadata `kind = action_ensemble`, `M`, `obs_dim`, `hidden`, `n_out`.

use crate::gpu::{Batch, DType, GpuContext, Tensor};
use crate::nn::ops::ensemble::{self, GateRow, Stats};
use crate::nn::ops::linear::{self, Grads};
use crate::nn::ops::optim::{self, Adam, Moments};
use crate::nn::ops::{activation, softmax_ce};
use crate::util::safetensors::{self, StFile};
use anyhow::{Context, Result, bail};
use rand::RngExt;
use std::collections::HashMap;
use std::path::Path;

/// Number of linear layers per member.
const LAYERS: usize = 3;

/// Sizes of the ensemble.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    pub members: usize,
    pub obs: usize,
    pub hidden: usize,
    pub classes: usize,
}

impl Shape {
    /// (out, in) of layer j.
    fn layer(&self, j: usize) -> (usize, usize) {
        match j {
            0 => (self.hidden, 2 * self.obs),
            1 => (self.hidden, self.hidden),
            _ => (self.classes, self.hidden),
        }
    }

    /// Parameter names and shapes in checkpoint order: lin0.weight, lin0.bias, lin1.weight, ...
    pub fn params(&self) -> Vec<(String, Vec<usize>)> {
        (0..LAYERS)
            .flat_map(|j| {
                let (o, i) = self.layer(j);
                [
                    (format!("lin{j}.weight"), vec![self.members, o, i]),
                    (format!("lin{j}.bias"), vec![self.members, o]),
                ]
            })
            .collect()
    }

    fn check(&self) -> Result<()> {
        if self.members == 0 || self.obs == 0 || self.hidden == 0 || self.classes == 0 {
            bail!("action ensemble {self:?}: every size must be positive");
        }
        Ok(())
    }
}

/// Activations and gradients for one batch size N.
pub struct Workspace {
    pub n: usize,
    /// Pre-activations and activations of the hidden layers, `[M, N, h]`.
    z: [Tensor; 2],
    h: [Tensor; 2],
    /// `[M, N, classes]`.
    pub logits: Tensor,
    pub probs: Tensor,
    pub stats: Stats,
    /// Per-row CE `[M, N]` and the per-member masked mean `[M]`.
    pub ce: Tensor,
    pub loss: Tensor,
    /// 1 / sum(mask), `[1]`.
    norm: Tensor,
    /// Ones `[M]`: the loss being differentiated is sum_m loss[m].
    gloss: Tensor,
    dlogits: Tensor,
    /// Gradients wrt the hidden activations and pre-activations.
    dh: [Tensor; 2],
    dz: [Tensor; 2],
}

impl Workspace {
    fn new(ctx: &GpuContext, s: &Shape, n: usize) -> Result<Workspace> {
        let f = |name: &str, shape: &[usize]| ctx.zeros(name, shape, DType::F32);
        let hid = [s.members, n, s.hidden];
        let out = [s.members, n, s.classes];
        Ok(Workspace {
            n,
            z: [f("ens.z0", &hid)?, f("ens.z1", &hid)?],
            h: [f("ens.h0", &hid)?, f("ens.h1", &hid)?],
            logits: f("ens.logits", &out)?,
            probs: f("ens.probs", &out)?,
            stats: Stats::new(ctx, n, s.classes)?,
            ce: f("ens.ce", &[s.members, n])?,
            loss: f("ens.loss", &[s.members])?,
            norm: f("ens.norm", &[1])?,
            gloss: ctx.upload_f32("ens.gloss", &[s.members], &vec![1.0; s.members])?,
            dlogits: f("ens.dlogits", &out)?,
            dh: [f("ens.dh0", &hid)?, f("ens.dh1", &hid)?],
            dz: [f("ens.dz0", &hid)?, f("ens.dz1", &hid)?],
        })
    }
}

/// What an evaluation reads back to the host.
#[derive(Clone, Debug)]
pub struct Eval {
    /// `[M, N, classes]` flattened.
    pub logits: Vec<f32>,
    pub probs: Vec<f32>,
    /// `[N, classes]`.
    pub p_mean: Vec<f32>,
    pub entropy: Vec<f32>,
    pub aleatoric: Vec<f32>,
    pub epistemic: Vec<f32>,
    pub action: Vec<u32>,
}

/// The ensemble: parameters, gradients and Adam state on the device.
pub struct MlpEnsemble {
    pub shape: Shape,
    /// In [`Shape::params`] order.
    pub params: Vec<Tensor>,
    pub grads: Vec<Tensor>,
    moments: Vec<Moments>,
    pub adam: Adam,
    /// Adam steps taken.
    pub step: u64,
    work: Option<Workspace>,
}

/// `[N, 2*obs]` rows `concat(s[n], s_next[n])` from two `[N, obs]` host arrays.
pub fn pair_rows(s: &[f32], s_next: &[f32], obs: usize) -> Result<Vec<f32>> {
    if obs == 0 || s.len() != s_next.len() || !s.len().is_multiple_of(obs) {
        bail!(
            "state pairs: {} and {} values do not form [N, {obs}] arrays",
            s.len(),
            s_next.len()
        );
    }
    Ok(s.chunks(obs)
        .zip(s_next.chunks(obs))
        .flat_map(|(a, b)| a.iter().chain(b).copied())
        .collect())
}

impl MlpEnsemble {
    /// Builds the ensemble from host parameter values in [`Shape::params`] order.
    pub fn from_host(ctx: &GpuContext, shape: Shape, values: &[Vec<f32>]) -> Result<Self> {
        shape.check()?;
        let specs = shape.params();
        if values.len() != specs.len() {
            bail!(
                "action ensemble: {} parameter tensors given, {} expected",
                values.len(),
                specs.len()
            );
        }
        let mut params = Vec::new();
        let mut grads = Vec::new();
        let mut moments = Vec::new();
        for ((name, dims), v) in specs.iter().zip(values) {
            let p = ctx.upload_f32(name, dims, v)?;
            grads.push(ctx.zeros(&format!("grad.{name}"), dims, DType::F32)?);
            moments.push(Moments::zeros(ctx, &p)?);
            params.push(p);
        }
        Ok(MlpEnsemble {
            shape,
            params,
            grads,
            moments,
            adam: Adam::default(),
            step: 0,
            work: None,
        })
    }

    /// A fresh ensemble initialised as PyTorch's `nn.Linear` does (weights and biases uniform
    /// in +-1/sqrt(fan_in)), each member from its own random stream of `seed`.
    pub fn new(ctx: &GpuContext, shape: Shape, seed: u64) -> Result<Self> {
        shape.check()?;
        let mut values: Vec<Vec<f32>> = shape
            .params()
            .iter()
            .map(|(_, d)| vec![0.0; d.iter().product()])
            .collect();
        for m in 0..shape.members {
            let mut rng = rand_pcg::Pcg64::new(seed as u128, 0xa5a5 + m as u128);
            for (j, pair) in values.chunks_mut(2).enumerate() {
                let (o, i) = shape.layer(j);
                let bound = 1.0 / (i as f32).sqrt();
                let per = [o * i, o];
                for (t, per) in pair.iter_mut().zip(per) {
                    for v in &mut t[m * per..(m + 1) * per] {
                        *v = rng.random_range(-bound..bound);
                    }
                }
            }
        }
        Self::from_host(ctx, shape, &values)
    }

    /// Loads a checkpoint written by [`save`](Self::save), or a fixture whose names carry a
    /// `param.` prefix. Sizes come from the tensors; every shape is checked.
    pub fn load(ctx: &GpuContext, path: &Path) -> Result<Self> {
        let f = StFile::open(path)?;
        let prefix = if f.contains("lin0.weight") {
            ""
        } else {
            "param."
        };
        let w0 = f.shape(&format!("{prefix}lin0.weight"))?;
        let w2 = f.shape(&format!("{prefix}lin2.weight"))?;
        let (&[members, hidden, two_obs], &[_, classes, _]) = (&w0[..], &w2[..]) else {
            bail!(
                "{}: lin0.weight {w0:?} / lin2.weight {w2:?} are not [M, out, in]",
                path.display()
            );
        };
        if two_obs % 2 != 0 {
            bail!(
                "{}: lin0.weight {w0:?} has an odd input width, expected 2 * obs",
                path.display()
            );
        }
        let shape = Shape {
            members,
            obs: two_obs / 2,
            hidden,
            classes,
        };
        let values = shape
            .params()
            .iter()
            .map(|(name, dims)| f.f32_shaped(&format!("{prefix}{name}"), dims))
            .collect::<Result<Vec<_>>>()?;
        Self::from_host(ctx, shape, &values).with_context(|| format!("loading {}", path.display()))
    }

    /// Writes the parameters (not the optimiser state) to `path` atomically.
    pub fn save(&self, ctx: &GpuContext, path: &Path) -> Result<()> {
        let specs = self.shape.params();
        let values = self
            .params
            .iter()
            .map(|p| ctx.read_f32(p))
            .collect::<Result<Vec<_>>>()?;
        let outs: Vec<safetensors::Out> = specs
            .iter()
            .zip(&values)
            .map(|((name, dims), v)| safetensors::Out::F32(name, dims.clone(), v))
            .collect();
        let s = &self.shape;
        let meta = HashMap::from([
            ("kind".to_string(), "action_ensemble".to_string()),
            ("M".to_string(), s.members.to_string()),
            ("obs_dim".to_string(), s.obs.to_string()),
            ("hidden".to_string(), s.hidden.to_string()),
            ("n_out".to_string(), s.classes.to_string()),
            ("adam_steps".to_string(), self.step.to_string()),
        ]);
        safetensors::write(path, &outs, meta)
    }

    /// The workspace for `n` rows, allocated when the batch size changes.
    pub fn workspace(&mut self, ctx: &GpuContext, n: usize) -> Result<&Workspace> {
        if self.work.as_ref().map(|w| w.n) != Some(n) {
            self.work = Some(Workspace::new(ctx, &self.shape, n)?);
        }
        Ok(self.work.as_ref().expect("just set"))
    }

    /// N of `x`: `[N, 2 obs]` (one input for every member) or `[M, N, 2 obs]` (each member its
    /// own rows, as in training on per-member minibatches).
    fn checked_rows(&self, x: &Tensor) -> Result<usize> {
        let w = 2 * self.shape.obs;
        match x.shape[..] {
            [n, c] if c == w => Ok(n),
            [m, n, c] if c == w && m == self.shape.members => Ok(n),
            _ => bail!(
                "tensor `{}` has shape {:?}, expected [N, {w}] or [{}, N, {w}] (concat of s and s_next)",
                x.name,
                x.shape,
                self.shape.members
            ),
        }
    }

    /// Records the forward pass of every member on `x` `[N, 2*obs]`: logits, probabilities and
    /// the ensemble statistics, left in the workspace.
    pub fn record_forward(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        x: &Tensor,
    ) -> Result<()> {
        let n = self.checked_rows(x)?;
        self.workspace(ctx, n)?;
        let w = self.work.as_ref().expect("allocated");
        let p = &self.params;
        linear::forward(ctx, batch, x, &p[0], Some(&p[1]), &w.z[0])?;
        activation::relu(ctx, batch, &w.z[0], &w.h[0])?;
        linear::forward(ctx, batch, &w.h[0], &p[2], Some(&p[3]), &w.z[1])?;
        activation::relu(ctx, batch, &w.z[1], &w.h[1])?;
        linear::forward(ctx, batch, &w.h[1], &p[4], Some(&p[5]), &w.logits)?;
        softmax_ce::softmax(ctx, batch, &w.logits, &w.probs)?;
        ensemble::stats(ctx, batch, &w.probs, &w.stats)
    }

    /// Records the per-member masked CE loss (`labels` U32 `[N]`, or `[M N]` with `x`
    /// `[M, N, 2 obs]`; `mask` `[N]`) and the
    /// gradients of sum_m loss[m] into `grads`; [`record_forward`](Self::record_forward) on
    /// the same `x` must come first.
    pub fn record_backward(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        x: &Tensor,
        labels: &Tensor,
        mask: &Tensor,
    ) -> Result<()> {
        let n = self.checked_rows(x)?;
        let Some(w) = self.work.as_ref().filter(|w| w.n == n) else {
            bail!("action ensemble: backward on {n} rows without a forward pass on them");
        };
        let (p, g) = (&self.params, &self.grads);
        let targets = softmax_ce::Targets {
            labels,
            weights: mask,
            norm: &w.norm,
        };
        softmax_ce::mask_norm(ctx, batch, mask, &w.norm)?;
        softmax_ce::ce_loss(ctx, batch, &w.logits, targets, &w.ce, &w.loss)?;
        softmax_ce::ce_backward(ctx, batch, &w.logits, targets, &w.gloss, &w.dlogits)?;
        // Layer 2, then the hidden layers back to the (shared) input, whose gradient is unused.
        let layer = |j: usize, input: &Tensor, dy: &Tensor, dx: Option<&Tensor>, b: &mut Batch| {
            let gr = Grads {
                dx,
                dw: Some(&g[2 * j]),
                db: Some(&g[2 * j + 1]),
                accumulate: false,
            };
            linear::backward(ctx, b, input, &p[2 * j], dy, &gr)
        };
        layer(2, &w.h[1], &w.dlogits, Some(&w.dh[1]), batch)?;
        activation::relu_backward(ctx, batch, &w.h[1], &w.dh[1], &w.dz[1])?;
        layer(1, &w.h[0], &w.dz[1], Some(&w.dh[0]), batch)?;
        activation::relu_backward(ctx, batch, &w.h[0], &w.dh[0], &w.dz[0])?;
        layer(0, x, &w.dz[0], None, batch)
    }

    /// Records one Adam step on every parameter from `grads`.
    pub fn record_adam(&mut self, ctx: &GpuContext, batch: &mut Batch) -> Result<()> {
        self.step += 1;
        for ((p, g), m) in self.params.iter().zip(&self.grads).zip(&self.moments) {
            optim::adam(ctx, batch, &self.adam, self.step, p, g, m)?;
        }
        Ok(())
    }

    /// One training step (forward, loss, backward, Adam) submitted without waiting.
    pub fn train_step(
        &mut self,
        ctx: &GpuContext,
        x: &Tensor,
        labels: &Tensor,
        mask: &Tensor,
    ) -> Result<()> {
        let mut batch = ctx.batch("ensemble train step");
        self.record_forward(ctx, &mut batch, x)?;
        self.record_backward(ctx, &mut batch, x, labels, mask)?;
        self.record_adam(ctx, &mut batch)?;
        batch.submit()?;
        Ok(())
    }

    /// The per-member losses of the last recorded loss, `[M]`.
    pub fn read_loss(&self, ctx: &GpuContext) -> Result<Vec<f32>> {
        match &self.work {
            Some(w) => ctx.read_f32(&w.loss),
            None => bail!("action ensemble: no loss computed yet"),
        }
    }

    /// Runs the forward pass on `x` and reads back only what the replanning gate needs, in one
    /// transfer: per row the action (argmax of the mean), entropy, aleatoric and epistemic parts.
    pub fn predict(&mut self, ctx: &GpuContext, x: &Tensor) -> Result<Vec<GateRow>> {
        let mut batch = ctx.batch("ensemble predict");
        self.record_forward(ctx, &mut batch, x)?;
        batch.run()?;
        let w = self.work.as_ref().expect("allocated by the forward pass");
        Ok(GateRow::decode(&ctx.read_f32(&w.stats.gate)?))
    }

    /// Runs the forward pass on `x` and reads everything back.
    pub fn evaluate(&mut self, ctx: &GpuContext, x: &Tensor) -> Result<Eval> {
        let mut batch = ctx.batch("ensemble evaluate");
        self.record_forward(ctx, &mut batch, x)?;
        batch.run()?;
        let w = self.work.as_ref().expect("allocated by the forward pass");
        let s = &w.stats;
        Ok(Eval {
            logits: ctx.read_f32(&w.logits)?,
            probs: ctx.read_f32(&w.probs)?,
            p_mean: ctx.read_f32(&s.p_mean)?,
            entropy: ctx.read_f32(&s.entropy)?,
            aleatoric: ctx.read_f32(&s.aleatoric)?,
            epistemic: ctx.read_f32(&s.epistemic)?,
            action: ctx.read_u32(&s.action)?,
        })
    }
}
