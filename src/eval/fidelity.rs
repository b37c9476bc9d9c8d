//! How well the planner predicts the data: several plans drawn from each of many dataset
//! states, set beside what the data policy actually did next, per observation feature, and
//! beside two guesses that need no model ("nothing moves" and constant velocity). A plan is a
//! sample, so one plan against one recorded future favours a blurred point guess; the best of
//! n plans says whether the recorded future is among what the model proposes, the mean of n
//! what a typical plan looks like. Action match is scored against the labels the ensemble was
//! trained on (the effective actions where the dataset has them), so a perfect plan reaches the
//! recorded pair's score, not a cap set by sampled labels.

use super::suite::Stack;
use crate::data::dataset::Dataset;
use crate::data::normalizer::Normalizer;
use crate::data::spread::{group_dims, group_errors, group_names};
use crate::plan::gate::Prediction;
use crate::plan::planner::{ActionSource, PlanSource};
use anyhow::{Result, bail};
use serde::Serialize;

/// Plans per sampling call (bounds the GPU workspace).
const CHUNK: usize = 64;

/// A guess of the next raw observation from the current one (`None`: no guess possible).
pub type Extrapolate<'a> = &'a dyn Fn(&[f32]) -> Option<Vec<f32>>;

/// What to score and how the observation reads.
pub struct FidelitySpec<'a> {
    /// Dataset states planned from.
    pub states: usize,
    /// Plans drawn from each state.
    pub plans_per_state: usize,
    pub seed: u64,
    /// The observation's feature columns (rows x features, row-major).
    pub features: Vec<String>,
    /// The constant-velocity guess of the next raw observation, where the observation has one.
    pub constant_velocity: Option<Extrapolate<'a>>,
    /// For dataset step t: per observation row, whether it shows the same vehicle at t + 1
    /// (`None`: not known).
    pub row_kept: Option<RowKept<'a>>,
}

/// See `FidelitySpec::row_kept`.
pub type RowKept<'a> = &'a dyn Fn(usize) -> Option<Vec<bool>>;

/// Mean absolute errors (normalised units) of one feature group.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct Errors {
    /// Over all plans.
    pub plan_mean: f64,
    /// Of the plan closest to the recorded future (chosen over all features).
    pub plan_best: f64,
    /// Of the plans' mean, a point guess (near the model's conditional mean for many plans).
    pub plan_centroid: f64,
    /// The plans' continuous ranked probability score per value (mean error less half the
    /// mean distance between two plans, over pairs i != j): a proper score, lowest in
    /// expectation for plans drawn from the recorded future's own distribution given s_0, where
    /// a point guess (persistence) scores its error. `None` with one plan per state.
    pub plan_crps: Option<f64>,
    /// "Nothing moves": the current state repeated.
    pub persistence: f64,
    /// Constant velocity from the current state (`None`: the observation has no x / vx).
    pub constant_velocity: Option<f64>,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct FeatureErrors {
    /// A feature column's name, or "all".
    pub feature: String,
    /// The next state, s_1.
    pub next: Errors,
    /// Every planned state h = 1..H-1 while the episode lasts.
    pub horizon: Errors,
}

#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct Fidelity {
    pub states: usize,
    pub plans_per_state: usize,
    /// "all" first, then one row per feature column, then (observations of several rows) the
    /// ego's row and the other rows.
    pub features: Vec<FeatureErrors>,
    /// "effective" or "executed": what the action match is scored against.
    pub labels: String,
    /// Share of plans where the ensemble's action on (s_0, s_hat_1) is the label a_0.
    pub plan_action_match: f64,
    /// The same on the recorded pair (s_0, s_1): what a perfect plan's first step scores.
    pub data_action_match: f64,
    /// Share of each action (by index) among those the ensemble reads off the plans' first
    /// steps, and among the labels: a planner that under-draws an action shows it here.
    pub plan_action_shares: Vec<f64>,
    pub label_action_shares: Vec<f64>,
    /// Mean signed error of the ego's vx at s_1 over all plans, plan minus recorded
    /// (normalised units; `None` without a vx feature): above 0, plans speed the ego up more
    /// than the data policy did.
    pub ego_vx_bias: Option<f64>,
    /// The recorded mean change of the ego's vx from s_0 to s_1, for scale.
    pub ego_vx_change: Option<f64>,
    /// The next state's error split by whether the recorded value moved at all.
    pub next_split: NextSplit,
}

/// s_1's values split into those the data left exactly as in s_0 (where "nothing moves" is
/// exact: a straight vehicle's y and vy, presence, a row that keeps its vehicle) and the rest,
/// so an excess over persistence can be placed (normalised units per value).
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct NextSplit {
    /// Share of the values equal in s_0 and the recorded s_1.
    pub share: f64,
    /// The plans' mean error on those values ("nothing moves" scores 0 there).
    pub plan_unchanged: f64,
    /// The plans' mean error on the values that moved, and "nothing moves"' there.
    pub plan_moved: f64,
    pub persistence_moved: f64,
    /// Where the rows' vehicles are known: the moved values of rows that show the same vehicle
    /// at s_0 and s_1, then of rows that show another one (or start or stop showing one).
    pub by_row: Option<[MovedPart; 2]>,
}

