//! The PPO actor-critic: separate policy and value MLPs on the flattened observation, as in
//! Stable-Baselines3's `MlpPolicy` with `net_arch = dict(pi=[256, 256], vf=[256, 256])`.

use super::mlp::{Dense, Mlp};
use crate::util::rng::Stream;
use crate::util::safetensors::{Out, StFile, write};
use anyhow::{Result, bail};
use std::collections::HashMap;
use std::path::Path;

#[derive(Clone, Debug, PartialEq)]
pub struct Policy {
    pub pi: Mlp,
    pub vf: Mlp,
}

/// How an action is chosen from the policy's distribution.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ActMode {
    /// The most probable action.
    Greedy,
    /// A draw from the policy's distribution.
    Sample,
    /// Greedy, but a uniformly random action with probability `eps`.
    EpsilonGreedy(f64),
}

pub fn softmax_rows(logits: &[f32], k: usize) -> Vec<f32> {
    let mut p = logits.to_vec();
    for row in p.chunks_mut(k) {
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0.0;
        row.iter_mut().for_each(|v| {
            *v = (*v - max).exp();
            sum += *v;
        });
        row.iter_mut().for_each(|v| *v /= sum);
    }
    p
}

pub fn argmax(row: &[f32]) -> usize {
    let mut best = 0;
    for (i, v) in row.iter().enumerate() {
        if *v > row[best] {
            best = i;
        }
    }
    best
}

/// An action from the probabilities `row`, chosen as `mode` says.
pub fn choose(row: &[f32], mode: ActMode, s: &mut Stream) -> usize {
    match mode {
        ActMode::Greedy => argmax(row),
        ActMode::Sample => s.categorical(row),
        ActMode::EpsilonGreedy(eps) => {
            if s.uniform() < eps {
                s.below(row.len())
            } else {
                argmax(row)
            }
        }
    }
}

impl Policy {
    pub fn new(obs_dim: usize, n_actions: usize, hidden: &[usize], rng: &mut Stream) -> Policy {
        let sizes = |out: usize| {
            let mut s = vec![obs_dim];
            s.extend_from_slice(hidden);
            s.push(out);
            s
        };
        // SB3's gains: 0.01 on the action head, 1 on the value head.
        Policy {
            pi: Mlp::new(&sizes(n_actions), 0.01, rng),
            vf: Mlp::new(&sizes(1), 1.0, rng),
        }
    }

    pub fn obs_dim(&self) -> usize {
        self.pi.n_in()
    }

    pub fn n_actions(&self) -> usize {
        self.pi.n_out()
    }

    pub fn probs(&self, obs: &[f32], n: usize) -> Vec<f32> {
        softmax_rows(self.pi.forward(obs, n).output(), self.n_actions())
    }

    pub fn values(&self, obs: &[f32], n: usize) -> Vec<f32> {
        self.vf.forward(obs, n).output().to_vec()
    }

    /// One action per row of `obs`; row i draws from `streams[i]`.
    pub fn act(&self, obs: &[f32], mode: ActMode, streams: &mut [Stream]) -> Vec<usize> {
        let k = self.n_actions();
        let p = self.probs(obs, streams.len());
        p.chunks(k)
            .zip(streams.iter_mut())
            .map(|(row, s)| choose(row, mode, s))
            .collect()
    }

    fn tensors(&self) -> Vec<(String, Vec<usize>, &[f32])> {
        let mut out = Vec::new();
        for (net, mlp) in [("pi", &self.pi), ("vf", &self.vf)] {
            for (i, l) in mlp.layers.iter().enumerate() {
                out.push((format!("{net}.{i}.weight"), vec![l.n_out, l.n_in], &l.w[..]));
                out.push((format!("{net}.{i}.bias"), vec![l.n_out], &l.b[..]));
            }
        }
        out
    }

    /// Saves the weights (and `meta`) as safetensors, atomically.
    pub fn save(&self, path: &Path, meta: HashMap<String, String>) -> Result<()> {
        let t = self.tensors();
        let outs: Vec<Out> = t
            .iter()
            .map(|(n, s, d)| Out::F32(n, s.clone(), d))
            .collect();
        write(path, &outs, meta)
    }

    /// Loads a policy saved by `save`; shapes come from the file and must chain.
    pub fn load(path: &Path) -> Result<Policy> {
        let f = StFile::open(path)?;
        let net = |name: &str| -> Result<Mlp> {
            let mut layers: Vec<Dense> = Vec::new();
            for i in 0.. {
                let wn = format!("{name}.{i}.weight");
                if !f.contains(&wn) {
                    break;
                }
                let w = f.f32(&wn)?;
                if w.shape.len() != 2 {
                    bail!(
                        "{}: tensor `{wn}` has shape {:?}, expected [out, in]",
                        path.display(),
                        w.shape
                    );
                }
                let (n_out, n_in) = (w.shape[0], w.shape[1]);
                if let Some(prev) = layers.last()
                    && prev.n_out != n_in
                {
                    bail!(
                        "{}: tensor `{wn}` takes {n_in} inputs but the layer before gives {}",
                        path.display(),
                        prev.n_out
                    );
                }
                let b = f.f32_shaped(&format!("{name}.{i}.bias"), &[n_out])?;
                layers.push(Dense {
                    n_in,
                    n_out,
                    w: w.data,
                    b,
                });
            }
            if layers.is_empty() {
                bail!(
                    "{}: no `{name}.0.weight`: not a policy checkpoint",
                    path.display()
                );
            }
            Ok(Mlp { layers })
        };
        let p = Policy {
            pi: net("pi")?,
            vf: net("vf")?,
        };
        if p.vf.n_out() != 1 || p.vf.n_in() != p.pi.n_in() {
            bail!(
                "{}: value net does not match the policy net",
                path.display()
            );
        }
        Ok(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn save_load_round_trip() {
        let mut rng = Stream::new(1, &[]);
        let p = Policy::new(25, 5, &[16, 8], &mut rng);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.safetensors");
        p.save(&path, HashMap::new()).unwrap();
        assert_eq!(Policy::load(&path).unwrap(), p);
        std::fs::write(&path, b"garbage").unwrap();
        let e = Policy::load(&path).unwrap_err().to_string();
        assert!(e.contains("p.safetensors"), "{e}");
    }

    #[test]
    fn softmax_is_stable_and_normalised() {
        let p = softmax_rows(&[1000.0, 0.0, -1000.0, 1.0, 1.0, 1.0], 3);
        assert!((p[0] - 1.0).abs() < 1e-6 && p[2] == 0.0);
        assert!((p[3] - 1.0 / 3.0).abs() < 1e-6);
    }
}
