// GroupNorm over [B, C, L] with G groups of C/G consecutive channels (a group is one contiguous
// run of C/G * L values), biased variance, affine gamma/beta [C].
//
// forward: one workgroup per (b, g). Two passes, mean then the mean of (x - mean)^2, because
// E[x^2] - E[x]^2 loses digits when |mean| >> std. Stats (mean, rstd) go to `stats` [B, G, 2]
// for the backward pass.
// backward_x: one workgroup per (b, g): gx = rstd * (d - mean(d) - xhat * mean(d * xhat)),
// d = gy * gamma.
// backward_affine: one thread per channel: ggamma = sum gy * xhat, gbeta = sum gy.
// Reductions use a fixed-shape tree in workgroup memory: deterministic for a given WG.

struct Params {
    b: u32,
    c: u32,
    l: u32,
    g: u32,
    eps: f32,
    // bit 1: backward_affine adds into ggamma / gbeta
    flags: u32,
    _pad1: u32,
    _pad2: u32,
}

override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> gamma: array<f32>;
@group(0) @binding(3) var<storage, read> beta: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(5) var<storage, read_write> stats: array<f32>;
@group(0) @binding(6) var<storage, read> gy: array<f32>;
@group(0) @binding(7) var<storage, read_write> gx: array<f32>;
@group(0) @binding(8) var<storage, read> stats_in: array<f32>;
@group(0) @binding(9) var<storage, read_write> ggamma: array<f32>;
@group(0) @binding(10) var<storage, read_write> gbeta: array<f32>;

var<workgroup> red: array<vec2<f32>, WG>;

// Sums v over the workgroup (tree, fixed order); every invocation gets the total.
fn workgroup_sum(lid: u32, v: vec2<f32>) -> vec2<f32> {
    red[lid] = v;
    workgroupBarrier();
    var half = WG / 2u;
    while half > 0u {
        if lid < half {
            red[lid] += red[lid + half];
        }
        workgroupBarrier();
        half /= 2u;
    }
    let total = red[0];
    workgroupBarrier();
    return total;
}

fn group_index(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

@compute @workgroup_size(WG)
fn forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let grp = group_index(wid, nwg);
    // uniform control flow: every invocation of the workgroup takes the same branch
    if grp >= p.b * p.g {
        return;
    }
    let cpg = p.c / p.g;
    let n = cpg * p.l;
    let base = grp * n;
    var s = 0.0;
    for (var i = lid; i < n; i += WG) {
        s += x[base + i];
    }
    let mean = workgroup_sum(lid, vec2(s, 0.0)).x / f32(n);
    var q = 0.0;
    for (var i = lid; i < n; i += WG) {
        let d = x[base + i] - mean;
        q += d * d;
    }
    let var_ = workgroup_sum(lid, vec2(q, 0.0)).x / f32(n);
    let rstd = 1.0 / sqrt(var_ + p.eps);
    let c0 = (grp % p.g) * cpg;
    for (var i = lid; i < n; i += WG) {
        let ch = c0 + i / p.l;
        y[base + i] = (x[base + i] - mean) * rstd * gamma[ch] + beta[ch];
    }
    if lid == 0u {
        stats[2u * grp] = mean;
        stats[2u * grp + 1u] = rstd;
    }
}

@compute @workgroup_size(WG)
fn backward_x(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let grp = group_index(wid, nwg);
    if grp >= p.b * p.g {
        return;
    }
    let cpg = p.c / p.g;
    let n = cpg * p.l;
    let base = grp * n;
    let mean = stats_in[2u * grp];
    let rstd = stats_in[2u * grp + 1u];
    let c0 = (grp % p.g) * cpg;
    var s = vec2(0.0, 0.0);
    for (var i = lid; i < n; i += WG) {
        let d = gy[base + i] * gamma[c0 + i / p.l];
        s += vec2(d, d * (x[base + i] - mean) * rstd);
    }
    let m = workgroup_sum(lid, s) / f32(n);
    for (var i = lid; i < n; i += WG) {
        let d = gy[base + i] * gamma[c0 + i / p.l];
        let xhat = (x[base + i] - mean) * rstd;
        gx[base + i] = rstd * (d - m.x - xhat * m.y);
    }
}

@compute @workgroup_size(WG)
fn backward_affine(@builtin(global_invocation_id) gid: vec3<u32>) {
    let ch = gid.x;
    if ch >= p.c {
        return;
    }
    let grp_c = ch / (p.c / p.g);
    var sg = 0.0;
    var sb = 0.0;
    for (var b = 0u; b < p.b; b++) {
        let grp = b * p.g + grp_c;
        let mean = stats_in[2u * grp];
        let rstd = stats_in[2u * grp + 1u];
        let row = (b * p.c + ch) * p.l;
        for (var l = 0u; l < p.l; l++) {
            let g = gy[row + l];
            sg += g * (x[row + l] - mean) * rstd;
            sb += g;
        }
    }
    if (p.flags & 2u) != 0u {
        sg += ggamma[ch];
        sb += gbeta[ch];
    }
    ggamma[ch] = sg;
    gbeta[ch] = sb;
}
