// 1-D convolution over [B, C, L] tensors and its adjoints. Also serves ConvTranspose1d, whose
// forward is this file's `transposed` entry and whose input gradient is `forward`.
//
// Roles: the "x side" is [B, CX, LX], the "y side" [B, CY, LY], weight w is [CY, CX, K], and
// y[b,o,l] = sum_{i,j} w[o,i,j] * x[b,i,l*STRIDE + j - PAD] (zero outside 0..LX).
//   forward:     x side -> y side (+ bias[o])               Conv1d forward, ConvT input grad
//   transposed:  y side -> x side (+ bias[i])               Conv1d input grad, ConvT forward
//   weight_grad: gw[o,i,j] = sum_{b,l} ys[b,o,l] * xs[b,i,l*STRIDE + j - PAD]
//   bias_grad:   gb[c] = sum_{b,l} g[b,c,l]
// Every sum runs in a fixed order (no atomics), so results repeat bit for bit.
//
// Register blocking: a thread of `forward` / `transposed` computes RB channels x LB positions in
// registers, one of `weight_grad` RB output x LB input channels. RB and LB are override constants up to MAX_RB / MAX_LB (WGSL needs constant array
// sizes), so one source serves a CPU adapter (small blocks) and a GPU (larger blocks).

struct Params {
    b: u32,
    cx: u32,
    lx: u32,
    cy: u32,
    ly: u32,
    k: u32,
    stride: u32,
    pad: u32,
    // bit 0: add bias; bit 1: accumulate into the output instead of overwriting it
    flags: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const MAX_RB: u32 = 8u;
const MAX_LB: u32 = 8u;
override WG: u32 = 64u;
override RB: u32 = 4u;
override LB: u32 = 4u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> dst: array<f32>;
// weight_grad: ys = src (y side), xs = other (x side)
@group(0) @binding(5) var<storage, read> other: array<f32>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

// Writes the register block acc into dst[b, c0.., l0..] of a [B, C, L] tensor.
fn store_block(acc: ptr<function, array<f32, 64>>, b: u32, c0: u32, c: u32, l0: u32, l: u32) {
    for (var u = 0u; u < RB; u++) {
        let ch = c0 + u;
        if ch >= c {
            break;
        }
        var add = 0.0;
        if (p.flags & 1u) != 0u {
            add = bias[ch];
        }
        for (var v = 0u; v < LB; v++) {
            let pos = l0 + v;
            if pos >= l {
                break;
            }
            let at = (b * c + ch) * l + pos;
            var prev = 0.0;
            if (p.flags & 2u) != 0u {
                prev = dst[at];
            }
            dst[at] = prev + (*acc)[u * MAX_LB + v] + add;
        }
    }
}

// The inner loops below are branch-free: per tap j, each of the LB positions gets a clamped
// index and an inside flag once, so the channel loop only loads and multiplies.

// y side from x side; src = x [B, CX, LX], dst = y [B, CY, LY].
@compute @workgroup_size(WG)
fn forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    let nlb = (p.ly + LB - 1u) / LB;
    let nrb = (p.cy + RB - 1u) / RB;
    if idx >= p.b * nrb * nlb {
        return;
    }
    let l0 = (idx % nlb) * LB;
    let o0 = ((idx / nlb) % nrb) * RB;
    let b = idx / (nlb * nrb);
    var acc: array<f32, 64>;
    var xv: array<f32, MAX_LB>;
    var pos: array<u32, MAX_LB>;
    var inside: array<bool, MAX_LB>;
    var wrow: array<u32, MAX_RB>;
    for (var u = 0u; u < RB; u++) {
        wrow[u] = min(o0 + u, p.cy - 1u) * p.cx * p.k;
    }
    for (var j = 0u; j < p.k; j++) {
        for (var v = 0u; v < LB; v++) {
            // may be negative: compare in i32
            let q = i32((l0 + v) * p.stride + j) - i32(p.pad);
            inside[v] = q >= 0 && q < i32(p.lx);
            pos[v] = u32(clamp(q, 0, i32(p.lx) - 1));
        }
        for (var i = 0u; i < p.cx; i++) {
            let xrow = (b * p.cx + i) * p.lx;
            for (var v = 0u; v < LB; v++) {
                xv[v] = select(0.0, src[xrow + pos[v]], inside[v]);
            }
            for (var u = 0u; u < RB; u++) {
                let wv = w[wrow[u] + i * p.k + j];
                for (var v = 0u; v < LB; v++) {
                    acc[u * MAX_LB + v] += wv * xv[v];
                }
            }
        }
    }
    store_block(&acc, b, o0, p.cy, l0, p.ly);
}

