//! Per-dimension normalisers fitted on the dataset, mapping each state dimension to [-1, 1].
//!
//! `cdf` (Decision Diffuser's default): the empirical marginal CDF, stored as a quantile table
//! of at most `knots` points per dimension and linear between them, rescaled so the data's
//! minimum maps to -1 and its maximum to +1. Dimensions with one value pass through unchanged.
//! `minmax`: an affine map of [min, max] to [-1, 1]. The CDF spreads the mass of skewed
//! dimensions (presence flags, saturated ego x) evenly; min-max keeps distances linear.

use crate::util::safetensors::{Out, StFile};
use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// (tensor name, values) pairs.
pub type NamedVecs = Vec<(String, Vec<f32>)>;

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum NormKind {
    Cdf,
    Minmax,
}

/// One dimension's table: increasing `x` knots and their normalised values `y` in [-1, 1].
#[derive(Clone, Debug, PartialEq)]
struct Table {
    x: Vec<f32>,
    y: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Normalizer {
    pub kind: NormKind,
    tables: Vec<Table>,
}

/// Piecewise-linear interpolation through increasing `xs`, clamped at both ends.
fn interp(v: f32, xs: &[f32], ys: &[f32]) -> f32 {
    if xs.len() == 1 || v <= xs[0] {
        return ys[0];
    }
    let last = xs.len() - 1;
    if v >= xs[last] {
        return ys[last];
    }
    let i = xs.partition_point(|&x| x <= v).clamp(1, last);
    let (x0, x1, y0, y1) = (xs[i - 1], xs[i], ys[i - 1], ys[i]);
    if x1 == x0 {
        return y0;
    }
    y0 + (y1 - y0) * ((v - x0) / (x1 - x0))
}

fn fit_cdf(sorted: &[f32], knots: usize) -> Table {
    let n = sorted.len();
    // Knots: every unique value when there are few, else evenly spaced order statistics.
    let mut xs: Vec<f32> = if n <= knots {
        sorted.to_vec()
    } else {
        (0..knots)
            .map(|i| sorted[(i * (n - 1)) / (knots - 1)])
            .collect()
    };
    xs.dedup();
    // CDF at each knot: the fraction of data at or below it.
    let cdf: Vec<f64> = xs
        .iter()
        .map(|&x| sorted.partition_point(|&v| v <= x) as f64 / n as f64)
        .collect();
    let c0 = cdf[0];
    let span = (1.0 - c0).max(f64::MIN_POSITIVE);
    let y = cdf
        .iter()
        .map(|&c| (2.0 * (c - c0) / span - 1.0) as f32)
        .collect();
    Table { x: xs, y }
}

impl Normalizer {
    /// Fits one table per column of `data` ([n, dim] row-major).
    pub fn fit(kind: NormKind, data: &[f32], dim: usize, knots: usize) -> Result<Normalizer> {
        if dim == 0 || data.is_empty() || !data.len().is_multiple_of(dim) {
            bail!(
                "normaliser: {} values cannot be split into rows of {dim}",
                data.len()
            );
        }
        if knots < 2 {
            bail!("normaliser: needs at least 2 knots, got {knots}");
        }
        let tables = (0..dim)
            .map(|d| {
                let mut col: Vec<f32> = data.iter().skip(d).step_by(dim).copied().collect();
                col.sort_by(f32::total_cmp);
                let (lo, hi) = (col[0], col[col.len() - 1]);
                if lo == hi {
                    // Constant: identity.
                    return Table {
                        x: vec![lo],
                        y: vec![lo],
                    };
                }
                match kind {
                    NormKind::Cdf => fit_cdf(&col, knots),
                    NormKind::Minmax => Table {
                        x: vec![lo, hi],
                        y: vec![-1.0, 1.0],
                    },
                }
            })
            .collect();
        Ok(Normalizer { kind, tables })
    }

    pub fn dim(&self) -> usize {
        self.tables.len()
    }

    /// Normalises rows of `x` in place.
    pub fn normalize(&self, x: &mut [f32]) {
        let d = self.dim();
        for (i, v) in x.iter_mut().enumerate() {
            let t = &self.tables[i % d];
            *v = if t.x.len() == 1 {
                *v
            } else {
                interp(*v, &t.x, &t.y)
            };
        }
    }

    /// Maps normalised rows back to state units in place (clamped to the data's range).
    pub fn unnormalize(&self, y: &mut [f32]) {
        let d = self.dim();
        for (i, v) in y.iter_mut().enumerate() {
            let t = &self.tables[i % d];
            *v = if t.x.len() == 1 {
                *v
            } else {
                interp(*v, &t.y, &t.x)
            };
        }
    }

