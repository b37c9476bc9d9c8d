//! The trained models as the planner's sources: the diffusion model draws plans (one batched
//! sampling call per step for every env that asked), the ensemble predicts actions.

use crate::diffusion::change::ChangeScale;
use crate::diffusion::denoiser::UnetDenoiser;
use crate::diffusion::sample::{Part, SampleStats, SamplerSpec, WarmStart, sample_split, steps};
use crate::diffusion::schedule::Schedule;
use crate::gpu::GpuContext;
use crate::nn::mlp_ensemble::MlpEnsemble;
use crate::plan::gate::Prediction;
use crate::plan::planner::{ActionSource, PlanSource};
use anyhow::Result;

pub struct DiffusionSource<'a> {
    pub ctx: &'a GpuContext,
    pub model: UnetDenoiser,
    pub schedule: Schedule,
    pub spec: SamplerSpec,
    /// Normalised target return of every plan (conditioned models).
    pub target_return: f32,
    /// The plan space of a `Prediction::Change` model: plans are encoded into it and decoded
    /// out of it here, so that every caller sees normalised states.
    pub change: Option<ChangeScale>,
    /// `diffusion.still_band`: planned values this near s_0's are set to s_0's.
    pub still_band: f32,
    pub last: SampleStats,
    /// Copies of the model on other lanes: each call's rows are shared between `model` and
    /// them (`sample_split`), the same plans drawn on more cores.
    pub beside: Vec<(&'a GpuContext, UnetDenoiser)>,
}

impl PlanSource for DiffusionSource<'_> {
    fn horizon(&self) -> usize {
        self.model.net.cfg.horizon
    }

    fn plan(&mut self, s0: &[f32], requests: &[u32]) -> Result<Vec<f32>> {
        self.draw(s0, requests, None)
    }

    fn nfe_per_call(&self) -> usize {
        steps(&self.schedule, &self.spec).len()
    }

    fn plan_warm(
        &mut self,
        s0: &[f32],
        requests: &[u32],
        start: &[f32],
        steps: usize,
    ) -> Result<Vec<f32>> {
        let warm = WarmStart {
            plans: start,
            steps,
        };
        self.draw(s0, requests, Some(warm))
    }
}

impl DiffusionSource<'_> {
    fn draw(&mut self, s0: &[f32], requests: &[u32], warm: Option<WarmStart>) -> Result<Vec<f32>> {
        let returns = vec![self.target_return; requests.len()];
        let cond = self.model.net.cfg.returns_condition.then_some(&returns[..]);
        // A change-space model starts from its own encoding of the plans.
        let encoded = self.change.as_ref().zip(warm.as_ref()).map(|(c, w)| {
            let mut p = w.plans.to_vec();
            c.encode(&mut p);
            p
        });
        let warm = warm.map(|w| WarmStart {
            plans: encoded.as_deref().unwrap_or(w.plans),
            ..w
        });
        let mut parts: Vec<Part> = vec![(self.ctx, &mut self.model)];
        for (ctx, model) in &mut self.beside {
            parts.push((*ctx, model));
        }
        let (mut plans, stats) = sample_split(
            &mut parts,
            (&self.schedule, &self.spec),
            s0,
            requests,
            cond,
            warm,
        )?;
        self.last = stats;
        if let Some(c) = &self.change {
            c.decode(&mut plans);
        }
        hold_still(
            &mut plans,
            s0,
            s0.len() / requests.len().max(1),
            self.still_band,
        );
        Ok(plans)
    }
}

/// Sets every planned value (steps 1.. of each plan [H, D] in `plans`) within `band` of its
/// plan's s_0 (`s0` [B, D]) to s_0's value; `band` 0 changes nothing.
pub fn hold_still(plans: &mut [f32], s0: &[f32], d: usize, band: f32) {
    if band <= 0.0 || d == 0 || s0.is_empty() {
        return;
    }
    let hd = plans.len() / (s0.len() / d);
    for (plan, s) in plans.chunks_mut(hd).zip(s0.chunks(d)) {
        for row in plan.chunks_mut(d).skip(1) {
            for (p, &x) in row.iter_mut().zip(s) {
                if (*p - x).abs() < band {
                    *p = x;
                }
            }
        }
    }
}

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

#[cfg(test)]
mod tests {
    use super::hold_still;

    #[test]
    fn values_near_the_current_state_are_held_and_the_rest_kept() {
        // Two plans of H 2 over D 2; s_0 rows (0, 1) and (5, 5).
        let s0 = [0.0, 1.0, 5.0, 5.0];
        let mut plans = [0.0, 1.0, 0.04, 1.2, 5.0, 5.0, 4.96, 5.05];
        hold_still(&mut plans, &s0, 2, 0.05);
        assert_eq!(plans, [0.0, 1.0, 0.0, 1.2, 5.0, 5.0, 5.0, 5.05]);
        let mut same = [0.0, 1.0, 0.04, 1.2];
        hold_still(&mut same, &s0[..2], 2, 0.0);
        assert_eq!(same, [0.0, 1.0, 0.04, 1.2], "band 0 is off");
    }
}