/// A part of s_1's moved values.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct MovedPart {
    /// Share of all s_1 values.
    pub share: f64,
    pub plan: f64,
    pub persistence: f64,
}

impl Fidelity {
    /// The all-feature row.
    pub fn all(&self) -> &FeatureErrors {
        &self.features[0]
    }
}

/// Sums of absolute errors per feature group (index 0: all), and their counts.
#[derive(Clone, Default)]
struct Acc {
    sum: Vec<f64>,
    count: Vec<usize>,
}

impl Acc {
    fn new(groups: usize) -> Acc {
        Acc {
            sum: vec![0.0; groups],
            count: vec![0; groups],
        }
    }
    fn add(&mut self, other: &[f64], n_per_group: &[usize]) {
        for (g, v) in other.iter().enumerate() {
            self.sum[g] += v;
            self.count[g] += n_per_group[g];
        }
    }
    fn mean(&self, g: usize) -> f64 {
        self.sum[g] / self.count[g].max(1) as f64
    }
}

/// Draws `states` seeded dataset states, plans `eval.fidelity_plans` times from each with the
/// stack's diffusion model and scores the plans against the recorded futures, reading the
/// observation as the config's `[env]` encodes it.
///
/// `rows`: also split the moved values by whether their row keeps its vehicle, replaying each
/// state's episode in the simulator (about a data step's time per replayed step, so `adaplan
/// sample --fidelity` does it and the evaluation report does not).
pub fn fidelity(
    stack: &mut Stack,
    ds: &Dataset,
    cfg: &crate::config::Config,
    states: usize,
    rows: bool,
) -> Result<Fidelity> {
    let env = crate::sim::HighwayEnv::new(&cfg.env)?;
    let obs = env.observer();
    let dt = 1.0 / cfg.env.policy_frequency as f64;
    let cv = |s: &[f32]| obs.constant_velocity(s, dt);
    let replay = match rows {
        true => Some(super::row_replay::RowReplay::new(&cfg.env, ds)?),
        false => None,
    };
    let kept = |t: usize| replay.as_ref().and_then(|r| r.kept(t));
    let spec = FidelitySpec {
        states,
        plans_per_state: cfg.eval.fidelity_plans,
        seed: cfg.seed,
        features: obs.features().to_vec(),
        constant_velocity: Some(&cv),
        row_kept: rows.then_some(&kept as RowKept),
    };
    score(
        &mut stack.plans,
        Some(&mut stack.actions),
        &stack.norm,
        ds,
        &spec,
    )
}

/// `fidelity` with any plan source, and an action source for the action match (without one
/// both matches are NaN).
pub fn score(
    plans: &mut dyn PlanSource,
    mut actions: Option<&mut dyn ActionSource>,
    norm: &Normalizer,
    ds: &Dataset,
    spec: &FidelitySpec,
) -> Result<Fidelity> {
    let d = ds.obs_dim;
    let h = plans.horizon();
    let nf = spec.features.len();
    if nf == 0 || !d.is_multiple_of(nf) {
        bail!(
            "planner fidelity: {} feature names do not divide observations of {d} values",
            nf
        );
    }
    let (n, per) = (spec.states, spec.plans_per_state.max(1));
    let usable = usable_transitions(ds);
    if usable.is_empty() || n == 0 {
        bail!("planner fidelity: the dataset has no transition with a next state to compare");
    }
    let (labels, label_name) = match &ds.effective_actions {
        Some(e) => (e, "effective"),
        None => (&ds.actions, "executed"),
    };
    let mut rng = crate::util::rng::Stream::new(spec.seed, &[0xF1DE]);
    let picks: Vec<(usize, usize)> = (0..n).map(|_| usable[rng.below(usable.len())]).collect();
    let scorer = Scorer {
        ds,
        norm,
        cv: spec.constant_velocity,
        d,
        h,
        nf,
        per,
        dims: group_dims(d, nf),
        // the ego is row 0: its vx is column `vx` of the first row
        vx: spec.features.iter().position(|f| f == "vx"),
        row_kept: spec.row_kept,
    };
    let mut tally = Tally::new(
        scorer.dims.len(),
        spec.constant_velocity.is_some(),
        ds.n_actions,
    );
    let states_per_call = (CHUNK / per).max(1);
    for (c, chunk) in picks.chunks(states_per_call).enumerate() {
        let base = (c * states_per_call * per) as u32;
        scorer.score_chunk((plans, &mut actions), base, chunk, labels, &mut tally)?;
    }
    let mut f = tally.finish(spec, label_name, (n, per, d > nf), scorer.vx);
    if actions.is_none() {
        f.plan_action_match = f64::NAN;
        f.data_action_match = f64::NAN;
    }
    Ok(f)
}

/// Every (t, end of t's episode) where t + 1 is still in t's episode.
fn usable_transitions(ds: &Dataset) -> Vec<(usize, usize)> {
    (0..ds.n_episodes())
        .flat_map(|e| {
            let r = ds.episode(e);
            (r.start..r.end.saturating_sub(1)).map(move |t| (t, r.end))
        })
        .collect()
}

