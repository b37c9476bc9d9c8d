// Embedding and layout helpers of the U-Net:
//   time_rows:    out[b, :] = table[t_b, :], the sinusoidal embedding [sin(t f), cos(t f)] of
//                 every step, built exactly on the host (GPU sin/cos are only accurate to
//                 2^-11 absolute by the Vulkan spec); NaN for a step past the table
//   add_over_len: acc[b, c, l] += e[b, c]          (time embedding broadcast over length)
//   sum_over_len: out[b, c] = sum_l g[b, c, l]     (its backward, fixed order)
//   copy_channels: dst[b, dst_off + c, l] (+)= src[b, src_off + c, l] (* rowscale[b]), c < n
//                  (channel concat, and split for its backward; the row scale is the CFG mask)
//   transpose:    out[b, j, i] = src[b, i, j] for src [B, R, S]   ([B, H, obs] <-> [B, obs, H])

struct Params {
    b: u32,
    // time_rows: dim; others: channels of src / the [B, C] embedding
    c: u32,
    // time_rows: rows of the table; others: length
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
@group(0) @binding(4) var<storage, read> table: array<f32>;
@group(0) @binding(5) var<storage, read> rowscale: array<f32>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

// One thread per (b, j < dim): a copy, so the result is the host's value on any GPU.
@compute @workgroup_size(WG)
fn time_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    if idx >= p.b * p.c {
        return;
    }
    let b = idx / p.c;
    let j = idx % p.c;
    let t = steps[b];
    if t >= p.l {
        dst[idx] = bitcast<f32>(0x7fc00000u);
        return;
    }
    dst[idx] = table[t * p.c + j];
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
