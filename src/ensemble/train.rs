//! Training the inverse-dynamics ensemble f(s_t, s_t+1) -> action on consecutive normalised
//! state pairs of the dataset, all M members in the same dispatches, with a held-out split for
//! accuracy and calibration per member and for the mean.

use crate::data::dataset::Dataset;
use crate::data::normalizer::Normalizer;
use crate::gpu::{DType, GpuContext};
use crate::nn::mlp_ensemble::{MlpEnsemble, Shape};
use crate::util::rng::Stream;
use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

/// `[ensemble]`: the action-model ensemble.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct EnsembleConfig {
    /// Members M. Default 5 (the IROS code loads 5 action models).
    pub members: usize,
    /// Hidden width of each member's two hidden layers. Default 256.
    pub hidden: usize,
    /// Pairs per training step. Default 256.
    pub batch_size: usize,
    /// Adam steps. Default 2000.
    pub steps: usize,
    /// Adam learning rate. Default 1e-3.
    pub learning_rate: f64,
    /// Fraction of episodes held out for accuracy and calibration. Default 0.1.
    pub holdout: f64,
    /// Print a line (and log a CSV row) every this many steps. Default 100.
    pub log_every: usize,
    /// Which action labels a pair: "effective" (IDLE where the executed action changed nothing,
    /// so inverse dynamics is well posed; needs a dataset that records them) or "chosen" (the
    /// policy's action as executed). Default "effective".
    pub labels: String,
}

impl Default for EnsembleConfig {
    fn default() -> Self {
        Self {
            members: 5,
            hidden: 256,
            batch_size: 256,
            steps: 2000,
            learning_rate: 1e-3,
            holdout: 0.1,
            log_every: 100,
            labels: "effective".into(),
        }
    }
}

impl EnsembleConfig {
    pub fn validate(&self) -> Result<()> {
        for (k, v) in [
            ("members", self.members),
            ("hidden", self.hidden),
            ("batch_size", self.batch_size),
            ("steps", self.steps),
            ("log_every", self.log_every),
        ] {
            if v == 0 {
                bail!("key `ensemble.{k}`: must be at least 1");
            }
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            bail!(
                "key `ensemble.learning_rate`: must be a positive number, got {}",
                self.learning_rate
            );
        }
        if !["effective", "chosen"].contains(&self.labels.as_str()) {
            bail!(
                "key `ensemble.labels`: expected \"effective\" or \"chosen\", got {:?}",
                self.labels
            );
        }
        if !(0.0..0.9).contains(&self.holdout) {
            bail!(
                "key `ensemble.holdout`: must be in [0, 0.9), got {}",
                self.holdout
            );
        }
        Ok(())
    }
}

/// Consecutive normalised pairs `[N, 2D]` and their actions, from the listed episodes.
pub struct Pairs {
    pub x: Vec<f32>,
    pub labels: Vec<u32>,
    pub dim: usize,
}

impl Pairs {
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    /// Every (s_t, s_t+1, a_t) inside the episodes (an episode's last action has no next state
    /// in the data and is left out), labelled by `labels` (`ds.actions` or its effective ones).
    pub fn from_dataset(
        ds: &Dataset,
        labels_of: &[i64],
        norm: &Normalizer,
        episodes: &[usize],
    ) -> Pairs {
        let d = ds.obs_dim;
        let mut x = Vec::new();
        let mut labels = Vec::new();
        for &e in episodes {
            let r = ds.episode(e);
            let last = r.end.saturating_sub(1).max(r.start);
            for (t, &a) in (r.start..last).zip(&labels_of[r.start..last]) {
                let mut pair = [ds.obs(t), ds.obs(t + 1)].concat();
                norm.normalize(&mut pair[..d]);
                norm.normalize(&mut pair[d..]);
                x.extend_from_slice(&pair);
                labels.push(a as u32);
            }
        }
        Pairs { x, labels, dim: d }
    }

    /// The pairs with each next state replaced by its state, (s_t, s_t): what a policy of
    /// the state alone sees through the ensemble's two-state input (`crate::bc`).
    pub fn state_only(mut self) -> Pairs {
        let d = self.dim;
        for row in self.x.chunks_mut(2 * d) {
            let (s, next) = row.split_at_mut(d);
            next.copy_from_slice(s);
        }
        self
    }
}