    /// Tensors to store beside a dataset or checkpoint: `norm.x.{d}` and `norm.y.{d}` per
    /// dimension, and the kind in the metadata.
    pub fn tensors(&self) -> (NamedVecs, HashMap<String, String>) {
        let mut t = Vec::new();
        for (d, tab) in self.tables.iter().enumerate() {
            t.push((format!("norm.x.{d}"), tab.x.clone()));
            t.push((format!("norm.y.{d}"), tab.y.clone()));
        }
        let kind = serde_json::to_string(&self.kind).unwrap();
        let meta = HashMap::from([
            ("norm.kind".to_string(), kind),
            ("norm.dim".to_string(), self.dim().to_string()),
        ]);
        (t, meta)
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let (t, meta) = self.tensors();
        let outs: Vec<Out> = t
            .iter()
            .map(|(n, v)| Out::F32(n, vec![v.len()], v))
            .collect();
        crate::util::safetensors::write(path, &outs, meta)
    }

    pub fn from_file(f: &StFile) -> Result<Normalizer> {
        let p = f.path.display();
        let kind: NormKind = serde_json::from_str(f.meta("norm.kind")?)
            .map_err(|e| anyhow::anyhow!("{p}: metadata `norm.kind`: {e}"))?;
        let dim: usize = f
            .meta("norm.dim")?
            .parse()
            .map_err(|_| anyhow::anyhow!("{p}: metadata `norm.dim` is not a count"))?;
        if dim == 0 {
            bail!("{p}: metadata `norm.dim` is 0; a normaliser needs at least one dimension");
        }
        let tables = (0..dim)
            .map(|d| {
                let x = f.f32(&format!("norm.x.{d}"))?.data;
                let y = f.f32(&format!("norm.y.{d}"))?.data;
                let increasing =
                    x.windows(2).all(|w| w[0] < w[1]) && y.windows(2).all(|w| w[0] <= w[1]);
                if x.is_empty() || x.len() != y.len() || !increasing {
                    bail!("{p}: tensors `norm.x.{d}` / `norm.y.{d}` are not an increasing table");
                }
                Ok(Table { x, y })
            })
            .collect::<Result<_>>()?;
        Ok(Normalizer { kind, tables })
    }

    pub fn load(path: &Path) -> Result<Normalizer> {
        Self::from_file(&StFile::open(path)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn columns() -> Vec<f32> {
        // dim 0: skewed continuous; dim 1: binary (90% ones); dim 2: constant.
        let mut v = Vec::new();
        for i in 0..1000 {
            let u = i as f32 / 999.0;
            v.extend_from_slice(&[u * u * 10.0, if i % 10 == 0 { 0.0 } else { 1.0 }, 3.5]);
        }
        v
    }

    #[test]
    fn cdf_maps_range_to_unit_interval_and_inverts() {
        let data = columns();
        let n = Normalizer::fit(NormKind::Cdf, &data, 3, 64).unwrap();
        let mut x = data.clone();
        n.normalize(&mut x);
        assert!(x.iter().all(|v| (-1.0..=3.5).contains(v)));
        // Extremes map to the ends; the median of dim 0 lands near 0 (uniform in CDF space).
        assert_eq!(x[0], -1.0);
        assert!((x[999 * 3] - 1.0).abs() < 1e-6);
        assert!(x[500 * 3].abs() < 0.05, "{}", x[500 * 3]);
        // The binary dim uses both ends; the constant dim passes through.
        assert_eq!((x[1], x[4]), (-1.0, 1.0));
        assert_eq!(x[2], 3.5);
        let mut back = x.clone();
        n.unnormalize(&mut back);
        for (i, (a, b)) in back.iter().zip(&data).enumerate() {
            assert!((a - b).abs() < 0.05, "index {i}: {a} vs {b}");
        }
    }

    #[test]
    fn minmax_is_affine_and_tables_round_trip() {
        let data = columns();
        let n = Normalizer::fit(NormKind::Minmax, &data, 3, 64).unwrap();
        let mut x = vec![5.0, 0.5, 3.5];
        n.normalize(&mut x);
        assert!((x[0] - 0.0).abs() < 1e-6 && (x[1] - 0.0).abs() < 1e-6 && x[2] == 3.5);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("n.safetensors");
        n.save(&p).unwrap();
        assert_eq!(Normalizer::load(&p).unwrap(), n);
    }

    #[test]
    fn bad_shapes_are_errors() {
        assert!(Normalizer::fit(NormKind::Cdf, &[1.0, 2.0, 3.0], 2, 8).is_err());
        assert!(Normalizer::fit(NormKind::Cdf, &[1.0, 2.0], 1, 1).is_err());
    }
}
