//! The trained ensemble as the planner's action source: one batched evaluation per call.

use crate::gpu::GpuContext;
use crate::nn::mlp_ensemble::MlpEnsemble;
use crate::plan::gate::Prediction;
use crate::plan::planner::ActionSource;
use anyhow::Result;

pub struct EnsembleSource<'a> {
    pub ctx: &'a GpuContext,
    pub ens: MlpEnsemble,
}

impl ActionSource for EnsembleSource<'_> {
    fn predict(&mut self, pairs: &[f32]) -> Result<Vec<Prediction>> {
        let w = 2 * self.ens.shape.obs;
        let n = pairs.len() / w;
        let x = self.ctx.upload_f32("gate.pairs", &[n, w], pairs)?;
        Ok(self
            .ens
            .predict(self.ctx, &x)?
            .into_iter()
            .map(|g| Prediction {
                action: g.action as usize,
                entropy: g.entropy,
                aleatoric: g.aleatoric,
            })
            .collect())
    }
}
