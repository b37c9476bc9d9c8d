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
}

impl UnetDenoiser {
    pub fn new(net: TemporalUnet) -> UnetDenoiser {
        UnetDenoiser {
            net,
            steps: HashMap::new(),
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
}
