//! Loading the trained stages and running planners over seeded episodes: what `adaplan eval`,
//! `adaplan sweep` and `adaplan run` share.

use super::episodes::{EvalRun, run_planner};
use super::metrics::Metrics;
use crate::config::Config;
use crate::data::normalizer::Normalizer;
use crate::diffusion::change::ChangeScale;
use crate::diffusion::denoiser::UnetDenoiser;
use crate::diffusion::sample::{Prediction, SampleStats, sample};
use crate::diffusion::schedule::Schedule;
use crate::diffusion::train::DiffusionPaths;
use crate::gpu::GpuContext;
use crate::nn::mlp_ensemble::MlpEnsemble;
use crate::nn::unet::{TemporalUnet, UnetConfig};
use crate::plan::planner::{PlannerKind, PlannerSpec};
use crate::plan::sources::{DiffusionSource, EnsembleSource};
use crate::rollout::env::highway_envs;
use anyhow::{Result, bail};
use std::path::Path;

/// The evaluation episodes' seed stream (shared with `adaplan eval expert`).
pub fn eval_seed(cfg: &Config) -> u64 {
    crate::util::rng::derive(cfg.seed, &[0xE7A1])
}

/// Checks a saved U-Net against the model the config describes: the first parameter whose
/// shape differs is named with both shapes, so a config edit after training is caught before
/// anything is uploaded.
fn check_model_matches(f: &crate::util::safetensors::StFile, want: &UnetConfig) -> Result<()> {
    let p = f.path.display();
    let fix = "retrain or fix the config";
    let specs = want.param_shapes();
    crate::nn::checkpoint::check_shapes(
        f,
        crate::nn::unet::PARAM_PREFIX,
        &specs,
        "the config's [diffusion]",
    )
    .map_err(|e| anyhow::anyhow!("{e}; {fix}"))?;
    let saved = UnetConfig::from_json(f.meta("config")?, &p.to_string())?;
    if &saved != want {
        bail!("{p}: model {saved:?} does not match the config's [diffusion] {want:?}; {fix}");
    }
    Ok(())
}

/// What the saved model was trained to output (models from before the key existed: eps).
/// Sampling an eps model as an x0 model (or back) gives plans of noise, so a mismatch with
/// the config is an error.
fn check_prediction_matches(f: &crate::util::safetensors::StFile, want: Prediction) -> Result<()> {
    let saved = match f.meta("diffusion").is_ok() {
        true => f.meta_json("diffusion")?,
        false => serde_json::Value::Null,
    };
    let saved = match saved.get("predict") {
        None => Prediction::Eps,
        Some(v) => serde_json::from_value(v.clone()).map_err(|e| {
            anyhow::anyhow!("{}: metadata `diffusion.predict`: {e}", f.path.display())
        })?,
    };
    if saved != want {
        bail!(
            "{}: the model was trained with diffusion.predict = {saved:?}, the config says {want:?}; retrain or fix the config",
            f.path.display()
        );
    }
    Ok(())
}

/// What a planner reads actions from: the ensemble, or for `bc` the policy.
fn actions_for<'b, 'a>(
    ensemble: &'b mut EnsembleSource<'a>,
    bc: &'b mut Option<EnsembleSource<'a>>,
    kind: PlannerKind,
) -> Result<&'b mut EnsembleSource<'a>> {
    match kind {
        PlannerKind::Bc => bc.as_mut().ok_or_else(no_bc),
        _ => Ok(ensemble),
    }
}

fn no_bc() -> anyhow::Error {
    anyhow::anyhow!(
        "planner bc: no trained policy in the run folder (adaplan train bc, or adaplan run)"
    )
}

/// A missing policy is an error before any episode is played, not after the other planners.
pub fn check_policies(kinds: &[PlannerSpec], run_dir: &Path) -> Result<()> {
    let needs_bc = kinds.iter().any(|k| k.kind == PlannerKind::Bc);
    match needs_bc && !crate::bc::BcPaths::new(run_dir).model().exists() {
        true => Err(no_bc()),
        false => Ok(()),
    }
}

