//! A lookahead shield over the base policy: our simulator is exact and deterministic after the
//! reset, so a copy of the local scene rolled a few steps ahead shows what each action leads
//! to. An action is safe when it, followed by one fallback (IDLE, SLOWER, LANE_LEFT or
//! LANE_RIGHT) held for the rest of the horizon, does not crash; the proposed action is kept when safe, else the most likely
//! safe alternative is taken, else the one that crashes latest.

use crate::rollout::env::Env;
use crate::sim::HighwayEnv;
use crate::sim::control::Meta;
use anyhow::{Result, bail};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ShieldConfig {
    /// Policy steps each lookahead rolls (the action, then the fallback). Default 10: on the
    /// paper preset (1000 episodes, quick config's expert) 5 steps left 3.3 % of episodes
    /// crashing, cornered where no action was safe any more; 10 sees such spots coming (2.1 %).
    pub horizon: usize,
    /// Vehicles within this many metres of the ego along the road are simulated. Default 200.
    pub radius: f64,
}

impl Default for ShieldConfig {
    fn default() -> Self {
        Self {
            horizon: 10,
            radius: 200.0,
        }
    }
}

impl ShieldConfig {
    pub fn validate(&self) -> Result<()> {
        if self.horizon == 0 {
            bail!("key `data.shield.horizon`: must be at least 1");
        }
        if !(self.radius.is_finite() && self.radius > 0.0) {
            bail!(
                "key `data.shield.radius`: must be a positive number of metres, got {}",
                self.radius
            );
        }
        Ok(())
    }
}

/// What an action is followed by in a lookahead, tried in this order: holding the lane, braking,
/// then moving over (an escape where the lane itself is blocked).
const FALLBACKS: [Meta; 4] = [Meta::Idle, Meta::Slower, Meta::LaneLeft, Meta::LaneRight];

/// The shield's decision for one step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Verdict {
    pub action: usize,
    /// The proposed action was replaced.
    pub vetoed: bool,
    /// The chosen action's lookahead reached the horizon without a crash.
    pub safe: bool,
}

/// Policy steps `prefix`, then `fallback` repeated, survive on `scene` (horizon when none crash).
fn survives(scene: &HighwayEnv, prefix: &[usize], fallback: usize, horizon: usize) -> usize {
    let mut env = scene.clone();
    for k in 0..horizon {
        let a = prefix.get(k).copied().unwrap_or(fallback);
        match env.step(a) {
            Ok(s) if s.info.crashed => return k,
            Ok(s) if s.done() => return horizon,
            Ok(_) => {}
            Err(_) => return k,
        }
    }
    horizon
}

/// The longest survival of `prefix` over the fallbacks.
fn best_survival(scene: &HighwayEnv, prefix: &[usize], fallbacks: &[usize], h: usize) -> usize {
    let mut best = 0;
    for &f in fallbacks {
        best = best.max(survives(scene, prefix, f, h));
        if best == h {
            break;
        }
    }
    best
}

/// `action`'s survival: first as the start of a fallback sequence; where that crashes, with
/// every second action before the fallback (a depth-2 escape, searched only in tight spots).
fn survival(scene: &HighwayEnv, action: usize, n: usize, fallbacks: &[usize], h: usize) -> usize {
    let mut best = best_survival(scene, &[action], fallbacks, h);
    for second in 0..n {
        if best == h || h < 2 {
            break;
        }
        best = best.max(best_survival(scene, &[action, second], fallbacks, h));
    }
    best
}

/// Keeps `ranked[0]` (the proposed action) when its lookahead is safe; else the first safe
/// action of `ranked` (the rest, most likely first); else the one that survives longest.
pub fn shield(env: &HighwayEnv, ranked: &[usize], cfg: &ShieldConfig) -> Verdict {
    let fallbacks: Vec<usize> = FALLBACKS
        .iter()
        .filter_map(|&m| env.action_index(m))
        .collect();
    let proposed = ranked[0];
    if fallbacks.is_empty() {
        return Verdict {
            action: proposed,
            vetoed: false,
            safe: false,
        };
    }
    let scene = env.local_scene(cfg.radius);
    let h = cfg.horizon;
    let mut longest = (0, proposed);
    for &a in ranked {
        let s = survival(&scene, a, env.n_actions(), &fallbacks, h);
        if s == h {
            return Verdict {
                action: a,
                vetoed: a != proposed,
                safe: true,
            };
        }
        if s > longest.0 {
            longest = (s, a);
        }
    }
    Verdict {
        action: longest.1,
        vetoed: longest.1 != proposed,
        safe: false,
    }
}

