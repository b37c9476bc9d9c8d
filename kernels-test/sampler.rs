//! The batched sampler's orchestration (init, CFG fan-out, K steps, counter noise, row-0
//! overwrite) on the device against a CPU replay of the same chain, with a stand-in model
//! whose eps is linear in x (a different slope for rows whose return is kept or masked out).

use crate::common::{assert_close, ctx, data};
use adaplan::diffusion::noise;
use adaplan::diffusion::sample::{
    Denoiser, Prediction, SamplerKind, SamplerSpec, WarmStart, sample, sample_from, steps,
};
use adaplan::diffusion::schedule::Schedule;
use adaplan::gpu::{Batch, Bind, GpuContext, Tensor};
use adaplan::nn::ops::elementwise::Params;

const H: usize = 8;
const D: usize = 8; // H * D * 4 bytes = 256: each row is an aligned binding range
const COND: f32 = 0.7;
const UNCOND: f32 = 0.2;

struct Linear;

impl Denoiser for Linear {
    fn shape(&self) -> (usize, usize) {
        (H, D)
    }
    fn conditional(&self) -> bool {
        true
    }
    fn encode_eps(
        &mut self,
        c: &GpuContext,
        batch: &mut Batch,
        x: &Tensor,
        _t: u32,
        cond: Option<(&Tensor, &Tensor)>,
    ) -> anyhow::Result<Tensor> {
        let eps = c.zeros("eps", &x.shape, adaplan::gpu::DType::F32)?;
        let eps = &eps;
        let k = c.kernel("elementwise", "scale", &[])?;
        let rows = x.shape[0];
        // the mask was uploaded before this batch, so it can be read while recording
        let mask = match cond {
            Some((_, m)) => c.read_f32(m)?,
            None => vec![0.0; rows],
        };
        for (r, &kept) in mask.iter().enumerate() {
            let alpha = if kept > 0.5 { COND } else { UNCOND };
            let p = Params {
                n: (H * D) as u32,
                alpha,
                _pad0: 0,
                _pad1: 0,
            };
            let binds = [
                (1, Bind::range(x, r * H * D, H * D)?),
                (3, Bind::range(eps, r * H * D, H * D)?),
            ];
            batch.dispatch(&k, Some(bytemuck::bytes_of(&p)), &binds, [1, 1, 1])?;
        }
        Ok(eps.clone())
    }
}

fn cpu_chain(sched: &Schedule, spec: &SamplerSpec, s0: &[f32], req: &[u32]) -> Vec<f32> {
    cpu_chain_from(sched, spec, s0, req, None)
}

/// The chain from noise, or with `warm` = (plans, k_w) from the plans noised to step k_w:
/// sqrt(ac) plan + sqrt(1 - ac) scale z, ac the cumulative alpha of index k_w - 1 (pure
/// noise at k_w = K), through the reverse steps t < k_w.
fn cpu_chain_from(
    sched: &Schedule,
    spec: &SamplerSpec,
    s0: &[f32],
    req: &[u32],
    warm: Option<(&[f32], usize)>,
) -> Vec<f32> {
    let seed = noise::fold_seed(spec.seed);
    let row = H * D;
    let (ca, cz, k_w) = match warm {
        None => (0.0, 1.0, sched.k),
        Some((_, k_w)) if k_w == sched.k => (0.0, 1.0, k_w),
        Some((_, k_w)) => {
            let ac = sched.alphas_cumprod[k_w - 1];
            (ac.sqrt() as f32, (1.0 - ac).sqrt() as f32, k_w)
        }
    };
    let mut x: Vec<f32> = (0..req.len() * row)
        .map(|i| {
            let (b, e) = (i / row, i % row);
            let z = spec.noise_scale * noise::normal(seed, req[b], sched.k as u32, e as u32);
            let plan = warm.map_or(0.0, |(p, _)| p[i]);
            if e < D {
                s0[b * D + e]
            } else if warm.is_none() {
                z
            } else {
                ca * plan + cz * z
            }
        })
        .collect();
    let w = spec.guidance.unwrap_or(0.0);
    for (t, c, noisy) in steps(sched, spec).into_iter().filter(|s| s.0 < k_w) {
        for (i, v) in x.iter_mut().enumerate() {
            let (b, e) = (i / row, i % row);
            // the guided model output: eps, for an x0 model x0 itself, for a residual model
            // x0 - s0; clamped to [-1, 1] except in change space (unbounded there)
            let out = UNCOND * *v + w * (COND * *v - UNCOND * *v);
            let x0 = match spec.prediction {
                Prediction::Eps => {
                    (c.sqrt_recip_ac * *v - c.sqrt_recipm1_ac * out).clamp(-1.0, 1.0)
                }
                Prediction::X0 => out.clamp(-1.0, 1.0),
                Prediction::Residual => (out + s0[b * D + e % D]).clamp(-1.0, 1.0),
                Prediction::Change => out,
            };
            let mut out = c.c1 * x0 + c.c2 * *v;
            if noisy {
                out += spec.noise_scale * c.std * noise::normal(seed, req[b], t as u32, e as u32);
            }
            *v = if e < D { s0[b * D + e] } else { out };
        }
    }
    x
}