/// What scoring every picked state shares: the data, the guesses and the sizes.
struct Scorer<'a> {
    ds: &'a Dataset,
    norm: &'a Normalizer,
    cv: Option<Extrapolate<'a>>,
    /// Observation values, plan horizon, feature columns, plans per state.
    d: usize,
    h: usize,
    nf: usize,
    per: usize,
    /// Values per feature group (index 0: all) of one state.
    dims: Vec<usize>,
    /// The ego's vx column, where the observation has one.
    vx: Option<usize>,
    row_kept: Option<RowKept<'a>>,
}

/// Running sums over all scored states.
struct Tally {
    /// [next, horizon] x [plan mean, plan best, persistence, constant velocity, plans' mean,
    /// distance between two plans].
    acc: [[Acc; 6]; 2],
    /// Whether the constant-velocity guess was possible at every step.
    cv_ok: bool,
    plan_matches: usize,
    data_matches: usize,
    /// Counts by action: read off the plans' first steps, and of the labels.
    plan_actions: Vec<usize>,
    label_actions: Vec<usize>,
    vx_bias: f64,
    vx_change: f64,
    /// [unchanged, moved, moved in a row that kept its vehicle, moved in one that did not] x
    /// (plans' error sum, their value count, persistence's error sum).
    split: [(f64, usize, f64); 4],
    /// Whether every scored state's rows were known.
    rows_known: bool,
}

