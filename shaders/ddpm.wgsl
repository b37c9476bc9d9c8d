// DDPM reverse steps and forward noising for [B, H, D] trajectories in flat buffers.
// Element i belongs to row b = i / (H*D) at offset e = i % (H*D); e < D is plan index 0, the
// current state, which is overwritten with s0 after every update (inpainting).
// Noise is counter-based: normal(seed, request[b], step, e), the same function as
// src/diffusion/noise.rs, so it does not depend on batch composition.

struct Params {
    n: u32,          // B * H * D
    row: u32,        // H * D
    dim: u32,        // D
    seed: u32,
    step: u32,       // the noise counter's step (t for a reverse step, K for init)
    noise_mode: u32, // 0 none, 1 generated, 2 read from `z`
    cfg: u32,        // 1: eps holds 2B rows, conditional first, then unconditional
    x0_plus_s0: u32, // 1: the model's x0 is a change from s0 (x0 = out + s0 per plan step)
    sqrt_recip_ac: f32,
    sqrt_recipm1_ac: f32,
    c1: f32,
    c2: f32,
    noise_scale: f32, // std * 0.5 for a step, 0.5 for init
    guidance: f32,    // w of classifier-free guidance
    clip: f32,        // x0 is clamped to [-clip, clip] (no clamp for change-space plans)
    _pad2: f32,
}

override WG: u32 = 256u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> eps: array<f32>;
@group(0) @binding(2) var<storage, read> request: array<u32>;
@group(0) @binding(3) var<storage, read> s0: array<f32>;
@group(0) @binding(4) var<storage, read> z: array<f32>;
@group(0) @binding(5) var<storage, read_write> x: array<f32>;
@group(0) @binding(6) var<storage, read_write> x2: array<f32>;
@group(0) @binding(7) var<storage, read> x0: array<f32>;
@group(0) @binding(8) var<storage, read> coef: array<f32>;
@group(0) @binding(9) var<storage, read_write> noise_out: array<f32>;

fn hash32(v: u32) -> u32 {
    var h = v;
    h = h ^ (h >> 16u);
    h = h * 0x7feb352du;
    h = h ^ (h >> 15u);
    h = h * 0x846ca68bu;
    h = h ^ (h >> 16u);
    return h;
}

fn normal(seed: u32, req: u32, step: u32, e: u32) -> f32 {
    let base = hash32(seed ^ hash32(req ^ hash32(step ^ hash32(e))));
    let a = hash32(base ^ 0x68e31da4u);
    let b = hash32(base ^ 0xb5297a4du);
    let u1 = f32((a >> 8u) + 1u) * (1.0 / 16777216.0);
    let u2 = f32(b >> 8u) * (1.0 / 16777216.0);
    return sqrt(-2.0 * ln_unit(u1)) * cos_turns(u2);
}

// Box-Muller's log and cos from mul, add and one division, not the driver's log / cos: the
// Vulkan spec bounds log() only to 2^-21 absolute near 1 (where sqrt(-2 ln u1) would amplify
// it ~1000x) and cos() to 2^-11 absolute. These are within a few f32 ulp on any conforming GPU.
const LN2_HI: f32 = 0.693145751953125; // 15 significant bits: e * LN2_HI is exact
const LN2_LO: f32 = 1.4286068203094172e-06;
const TWO_PI: f32 = 6.283185307179586;

// ln(u) for u > 0: u = m 2^e with m in [sqrt(1/2), sqrt(2)), ln m = 2 atanh(s) with
// s = (m - 1) / (m + 1), |s| <= 0.172, summed to s^11 (the next term is < 1e-10 relative).
fn ln_unit(u: f32) -> f32 {
    let fr = frexp(u);
    var m = fr.fract;
    var e = f32(fr.exp);
    if m < 0.70710678 {
        m = 2.0 * m;
        e = e - 1.0;
    }
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let odd = 1.0 + s2 * (1.0 / 3.0 + s2 * (0.2 + s2 * (1.0 / 7.0 + s2 * (1.0 / 9.0 + s2 * (1.0 / 11.0)))));
    return e * LN2_HI + (e * LN2_LO + 2.0 * s * odd);
}