#[test]
fn ddpm_and_ddim_chains_match_cpu_replay_for_eps_x0_residual_and_change_models() {
    let c = ctx();
    let sched = Schedule::cosine(20);
    let req = [3u32, 11, 12];
    let s0 = data(req.len() * D, 8);
    let cases = [SamplerKind::Ddpm, SamplerKind::Ddim]
        .into_iter()
        .flat_map(|k| {
            [
                Prediction::Eps,
                Prediction::X0,
                Prediction::Residual,
                Prediction::Change,
            ]
            .map(|p| (k, p))
        });
    for (kind, prediction) in cases {
        let spec = SamplerSpec {
            kind,
            prediction,
            ddim_steps: 5,
            guidance: Some(1.2),
            noise_scale: 0.5,
            seed: 42,
        };
        let (got, stats) = sample(
            c,
            &mut Linear,
            &sched,
            &spec,
            &s0,
            &req,
            Some(&[0.9, 0.9, 0.9]),
        )
        .unwrap();
        let want = cpu_chain(&sched, &spec, &s0, &req);
        assert_close(&format!("{kind:?} {prediction:?}"), &got, &want, 2e-5, 1e-4);
        let n = if kind == SamplerKind::Ddpm { 20 } else { 5 };
        assert_eq!((stats.nfe, stats.passes), (n, 2 * n));
    }
}

#[test]
fn a_plan_does_not_depend_on_its_batch_mates() {
    let c = ctx();
    let sched = Schedule::cosine(10);
    let spec = SamplerSpec {
        prediction: adaplan::diffusion::sample::Prediction::Eps,
        kind: SamplerKind::Ddpm,
        ddim_steps: 0,
        guidance: Some(1.2),
        noise_scale: 0.5,
        seed: 1,
    };
    let s0 = data(2 * D, 9);
    let (both, _) = sample(
        c,
        &mut Linear,
        &sched,
        &spec,
        &s0,
        &[5, 6],
        Some(&[0.9, 0.9]),
    )
    .unwrap();
    let (alone, _) = sample(c, &mut Linear, &sched, &spec, &s0[D..], &[6], Some(&[0.9])).unwrap();
    assert_eq!(alone, both[H * D..].to_vec());
}

#[test]
fn guidance_zero_runs_the_masked_half_alone() {
    let c = ctx();
    let sched = Schedule::cosine(10);
    let req = [2u32, 7];
    let s0 = data(req.len() * D, 10);
    for guidance in [Some(0.0), None] {
        let spec = SamplerSpec {
            kind: SamplerKind::Ddpm,
            prediction: Prediction::Residual,
            ddim_steps: 0,
            guidance,
            noise_scale: 0.5,
            seed: 3,
        };
        let (got, stats) =
            sample(c, &mut Linear, &sched, &spec, &s0, &req, Some(&[0.9, 0.9])).unwrap();
        let want = cpu_chain(&sched, &spec, &s0, &req);
        assert_close(&format!("w {guidance:?}"), &got, &want, 2e-5, 1e-4);
        assert_eq!(
            (stats.nfe, stats.passes),
            (10, 10),
            "w {guidance:?}: one pass a step"
        );
    }
}

#[test]
fn warm_chains_match_cpu_replay_and_k_steps_are_the_cold_chain() {
    let c = ctx();
    let sched = Schedule::cosine(10);
    let req = [4u32, 8, 15];
    let s0 = data(req.len() * D, 11);
    // Last plans in [-0.5, 0.5]; their first rows are not s0 (the sampler puts s0 there).
    let last = data(req.len() * H * D, 12);
    let ret = [0.9f32; 3];
    for prediction in [Prediction::Eps, Prediction::Residual] {
        let spec = SamplerSpec {
            kind: SamplerKind::Ddpm,
            prediction,
            ddim_steps: 0,
            guidance: Some(1.2),
            noise_scale: 0.5,
            seed: 9,
        };
        let warm = |steps| {
            let w = WarmStart {
                plans: &last,
                steps,
            };
            sample_from(
                c,
                &mut Linear,
                (&sched, &spec),
                &s0,
                &req,
                Some(&ret),
                Some(w),
            )
        };
        for k_w in [1, 3, 9] {
            let (got, stats) = warm(k_w).unwrap();
            let want = cpu_chain_from(&sched, &spec, &s0, &req, Some((&last, k_w)));
            assert_close(
                &format!("{prediction:?} k_w {k_w}"),
                &got,
                &want,
                2e-5,
                1e-4,
            );
            assert_eq!((stats.nfe, stats.passes), (k_w, 2 * k_w));
        }
        // k_w = K starts from the noise alone: the cold chain, bit for bit.
        let (got, _) = warm(10).unwrap();
        let (cold, _) = sample(c, &mut Linear, &sched, &spec, &s0, &req, Some(&ret)).unwrap();
        assert_eq!(got, cold, "{prediction:?}: k_w = K against cold");
    }
}

#[test]
fn bad_warm_starts_are_named_errors() {
    let c = ctx();
    let sched = Schedule::cosine(10);
    let s0 = data(D, 13);
    let last = data(H * D, 14);
    let mut spec = SamplerSpec {
        kind: SamplerKind::Ddpm,
        prediction: Prediction::Residual,
        ddim_steps: 4,
        guidance: None,
        noise_scale: 0.5,
        seed: 9,
    };
    let try_warm = |spec: &SamplerSpec, plans: &[f32], steps| {
        let w = WarmStart { plans, steps };
        sample_from(c, &mut Linear, (&sched, spec), &s0, &[1], None, Some(w))
            .unwrap_err()
            .to_string()
    };
    assert!(try_warm(&spec, &last, 0).contains("1 to K = 10"));
    assert!(try_warm(&spec, &last, 11).contains("1 to K = 10"));
    assert!(try_warm(&spec, &last[1..], 3).contains("expected [1, 8, 8]"));
    spec.kind = SamplerKind::Ddim;
    assert!(try_warm(&spec, &last, 3).contains("DDPM"));
}
