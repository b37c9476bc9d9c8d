//! Simulator cases: policy steps per second of adaplan's highway-env port beside highway-env
//! itself, one environment and one per core (adaplan: rayon threads; highway-env: gymnasium's
//! AsyncVectorEnv, one process per environment). Both draw the golden traces' weighted random
//! meta-actions from a seeded stream per environment and reset finished episodes inside the
//! timed loop.

use super::ab;
use super::plan::Plan;
use super::py::{self, PyWorker};
use super::report::{Row, Side};
use crate::sim::{EnvConfig, HighwayEnv};
use anyhow::{Context, Result};
use rand::RngExt;
use rayon::prelude::*;
use serde_json::json;

/// P(action) of the golden traces: LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER.
const ACTION_WEIGHTS: [f64; 5] = [0.15, 0.35, 0.15, 0.20, 0.15];

fn weighted_action(rng: &mut rand_pcg::Pcg64) -> usize {
    let mut u: f64 = rng.random();
    for (a, w) in ACTION_WEIGHTS.iter().enumerate() {
        if u < *w {
            return a;
        }
        u -= w;
    }
    ACTION_WEIGHTS.len() - 1
}

/// The actions a simulator measurement plays.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SimPolicy {
    /// The golden traces' weighted random meta-actions, one seeded stream per environment.
    Weighted,
    /// One action throughout (e.g. 1, IDLE).
    Constant(usize),
}

/// What one simulator measurement runs.
#[derive(Clone, Debug)]
pub struct SimCase {
    pub preset: String,
    pub envs: usize,
    /// rayon threads stepping the environments.
    pub threads: usize,
    /// Policy steps per environment per repetition.
    pub steps: usize,
    pub seed: u64,
    pub policy: SimPolicy,
}

/// `envs` environments of one preset, each with its own action stream, stepped in parallel
/// and reset inside the timed loop when their episode ends.
pub struct SimRunner {
    envs: Vec<(HighwayEnv, rand_pcg::Pcg64)>,
    pool: rayon::ThreadPool,
    pub case: SimCase,
    /// Vehicles on the road (the ego included).
    pub vehicles: usize,
}

impl SimRunner {
    pub fn new(case: SimCase) -> Result<SimRunner> {
        let cfg = EnvConfig::preset(&case.preset)?;
        let envs = (0..case.envs)
            .map(|i| {
                let mut env = HighwayEnv::new(&cfg)?;
                env.reset(case.seed + i as u64);
                let rng = rand_pcg::Pcg64::new(case.seed as u128, 0x5eed + i as u128);
                Ok((env, rng))
            })
            .collect::<Result<Vec<_>>>()?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(case.threads)
            .build()
            .context("building the simulator thread pool")?;
        let vehicles = cfg.vehicles_count + 1;
        Ok(SimRunner {
            envs,
            pool,
            case,
            vehicles,
        })
    }

    /// Steps every environment `case.steps` times; the seconds it took.
    pub fn rep(&mut self) -> Result<f64> {
        let (steps, policy) = (self.case.steps, self.case.policy);
        let envs = &mut self.envs;
        let (s, ()) = ab::seconds(|| {
            self.pool.install(|| {
                envs.par_iter_mut().try_for_each(|(env, rng)| {
                    for _ in 0..steps {
                        let a = match policy {
                            SimPolicy::Weighted => weighted_action(rng),
                            SimPolicy::Constant(a) => a,
                        };
                        if env.step(a)?.done() {
                            env.reset_unseeded();
                        }
                    }
                    anyhow::Ok(())
                })
            })
        })?;
        Ok(s)
    }
}

/// The simulator rows: each preset at 1 environment and at one per core.
pub fn rows(plan: &Plan, mut py: Option<&mut PyWorker>, seed: u64) -> Result<Vec<Row>> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut rows = Vec::new();
    for (i, preset) in plan.sim.presets.iter().enumerate() {
        for n in [1, cores] {
            let label = format!("{preset}, {n} env{}", if n == 1 { "" } else { "s" });
            let name = format!("sim {label}");
            let mut ours = SimRunner::new(SimCase {
                preset: preset.clone(),
                envs: n,
                threads: n,
                steps: plan.sim.steps[i],
                seed,
                policy: SimPolicy::Weighted,
            })
            .with_context(|| format!("case {name}"))?;
            let ref_steps = plan.sim.ref_steps[i];
            let req = json!({"case": "sim", "preset": preset, "envs": n,
                             "steps": ref_steps, "seed": seed});
            let mut theirs = py::setup(py.as_deref_mut(), &name, req);
            let mut a = || ours.rep();
            let (ta, tb) = py::time_against(&mut a, theirs.worker.as_deref_mut(), plan, &name)?;
            rows.push(Row {
                family: "simulator".into(),
                case: label,
                unit: "env steps".into(),
                flops_per_unit: None,
                adaplan: Side {
                    timing: ta,
                    work: (n * plan.sim.steps[i]) as f64,
                },
                reference: tb.map(|t| Side {
                    timing: t,
                    work: (n * ref_steps) as f64,
                }),
                check: theirs.failed.take(),
            });
            if n == cores {
                break; // a 1-core machine has one row per preset
            }
        }
    }
    Ok(rows)
}