/// Accuracy and expected calibration error (15 equal-width confidence bins).
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Calibration {
    pub accuracy: f64,
    pub ece: f64,
}

pub fn calibration(probs: &[f32], labels: &[u32], k: usize) -> Calibration {
    let bins = 15;
    let mut count = vec![0f64; bins];
    let mut conf = vec![0f64; bins];
    let mut hit = vec![0f64; bins];
    for (row, &y) in probs.chunks(k).zip(labels) {
        let a = crate::expert::policy::argmax(row);
        let c = row[a] as f64;
        let b = ((c * bins as f64) as usize).min(bins - 1);
        count[b] += 1.0;
        conf[b] += c;
        hit[b] += (a as u32 == y) as u8 as f64;
    }
    let n: f64 = count.iter().sum::<f64>().max(1.0);
    let ece = (0..bins)
        .filter(|&b| count[b] > 0.0)
        .map(|b| (count[b] / n) * ((hit[b] - conf[b]) / count[b]).abs())
        .sum();
    Calibration {
        accuracy: hit.iter().sum::<f64>() / n,
        ece,
    }
}

/// Held-out quality of each member and of the ensemble mean.
#[derive(Clone, Debug, Serialize)]
pub struct EnsembleReport {
    pub members: Vec<Calibration>,
    pub mean: Calibration,
    pub train_pairs: usize,
    pub heldout_pairs: usize,
    /// (step, mean member loss) every `log_every` steps.
    pub loss_curve: Vec<(usize, f64)>,
    /// On the held-out recorded pairs: the share the gate would let pass (entropy below epsilon).
    pub gate_pass_rate: Vec<GatePass>,
}

/// The gate's pass rate at one threshold: the share of pairs whose total entropy (the gate of
/// the paper) and whose epistemic part (mutual information) are below `epsilon`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct GatePass {
    pub epsilon: f64,
    pub total: f64,
    pub epistemic: f64,
}

/// The thresholds the report measures.
pub const GATE_EPSILONS: [f64; 4] = [0.05, 0.1, 0.3, 1.0];

pub fn gate_pass_rate(total: &[f32], epistemic: &[f32], epsilons: &[f64]) -> Vec<GatePass> {
    let share = |v: &[f32], e: f64| {
        v.iter().filter(|&&u| (u as f64) < e).count() as f64 / v.len().max(1) as f64
    };
    epsilons
        .iter()
        .map(|&e| GatePass {
            epsilon: e,
            total: share(total, e),
            epistemic: share(epistemic, e),
        })
        .collect()
}

/// Splits episodes into (train, held-out) by a seeded shuffle.
pub fn split_episodes(n: usize, holdout: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut idx: Vec<usize> = (0..n).collect();
    Stream::new(seed, &[0x5B17]).shuffle(&mut idx);
    let k = ((n as f64 * holdout).round() as usize).min(n.saturating_sub(1));
    let held = idx[..k].to_vec();
    let mut train = idx[k..].to_vec();
    train.sort_unstable();
    (train, held)
}

/// Every member's and the mean's calibration on `pairs`, and the gate's pass rate there.
pub struct Assessment {
    pub members: Vec<Calibration>,
    pub mean: Calibration,
    pub gate_pass_rate: Vec<GatePass>,
}

/// Evaluates every member and the mean on `pairs`, in chunks.
pub fn assess(ctx: &GpuContext, ens: &mut MlpEnsemble, pairs: &Pairs) -> Result<Assessment> {
    let (m, k) = (ens.shape.members, ens.shape.classes);
    let chunk = 4096;
    let mut member_probs: Vec<Vec<f32>> = vec![Vec::new(); m];
    let mut mean = Vec::new();
    let (mut total, mut epistemic) = (Vec::new(), Vec::new());
    for (ci, lab) in pairs
        .x
        .chunks(chunk * 2 * pairs.dim)
        .zip(pairs.labels.chunks(chunk))
    {
        let n = lab.len();
        let x = ctx.upload_f32("pairs", &[n, 2 * pairs.dim], ci)?;
        let ev = ens.evaluate(ctx, &x)?;
        for (mi, mp) in member_probs.iter_mut().enumerate() {
            mp.extend_from_slice(&ev.probs[mi * n * k..(mi + 1) * n * k]);
        }
        mean.extend_from_slice(&ev.p_mean);
        total.extend_from_slice(&ev.entropy);
        epistemic.extend_from_slice(&ev.epistemic);
    }
    let members = member_probs
        .iter()
        .map(|p| calibration(p, &pairs.labels, k))
        .collect();
    Ok(Assessment {
        members,
        mean: calibration(&mean, &pairs.labels, k),
        gate_pass_rate: gate_pass_rate(&total, &epistemic, &GATE_EPSILONS),
    })
}

