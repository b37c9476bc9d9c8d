//! Training windows: H consecutive states of one episode, normalised, with rows past the
//! episode's end filled with raw zeros before normalisation (the Decision Diffuser's padding),
//! and the window's discounted return-to-go as the condition.

use crate::data::dataset::Dataset;
use crate::data::normalizer::Normalizer;

pub struct Windows {
    /// (episode, start) of every window.
    pub index: Vec<(usize, usize)>,
    pub horizon: usize,
    /// Discounted return-to-go of each window, divided by `returns_scale`.
    pub returns: Vec<f32>,
    pub returns_scale: f32,
}

impl Windows {
    /// Every start in [0, min(L - 1, max_path_length - H)) of each episode of `episodes`.
    pub fn new(
        ds: &Dataset,
        episodes: &[usize],
        horizon: usize,
        max_path_length: usize,
        gamma: f64,
    ) -> Windows {
        let mut index = Vec::new();
        let mut raw = Vec::new();
        for &e in episodes {
            let r = ds.episode(e);
            let len = r.len();
            let last = (len.saturating_sub(1)).min(max_path_length.saturating_sub(horizon));
            for s in 0..last {
                index.push((e, s));
                let mut g = 0.0;
                for (i, rw) in ds.rewards[r.start + s..r.end].iter().enumerate() {
                    g += gamma.powi(i as i32) * *rw as f64;
                }
                raw.push(g);
            }
        }
        let scale = raw.iter().copied().fold(0.0f64, f64::max).max(1e-6) as f32;
        Windows {
            index,
            horizon,
            returns: raw.iter().map(|&g| g as f32 / scale).collect(),
            returns_scale: scale,
        }
    }

    pub fn len(&self) -> usize {
        self.index.len()
    }

    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// Writes window `w` as [H, D] normalised rows into `out`.
    pub fn fill(&self, ds: &Dataset, norm: &Normalizer, w: usize, out: &mut [f32]) {
        let (e, s) = self.index[w];
        let r = ds.episode(e);
        let d = ds.obs_dim;
        for h in 0..self.horizon {
            let row = &mut out[h * d..(h + 1) * d];
            let t = r.start + s + h;
            if t < r.end {
                row.copy_from_slice(ds.obs(t));
            } else {
                row.iter_mut().for_each(|v| *v = 0.0);
            }
            norm.normalize(row);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::dataset::EpisodeData;
    use crate::data::normalizer::NormKind;

    #[test]
    fn windows_pad_and_discount() {
        let mut ds = Dataset::new(1, 5, "{}".into());
        ds.push(EpisodeData {
            seed: 0,
            observations: vec![1.0, 2.0, 3.0, 4.0],
            actions: vec![1; 4],
            effective: Vec::new(),
            rewards: vec![1.0; 4],
            terminated: true,
            truncated: false,
        });
        let norm = Normalizer::fit(NormKind::Minmax, &[0.0, 4.0], 1, 8).unwrap();
        let w = Windows::new(&ds, &[0], 2, 10, 0.5);
        // starts 0..min(3, 8) = 0, 1, 2
        assert_eq!(w.index, vec![(0, 0), (0, 1), (0, 2)]);
        // returns 1 + .5 + .25 + .125, 1.75, 1.5 over the max
        assert!((w.returns[0] - 1.0).abs() < 1e-6 && (w.returns[2] - 1.5 / 1.875).abs() < 1e-6);
        let mut out = [0f32; 2];
        w.fill(&ds, &norm, 2, &mut out);
        assert_eq!(out, [0.5, 1.0]);
        // max_path_length - H bounds the starts.
        assert_eq!(Windows::new(&ds, &[0], 2, 3, 0.5).len(), 1);
    }
}
