//! The Decision Diffuser's TemporalUnet on our kernels: forward and full backward, every
//! dispatch recorded into one caller-owned `Batch` (nothing is read back inside), parameters and
//! gradients in per-tensor buffers named as in kernels-test/fixtures/README.md.
//!
//! Activations live in a workspace of named tensors, allocated on first use for a batch size
//! and reused by later passes; `record_backward` uses the activations of the last
//! `record_forward`, so record them in that order with the same inputs.

mod backward;
pub mod config;
mod forward;
mod names;

pub use config::{GROUPS, KERNEL, Res, UnetConfig};

use crate::gpu::{Batch, GpuContext, Tensor};
use crate::nn::checkpoint::{self, ParamSet};
use crate::nn::ops::embed;
use crate::nn::ops::optim::{self, Adam, SetMoments};
use crate::util::safetensors::StFile;
use anyhow::{Result, anyhow};
use std::collections::{HashMap, HashSet};
use std::path::Path;

/// Inputs of one pass. `t` is U32 [B] (diffusion step), `x` [B, H, obs], `returns` [B, 1]
/// (conditioned models only) and `mask` [B] (the CFG keep-mask; None keeps every row,
/// all zeros is the unconditional pass).
#[derive(Clone, Copy)]
pub struct Inputs<'a> {
    pub x: &'a Tensor,
    pub t: &'a Tensor,
    pub returns: Option<&'a Tensor>,
    pub mask: Option<&'a Tensor>,
}

/// Input gradients of a backward pass (parameter gradients are in `TemporalUnet::grads`).
pub struct InputGrads {
    pub x: Tensor,
    pub returns: Option<Tensor>,
}

/// What the backward pass needs from the forward's inputs.
struct Saved {
    batch: usize,
    returns: Option<Tensor>,
    mask: Option<Tensor>,
}

#[derive(Default)]
struct Workspace {
    tensors: HashMap<String, Tensor>,
    /// Gradient buffers written so far in the current backward (later writers accumulate).
    written: HashSet<String>,
}

pub struct TemporalUnet {
    pub cfg: UnetConfig,
    pub params: ParamSet,
    /// dL/dθ of the last `record_backward`, same names and shapes as `params`.
    pub grads: ParamSet,
    /// false (the default): each backward overwrites `grads`; true: it adds into them (tested
    /// in kernels-test; training sums its micro-batches in `diffusion/micro.rs` instead).
    pub accumulate_grads: bool,
    /// The sinusoidal embedding of steps 0..TIME_STEPS_MAX, [steps, dim].
    time_table: Tensor,
    ws: Workspace,
    saved: Option<Saved>,
    /// Adam state, made on the first update.
    moments: Option<SetMoments>,
    /// Adam steps taken.
    pub step: u64,
}

/// Key prefix of the parameters in fixtures and checkpoints.
pub const PARAM_PREFIX: &str = "param.";

impl TemporalUnet {
    /// A model with the given parameter values (in `cfg.param_shapes()` order).
    pub fn new(ctx: &GpuContext, cfg: UnetConfig, values: &[Vec<f32>]) -> Result<TemporalUnet> {
        cfg.validate()?;
        let specs = cfg.param_shapes();
        let params = ParamSet::from_host(ctx, &specs, values, "")?;
        let grads = ParamSet::zeros(ctx, &specs, "grad.")?;
        let rows = embed::TIME_STEPS_MAX;
        let table = embed::sinusoidal_table(cfg.dim, rows)?;
        let time_table = ctx.upload_f32("sinusoidal.table", &[rows, cfg.dim], &table)?;
        Ok(TemporalUnet {
            cfg,
            params,
            grads,
            accumulate_grads: false,
            time_table,
            ws: Workspace::default(),
            saved: None,
            moments: None,
            step: 0,
        })
    }

