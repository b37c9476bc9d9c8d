// Embedding and layout helpers of the U-Net:
//   sinusoidal:   out[b, i] = sin(t_b f_i), out[b, half + i] = cos(t_b f_i), f = freqs [half]
//   add_over_len: acc[b, c, l] += e[b, c]          (time embedding broadcast over length)
//   sum_over_len: out[b, c] = sum_l g[b, c, l]     (its backward, fixed order)
//   copy_channels: dst[b, dst_off + c, l] (+)= src[b, src_off + c, l] (* rowscale[b]), c < n
//                  (channel concat, and split for its backward; the row scale is the CFG mask)
//   transpose:    out[b, j, i] = src[b, i, j] for src [B, R, S]   ([B, H, obs] <-> [B, obs, H])

struct Params {
    b: u32,
    // sinusoidal: dim; others: channels of src / the [B, C] embedding
    c: u32,
    l: u32,
    n: u32,
    dst_c: u32,
    dst_off: u32,
    src_off: u32,
    // bit 1: accumulate into dst; bit 2: multiply by rowscale[b]
    flags: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
    _pad3: u32,
}

override WG: u32 = 256u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;
@group(0) @binding(3) var<storage, read> steps: array<u32>;
@group(0) @binding(4) var<storage, read> freqs: array<f32>;
@group(0) @binding(5) var<storage, read> rowscale: array<f32>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

// 2 pi = HI + MID + LO with 8 and 12 significant bits in HI and MID, so k * HI and k * MID are
// exact for k < 2^11 (Cody-Waite): a - 2 pi k keeps its digits for t up to ~12000.
const TWO_PI_HI: f32 = 6.28125;
const TWO_PI_MID: f32 = 0.0019354820251464844;
const TWO_PI_LO: f32 = -1.7484555314695172e-07;

// The f32 argument a reduced to [-pi, pi] before sin/cos: GPU sin/cos are only accurate there.
fn reduce(a: f32) -> f32 {
    let k = round(a * 0.15915494309189535);
    return ((a - k * TWO_PI_HI) - k * TWO_PI_MID) - k * TWO_PI_LO;
}

// One thread per (b, i < dim / 2): writes the sin and the cos entry.
@compute @workgroup_size(WG)
fn sinusoidal(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    let half = p.c / 2u;
    if idx >= p.b * half {
        return;
    }
    let b = idx / half;
    let i = idx % half;
    // the f32 product t * f, as the reference rounds it
    let a = reduce(f32(steps[b]) * freqs[i]);
    dst[b * p.c + i] = sin(a);
    dst[b * p.c + half + i] = cos(a);
}

// dst = acc [B, C, L], src = e [B, C]
@compute @workgroup_size(WG)
fn add_over_len(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if idx >= p.b * p.c * p.l {
        return;
    }
    dst[idx] += src[idx / p.l];
}

// src = g [B, C, L], dst = [B, C]
@compute @workgroup_size(WG)
fn sum_over_len(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = index(gid, nwg);
    if row >= p.b * p.c {
        return;
    }
    var s = 0.0;
    for (var l = 0u; l < p.l; l++) {
        s += src[row * p.l + l];
    }
    var prev = 0.0;
    if (p.flags & 2u) != 0u {
        prev = dst[row];
    }
    dst[row] = prev + s;
}

// src [B, C, L], dst [B, DST_C, L]; n channels from src_off go to dst_off
@compute @workgroup_size(WG)
fn copy_channels(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if idx >= p.b * p.n * p.l {
        return;
    }
    let l = idx % p.l;
    let c = (idx / p.l) % p.n;
    let b = idx / (p.l * p.n);
    let at = (b * p.dst_c + p.dst_off + c) * p.l + l;
    var prev = 0.0;
    if (p.flags & 2u) != 0u {
        prev = dst[at];
    }
    var v = src[(b * p.c + p.src_off + c) * p.l + l];
    if (p.flags & 4u) != 0u {
        v *= rowscale[b];
    }
    dst[at] = prev + v;
}

// src [B, R = c, S = l], dst [B, S, R]
@compute @workgroup_size(WG)
fn transpose(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if idx >= p.b * p.c * p.l {
        return;
    }
    let j = idx % p.l;
    let i = (idx / p.l) % p.c;
    let b = idx / (p.l * p.c);
    dst[(b * p.l + j) * p.c + i] = src[idx];
}
