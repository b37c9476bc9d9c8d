//! The behaviour-cloning baseline (`bc`): one MLP a_t = pi(s_t) trained by cross-entropy on the
//! dataset's (state, action) pairs with the ensemble's width, batch, steps and learning rate,
//! so a row of Table 1 says how well any learner of this data drives, without plans.
//!
//! It is the ensemble's network with one member, fed (s_t, s_t): an MLP on concat(s, s) is an
//! MLP on s whose first layer's two weight blocks act as their sum.

use crate::data::dataset::Dataset;
use crate::data::normalizer::Normalizer;
use crate::ensemble::train::{EnsembleConfig, EnsembleReport, Pairs, fit, split_pairs};
use crate::gpu::GpuContext;
use crate::nn::mlp_ensemble::MlpEnsemble;
use anyhow::Result;
use std::path::{Path, PathBuf};

/// Where the bc stage keeps its files.
pub struct BcPaths {
    pub dir: PathBuf,
}

impl BcPaths {
    pub fn new(run_dir: &Path) -> BcPaths {
        BcPaths {
            dir: run_dir.join("bc"),
        }
    }
    pub fn model(&self) -> PathBuf {
        self.dir.join("bc.safetensors")
    }
    pub fn report(&self) -> PathBuf {
        self.dir.join("report.json")
    }
}

/// The ensemble's settings with one member: the policy's training budget.
pub fn config(ensemble: &EnsembleConfig) -> EnsembleConfig {
    EnsembleConfig {
        members: 1,
        ..ensemble.clone()
    }
}

/// Trains the policy on the episodes the ensemble trains on, assessed on those it holds out.
pub fn train(
    ctx: &GpuContext,
    (ensemble, seed): (&EnsembleConfig, u64),
    ds: &Dataset,
    norm: &Normalizer,
    on_step: impl FnMut(usize, f64),
) -> Result<(MlpEnsemble, EnsembleReport)> {
    let cfg = config(ensemble);
    let pairs = split_pairs(ds, norm, (&cfg, seed), Pairs::state_only)?;
    // Its own initialisation and minibatch stream, apart from the ensemble's.
    let seed = crate::util::rng::derive(seed, &[0xBC]);
    fit(ctx, (&cfg, seed), ds.n_actions, pairs, on_step)
}