/// The shield's verdict for every environment (in parallel, collected in order): env i's
/// proposal `proposed[i]` with its policy probabilities `probs[i k..(i + 1) k]`.
pub fn verdicts<E: Env + Sync>(
    envs: &[E],
    proposed: &[usize],
    probs: &[f32],
    cfg: &ShieldConfig,
) -> Result<Vec<Verdict>> {
    let k = probs.len() / envs.len().max(1);
    envs.par_iter()
        .zip(proposed.par_iter())
        .enumerate()
        .map(|(i, (env, &a))| {
            env.shielded(&ranked(a, &probs[i * k..(i + 1) * k]), cfg)
                .ok_or_else(|| anyhow::anyhow!("shield: this environment cannot look ahead"))
        })
        .collect()
}

/// `proposed` first, then the other actions by decreasing probability (ties: lower index).
pub fn ranked(proposed: usize, probs: &[f32]) -> Vec<usize> {
    let mut rest: Vec<usize> = (0..probs.len()).filter(|&a| a != proposed).collect();
    rest.sort_by(|&a, &b| probs[b].total_cmp(&probs[a]).then(a.cmp(&b)));
    std::iter::once(proposed).chain(rest).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::EnvConfig;
    use crate::sim::vehicle::{Driver, Vehicle};

    /// The ego at 30 m/s in lane 1 and a (nearly) stopped car 40 m ahead in the same lane;
    /// lanes 0 and 2 free.
    fn stopped_car_ahead() -> HighwayEnv {
        let cfg = EnvConfig::default();
        let lanes = cfg.lanes_count;
        let mut ego = Vehicle::new(lanes, 100.0, 4.0, 0.0, 30.0, Driver::Mdp { speed_index: 2 });
        ego.target_speed = 30.0;
        let mut stopped = Vehicle::new(
            lanes,
            140.0,
            4.0,
            0.0,
            0.0,
            Driver::Idm {
                timer: 0.0,
                delta: 4.0,
                enable_lane_change: false,
            },
        );
        stopped.target_speed = 1.0; // IDM divides by it
        HighwayEnv::from_state(&cfg, vec![ego, stopped]).unwrap()
    }

    #[test]
    fn never_executes_an_action_its_lookahead_saw_crash() {
        let env = stopped_car_ahead();
        let cfg = ShieldConfig::default();
        let (h, n) = (cfg.horizon, env.n_actions());
        let fb: Vec<usize> = FALLBACKS
            .iter()
            .filter_map(|&m| env.action_index(m))
            .collect();
        let scene = env.local_scene(cfg.radius);
        let faster = env.action_index(Meta::Faster).unwrap();
        let left = env.action_index(Meta::LaneLeft).unwrap();
        // Staying in the lane (FASTER, IDLE, SLOWER first) runs into the stopped car whatever
        // follows; moving over first does not.
        for m in [Meta::Faster, Meta::Idle, Meta::Slower] {
            let a = env.action_index(m).unwrap();
            assert!(survival(&scene, a, n, &fb, h) < h, "{m:?}");
        }
        // So the shield vetoes the likely FASTER and takes the likeliest safe action.
        let probs = [0.05, 0.05, 0.05, 0.8, 0.05];
        let v = shield(&env, &ranked(faster, &probs), &cfg);
        assert_eq!(
            v,
            Verdict {
                action: left,
                vetoed: true,
                safe: true
            }
        );
        assert_eq!(survival(&scene, v.action, n, &fb, h), h);
        // Every verdict's action is one its lookahead saw survive, whatever was proposed.
        for proposed in 0..n {
            let v = shield(&env, &ranked(proposed, &probs), &cfg);
            assert!(
                v.safe && survival(&scene, v.action, n, &fb, h) == h,
                "{v:?}"
            );
        }
        // On an empty road nothing is vetoed.
        let free = env.local_scene(1.0);
        let v = shield(&free, &ranked(faster, &probs), &cfg);
        assert_eq!((v.action, v.vetoed, v.safe), (faster, false, true));
    }

    #[test]
    fn ranking_keeps_the_proposal_first_then_probability() {
        assert_eq!(ranked(2, &[0.1, 0.4, 0.2, 0.3]), vec![2, 1, 3, 0]);
        assert_eq!(ranked(0, &[0.5, 0.25, 0.25]), vec![0, 1, 2]);
    }
}
