//! FLOP counts from layer shapes: 2 x the multiply-accumulates of the convolutions and linear
//! layers (dense, zero-padded taps included, as the kernels compute them). Element-wise work
//! (GroupNorm, Mish, adds, softmax) is under 1 % here and left out of GFLOP/s.

use crate::nn::unet::{KERNEL, Res, UnetConfig};

/// Multiply-accumulates of one U-Net forward for one plan (batch 1).
pub fn unet_macs(cfg: &UnetConfig) -> u64 {
    let (d, e) = (cfg.dim as u64, cfg.embed_dim() as u64);
    let k = KERNEL as u64;
    let mut m = d * 4 * d + 4 * d * d; // time MLP
    if cfg.returns_condition {
        m += d + d * 4 * d + 4 * d * d;
    }
    let res = |r: &Res| {
        let (ci, co, l) = (r.cin as u64, r.cout as u64, r.len as u64);
        let resid = if r.has_residual_conv() {
            l * ci * co
        } else {
            0
        };
        l * ci * co * k + l * co * co * k + e * co + resid
    };
    let n = cfg.levels();
    let dims = cfg.dims();
    for i in 0..n {
        m += res(&cfg.down_res(i, 0)) + res(&cfg.down_res(i, 1));
        if i + 1 < n {
            // k 3, stride 2: ceil(L/2) outputs
            let c = dims[i + 1] as u64;
            m += cfg.len_at(i).div_ceil(2) as u64 * c * c * 3;
        }
    }
    m += res(&cfg.mid_res(0)) + res(&cfg.mid_res(1));
    for j in 0..n - 1 {
        let r1 = cfg.up_res(j, 1);
        m += res(&cfg.up_res(j, 0)) + res(&r1);
        // transposed conv k 4: every input position feeds 4 outputs
        m += r1.len as u64 * (r1.cout * r1.cout) as u64 * 4;
    }
    let h = cfg.horizon as u64;
    m + h * d * d * k + h * d * cfg.obs_dim as u64
}

/// FLOPs of a forward over `batch` plans.
pub fn unet_forward(cfg: &UnetConfig, batch: usize) -> f64 {
    2.0 * unet_macs(cfg) as f64 * batch as f64
}

/// Forward + backward (input and weight gradients, each as costly as the forward).
pub fn unet_train(cfg: &UnetConfig, batch: usize) -> f64 {
    3.0 * unet_forward(cfg, batch)
}

/// A K-step sampling call with classifier-free guidance: K forwards of the 2B batch.
pub fn unet_sample(cfg: &UnetConfig, batch: usize, steps: usize) -> f64 {
    let rows = if cfg.returns_condition {
        2 * batch
    } else {
        batch
    };
    steps as f64 * unet_forward(cfg, rows)
}

/// M MLPs 2 obs -> h -> h -> classes on n pairs.
pub fn ensemble(members: usize, n: usize, obs: usize, hidden: usize, classes: usize) -> f64 {
    let macs = 2 * obs * hidden + hidden * hidden + hidden * classes;
    2.0 * (members * n * macs) as f64
}