impl Scorer<'_> {
    /// A copy of raw observation `v`, normalised.
    fn normed(&self, v: &[f32]) -> Vec<f32> {
        let mut v = v.to_vec();
        self.norm.normalize(&mut v);
        v
    }

    /// Plan j of state i among the `drawn` plans of a chunk.
    fn plan<'p>(&self, drawn: &'p [f32], i: usize, j: usize) -> &'p [f32] {
        let (per, hd) = (self.per, self.h * self.d);
        &drawn[(i * per + j) * hd..(i * per + j + 1) * hd]
    }

    /// Plans `per` times from each state of `chunk` (request ids from `base`) in one call,
    /// scores the plans, then scores the ensemble's actions on the plans' and recorded first
    /// steps in one call.
    fn score_chunk(
        &self,
        (plans, actions): (&mut dyn PlanSource, &mut Option<&mut dyn ActionSource>),
        base: u32,
        chunk: &[(usize, usize)],
        labels: &[i64],
        tally: &mut Tally,
    ) -> Result<()> {
        let (d, per) = (self.d, self.per);
        let s0: Vec<f32> = chunk
            .iter()
            .flat_map(|&(t, _)| std::iter::repeat_n(self.normed(self.ds.obs(t)), per).flatten())
            .collect();
        let req: Vec<u32> = (0..(chunk.len() * per) as u32).map(|i| base + i).collect();
        let drawn = plans.plan(&s0, &req)?;
        let mut pairs = Vec::with_capacity(chunk.len() * (per + 1) * 2 * d);
        for (i, &(t, end)) in chunk.iter().enumerate() {
            let s_0 = &s0[i * per * d..(i * per + 1) * d];
            self.score_state((i, t, end), s_0, &drawn, &mut pairs, tally);
        }
        let Some(actions) = actions else {
            return Ok(());
        };
        let pred = actions.predict(&pairs)?;
        for (i, &(t, _)) in chunk.iter().enumerate() {
            let a = labels[t] as usize;
            let row = &pred[i * (per + 1)..(i + 1) * (per + 1)];
            tally.plan_matches += row[..per].iter().filter(|p| p.action == a).count();
            tally.data_matches += usize::from(row[per].action == a);
            tally.count_actions(&row[..per], a);
        }
        Ok(())
    }

    /// Scores the plans of chunk state i (dataset step t of an episode ending at `end`, from
    /// normalised s_0) and the two guesses against the recorded future; appends the state's
    /// (s_0, s_1) pairs, each plan's then the recorded one, to `pairs`.
    fn score_state(
        &self,
        (i, t, end): (usize, usize, usize),
        s_0: &[f32],
        drawn: &[f32],
        pairs: &mut Vec<f32>,
        tally: &mut Tally,
    ) {
        let (d, nf) = (self.d, self.nf);
        let steps = self.h.min(end - t);
        let cv_rows = self.constant_velocity_rows(t, steps, &mut tally.cv_ok);
        let truth: Vec<Vec<f32>> = (1..steps)
            .map(|k| self.normed(self.ds.obs(t + k)))
            .collect();
        let plan_errs: Vec<[Vec<f64>; 2]> = (0..self.per)
            .map(|j| self.plan_errors(self.plan(drawn, i, j), &truth))
            .collect();
        let horizon_dims: Vec<usize> = self.dims.iter().map(|x| x * truth.len()).collect();
        for (w, count) in [(0, &self.dims), (1, &horizon_dims)] {
            for e in &plan_errs {
                tally.acc[w][0].add(&e[w], count);
            }
            let best = plan_errs
                .iter()
                .min_by(|a, b| a[w][0].total_cmp(&b[w][0]))
                .expect("at least one plan");
            tally.acc[w][1].add(&best[w], count);
        }
        self.score_spread(i, drawn, &truth, tally);
        for (k, tr) in truth.iter().enumerate() {
            let p = group_errors(s_0, tr, nf);
            let cvk = cv_rows.get(k).map(|g| group_errors(g, tr, nf));
            if k == 0 {
                tally.acc[0][2].add(&p, &self.dims);
                if let Some(e) = &cvk {
                    tally.acc[0][3].add(e, &self.dims);
                }
            }
            tally.acc[1][2].add(&p, &self.dims);
            if let Some(e) = &cvk {
                tally.acc[1][3].add(e, &self.dims);
            }
        }
        self.score_split((i, t), s_0, drawn, &truth[0], tally);
        for j in 0..self.per {
            let plan = self.plan(drawn, i, j);
            pairs.extend_from_slice(s_0);
            pairs.extend_from_slice(&plan[d..2 * d]);
            if let Some(c) = self.vx {
                tally.vx_bias += (plan[d + c] - truth[0][c]) as f64;
            }
        }
        if let Some(c) = self.vx {
            tally.vx_change += (truth[0][c] - s_0[c]) as f64;
        }
        pairs.extend_from_slice(s_0);
        pairs.extend(self.normed(self.ds.obs(t + 1)));
    }

    /// The plans' s_1 errors of chunk state i on the values `next` left as in `s_0`, and on
    /// the others beside persistence's.
    fn score_split(
        &self,
        (i, t): (usize, usize),
        s_0: &[f32],
        drawn: &[f32],
        next: &[f32],
        tally: &mut Tally,
    ) {
        let d = self.d;
        let kept = self.row_kept.and_then(|f| f(t));
        tally.rows_known &= kept.is_some();
        for (v, (&a, &b)) in s_0.iter().zip(next).enumerate() {
            let moved = a != b;
            let row = kept.as_ref().and_then(|k| k.get(v / self.nf));
            let by_row = row.filter(|_| moved).map(|&same| if same { 2 } else { 3 });
            for p in std::iter::once(usize::from(moved)).chain(by_row) {
                for j in 0..self.per {
                    tally.split[p].0 += (self.plan(drawn, i, j)[d + v] - b).abs() as f64;
                    tally.split[p].1 += 1;
                }
                tally.split[p].2 += (a - b).abs() as f64;
            }
        }
    }

    /// The centroid's errors and the distances between two plans of chunk state i.
    fn score_spread(&self, i: usize, drawn: &[f32], truth: &[Vec<f32>], tally: &mut Tally) {
        let (d, nf, per) = (self.d, self.nf, self.per);
        let row = |j: usize, k: usize| &self.plan(drawn, i, j)[(k + 1) * d..(k + 2) * d];
        for (k, tr) in truth.iter().enumerate() {
            let mut centroid = vec![0.0f32; d];
            for j in 0..per {
                centroid
                    .iter_mut()
                    .zip(row(j, k))
                    .for_each(|(c, v)| *c += v);
            }
            centroid.iter_mut().for_each(|c| *c /= per as f32);
            let mut e = vec![group_errors(&centroid, tr, nf)];
            for a in 0..per {
                for b in a + 1..per {
                    e.push(group_errors(row(a, k), row(b, k), nf));
                }
            }
            for w in (0..2).filter(|&w| w == 1 || k == 0) {
                tally.acc[w][4].add(&e[0], &self.dims);
                for pair in &e[1..] {
                    tally.acc[w][5].add(pair, &self.dims);
                }
            }
        }
    }

    /// The constant-velocity guesses of s_1..s_{steps-1} from dataset step t, extrapolated in
    /// raw units, then normalised; clears `cv_ok` at every step with no guess.
    fn constant_velocity_rows(&self, t: usize, steps: usize, cv_ok: &mut bool) -> Vec<Vec<f32>> {
        let mut guess = self.ds.obs(t).to_vec();
        let mut cv_rows = Vec::new();
        for _ in 1..steps {
            match self.cv.and_then(|f| f(&guess)) {
                Some(g) => {
                    cv_rows.push(self.normed(&g));
                    guess = g;
                }
                None => *cv_ok = false,
            }
        }
        cv_rows
    }

    /// One plan's per-group error sums against the recorded future `truth` (s_1..):
    /// [0] of the next state, [1] over the horizon.
    fn plan_errors(&self, plan: &[f32], truth: &[Vec<f32>]) -> [Vec<f64>; 2] {
        let (d, groups) = (self.d, self.dims.len());
        let mut hor = vec![0.0; groups];
        let mut next = vec![0.0; groups];
        for (k, tr) in truth.iter().enumerate() {
            let e = group_errors(&plan[(k + 1) * d..(k + 2) * d], tr, self.nf);
            if k == 0 {
                next = e.clone();
            }
            hor.iter_mut().zip(&e).for_each(|(a, b)| *a += b);
        }
        [next, hor]
    }
}

/// Each count over their sum (0 where there are none).
fn shares(counts: &[usize]) -> Vec<f64> {
    let total = counts.iter().sum::<usize>().max(1) as f64;
    counts.iter().map(|&c| c as f64 / total).collect()
}

impl Tally {
    /// Counts the actions read off one state's plans and its label `a`; an action past the
    /// counts' range (a source with more actions than the data) is left out.
    fn count_actions(&mut self, plans: &[Prediction], a: usize) {
        for p in plans {
            if let Some(c) = self.plan_actions.get_mut(p.action) {
                *c += 1;
            }
        }
        if let Some(c) = self.label_actions.get_mut(a) {
            *c += 1;
        }
    }