// x side from y side; src = g [B, CY, LY], dst = [B, CX, LX].
@compute @workgroup_size(WG)
fn transposed(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    let nlb = (p.lx + LB - 1u) / LB;
    let nrb = (p.cx + RB - 1u) / RB;
    if idx >= p.b * nrb * nlb {
        return;
    }
    let m0 = (idx % nlb) * LB;
    let i0 = ((idx / nlb) % nrb) * RB;
    let b = idx / (nlb * nrb);
    var acc: array<f32, 64>;
    var gv: array<f32, MAX_LB>;
    var pos: array<u32, MAX_LB>;
    var inside: array<bool, MAX_LB>;
    var wcol: array<u32, MAX_RB>;
    for (var u = 0u; u < RB; u++) {
        wcol[u] = min(i0 + u, p.cx - 1u) * p.k;
    }
    for (var j = 0u; j < p.k; j++) {
        for (var v = 0u; v < LB; v++) {
            // m = l*STRIDE + j - PAD  <=>  l = (m + PAD - j) / STRIDE when it divides
            let num = i32(m0 + v + p.pad) - i32(j);
            let l = u32(max(num, 0)) / p.stride;
            inside[v] = num >= 0 && u32(num) % p.stride == 0u && l < p.ly;
            pos[v] = min(l, p.ly - 1u);
        }
        for (var o = 0u; o < p.cy; o++) {
            let grow = (b * p.cy + o) * p.ly;
            for (var v = 0u; v < LB; v++) {
                gv[v] = select(0.0, src[grow + pos[v]], inside[v]);
            }
            let wo = o * p.cx * p.k + j;
            for (var u = 0u; u < RB; u++) {
                let wv = w[wo + wcol[u]];
                for (var v = 0u; v < LB; v++) {
                    acc[u * MAX_LB + v] += wv * gv[v];
                }
            }
        }
    }
    store_block(&acc, b, i0, p.cx, m0, p.lx);
}

// dst = gw [CY, CX, K]; src = y side [B, CY, LY], other = x side [B, CX, LX]. A thread owns RB
// output channels x LB input channels of one tap j and walks (b, l) in order, over only the
// l whose tap lands inside the signal.
@compute @workgroup_size(WG)
fn weight_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = index(gid, nwg);
    let nrb = (p.cy + RB - 1u) / RB;
    let nib = (p.cx + LB - 1u) / LB;
    if idx >= nrb * nib * p.k {
        return;
    }
    let j = idx % p.k;
    let i0 = ((idx / p.k) % nib) * LB;
    let o0 = (idx / (p.k * nib)) * RB;
    // 0 <= l*STRIDE + j - PAD < LX  <=>  l_lo <= l < l_hi
    var l_lo = 0u;
    if j < p.pad {
        l_lo = (p.pad - j + p.stride - 1u) / p.stride;
    }
    var l_hi = 0u;
    if p.lx + p.pad > j {
        l_hi = min(p.ly, (p.lx + p.pad - j - 1u) / p.stride + 1u);
    }
    var acc: array<f32, 64>;
    var gv: array<f32, MAX_RB>;
    var xv: array<f32, MAX_LB>;
    for (var b = 0u; b < p.b; b++) {
        for (var l = l_lo; l < l_hi; l++) {
            let pos = l * p.stride + j - p.pad;
            for (var u = 0u; u < RB; u++) {
                gv[u] = src[(b * p.cy + min(o0 + u, p.cy - 1u)) * p.ly + l];
            }
            for (var v = 0u; v < LB; v++) {
                xv[v] = other[(b * p.cx + min(i0 + v, p.cx - 1u)) * p.lx + pos];
            }
            for (var u = 0u; u < RB; u++) {
                for (var v = 0u; v < LB; v++) {
                    acc[u * MAX_LB + v] += gv[u] * xv[v];
                }
            }
        }
    }
    for (var u = 0u; u < RB; u++) {
        let o = o0 + u;
        for (var v = 0u; v < LB; v++) {
            let i = i0 + v;
            if o < p.cy && i < p.cx {
                let at = (o * p.cx + i) * p.k + j;
                var prev = 0.0;
                if (p.flags & 2u) != 0u {
                    prev = dst[at];
                }
                dst[at] = prev + acc[u * MAX_LB + v];
            }
        }
    }
}

// dst = gb [CY]; src = g [B, CY, LY]. One thread per channel.
@compute @workgroup_size(WG)
fn bias_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let o = index(gid, nwg);
    if o >= p.cy {
        return;
    }
    var s = 0.0;
    for (var b = 0u; b < p.b; b++) {
        let row = (b * p.cy + o) * p.ly;
        for (var l = 0u; l < p.ly; l++) {
            s += src[row + l];
        }
    }
    var prev = 0.0;
    if (p.flags & 2u) != 0u {
        prev = dst[o];
    }
    dst[o] = prev + s;
}
