//! The plan space of a `Prediction::Change` model: row 0 is the current state (normalised, as
//! in every plan), row k >= 1 its change from row 0 divided per feature by that change's RMS
//! over the training windows. Why: in state space a one-step change (about 0.07 per value)
//! is below the smallest noise a K = 10 chain leaves (std 0.17), so the plan's first steps are
//! decided by the model's prior alone; scaled, every row's changes have unit RMS against the
//! same noise.

use super::windows::Windows;
use crate::data::dataset::Dataset;
use crate::data::normalizer::Normalizer;
use anyhow::{Result, bail};

/// A change's RMS is floored here (normalised units) so that a feature that hardly moves
/// (the presence flags) is not blown up by its rare changes: scaled, no RMS exceeds 1.
pub const FLOOR: f32 = 0.05;

#[derive(Clone, Debug, PartialEq)]
pub struct ChangeScale {
    pub horizon: usize,
    pub dim: usize,
    /// [H, D]: the divisor of each row's change; row 0 is 1 (the state itself).
    pub scale: Vec<f32>,
}

impl ChangeScale {
    /// The per-row, per-feature RMS of the change from row 0 over every window of `windows`,
    /// as `Windows::fill` writes them (padding included), floored at `FLOOR`.
    pub fn fit(ds: &Dataset, norm: &Normalizer, windows: &Windows) -> ChangeScale {
        let (h, d) = (windows.horizon, ds.obs_dim);
        let mut sum = vec![0f64; h * d];
        let mut w = vec![0f32; h * d];
        for i in 0..windows.len() {
            windows.fill(ds, norm, i, &mut w);
            for (e, s) in sum.iter_mut().enumerate().skip(d) {
                let c = (w[e] - w[e % d]) as f64;
                *s += c * c;
            }
        }
        let n = windows.len().max(1) as f64;
        let scale = sum
            .iter()
            .enumerate()
            .map(|(e, s)| match e < d {
                true => 1.0,
                false => ((s / n).sqrt() as f32).max(FLOOR),
            })
            .collect();
        ChangeScale {
            horizon: h,
            dim: d,
            scale,
        }
    }

    /// Plans [B, H, D] of normalised states into the model's space, in place.
    pub fn encode(&self, plans: &mut [f32]) {
        let d = self.dim;
        for p in plans.chunks_exact_mut(self.horizon * d) {
            let (s0, rest) = p.split_at_mut(d);
            for (e, v) in rest.iter_mut().enumerate() {
                *v = (*v - s0[e % d]) / self.scale[d + e];
            }
        }
    }

    /// Plans [B, H, D] in the model's space back to normalised states, in place, clamped to
    /// the normaliser's [-1, 1] (what the sampler's clamp does in state space).
    pub fn decode(&self, plans: &mut [f32]) {
        let d = self.dim;
        for p in plans.chunks_exact_mut(self.horizon * d) {
            let (s0, rest) = p.split_at_mut(d);
            for (e, v) in rest.iter_mut().enumerate() {
                *v = (s0[e % d] + *v * self.scale[d + e]).clamp(-1.0, 1.0);
            }
        }
    }

    /// The scale as model metadata (JSON: horizon, dim, scale).
    pub fn to_meta(&self) -> String {
        serde_json::json!({"horizon": self.horizon, "dim": self.dim, "scale": self.scale})
            .to_string()
    }

