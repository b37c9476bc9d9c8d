//! The TemporalUnet's shape: channel plan, parameter names and shapes in PyTorch registration
//! order (kernels-test/fixtures/README.md, "Parameter naming scheme").

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

/// Conv kernel of every block, GroupNorm groups: fixed by the architecture.
pub const KERNEL: usize = 5;
pub const GROUPS: usize = 8;

/// Hyper-parameters of one U-Net, as stored in a fixture's or checkpoint's `config` metadata.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnetConfig {
    /// State dimension (input / output channels).
    pub obs_dim: usize,
    /// Base width; level i has dim * dim_mults[i] channels.
    pub dim: usize,
    pub dim_mults: Vec<usize>,
    /// Plan length H; must be divisible by 2^(levels - 1).
    pub horizon: usize,
    /// Return-conditioned (an extra returns MLP, embedding width 2 dim) or not.
    pub returns_condition: bool,
    /// Always 5 (present in fixtures, checked).
    #[serde(default = "default_kernel")]
    pub kernel_size: usize,
    /// Always 8 (present in fixtures, checked).
    #[serde(default = "default_groups")]
    pub n_groups: usize,
}

fn default_kernel() -> usize {
    KERNEL
}

fn default_groups() -> usize {
    GROUPS
}

/// One ResidualTemporalBlock: parameter prefix, channels and signal length.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Res {
    pub name: String,
    pub cin: usize,
    pub cout: usize,
    pub len: usize,
}

impl Res {
    pub fn has_residual_conv(&self) -> bool {
        self.cin != self.cout
    }
}

impl UnetConfig {
    /// Parses the JSON `config` metadata and validates it; errors name `what` (file or key).
    pub fn from_json(json: &str, what: &str) -> Result<UnetConfig> {
        let c: UnetConfig =
            serde_json::from_str(json).map_err(|e| anyhow::anyhow!("{what}: U-Net config: {e}"))?;
        c.validate()
            .map_err(|e| anyhow::anyhow!("{what}: U-Net config: {e}"))?;
        Ok(c)
    }

    pub fn validate(&self) -> Result<()> {
        if self.kernel_size != KERNEL || self.n_groups != GROUPS {
            bail!(
                "kernel_size {} / n_groups {}: only {KERNEL} / {GROUPS} are implemented",
                self.kernel_size,
                self.n_groups
            );
        }
        if self.obs_dim == 0 || self.dim_mults.is_empty() || self.dim_mults.contains(&0) {
            bail!("obs_dim and every dim_mults entry must be positive, with at least one level");
        }
        if self.dim < 4 || !self.dim.is_multiple_of(GROUPS) {
            bail!(
                "dim {} must be a positive multiple of {GROUPS} (GroupNorm groups)",
                self.dim
            );
        }
        let down = 1usize
            .checked_shl(self.levels() as u32 - 1)
            .unwrap_or(usize::MAX);
        if self.horizon == 0 || !self.horizon.is_multiple_of(down) {
            bail!(
                "horizon {} must be a positive multiple of 2^(levels-1) = {down}",
                self.horizon
            );
        }
        Ok(())
    }

    pub fn levels(&self) -> usize {
        self.dim_mults.len()
    }

    /// Width of the embedding fed to every block: time (dim) plus returns (dim) if conditioned.
    pub fn embed_dim(&self) -> usize {
        if self.returns_condition {
            2 * self.dim
        } else {
            self.dim
        }
    }

    /// [obs, dim m0, dim m1, ...]
    pub fn dims(&self) -> Vec<usize> {
        let mut d = vec![self.obs_dim];
        d.extend(self.dim_mults.iter().map(|m| self.dim * m));
        d
    }

    /// Signal length at down level i.
    pub fn len_at(&self, level: usize) -> usize {
        self.horizon >> level
    }

    pub fn down_res(&self, i: usize, r: usize) -> Res {
        let d = self.dims();
        let cin = if r == 0 { d[i] } else { d[i + 1] };
        Res {
            name: format!("down.{i}.res{r}"),
            cin,
            cout: d[i + 1],
            len: self.len_at(i),
        }
    }

    pub fn mid_res(&self, r: usize) -> Res {
        let c = *self.dims().last().unwrap_or(&0);
        Res {
            name: format!("mid.res{r}"),
            cin: c,
            cout: c,
            len: self.len_at(self.levels() - 1),
        }
    }

    /// (ci, co) of up level j: reversed(in_out[1:])[j].
    pub fn up_channels(&self, j: usize) -> (usize, usize) {
        let d = self.dims();
        let n = self.levels();
        (d[n - 1 - j], d[n - j])
    }

    /// Up level j works at the length of down level n-1-j, then upsamples to twice that.
    pub fn up_res(&self, j: usize, r: usize) -> Res {
        let (ci, co) = self.up_channels(j);
        Res {
            name: format!("up.{j}.res{r}"),
            cin: if r == 0 { 2 * co } else { ci },
            cout: ci,
            len: self.len_at(self.levels() - 1 - j),
        }
    }