    /// Zero sums over `groups` feature groups; `cv_ok`: whether there is a constant-velocity guess.
    fn new(groups: usize, cv_ok: bool, n_actions: usize) -> Tally {
        Tally {
            acc: std::array::from_fn(|_| std::array::from_fn(|_| Acc::new(groups))),
            cv_ok,
            plan_matches: 0,
            data_matches: 0,
            plan_actions: vec![0; n_actions],
            label_actions: vec![0; n_actions],
            vx_bias: 0.0,
            vx_change: 0.0,
            split: [(0.0, 0, 0.0); 4],
            rows_known: true,
        }
    }

    /// The means over `n` states of `per` plans each, one row per feature group (and one for
    /// the ego's row and one for the others' where the observation has `rows`).
    fn finish(
        self,
        spec: &FidelitySpec,
        label_name: &str,
        (n, per, rows): (usize, usize, bool),
        vx: Option<usize>,
    ) -> Fidelity {
        let errors = |w: usize, g: usize| Errors {
            plan_mean: self.acc[w][0].mean(g),
            plan_best: self.acc[w][1].mean(g),
            plan_centroid: self.acc[w][4].mean(g),
            plan_crps: (per > 1).then(|| self.acc[w][0].mean(g) - 0.5 * self.acc[w][5].mean(g)),
            persistence: self.acc[w][2].mean(g),
            constant_velocity: self.cv_ok.then(|| self.acc[w][3].mean(g)),
        };
        let features = group_names(&spec.features, rows)
            .into_iter()
            .enumerate()
            .map(|(g, feature)| FeatureErrors {
                feature,
                next: errors(0, g),
                horizon: errors(1, g),
            })
            .collect();
        Fidelity {
            states: n,
            plans_per_state: per,
            features,
            labels: label_name.into(),
            plan_action_match: self.plan_matches as f64 / (n * per) as f64,
            data_action_match: self.data_matches as f64 / n as f64,
            plan_action_shares: shares(&self.plan_actions),
            label_action_shares: shares(&self.label_actions),
            ego_vx_bias: vx.map(|_| self.vx_bias / (n * per) as f64),
            ego_vx_change: vx.map(|_| self.vx_change / n as f64),
            next_split: self.next_split(per),
        }
    }

    fn next_split(&self, per: usize) -> NextSplit {
        let values = (self.split[0].1 + self.split[1].1).max(1) as f64;
        let part = |p: usize| {
            let (sum, n, persistence) = self.split[p];
            MovedPart {
                share: n as f64 / values,
                plan: sum / n.max(1) as f64,
                persistence: persistence / (n / per.max(1)).max(1) as f64,
            }
        };
        let (unchanged, moved) = (part(0), part(1));
        NextSplit {
            share: unchanged.share,
            plan_unchanged: unchanged.plan,
            plan_moved: moved.plan,
            persistence_moved: moved.persistence,
            by_row: self.rows_known.then(|| [part(2), part(3)]),
        }
    }
}

impl Fidelity {
    /// A markdown section for table.md.
    pub fn markdown(&self) -> String {
        let cv = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.4}"));
        let table = |pick: &dyn Fn(&FeatureErrors) -> &Errors| {
            let mut s = format!(
                "| feature | plan (mean of {0}) | best of {0} | mean of {0} plans | CRPS of {0} | \"nothing moves\" | constant velocity |\n|---|---:|---:|---:|---:|---:|---:|\n",
                self.plans_per_state
            );
            for f in &self.features {
                let e = pick(f);
                s += &format!(
                    "| {} | {:.4} | {:.4} | {:.4} | {} | {:.4} | {} |\n",
                    f.feature,
                    e.plan_mean,
                    e.plan_best,
                    e.plan_centroid,
                    cv(e.plan_crps),
                    e.persistence,
                    cv(e.constant_velocity)
                );
            }
            s
        };
        format!(
            "### Planner fidelity ({} dataset states, {} plans each)\n\n\
             Mean absolute error of the next state, per feature (normalised units). CRPS is the \
             plans' mean error less half the mean distance between two of them: a point guess \
             scores its error, and plans drawn from the data's own distribution score lowest.\n\n{}\n\
             {}\n\
             Over the plan (h = 1..H-1 while the episode lasts):\n\n{}\n\
             | ensemble picks the {} action | on (s_0, plan's s_1) | on the recorded (s_0, s_1) |\n|---|---:|---:|\n\
             | share | {:.3} | {:.3} |\n{}{}",
            self.states,
            self.plans_per_state,
            table(&|f| &f.next),
            self.next_split.markdown(),
            table(&|f| &f.horizon),
            self.labels,
            self.plan_action_match,
            self.data_action_match,
            match (self.ego_vx_bias, self.ego_vx_change) {
                (Some(b), Some(c)) => format!(
                    "\nThe ego's vx at s_1, signed: plan minus recorded {b:+.4} (the recorded change s_1 - s_0: {c:+.4}; normalised units).\n"
                ),
                _ => String::new(),
            },
            self.action_shares_markdown(),
        )
    }

    /// The actions read off the plans' first steps beside the labels' (empty without them).
    fn action_shares_markdown(&self) -> String {
        let (p, l) = (&self.plan_action_shares, &self.label_action_shares);
        if p.iter().all(|&x| x == 0.0) {
            return String::new();
        }
        let names = ["LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER"];
        let mut s = format!(
            "\n| action | share of the plans' first steps | share of the {} labels |\n|---|---:|---:|\n",
            self.labels
        );
        for (i, (a, b)) in p.iter().zip(l).enumerate() {
            let name = match p.len() {
                5 => names[i].to_string(),
                _ => format!("action {i}"),
            };
            s += &format!("| {name} | {a:.3} | {b:.3} |\n");
        }
        s
    }
}