/// Plays the seeded episodes `episodes` (0..n, or a shard's block) with each planner, the
/// planners spread over `lanes` (each lane loads the run's models from `run_dir` once; the
/// first planner records the trace where `trace_first`). Results in `kinds` order, the same
/// with any number of lanes.
pub fn evaluate(
    lanes: &[&GpuContext],
    cfg: &Config,
    run_dir: &Path,
    kinds: &[PlannerSpec],
    episodes: std::ops::Range<u64>,
    trace_first: bool,
    progress: impl Fn(&str, usize) + Sync,
) -> Result<Vec<(EvalRun, Metrics)>> {
    check_policies(kinds, run_dir)?;
    crate::gpu::lanes::run(
        lanes,
        kinds.len(),
        |ctx| Stack::load(ctx, cfg, run_dir),
        |stack, i| {
            let spans = if trace_first && i == 0 {
                cfg.eval.trace_spans
            } else {
                0
            };
            stack.play(cfg, kinds[i], episodes.clone(), spans, &progress)
        },
    )
}

/// Plays the seeded episodes `episodes` with each planner in turn, every sampling call's rows
/// shared over all of `lanes` (`Stack::share_plans`): each planner alone on the machine, on
/// every lane. Results in `kinds` order, the same episodes as `evaluate` plays.
pub fn evaluate_shared(
    lanes: &[&GpuContext],
    cfg: &Config,
    run_dir: &Path,
    kinds: &[PlannerSpec],
    episodes: std::ops::Range<u64>,
    progress: impl Fn(&str, usize),
) -> Result<Vec<(EvalRun, Metrics)>> {
    check_policies(kinds, run_dir)?;
    let Some((&ctx, others)) = lanes.split_first() else {
        bail!(
            "evaluation: no GPU context to play {} planners on",
            kinds.len()
        );
    };
    let mut stack = Stack::load(ctx, cfg, run_dir)?;
    stack.share_plans(others, run_dir)?;
    kinds
        .iter()
        .map(|&k| stack.play(cfg, k, episodes.clone(), 0, &progress))
        .collect()
}

/// The trained diffusion model, ensemble and normaliser of a run, ready to plan.
pub struct Stack<'a> {
    pub plans: DiffusionSource<'a>,
    pub actions: EnsembleSource<'a>,
    /// The behaviour-cloning policy, where the run trained one (the `bc` planner).
    pub bc: Option<EnsembleSource<'a>>,
    pub norm: Normalizer,
}