    /// Every residual block, in the order the forward pass runs them.
    pub fn res_blocks(&self) -> Vec<Res> {
        let n = self.levels();
        let mut v: Vec<Res> = (0..n)
            .flat_map(|i| [self.down_res(i, 0), self.down_res(i, 1)])
            .collect();
        v.extend([self.mid_res(0), self.mid_res(1)]);
        v.extend((0..n - 1).flat_map(|j| [self.up_res(j, 0), self.up_res(j, 1)]));
        v
    }

    /// Every parameter (name, shape), in PyTorch registration order.
    pub fn param_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let (dim, e) = (self.dim, self.embed_dim());
        let mut v: Vec<(String, Vec<usize>)> = Vec::new();
        let lin = |v: &mut Vec<_>, name: &str, o: usize, i: usize| {
            v.push((format!("{name}.weight"), vec![o, i]));
            v.push((format!("{name}.bias"), vec![o]));
        };
        lin(&mut v, "time_mlp.lin0", 4 * dim, dim);
        lin(&mut v, "time_mlp.lin1", dim, 4 * dim);
        if self.returns_condition {
            lin(&mut v, "returns_mlp.lin0", dim, 1);
            lin(&mut v, "returns_mlp.lin1", 4 * dim, dim);
            lin(&mut v, "returns_mlp.lin2", dim, 4 * dim);
        }
        let conv = |v: &mut Vec<(String, Vec<usize>)>, name: &str, o: usize, i: usize, k: usize| {
            v.push((format!("{name}.weight"), vec![o, i, k]));
            v.push((format!("{name}.bias"), vec![o]));
        };
        let res = |v: &mut Vec<(String, Vec<usize>)>, r: &Res| {
            for b in 0..2 {
                let cin = if b == 0 { r.cin } else { r.cout };
                conv(v, &format!("{}.block{b}.conv", r.name), r.cout, cin, KERNEL);
                v.push((format!("{}.block{b}.norm.weight", r.name), vec![r.cout]));
                v.push((format!("{}.block{b}.norm.bias", r.name), vec![r.cout]));
            }
            v.push((format!("{}.emb.weight", r.name), vec![r.cout, e]));
            v.push((format!("{}.emb.bias", r.name), vec![r.cout]));
            if r.has_residual_conv() {
                conv(v, &format!("{}.residual", r.name), r.cout, r.cin, 1);
            }
        };
        let n = self.levels();
        let d = self.dims();
        for i in 0..n {
            res(&mut v, &self.down_res(i, 0));
            res(&mut v, &self.down_res(i, 1));
            if i + 1 < n {
                conv(
                    &mut v,
                    &format!("down.{i}.downsample"),
                    d[i + 1],
                    d[i + 1],
                    3,
                );
            }
        }
        res(&mut v, &self.mid_res(0));
        res(&mut v, &self.mid_res(1));
        for j in 0..n - 1 {
            res(&mut v, &self.up_res(j, 0));
            res(&mut v, &self.up_res(j, 1));
            let (ci, _) = self.up_channels(j);
            // ConvTranspose1d weight is [C_in, C_out, k]
            conv(&mut v, &format!("up.{j}.upsample"), ci, ci, 4);
        }
        conv(&mut v, "final.block.conv", dim, dim, KERNEL);
        v.push(("final.block.norm.weight".into(), vec![dim]));
        v.push(("final.block.norm.bias".into(), vec![dim]));
        conv(&mut v, "final.out", self.obs_dim, dim, 1);
        v
    }

    /// The config as stored in metadata (the fixtures' JSON keys).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dd() -> UnetConfig {
        UnetConfig {
            obs_dim: 25,
            dim: 128,
            dim_mults: vec![1, 4, 8],
            horizon: 32,
            returns_condition: true,
            kernel_size: 5,
            n_groups: 8,
        }
    }

    #[test]
    fn parameter_counts_match_the_spec() {
        // the reference PyTorch model's counts: 59,745,049 with the return MLP, 58,761,113 without
        let count = |c: &UnetConfig| -> usize {
            c.param_shapes()
                .iter()
                .map(|(_, s)| s.iter().product::<usize>())
                .sum()
        };
        assert_eq!(count(&dd()), 59_745_049);
        let mut c = dd();
        c.returns_condition = false;
        assert_eq!(count(&c), 58_761_113);
    }

    #[test]
    fn bad_configs_are_named() {
        let mut c = dd();
        c.horizon = 30;
        assert!(c.validate().unwrap_err().to_string().contains("horizon 30"));
        let e = UnetConfig::from_json("{\"dim\": 8}", "f.safetensors").unwrap_err();
        assert!(e.to_string().contains("f.safetensors"), "{e}");
    }
}