/// The action labels `cfg.labels` names; a dataset without effective actions is an error that
/// says what to do.
pub fn labels<'a>(ds: &'a Dataset, cfg: &EnsembleConfig) -> Result<&'a [i64]> {
    if cfg.labels == "chosen" {
        return Ok(&ds.actions);
    }
    ds.effective_actions.as_deref().ok_or_else(|| {
        anyhow::anyhow!(
            "ensemble.labels = \"effective\": the dataset records no effective actions (made by an \
             older adaplan); regenerate it with `adaplan data gen` or set ensemble.labels = \"chosen\""
        )
    })
}

/// One minibatch stream per member, keyed by (seed, member).
pub fn member_streams(seed: u64, members: usize) -> Vec<Stream> {
    (0..members as u64)
        .map(|mi| Stream::new(seed, &[0xE5E, mi]))
        .collect()
}

/// The next minibatch of `b` pair indices in 0..n for every member, member after member.
pub fn draw(streams: &mut [Stream], b: usize, n: usize) -> Vec<usize> {
    streams
        .iter_mut()
        .flat_map(|s| (0..b).map(move |_| s.below(n)))
        .collect()
}

/// Trains a fresh ensemble; `on_step(step, loss)` is called every `log_every` steps.
/// The training pairs and the held-out pairs of the dataset's episode split, `view` applied
/// to both (the identity for the ensemble, `Pairs::state_only` for behaviour cloning).
pub fn split_pairs(
    ds: &Dataset,
    norm: &Normalizer,
    (cfg, seed): (&EnsembleConfig, u64),
    view: fn(Pairs) -> Pairs,
) -> Result<(Pairs, Pairs)> {
    cfg.validate()?;
    let (train_eps, held_eps) = split_episodes(ds.n_episodes(), cfg.holdout, seed);
    let labels_of = labels(ds, cfg)?;
    Ok((
        view(Pairs::from_dataset(ds, labels_of, norm, &train_eps)),
        view(Pairs::from_dataset(ds, labels_of, norm, &held_eps)),
    ))
}

pub fn train(
    ctx: &GpuContext,
    cfg: &EnsembleConfig,
    seed: u64,
    ds: &Dataset,
    norm: &Normalizer,
    on_step: impl FnMut(usize, f64),
) -> Result<(MlpEnsemble, EnsembleReport)> {
    let pairs = split_pairs(ds, norm, (cfg, seed), |p| p)?;
    fit(ctx, (cfg, seed), ds.n_actions, pairs, on_step)
}