    /// Reads `to_meta`'s JSON; `what` names its file in errors; the scale must be for plans
    /// of `horizon` x `dim`.
    pub fn from_meta(json: &str, what: &str, horizon: usize, dim: usize) -> Result<ChangeScale> {
        let v: serde_json::Value = serde_json::from_str(json)
            .map_err(|e| anyhow::anyhow!("{what}: metadata `change_scale`: {e}"))?;
        let count = |k: &str| v.get(k).and_then(|x| x.as_u64()).map(|x| x as usize);
        let scale: Option<Vec<f32>> = v.get("scale").and_then(|s| {
            s.as_array()?
                .iter()
                .map(|x| x.as_f64().map(|f| f as f32))
                .collect()
        });
        let (Some(h), Some(d), Some(scale)) = (count("horizon"), count("dim"), scale) else {
            bail!("{what}: metadata `change_scale` needs `horizon`, `dim` and `scale` numbers");
        };
        if (h, d) != (horizon, dim) || scale.len() != h * d {
            bail!(
                "{what}: metadata `change_scale` is for plans of {h} x {d} ({} values), the model plans {horizon} x {dim}",
                scale.len()
            );
        }
        if !scale.iter().all(|s| s.is_finite() && *s > 0.0) {
            bail!("{what}: metadata `change_scale` holds a divisor that is not a positive number");
        }
        Ok(ChangeScale {
            horizon: h,
            dim: d,
            scale,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::dataset::EpisodeData;
    use crate::data::normalizer::NormKind;

    fn dataset() -> Dataset {
        // D 2: dim 0 moves by 0.5 a step, dim 1 never moves.
        let mut ds = Dataset::new(2, 5, "{}".into());
        let obs: Vec<f32> = (0..6).flat_map(|t| [t as f32 * 0.5, 1.0]).collect();
        ds.push(EpisodeData {
            seed: 0,
            observations: obs,
            actions: vec![1; 6],
            effective: Vec::new(),
            rewards: vec![1.0; 6],
            terminated: false,
            truncated: true,
        });
        ds
    }

    #[test]
    fn the_scale_is_each_rows_rms_change_floored() {
        let ds = dataset();
        // min-max over [0, 2.5] maps a step of 0.5 to 0.4; dim 1 is constant (identity).
        let norm = Normalizer::fit(NormKind::Minmax, &ds.observations, 2, 8).unwrap();
        let w = Windows::new(&ds, &[0], 3, 100, 0.99);
        let s = ChangeScale::fit(&ds, &norm, &w);
        // Windows start at 0..5; the last runs one row past the end, padded with raw 0
        // (normalised: -1 in dim 0, 0 in dim 1, whose identity map keeps it).
        assert_eq!(w.len(), 5);
        let x = |i: usize, f: usize| match (i < 6, f) {
            (true, 0) => -1.0 + 0.4 * i as f64,
            (true, _) => 1.0,
            (false, 0) => -1.0,
            (false, _) => 0.0,
        };
        for k in 1..3 {
            for f in 0..2 {
                let sum: f64 = w
                    .index
                    .iter()
                    .map(|&(_, t)| (x(t + k, f) - x(t, f)).powi(2))
                    .sum();
                let rms = ((sum / 5.0).sqrt() as f32).max(FLOOR);
                let got = s.scale[k * 2 + f];
                assert!(
                    (got - rms).abs() < 1e-6,
                    "row {k} dim {f}: {got} against {rms}"
                );
            }
        }
        assert_eq!(s.scale[0..2], [1.0, 1.0]);
        // dim 1 does not move before the padding: the floor.
        assert_eq!(s.scale[3], FLOOR);
    }

    #[test]
    fn decode_undoes_encode_and_clamps_to_the_normalised_range() {
        let s = ChangeScale {
            horizon: 3,
            dim: 2,
            scale: vec![1.0, 1.0, 0.5, 0.1, 2.0, 0.25],
        };
        let plans = [
            0.2, -0.3, 0.4, -0.2, -0.6, 0.1, 0.0, 0.0, 0.5, 0.5, -1.0, 1.0,
        ];
        let mut enc = plans;
        s.encode(&mut enc);
        // row 0 untouched; row 1 of plan 0: (0.4 - 0.2) / 0.5, (-0.2 + 0.3) / 0.1
        assert_eq!(enc[0..2], [0.2, -0.3]);
        assert!((enc[2] - 0.4).abs() < 1e-6 && (enc[3] - 1.0).abs() < 1e-5);
        let mut back = enc;
        s.decode(&mut back);
        for (a, b) in back.iter().zip(&plans) {
            assert!((a - b).abs() < 1e-6, "{back:?}");
        }
        // a far change decodes to the range's edge
        let mut far = [0.9, 0.0, 1.0, 0.0, -3.0, 0.0];
        s.decode(&mut far);
        assert_eq!(far[2..], [1.0, 0.0, -1.0, 0.0]);
    }

    #[test]
    fn the_scale_round_trips_through_metadata_and_bad_metadata_is_named() {
        let s = ChangeScale {
            horizon: 2,
            dim: 2,
            scale: vec![1.0, 1.0, 0.123_456_79, 0.05],
        };
        let back = ChangeScale::from_meta(&s.to_meta(), "m.safetensors", 2, 2).unwrap();
        assert_eq!(back, s);
        let e = ChangeScale::from_meta(&s.to_meta(), "m.safetensors", 4, 2).unwrap_err();
        assert!(e.to_string().contains("m.safetensors") && e.to_string().contains("4 x 2"));
        let e = ChangeScale::from_meta(r#"{"horizon": 2}"#, "m", 2, 2).unwrap_err();
        assert!(e.to_string().contains("needs"), "{e}");
        let bad = r#"{"horizon": 1, "dim": 2, "scale": [1.0, 0.0]}"#;
        assert!(ChangeScale::from_meta(bad, "m", 1, 2).is_err());
    }
}