impl NextSplit {
    fn markdown(&self) -> String {
        let u = self.share;
        format!(
            "Where the next state's error lies: {:.1} % of s_1's values equal s_0's (\"nothing moves\" is exact there); the plans miss them by {:.4} per value. On the values that moved the plans miss by {:.4}, \"nothing moves\" by {:.4}. Of the plans' mean error, {:.4} comes from the unchanged values and {:.4} from the moved ones (\"nothing moves\": 0 and {:.4}).\n",
            100.0 * u,
            self.plan_unchanged,
            self.plan_moved,
            self.persistence_moved,
            u * self.plan_unchanged,
            (1.0 - u) * self.plan_moved,
            (1.0 - u) * self.persistence_moved,
        ) + &match &self.by_row {
            Some([k, c]) => format!(
                "Of the moved values, {:.1} % of all are in rows that show the same vehicle at s_0 and s_1 (plans {:.4}, \"nothing moves\" {:.4}) and {:.1} % in rows whose vehicle changed (plans {:.4}, \"nothing moves\" {:.4}).\n",
                100.0 * k.share,
                k.plan,
                k.persistence,
                100.0 * c.share,
                c.plan,
                c.persistence
            ),
            None => String::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::dataset::EpisodeData;
    use crate::data::normalizer::NormKind;
    use crate::plan::gate::Prediction;

    const H: usize = 4;
    const STEP: f32 = 0.01;

    /// One-dimensional states, strictly increasing over the whole dataset, so a state names
    /// its transition; s_t+1 - s_t = STEP * (a_t + 1).
    fn data() -> Dataset {
        let mut ds = Dataset::new(1, 5, "{}".into());
        let mut s = -0.9f32;
        for e in 0..6 {
            let len = 3 + e;
            let (mut obs, mut act) = (Vec::new(), Vec::new());
            for t in 0..len {
                let a = ((t * 7 + e) % 5) as i64;
                obs.push(s);
                act.push(a);
                s += STEP * (a + 1) as f32;
            }
            s += 0.05;
            ds.push(EpisodeData {
                seed: e as u64,
                observations: obs,
                actions: act,
                effective: Vec::new(),
                rewards: vec![0.0; len],
                terminated: false,
                truncated: true,
            });
        }
        ds
    }

    /// Reads the action off the step size, as the ensemble would from a perfect plan.
    struct StepReader;
    impl ActionSource for StepReader {
        fn predict(&mut self, pairs: &[f32]) -> Result<Vec<Prediction>> {
            Ok(pairs
                .chunks(2)
                .map(|p| Prediction {
                    action: (((p[1] - p[0]) / STEP).round() as i64 - 1).clamp(0, 4) as usize,
                    entropy: 0.0,
                    aleatoric: 0.0,
                })
                .collect())
        }
    }

    /// Plans the recorded future (oracle) or "nothing moves"; plan j of a state is shifted by
    /// `spread * j` after its first row, so only one of n plans is exact.
    struct Stub<'a> {
        ds: &'a Dataset,
        oracle: bool,
        spread: f32,
        per: u32,
    }
    impl PlanSource for Stub<'_> {
        fn horizon(&self) -> usize {
            H
        }
        fn plan(&mut self, s0: &[f32], req: &[u32]) -> Result<Vec<f32>> {
            let obs = &self.ds.observations;
            let oracle = self.oracle;
            Ok(s0
                .iter()
                .zip(req)
                .flat_map(|(&s, &r)| {
                    // the nearest state: the normaliser round-trip may move the last bit
                    let gap = |o: f32| (o - s).abs();
                    let t = (0..obs.len())
                        .min_by(|&a, &b| gap(obs[a]).total_cmp(&gap(obs[b])))
                        .unwrap();
                    let end = (0..self.ds.n_episodes())
                        .map(|e| self.ds.episode(e))
                        .find(|r| r.contains(&t))
                        .unwrap()
                        .end;
                    let shift = self.spread * (r % self.per) as f32;
                    (0..H).map(move |k| {
                        let v = match oracle && t + k < end {
                            true => obs[t + k],
                            false => s,
                        };
                        if k == 0 { v } else { v + shift }
                    })
                })
                .collect())
        }
        fn nfe_per_call(&self) -> usize {
            1
        }
    }

    /// "Constant velocity" for these states: one STEP on.
    fn one_step(s: &[f32]) -> Option<Vec<f32>> {
        Some(s.iter().map(|x| x + STEP).collect())
    }

