//! The TemporalUnet as the sampler's noise model.

use super::sample::Denoiser;
use crate::gpu::{Batch, GpuContext, Tensor};
use crate::nn::unet::{Inputs, TemporalUnet};
use anyhow::Result;
use std::collections::HashMap;

pub struct UnetDenoiser {
    pub net: TemporalUnet,
    /// Timestep tensors [N] of value t, made once per (t, N).
    steps: HashMap<(u32, usize), Tensor>,
    /// The steps `prepare` embedded, `n` rows each, step i at rows i * n.. of the tables.
    table: Option<(Vec<u32>, usize)>,
}

impl UnetDenoiser {
    pub fn new(net: TemporalUnet) -> UnetDenoiser {
        UnetDenoiser {
            net,
            steps: HashMap::new(),
            table: None,
        }
    }
}

impl Denoiser for UnetDenoiser {
    fn shape(&self) -> (usize, usize) {
        (self.net.cfg.horizon, self.net.cfg.obs_dim)
    }

    fn conditional(&self) -> bool {
        self.net.cfg.returns_condition
    }

    fn encode_eps(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        x: &Tensor,
        t: u32,
        cond: Option<(&Tensor, &Tensor)>,
    ) -> Result<Tensor> {
        let n = x.shape[0];
        if let Some((ts, rows)) = &self.table
            && *rows == n
            && let Some(i) = ts.iter().position(|&s| s == t)
        {
            return self.net.record_forward_from_table(ctx, batch, x, i * n);
        }
        let tt = match self.steps.get(&(t, n)) {
            Some(tt) => tt.clone(),
            None => {
                let tt = ctx.upload_u32("timesteps", &[n], &vec![t; n])?;
                self.steps.insert((t, n), tt.clone());
                tt
            }
        };
        let inp = Inputs {
            x,
            t: &tt,
            returns: cond.map(|c| c.0),
            mask: cond.map(|c| c.1),
        };
        self.net.record_forward(ctx, batch, &inp)
    }

    /// One embedding pass over every step's rows: t repeated n times per step, the condition
    /// tiled, so each step's forward skips the time and return MLPs and every block's projection.
    fn prepare(
        &mut self,
        ctx: &GpuContext,
        batch: &mut Batch,
        ts: &[u32],
        n: usize,
        cond: Option<(&[f32], &[f32])>,
    ) -> Result<()> {
        self.table = None;
        if ts.is_empty() || n == 0 {
            return Ok(());
        }
        let rows = ts.len() * n;
        let t_all: Vec<u32> = ts.iter().flat_map(|&t| std::iter::repeat_n(t, n)).collect();
        let t_all = ctx.upload_u32("timesteps.all", &[rows], &t_all)?;
        let tiled = |v: &[f32]| -> Vec<f32> { v.iter().copied().cycle().take(rows).collect() };
        let cond = match cond {
            Some((r, m)) => {
                if r.len() != n || m.len() != n {
                    anyhow::bail!(
                        "prepare: {} returns and {} mask values for {n} rows",
                        r.len(),
                        m.len()
                    );
                }
                let r = ctx.upload_f32("returns.all", &[rows, 1], &tiled(r))?;
                let m = ctx.upload_f32("cfg_mask.all", &[rows], &tiled(m))?;
                Some((r, m))
            }
            None => None,
        };
        let cond = cond.as_ref().map(|(r, m)| (r, Some(m)));
        self.net.record_embedding(ctx, batch, &t_all, cond)?;
        self.table = Some((ts.to_vec(), n));
        Ok(())
    }

    fn release(&mut self) {
        self.table = None;
    }
}