impl<'a> Stack<'a> {
    pub fn load(ctx: &'a GpuContext, cfg: &Config, run_dir: &Path) -> Result<Stack<'a>> {
        let dp = DiffusionPaths::new(run_dir);
        let f = crate::util::safetensors::StFile::open(&dp.model())?;
        let obs_dim = crate::data::env_obs_dim(cfg)?;
        check_model_matches(&f, &cfg.diffusion.unet(obs_dim))?;
        check_prediction_matches(&f, cfg.diffusion.predict)?;
        let net = TemporalUnet::from_st(ctx, &f)?;
        let change = match cfg.diffusion.predict {
            Prediction::Change => {
                let what = f.path.display().to_string();
                let (h, d) = (cfg.diffusion.horizon, obs_dim);
                Some(ChangeScale::from_meta(
                    f.meta("change_scale")?,
                    &what,
                    h,
                    d,
                )?)
            }
            _ => None,
        };
        let norm = Normalizer::load(&dp.normalizer())?;
        if norm.dim() != obs_dim {
            bail!(
                "{}: normaliser of {} dims, but the config's [env] observes {obs_dim}",
                dp.normalizer().display(),
                norm.dim()
            );
        }
        let ens_path = crate::ensemble::EnsemblePaths::new(run_dir).model();
        let ens = MlpEnsemble::load(ctx, &ens_path)?;
        if ens.shape.obs != obs_dim {
            bail!(
                "{}: ensemble takes states of {} dims, but the config's [env] observes {obs_dim}",
                ens_path.display(),
                ens.shape.obs
            );
        }
        let bc_path = crate::bc::BcPaths::new(run_dir).model();
        let bc = match bc_path.exists() {
            true => Some(EnsembleSource {
                ctx,
                ens: MlpEnsemble::load(ctx, &bc_path)?,
            }),
            false => None,
        };
        if let Some(b) = bc.as_ref().filter(|b| b.ens.shape.obs != obs_dim) {
            bail!(
                "{}: the bc policy takes states of {} dims, but the config's [env] observes {obs_dim}",
                bc_path.display(),
                b.ens.shape.obs
            );
        }
        let d = &cfg.diffusion;
        // target_return is in the training condition's units: a fraction of the best window.
        Ok(Stack {
            plans: DiffusionSource {
                ctx,
                model: UnetDenoiser::new(net),
                schedule: Schedule::cosine(d.k),
                spec: d.sampler(crate::util::rng::derive(cfg.seed, &[0x5A3])),
                target_return: d.target_return,
                change,
                still_band: d.still_band,
                last: SampleStats::default(),
                beside: Vec::new(),
            },
            actions: EnsembleSource { ctx, ens },
            bc,
            norm,
        })
    }

    /// Loads a copy of the diffusion model onto each of `others` (lanes beside this stack's):
    /// from then on every sampling call shares its rows with them, the same plans on more
    /// cores (`sample_split`).
    pub fn share_plans(&mut self, others: &[&'a GpuContext], run_dir: &Path) -> Result<()> {
        let f = crate::util::safetensors::StFile::open(&DiffusionPaths::new(run_dir).model())?;
        for &ctx in others {
            let net = TemporalUnet::from_st(ctx, &f)?;
            self.plans.beside.push((ctx, UnetDenoiser::new(net)));
        }
        Ok(())
    }

    /// Plays the seeded episodes `episodes` with one planner; `spans` > 0 records a trace of
    /// that many spans.
    pub fn play(
        &mut self,
        cfg: &Config,
        kind: PlannerSpec,
        episodes: std::ops::Range<u64>,
        spans: usize,
        progress: impl Fn(&str, usize),
    ) -> Result<(EvalRun, Metrics)> {
        let envs = highway_envs(&cfg.env, cfg.eval.n_envs)?;
        let label = kind.label();
        let actions = actions_for(&mut self.actions, &mut self.bc, kind.kind)?;
        let models = crate::eval::episodes::Models {
            norm: &self.norm,
            plans: &mut self.plans,
            actions,
        };
        let run = run_planner(
            envs,
            (eval_seed(cfg), episodes),
            kind,
            models,
            spans,
            |k| progress(&label, k),
            None,
        )?;
        let m = Metrics::from_run(&run, cfg.seed);
        Ok((run, m))
    }

    /// Plays evaluation episode `index` alone with `kind`, recording every step: the same
    /// seed and plan noise as `evaluate` gives that episode.
    pub fn watch(
        &mut self,
        cfg: &Config,
        kind: impl Into<PlannerSpec>,
        index: u64,
    ) -> Result<super::watch::Watched> {
        let env = crate::sim::HighwayEnv::new(&cfg.env)?;
        let kind = kind.into();
        let models = super::watch::Models {
            norm: &self.norm,
            plans: &mut self.plans,
            actions: actions_for(&mut self.actions, &mut self.bc, kind.kind)?,
        };
        let view = super::watch::EnvView::new(&cfg.env)?;
        super::watch::watch_episode(env, eval_seed(cfg), index, kind, models, &view)
    }

    /// One sampling call of `batch` plans with every kernel timed: the per-kernel table.
    pub fn kernel_profile(&mut self, batch: usize) -> Result<String> {
        let ctx = self.plans.ctx;
        let d = self.plans.model.net.cfg.obs_dim;
        let s0 = vec![0f32; batch * d];
        let req: Vec<u32> = (0..batch as u32).collect();
        let returns = vec![self.plans.target_return; batch];
        let cond = self
            .plans
            .model
            .net
            .cfg
            .returns_condition
            .then_some(&returns[..]);
        let p = &mut self.plans;
        let ((_, stats), gpu_s) =
            ctx.profiled(|| sample(ctx, &mut p.model, &p.schedule, &p.spec, &s0, &req, cond))?;
        Ok(format!(
            "Per-kernel GPU time of one sampling call ({batch} plans, {} on {}): {:.2} ms of kernel time per NFE ({} NFE)\n\n{}",
            match self.plans.spec.kind {
                crate::diffusion::sample::SamplerKind::Ddpm =>
                    format!("DDPM K={}", self.plans.schedule.k),
                crate::diffusion::sample::SamplerKind::Ddim =>
                    format!("DDIM {} steps", self.plans.spec.ddim_steps),
            },
            ctx.info.name,
            1e3 * gpu_s / stats.nfe.max(1) as f64,
            stats.nfe,
            ctx.kernel_table()
        ))
    }
}
