//! Fresh U-Net parameters as PyTorch initialises them: conv and linear weights and biases
//! uniform in +-1/sqrt(fan_in) (fan_in = size(1) * kernel, which for ConvTranspose1d's
//! [C_in, C_out, k] weight is C_out * k), GroupNorm weight 1 and bias 0.

use crate::nn::unet::UnetConfig;
use crate::util::rng::Stream;

pub fn init_values(cfg: &UnetConfig, seed: u64) -> Vec<Vec<f32>> {
    let specs = cfg.param_shapes();
    let mut rng = Stream::new(seed, &[0x1417]);
    let mut fan_in = std::collections::HashMap::new();
    for (name, shape) in &specs {
        if let Some(prefix) = name.strip_suffix(".weight")
            && shape.len() >= 2
        {
            fan_in.insert(prefix.to_string(), shape[1..].iter().product::<usize>());
        }
    }
    specs
        .iter()
        .map(|(name, shape)| {
            let n: usize = shape.iter().product();
            let is_norm = name.contains(".norm.");
            let (prefix, is_weight) = match name.strip_suffix(".weight") {
                Some(p) => (p, true),
                None => (name.strip_suffix(".bias").unwrap_or(name), false),
            };
            if is_norm {
                return vec![if is_weight { 1.0 } else { 0.0 }; n];
            }
            let bound = 1.0 / (*fan_in.get(prefix).unwrap_or(&1) as f64).sqrt();
            (0..n)
                .map(|_| ((2.0 * rng.uniform() - 1.0) * bound) as f32)
                .collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_follow_fan_in() {
        let cfg = UnetConfig {
            obs_dim: 5,
            dim: 8,
            dim_mults: vec![1, 2],
            horizon: 8,
            returns_condition: true,
            kernel_size: 5,
            n_groups: 8,
        };
        let v = init_values(&cfg, 1);
        for ((name, shape), vals) in cfg.param_shapes().iter().zip(&v) {
            if name.contains(".norm.") {
                assert!(
                    vals.iter()
                        .all(|&x| x == if name.ends_with("weight") { 1.0 } else { 0.0 })
                );
            } else if name == "time_mlp.lin0.weight" {
                assert_eq!(shape, &vec![32, 8]);
                let b = 1.0 / 8f32.sqrt();
                assert!(
                    vals.iter().all(|x| x.abs() <= b) && vals.iter().any(|x| x.abs() > b / 2.0)
                );
            }
        }
        assert_eq!(init_values(&cfg, 1), v, "seeded");
    }
}