/// Trains `cfg.members` MLPs on `train_pairs` and assesses them on `held` (on the training
/// pairs when nothing is held out).
pub fn fit(
    ctx: &GpuContext,
    (cfg, seed): (&EnsembleConfig, u64),
    classes: usize,
    (train_pairs, held): (Pairs, Pairs),
    mut on_step: impl FnMut(usize, f64),
) -> Result<(MlpEnsemble, EnsembleReport)> {
    cfg.validate()?;
    let obs_dim = train_pairs.dim;
    if train_pairs.is_empty() {
        bail!("ensemble: the dataset has no consecutive state pairs to train on");
    }
    let shape = Shape {
        members: cfg.members,
        obs: obs_dim,
        hidden: cfg.hidden,
        classes,
    };
    let mut ens = MlpEnsemble::new(ctx, shape, seed)?;
    ens.adam.lr = cfg.learning_rate;
    let b = cfg.batch_size;
    let d2 = 2 * obs_dim;
    let m = cfg.members;
    // Each member its own minibatches, from its own stream: the members differ in their data
    // order as well as their initialisation.
    let x = ctx.zeros("batch.pairs", &[m, b, d2], DType::F32)?;
    let labels = ctx.zeros("batch.labels", &[m * b], DType::U32)?;
    let mask = ctx.upload_f32("batch.mask", &[b], &vec![1.0; b])?;
    let mut rngs = member_streams(seed, m);
    let mut curve = Vec::new();
    let mut xb = vec![0f32; m * b * d2];
    let mut lb = vec![0u32; m * b];
    for step in 1..=cfg.steps {
        for (r, j) in draw(&mut rngs, b, train_pairs.len())
            .into_iter()
            .enumerate()
        {
            xb[r * d2..(r + 1) * d2].copy_from_slice(&train_pairs.x[j * d2..(j + 1) * d2]);
            lb[r] = train_pairs.labels[j];
        }
        ctx.write_f32(&x, &xb)?;
        ctx.write_u32(&labels, &lb)?;
        ens.train_step(ctx, &x, &labels, &mask)?;
        if step % cfg.log_every == 0 || step == cfg.steps {
            let loss = ens.read_loss(ctx)?;
            let mean = loss.iter().map(|&l| l as f64).sum::<f64>() / loss.len() as f64;
            if !mean.is_finite() {
                bail!("ensemble: loss became {mean} at step {step}");
            }
            curve.push((step, mean));
            on_step(step, mean);
        }
    }
    let eval_on = if held.is_empty() { &train_pairs } else { &held };
    let a = assess(ctx, &mut ens, eval_on)?;
    Ok((
        ens,
        EnsembleReport {
            members: a.members,
            mean: a.mean,
            gate_pass_rate: a.gate_pass_rate,
            train_pairs: train_pairs.len(),
            heldout_pairs: held.len(),
            loss_curve: curve,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calibration_of_a_perfectly_calibrated_predictor() {
        // Confidence 0.75 on class 0; right 3 times in 4: accuracy 0.75, ECE 0.
        let p = [0.75f32, 0.25].repeat(4);
        let c = calibration(&p, &[0, 0, 0, 1], 2);
        assert!(
            (c.accuracy - 0.75).abs() < 1e-12 && c.ece.abs() < 1e-7,
            "{c:?}"
        );
        // Always confident, always wrong: ECE 1.
        let c = calibration(&[1.0, 0.0], &[1], 2);
        assert!((c.ece - 1.0).abs() < 1e-7);
    }

    #[test]
    fn gate_pass_rate_counts_pairs_strictly_below_each_threshold() {
        let total = [0.01f32, 0.07, 0.2, 0.5, 1.2];
        let epistemic = [0.0f32, 0.0, 0.04, 0.1, 0.31];
        let r = gate_pass_rate(&total, &epistemic, &[0.05, 0.1, 1.0]);
        assert_eq!(
            r,
            vec![
                GatePass {
                    epsilon: 0.05,
                    total: 0.2,
                    epistemic: 0.6
                },
                GatePass {
                    epsilon: 0.1,
                    total: 0.4,
                    epistemic: 0.6
                },
                GatePass {
                    epsilon: 1.0,
                    total: 0.8,
                    epistemic: 1.0
                },
            ]
        );
        let json = serde_json::to_string(&r[1]).unwrap();
        assert_eq!(json, r#"{"epsilon":0.1,"total":0.4,"epistemic":0.6}"#);
    }

    #[test]
    fn each_member_draws_its_own_minibatches_repeatably() {
        let draws = |seed| draw(&mut member_streams(seed, 3), 64, 10_000);
        let a = draws(7);
        assert_eq!(a.len(), 3 * 64);
        assert_eq!(a, draws(7), "the same seed, the same batches");
        assert_ne!(a, draws(8));
        let (m0, m1, m2) = (&a[..64], &a[64..128], &a[128..]);
        assert!(
            m0 != m1 && m1 != m2 && m0 != m2,
            "members share a minibatch"
        );
        let same = m0.iter().zip(m1).filter(|(x, y)| x == y).count();
        assert!(same < 4, "{same} of 64 indices shared");
    }

    #[test]
    fn state_only_pairs_repeat_the_state() {
        let p = Pairs {
            x: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0],
            labels: vec![0, 3],
            dim: 2,
        }
        .state_only();
        assert_eq!(p.x, [1.0, 2.0, 1.0, 2.0, 5.0, 6.0, 5.0, 6.0]);
        assert_eq!(p.labels, [0, 3]);
    }

    #[test]
    fn split_is_seeded_and_disjoint() {
        let (a, b) = split_episodes(50, 0.2, 3);
        assert_eq!((a.len(), b.len()), (40, 10));
        assert!(b.iter().all(|e| !a.contains(e)));
        assert_eq!(split_episodes(50, 0.2, 3), (a, b));
    }
}