    /// Config from the `config` metadata and `param.<name>` tensors (a fixture or checkpoint).
    pub fn from_st(ctx: &GpuContext, f: &StFile) -> Result<TemporalUnet> {
        let what = f.path.display().to_string();
        let cfg = UnetConfig::from_json(f.meta("config")?, &what)?;
        let values = checkpoint::load_values(f, PARAM_PREFIX, &cfg.param_shapes())?;
        Self::new(ctx, cfg, &values)
    }

    pub fn load(ctx: &GpuContext, path: &Path) -> Result<TemporalUnet> {
        Self::from_st(ctx, &StFile::open(path)?)
    }

    /// Writes the parameters (`param.<name>`) and the config metadata atomically.
    pub fn save(&self, ctx: &GpuContext, path: &Path) -> Result<()> {
        let specs = self.cfg.param_shapes();
        let names: Vec<&String> = self.params.names.iter().collect();
        let meta = HashMap::from([
            ("kind".to_string(), "temporal_unet".to_string()),
            ("config".to_string(), self.cfg.to_json()),
            ("param_names".to_string(), serde_json::to_string(&names)?),
        ]);
        checkpoint::save(
            path,
            PARAM_PREFIX,
            &specs,
            &self.params.read_all(ctx)?,
            meta,
        )
    }

    /// Adam's moments (None before the first update), for checkpoints.
    pub fn moments(&self) -> Option<&SetMoments> {
        self.moments.as_ref()
    }

    /// Restores the Adam state of a checkpoint and its step count.
    pub fn set_moments(&mut self, moments: SetMoments, step: u64) {
        self.moments = Some(moments);
        self.step = step;
    }

    /// Records one Adam update of every parameter from `grads` (the last backward pass).
    pub fn record_adam(&mut self, ctx: &GpuContext, batch: &mut Batch, opt: &Adam) -> Result<()> {
        let m = match &mut self.moments {
            Some(m) => m,
            None => self.moments.insert(SetMoments::zeros(ctx, &self.params)?),
        };
        self.step += 1;
        optim::adam_set(ctx, batch, opt, self.step, (&self.params, &self.grads), m)
    }

    /// A forward activation by the fixtures' `act.` name (`temb_sin`, `emb`, `down.0.res1`,
    /// `final.block`, `out`, ...), after a recorded forward has run.
    pub fn activation(&self, name: &str) -> Result<Tensor> {
        let key = match name {
            "final.block" => "final.block.m",
            other => other,
        };
        self.saved(key)
    }

    /// A workspace tensor of `shape`, allocated (zeroed) when missing or of another shape.
    fn buf(&mut self, ctx: &GpuContext, name: &str, shape: &[usize]) -> Result<Tensor> {
        if let Some(t) = self.ws.tensors.get(name)
            && t.shape == shape
        {
            return Ok(t.clone());
        }
        let t = ctx.zeros(name, shape, crate::gpu::DType::F32)?;
        self.ws.tensors.insert(name.to_string(), t.clone());
        Ok(t)
    }

    /// A workspace tensor a forward pass must already have made.
    fn saved(&self, name: &str) -> Result<Tensor> {
        self.ws
            .tensors
            .get(name)
            .cloned()
            .ok_or_else(|| anyhow!("U-Net: no activation `{name}`: record a forward pass first"))
    }

    /// The gradient buffer `g.<name>` and whether this write must accumulate (an earlier
    /// consumer of the same activation already wrote it in this backward pass).
    fn grad_buf(
        &mut self,
        ctx: &GpuContext,
        name: &str,
        shape: &[usize],
    ) -> Result<(Tensor, bool)> {
        let key = names::grad(name);
        let t = self.buf(ctx, &key, shape)?;
        let acc = !self.ws.written.insert(key);
        Ok((t, acc))
    }

    fn p(&self, name: &str) -> Result<Tensor> {
        self.params.get(name).cloned()
    }

    fn g(&self, name: &str) -> Result<Tensor> {
        self.grads.get(name).cloned()
    }
}