    fn spec(per: usize) -> FidelitySpec<'static> {
        FidelitySpec {
            states: 100,
            plans_per_state: per,
            seed: 7,
            features: vec!["x".into()],
            constant_velocity: Some(&one_step),
            row_kept: None,
        }
    }

    fn run(ds: &Dataset, oracle: bool, spread: f32, per: usize) -> Fidelity {
        // min-max over [-1, 1] is the identity on these states
        let norm = Normalizer::fit(NormKind::Minmax, &[-1.0, 1.0], 1, 8).unwrap();
        let mut plans = Stub {
            ds,
            oracle,
            spread,
            per: per as u32,
        };
        score(&mut plans, Some(&mut StepReader), &norm, ds, &spec(per)).unwrap()
    }

    #[test]
    fn a_perfect_plan_scores_zero_error_and_the_recorded_actions() {
        let f = run(&data(), true, 0.0, 1);
        assert_eq!((f.states, f.labels.as_str()), (100, "executed"));
        let all = f.all();
        assert!(
            all.next.plan_mean < 1e-6 && all.horizon.plan_mean < 1e-6,
            "{f:?}"
        );
        assert_eq!(f.features[1].feature, "x");
        assert_eq!(f.data_action_match, 1.0);
        assert_eq!(f.plan_action_match, 1.0);
        // every plan reads as its label, so the two action mixes are one
        assert_eq!(f.plan_action_shares.len(), 5);
        assert_eq!(f.plan_action_shares, f.label_action_shares);
        assert!((f.label_action_shares.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(f.markdown().contains("| FASTER | "), "{}", f.markdown());
        // persistence misses by one to five steps; constant velocity (one step) by zero to four
        assert!(all.next.persistence >= STEP as f64 * 0.99, "{f:?}");
        assert!(all.horizon.persistence > all.next.persistence, "{f:?}");
        let cv = all.next.constant_velocity.unwrap();
        assert!(cv < all.next.persistence - STEP as f64 * 0.99, "{f:?}");
    }

    #[test]
    fn best_of_n_finds_the_one_exact_plan_among_shifted_ones() {
        let f = run(&data(), true, 0.003, 8);
        assert_eq!(f.ego_vx_bias, None, "no vx feature");
        let all = f.all();
        assert!(all.next.plan_best < 1e-6, "{f:?}");
        // shifts 0, 0.003, ..., 0.021: a mean of 0.0105
        assert!((all.next.plan_mean - 0.0105).abs() < 1e-5, "{f:?}");
        assert!((all.horizon.plan_mean - 0.0105).abs() < 1e-5, "{f:?}");
        assert_eq!(f.plans_per_state, 8);
        // the centroid is shifted by the mean shift; two plans lie 3 shifts apart on average
        // (2 sum_d d (8 - d) / 56 = 3), so the CRPS is 0.0105 - 0.0045
        assert!((all.next.plan_centroid - 0.0105).abs() < 1e-5, "{f:?}");
        assert!((all.next.plan_crps.unwrap() - 0.006).abs() < 1e-5, "{f:?}");
        assert!(
            (all.horizon.plan_crps.unwrap() - 0.006).abs() < 1e-5,
            "{f:?}"
        );
        // one row only: no ego / other rows split
        assert_eq!(f.features.len(), 2);
    }

    #[test]
    fn a_still_plan_scores_the_persistence_baseline() {
        let f = run(&data(), false, 0.0, 2);
        let all = f.all();
        assert!(
            (all.next.plan_mean - all.next.persistence).abs() < 1e-9,
            "{f:?}"
        );
        assert!(
            (all.horizon.plan_mean - all.horizon.persistence).abs() < 1e-9,
            "{f:?}"
        );
        // identical plans: the centroid is each plan, the CRPS its error
        assert!((all.next.plan_centroid - all.next.persistence).abs() < 1e-9);
        assert!((all.next.plan_crps.unwrap() - all.next.persistence).abs() < 1e-9);
        // a zero step reads as action 0, which is about a fifth of the data
        assert!(
            f.plan_action_match > 0.05 && f.plan_action_match < 0.5,
            "{f:?}"
        );
        assert_eq!(f.data_action_match, 1.0);
        // ... every plan, so its action mix is all action 0, and it matches where the label is
        assert_eq!(f.plan_action_shares, [1.0, 0.0, 0.0, 0.0, 0.0]);
        assert!((f.plan_action_match - f.label_action_shares[0]).abs() < 1e-12);
    }

    #[test]
    fn action_match_is_scored_against_the_effective_labels_where_recorded() {
        // Executed labels shifted by one: only the effective ones are what the steps show.
        let mut ds = data();
        ds.effective_actions = Some(ds.actions.clone());
        ds.actions.iter_mut().for_each(|a| *a = (*a + 1) % 5);
        let f = run(&ds, true, 0.0, 1);
        assert_eq!(f.labels, "effective");
        assert_eq!((f.plan_action_match, f.data_action_match), (1.0, 1.0));
        let md = f.markdown();
        assert!(
            md.contains("### Planner fidelity (100 dataset states, 1 plans each)"),
            "{md}"
        );
        assert!(
            md.contains("| ensemble picks the effective action |"),
            "{md}"
        );
    }

    #[test]
    fn the_ego_vx_bias_is_the_plans_signed_error() {
        // The one feature read as the ego's vx: shifted plans overshoot by 0.0105 on average.
        let ds = data();
        let norm = Normalizer::fit(NormKind::Minmax, &[-1.0, 1.0], 1, 8).unwrap();
        let mut plans = Stub {
            ds: &ds,
            oracle: true,
            spread: 0.003,
            per: 8,
        };
        let mut sp = spec(8);
        sp.features = vec!["vx".into()];
        let f = score(&mut plans, Some(&mut StepReader), &norm, &ds, &sp).unwrap();
        assert!((f.ego_vx_bias.unwrap() - 0.0105).abs() < 1e-5, "{f:?}");
        // recorded steps are STEP * (a + 1): between one and five steps
        let c = f.ego_vx_change.unwrap();
        assert!(c > STEP as f64 && c < 5.0 * STEP as f64, "{f:?}");
        assert!(
            f.markdown().contains("plan minus recorded +0.0105"),
            "{}",
            f.markdown()
        );
    }

    /// Every planned state is s_0 shifted by `by` in every value.
    struct Shifted {
        d: usize,
        by: f32,
    }
    impl PlanSource for Shifted {
        fn horizon(&self) -> usize {
            H
        }
        fn plan(&mut self, s0: &[f32], _req: &[u32]) -> Result<Vec<f32>> {
            let by = self.by;
            let mut out = Vec::new();
            for s in s0.chunks(self.d) {
                out.extend_from_slice(s);
                (1..H).for_each(|_| out.extend(s.iter().map(|&v| v + by)));
            }
            Ok(out)
        }
        fn nfe_per_call(&self) -> usize {
            1
        }
    }

    #[test]
    fn the_next_state_error_splits_into_values_that_stayed_and_that_moved() {
        // Two values a state: a constant (0.5), and data()'s rising one.
        let one = data();
        let mut ds = Dataset::new(2, 5, "{}".into());
        for e in 0..one.n_episodes() {
            let r = one.episode(e);
            ds.push(EpisodeData {
                seed: e as u64,
                observations: one.observations[r.clone()]
                    .iter()
                    .flat_map(|&x| [0.5, x])
                    .collect(),
                actions: one.actions[r.clone()].to_vec(),
                effective: Vec::new(),
                rewards: vec![0.0; r.len()],
                terminated: false,
                truncated: true,
            });
        }
        let norm = Normalizer::fit(NormKind::Minmax, &[-1.0, -1.0, 1.0, 1.0], 2, 8).unwrap();
        let mut plans = Shifted { d: 2, by: 0.001 };
        let mut sp = spec(2);
        sp.features = vec!["y".into(), "x".into()];
        sp.constant_velocity = None;
        let f = score(&mut plans, None, &norm, &ds, &sp).unwrap();
        let u = &f.next_split;
        assert!((u.share - 0.5).abs() < 1e-12, "{u:?}");
        assert!((u.plan_unchanged - 0.001).abs() < 1e-6, "{u:?}");
        // every recorded step is at least 0.01, so the shifted plan is 0.001 nearer than s_0
        assert!(
            (u.persistence_moved - u.plan_moved - 0.001).abs() < 1e-6,
            "{u:?}"
        );
        assert!(u.persistence_moved >= STEP as f64 * 0.99, "{u:?}");
        // the split adds up to the all-feature error
        let all = f.all().next.plan_mean;
        assert!((0.5 * u.plan_unchanged + 0.5 * u.plan_moved - all).abs() < 1e-6);
        assert!(f.markdown().contains("50.0 % of s_1's values equal s_0's"));
        assert_eq!(u.by_row, None, "rows not known");
        // Rows known: the one row keeps its vehicle at even steps only.
        let even = |t: usize| Some(vec![t.is_multiple_of(2)]);
        sp.row_kept = Some(&even);
        let g = score(&mut plans, None, &norm, &ds, &sp).unwrap();
        let [k, c] = g.next_split.by_row.clone().unwrap();
        assert!(k.share > 0.1 && c.share > 0.1, "{k:?} {c:?}");
        assert!((k.share + c.share - 0.5).abs() < 1e-12, "the moved half");
        let w = |p: &MovedPart, x: f64| p.share * x;
        let moved = w(&k, k.plan) + w(&c, c.plan);
        assert!(
            (moved - 0.5 * g.next_split.plan_moved).abs() < 1e-9,
            "{g:?}"
        );
        let still = w(&k, k.persistence) + w(&c, c.persistence);
        assert!(
            (still - 0.5 * g.next_split.persistence_moved).abs() < 1e-9,
            "{g:?}"
        );
        assert!(g.markdown().contains("in rows whose vehicle changed"));
        // one rising value: nothing stays
        assert_eq!(run(&data(), true, 0.0, 1).next_split.share, 0.0);
    }

    #[test]
    fn an_empty_dataset_is_an_error() {
        let ds = Dataset::new(1, 5, "{}".into());
        let norm = Normalizer::fit(NormKind::Minmax, &[-1.0, 1.0], 1, 8).unwrap();
        let mut plans = Stub {
            ds: &ds,
            oracle: true,
            spread: 0.0,
            per: 1,
        };
        let e = score(&mut plans, Some(&mut StepReader), &norm, &ds, &spec(1)).unwrap_err();
        assert!(e.to_string().contains("no transition"), "{e}");
    }
}