// cos(2 pi u) for u in [0, 1) a multiple of 2^-24: the quadrant q = round(4u) and r = u - q/4
// in [-1/8, 1/8] are exact, then Taylor series on |x| = |2 pi r| <= pi/4 to x^10.
fn cos_turns(u: f32) -> f32 {
    let q = round(4.0 * u);
    let x = TWO_PI * (u - 0.25 * q);
    let x2 = x * x;
    let c = 1.0 - x2 * (1.0 / 2.0 - x2 * (1.0 / 24.0 - x2 * (1.0 / 720.0 - x2 * (1.0 / 40320.0 - x2 * (1.0 / 3628800.0)))));
    let sn = x * (1.0 - x2 * (1.0 / 6.0 - x2 * (1.0 / 120.0 - x2 * (1.0 / 5040.0 - x2 * (1.0 / 362880.0)))));
    switch u32(q) % 4u {
        case 1u: { return -sn; }
        case 2u: { return -c; }
        case 3u: { return sn; }
        default: { return c; }
    }
}

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

fn noise_at(i: u32, b: u32, e: u32) -> f32 {
    if p.noise_mode == 1u {
        return normal(p.seed, request[b], p.step, e);
    }
    if p.noise_mode == 2u {
        return z[i];
    }
    return 0.0;
}

// x_K = noise_scale * N(0, I), then row 0 := s0.
@compute @workgroup_size(WG)
fn init(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if i >= p.n {
        return;
    }
    let b = i / p.row;
    let e = i % p.row;
    if e < p.dim {
        x[i] = s0[b * p.dim + e];
    } else {
        x[i] = p.noise_scale * noise_at(i, b, e);
    }
}

// One reverse step x_t -> x_{t-1}: guided eps, x0 (plus s0 for a residual model) clamped to
// [-1, 1], posterior mean, noise,
// row 0 := s0. In place: each invocation reads and writes only its own element.
@compute @workgroup_size(WG)
fn step(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if i >= p.n {
        return;
    }
    let b = i / p.row;
    let e = i % p.row;
    var ev = eps[i];
    if p.cfg == 1u {
        let eu = eps[i + p.n];
        ev = eu + p.guidance * (ev - eu);
    }
    let xt = x[i];
    var x0v = p.sqrt_recip_ac * xt - p.sqrt_recipm1_ac * ev;
    if p.x0_plus_s0 == 1u {
        x0v = x0v + s0[b * p.dim + e % p.dim];
    }
    x0v = clamp(x0v, -p.clip, p.clip);
    let mean = p.c1 * x0v + p.c2 * xt;
    var out = mean + p.noise_scale * noise_at(i, b, e);
    if e < p.dim {
        out = s0[b * p.dim + e];
    }
    x[i] = out;
}

// x2 = [x; x]: the conditional and unconditional halves of a classifier-free-guidance batch.
@compute @workgroup_size(WG)
fn fan_out(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if i >= p.n {
        return;
    }
    let v = x[i];
    x2[i] = v;
    x2[i + p.n] = v;
}

// Training input: noise_out = N(0, I) (counter-based, or `z` when given), x = sqrt(acp[t_b]) x0
// + sqrt(1 - acp[t_b]) noise with the per-row coefficients in coef[2b], coef[2b + 1]; row 0 :=
// x0's row 0.
@compute @workgroup_size(WG)
fn q_sample(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if i >= p.n {
        return;
    }
    let b = i / p.row;
    let e = i % p.row;
    let nz = noise_at(i, b, e);
    noise_out[i] = nz;
    if e < p.dim {
        x[i] = x0[i];
    } else {
        x[i] = coef[2u * b] * x0[i] + coef[2u * b + 1u] * nz;
    }
}
