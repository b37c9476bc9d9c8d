//! Validation while the planner trains: whole held-out episodes, the denoising loss on a fixed
//! set of their windows, and the plans' next-state error from their states against "nothing
//! moves", both with the EMA weights that sampling loads. Written to `val.csv` beside the loss,
//! and (with `diffusion.select`) what chooses the weights `model.safetensors` keeps.

use super::config::{DiffusionConfig, Select};
use super::windows::Windows;
use crate::data::dataset::{Dataset, EpisodeData};
use crate::data::normalizer::Normalizer;
use crate::util::rng::Stream;
use serde::Serialize;

/// The held-out part of the dataset and the fixed draws scored on it.
pub struct Validation {
    /// Windows of the held-out episodes, returns in the training windows' units.
    pub windows: Windows,
    /// (window, timestep) of every scored row: whole batches, the same at every validation.
    pub rows: Vec<(usize, usize)>,
    /// The held-out episodes alone, for the plans' fidelity.
    pub held: Dataset,
    /// States the plans start from (0: no fidelity).
    pub states: usize,
}

/// One validation's figures.
#[derive(Clone, Copy, Debug, Serialize, PartialEq)]
pub struct ValRow {
    pub step: u64,
    /// Mean denoising loss of the held-out rows (the unconditional pass).
    pub loss: f64,
    /// The plans' mean absolute next-state error (normalised units; NaN without fidelity).
    pub next_state: f64,
    /// "Nothing moves" on the same states.
    pub persistence: f64,
}

impl ValRow {
    pub const CSV_HEADER: &'static str = "step,val_loss,next_state_error,persistence_error,kept";

    /// The figure `select` ranks by (lower is better); None for "last".
    pub fn metric(&self, select: Select) -> Option<f64> {
        match select {
            Select::Last => None,
            Select::ValLoss => Some(self.loss),
            Select::NextState => Some(self.next_state),
        }
    }

    /// The row as the train state's metadata keeps it (NaN included, which JSON lacks).
    pub fn to_meta(&self) -> String {
        format!(
            "{},{},{},{}",
            self.step, self.loss, self.next_state, self.persistence
        )
    }

    pub fn from_meta(s: &str) -> Option<ValRow> {
        let v: Vec<&str> = s.split(',').collect();
        let f = |i: usize| v.get(i).and_then(|x| x.parse::<f64>().ok());
        (v.len() == 4).then_some(())?;
        Some(ValRow {
            step: v[0].parse().ok()?,
            loss: f(1)?,
            next_state: f(2)?,
            persistence: f(3)?,
        })
    }

    pub fn csv(&self, kept: bool) -> String {
        format!(
            "{},{:.6},{:.6},{:.6},{}\n",
            self.step, self.loss, self.next_state, self.persistence, kept as u8
        )
    }
}

impl Validation {
    /// The held-out part of `ds` (`held_eps`) with `train`'s return scale; None when there is
    /// nothing to score.
    pub fn new(
        ds: &Dataset,
        held_eps: &[usize],
        train: &Windows,
        cfg: &DiffusionConfig,
        max_len: usize,
        seed: u64,
    ) -> Option<Validation> {
        let mut windows = Windows::new(ds, held_eps, cfg.horizon, max_len, cfg.return_gamma);
        if windows.is_empty() {
            return None;
        }
        let rescale = windows.returns_scale / train.returns_scale;
        windows.returns.iter_mut().for_each(|r| *r *= rescale);
        windows.returns_scale = train.returns_scale;
        let b = cfg.batch_size;
        let n = cfg.val_windows.div_ceil(b) * b;
        let mut rng = Stream::new(seed, &[0x7A1D]);
        let rows = (0..n)
            .map(|_| (rng.below(windows.len()), rng.below(cfg.k)))
            .collect();
        Some(Validation {
            windows,
            rows,
            held: subset(ds, held_eps),
            states: cfg.val_states,
        })
    }
}

/// The episodes `eps` of `ds` as a dataset of their own.
pub fn subset(ds: &Dataset, eps: &[usize]) -> Dataset {
    let mut out = Dataset::new(ds.obs_dim, ds.n_actions, ds.source.clone());
    let d = ds.obs_dim;
    for &e in eps {
        let r = ds.episode(e);
        let last = r.end - 1;
        out.push(EpisodeData {
            seed: ds.episode_seeds[e],
            observations: ds.observations[r.start * d..r.end * d].to_vec(),
            actions: ds.actions[r.clone()].to_vec(),
            effective: ds
                .effective_actions
                .as_ref()
                .map_or(Vec::new(), |a| a[r.clone()].to_vec()),
            rewards: ds.rewards[r.clone()].to_vec(),
            terminated: ds.terminals[last],
            truncated: ds.timeouts[last],
        });
    }
    out
}

/// The plans' next-state error and persistence's from `v.states` held-out states, drawn by
/// `plans` (one plan a state, no action source).
pub fn next_state_errors(
    plans: &mut dyn crate::plan::planner::PlanSource,
    norm: &Normalizer,
    v: &Validation,
    seed: u64,
) -> anyhow::Result<(f64, f64)> {
    let spec = crate::eval::fidelity::FidelitySpec {
        states: v.states,
        plans_per_state: 1,
        seed,
        // one group: only the all-feature row is read
        features: vec!["value".into()],
        constant_velocity: None,
        row_kept: None,
    };
    let f = crate::eval::fidelity::score(plans, None, norm, &v.held, &spec)?;
    let next = &f.all().next;
    Ok((next.plan_mean, next.persistence))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_subset_keeps_whole_episodes_in_order() {
        let mut ds = Dataset::new(2, 5, "{}".into());
        for (e, n) in [3usize, 2, 4].into_iter().enumerate() {
            ds.push(EpisodeData {
                seed: 10 + e as u64,
                observations: (0..2 * n).map(|i| (100 * e + i) as f32).collect(),
                actions: vec![e as i64; n],
                effective: vec![e as i64 + 1; n],
                rewards: vec![0.5; n],
                terminated: e == 2,
                truncated: e != 2,
            });
        }
        let s = subset(&ds, &[2, 0]);
        assert_eq!(s.n_episodes(), 2);
        assert_eq!(s.episode_seeds, [12, 10]);
        assert_eq!(s.obs(0), [200.0, 201.0]);
        assert_eq!(s.obs(4), [0.0, 1.0]);
        assert_eq!(s.actions, [2, 2, 2, 2, 0, 0, 0]);
        assert_eq!(
            s.effective_actions.as_deref(),
            Some(&[3, 3, 3, 3, 1, 1, 1][..])
        );
        assert_eq!((s.terminals[3], s.timeouts[6]), (true, true));
    }

    #[test]
    fn a_kept_row_survives_the_metadata_nan_and_all() {
        let r = ValRow {
            step: 250,
            loss: 0.125,
            next_state: f64::NAN,
            persistence: 0.0875,
        };
        let back = ValRow::from_meta(&r.to_meta()).unwrap();
        assert_eq!(
            (back.step, back.loss, back.persistence),
            (250, 0.125, 0.0875)
        );
        assert!(back.next_state.is_nan());
        assert!(ValRow::from_meta("250,0.1").is_none());
        assert_eq!(r.metric(Select::ValLoss), Some(0.125));
        assert_eq!(r.metric(Select::Last), None);
    }
}
