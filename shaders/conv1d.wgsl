// 1-D convolution over [B, C, L] tensors and its adjoints. Also serves ConvTranspose1d, whose
// forward is this file's `transposed` entry and whose input gradient is `forward`.
//
// Roles: the "x side" is [B, CX, LX], the "y side" [B, CY, LY], weight w is [CY, CX, K], and
// y[b,o,l] = sum_{i,j} w[o,i,j] * x[b,i,l*STRIDE + j - PAD] (zero outside 0..LX).
//   forward:     x side -> y side (+ bias[o])               Conv1d forward, ConvT input grad
//   transposed:  y side -> x side (+ bias[i])               Conv1d input grad, ConvT forward
//   weight_grad: gw[o,i,j] = sum_{b,l} ys[b,o,l] * xs[b,i,l*STRIDE + j - PAD]
//   bias_grad:   gb[c] = sum_{b,l} g[b,c,l]
// Every sum runs in a fixed order (no atomics), so results repeat bit for bit, with fused
// multiply-adds. The variants the host tunes among (conv1d.rs) run the same order per entry, so
// they agree bit for bit and the host may pick any.
//
// Work split of the first entries (the `Direct` variant): a workgroup owns RB channels (from workgroup_id.y, so every weight or gradient row
// it reads is the same across the workgroup: a broadcast load on a GPU, a scalar load on a CPU
// adapter), and each invocation owns LB "columns" WG apart, so neighbouring invocations touch
// neighbouring positions. Columns are (b, l) pairs for `forward` / `transposed` and (i, j) pairs
// for `weight_grad`. A thread keeps its RB x LB outputs in registers. RB and LB are override
// constants up to MAX_RB / MAX_LB (WGSL needs constant array sizes): small on a CPU adapter,
// larger on a GPU.

struct Params {
    b: u32,
    cx: u32,
    lx: u32,
    cy: u32,
    ly: u32,
    k: u32,
    stride: u32,
    pad: u32,
    // bit 0: add bias; bit 1: accumulate into the output instead of overwriting it; bits 2
    // and 3: RESUME and PARTIAL (the uniform-window entries' chunks, below)
    flags: u32,
    // The uniform-window entries' chunk: its first batch row (`b` is the chunk's row count) and
    // its channel range [c0, c1) (output channels of `forward`, the summed ones of `transposed`).
    b0: u32,
    c0: u32,
    c1: u32,
    // Read by the conv_norm entries only (shaders/conv_norm.wgsl, assembled after this file):
    // the output's groups, groups per workgroup, the epilogue flags (group_norm.wgsl's bits 2,
    // 3, 4: add emb, add res, copy), GroupNorm's eps and the epilogue's placement.
    g: u32,
    gpw: u32,
    nflags: u32,
    eps: f32,
    emb_row0: u32,
    copy_c: u32,
    copy_off: u32,
    _pad: u32,
}

const RESUME: u32 = 4u;
const PARTIAL: u32 = 8u;
const MAX_RB: u32 = 16u;
const MAX_LB: u32 = 4u;
override WG: u32 = 64u;
override RB: u32 = 8u;
override LB: u32 = 2u;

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

// Column v of this invocation: clamped to the last one, and whether it exists.
fn column(wid: vec3<u32>, lid: u32, v: u32, ncol: u32) -> vec2<u32> {
    let col = wid.x * WG * LB + v * WG + lid;
    return vec2(min(col, ncol - 1u), u32(col < ncol));
}

// dst[at] = (dst[at] when accumulating) + sum (+ bias[ch]): every entry's output store; a
// uniform-window chunk that a later one resumes (flag PARTIAL) writes its running sum alone.
fn put(at: u32, ch: u32, sum: f32) {
    put_sum(at, sum, bias_of(ch));
}

// What put adds for channel ch: its bias, or 0 (no bias, or a PARTIAL chunk's running sum).
// The block stores read it once per channel: on lavapipe every storage load is a lane loop.
fn bias_of(ch: u32) -> f32 {
    var add = 0.0;
    if (p.flags & (1u | PARTIAL)) == 1u {
        add = bias[ch];
    }
    return add;
}

// put with the channel's bias_of already read.
fn put_sum(at: u32, sum: f32, add: f32) {
    if (p.flags & PARTIAL) != 0u {
        dst[at] = sum;
        return;
    }
    var prev = 0.0;
    if (p.flags & 2u) != 0u {
        prev = dst[at];
    }
    dst[at] = prev + sum + add;
}

// Writes the register block of a (b, l)-column entry into dst [B, C, L]: channels c0.. of
// this workgroup, (+)= acc (+ bias[ch]).
fn store_block(acc: ptr<function, array<f32, 64>>, wid: vec3<u32>, lid: u32, c0: u32, c: u32, l: u32) {
    let ncol = p.b * l;
    for (var v = 0u; v < LB; v++) {
        let col = column(wid, lid, v, ncol);
        for (var u = 0u; u < RB; u++) {
            let ch = c0 + u;
            if col.y == 1u && ch < c {
                put(((col.x / l) * c + ch) * l + col.x % l, ch, (*acc)[u * MAX_LB + v]);
            }
        }
    }
}

// y side from x side; src = x [B, CX, LX], dst = y [B, CY, LY]. Columns are (b, l).
@compute @workgroup_size(WG)
fn forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o0 = wid.y * RB;
    let ncol = p.b * p.ly;
    var acc: array<f32, 64>;
    var xv: array<f32, MAX_LB>;
    var lcol: array<u32, MAX_LB>;
    var xbase: array<u32, MAX_LB>;
    var pos: array<u32, MAX_LB>;
    var inside: array<bool, MAX_LB>;
    var wrow: array<u32, MAX_RB>;
    for (var v = 0u; v < LB; v++) {
        let c = column(wid, lid, v, ncol).x;
        lcol[v] = c % p.ly;
        xbase[v] = (c / p.ly) * p.cx * p.lx;
    }
    for (var u = 0u; u < RB; u++) {
        wrow[u] = min(o0 + u, p.cy - 1u) * p.cx * p.k;
    }
    for (var j = 0u; j < p.k; j++) {
        for (var v = 0u; v < LB; v++) {
            // may be negative: compare in i32
            let q = i32(lcol[v] * p.stride + j) - i32(p.pad);
            inside[v] = q >= 0 && q < i32(p.lx);
            pos[v] = xbase[v] + u32(clamp(q, 0, i32(p.lx) - 1));
        }
        for (var i = 0u; i < p.cx; i++) {
            for (var v = 0u; v < LB; v++) {
                xv[v] = select(0.0, src[pos[v] + i * p.lx], inside[v]);
            }
            for (var u = 0u; u < RB; u++) {
                let wv = w[wrow[u] + i * p.k + j];
                for (var v = 0u; v < LB; v++) {
                    acc[u * MAX_LB + v] = fma(wv, xv[v], acc[u * MAX_LB + v]);
                }
            }
        }
    }
    store_block(&acc, wid, lid, o0, p.cy, p.ly);
}

// x side from y side; src = g [B, CY, LY], dst = [B, CX, LX]. Columns are (b, m).
@compute @workgroup_size(WG)
fn transposed(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i0 = wid.y * RB;
    let ncol = p.b * p.lx;
    var acc: array<f32, 64>;
    var gv: array<f32, MAX_LB>;
    var mcol: array<u32, MAX_LB>;
    var gbase: array<u32, MAX_LB>;
    var pos: array<u32, MAX_LB>;
    var inside: array<bool, MAX_LB>;
    var wcol: array<u32, MAX_RB>;
    for (var v = 0u; v < LB; v++) {
        let c = column(wid, lid, v, ncol).x;
        mcol[v] = c % p.lx;
        gbase[v] = (c / p.lx) * p.cy * p.ly;
    }
    for (var u = 0u; u < RB; u++) {
        wcol[u] = min(i0 + u, p.cx - 1u) * p.k;
    }
    for (var j = 0u; j < p.k; j++) {
        for (var v = 0u; v < LB; v++) {
            // m = l*STRIDE + j - PAD  <=>  l = (m + PAD - j) / STRIDE when it divides
            let num = i32(mcol[v] + p.pad) - i32(j);
            let l = u32(max(num, 0)) / p.stride;
            inside[v] = num >= 0 && u32(num) % p.stride == 0u && l < p.ly;
            pos[v] = gbase[v] + min(l, p.ly - 1u);
        }
        for (var o = 0u; o < p.cy; o++) {
            for (var v = 0u; v < LB; v++) {
                gv[v] = select(0.0, src[pos[v] + o * p.ly], inside[v]);
            }
            let wo = o * p.cx * p.k + j;
            for (var u = 0u; u < RB; u++) {
                let wv = w[wo + wcol[u]];
                for (var v = 0u; v < LB; v++) {
                    acc[u * MAX_LB + v] = fma(wv, gv[v], acc[u * MAX_LB + v]);
                }
            }
        }
    }
    store_block(&acc, wid, lid, i0, p.cx, p.lx);
}

// dst = gw [CY, CX, K]; src = y side [B, CY, LY], other = x side [B, CX, LX]. Columns are
// (i, j), contiguous in gw; each sums over (b, l) in order.
@compute @workgroup_size(WG)
fn weight_grad(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o0 = wid.y * RB;
    let ncol = p.cx * p.k;
    var acc: array<f32, 64>;
    var gv: array<f32, MAX_RB>;
    var xv: array<f32, MAX_LB>;
    var tap: array<u32, MAX_LB>;
    var xrow: array<u32, MAX_LB>;
    for (var v = 0u; v < LB; v++) {
        let c = column(wid, lid, v, ncol).x;
        tap[v] = c % p.k;
        xrow[v] = (c / p.k) * p.lx;
    }
    for (var b = 0u; b < p.b; b++) {
        let xb = b * p.cx * p.lx;
        for (var l = 0u; l < p.ly; l++) {
            for (var u = 0u; u < RB; u++) {
                gv[u] = src[(b * p.cy + min(o0 + u, p.cy - 1u)) * p.ly + l];
            }
            for (var v = 0u; v < LB; v++) {
                let q = i32(l * p.stride + tap[v]) - i32(p.pad);
                let ok = q >= 0 && q < i32(p.lx);
                xv[v] = select(0.0, other[xb + xrow[v] + u32(clamp(q, 0, i32(p.lx) - 1))], ok);
            }
            for (var u = 0u; u < RB; u++) {
                for (var v = 0u; v < LB; v++) {
                    acc[u * MAX_LB + v] = fma(gv[u], xv[v], acc[u * MAX_LB + v]);
                }
            }
        }
    }
    for (var v = 0u; v < LB; v++) {
        let c = column(wid, lid, v, ncol);
        for (var u = 0u; u < RB; u++) {
            let o = o0 + u;
            if c.y == 1u && o < p.cy {
                let at = o * ncol + c.x;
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


// ---- Blocked and window variants (`*_blocked`, `*_window`). A workgroup owns BR channels
// (uniform, so their weight loads are scalar broadcasts) and each invocation 4 columns, kept as
// one vec4 accumulator per channel: constant indices let the compiler keep every accumulator in
// registers, where the indexed block above indexes one array at run time. For `forward` and `transposed` the taps are the
// inner loop (KT, the kernel size, is an override: a pipeline per size, constant loop bounds), so
// `*_blocked` and `*_window` sum in the same order and agree bit for bit; `weight_grad_blocked`
// keeps `weight_grad`'s order and agrees with it.
//   blocked: the 4 columns WG apart, each input gathered once per tap;
//   window (stride 1, L a multiple of 4, same length in and out): 4 neighbouring positions of
//   one row, whose taps all fall in the three aligned vec4s around them (pad <= 4 and
//   KT - 1 - pad <= 4 on the side the taps reach), loaded once per channel: 3 vector loads
//   where `blocked` makes 4 KT scalar gathers.

const MAX_BR: u32 = 16u;
const MAX_K: u32 = 8u;
override BR: u32 = 8u;
override KT: u32 = 5u;
// the padding, as an override for the window variants' constant window indices
override PT: u32 = 2u;

// The same buffer as `src`, read four elements at a time by the window variants.
@group(0) @binding(6) var<storage, read> src4: array<vec4<f32>>;

// The 4 columns of this invocation.
fn columns4(wid: vec3<u32>, lid: u32) -> vec4<u32> {
    return wid.x * WG * 4u + lid + vec4(0u, 1u, 2u, 3u) * WG;
}

fn gather4(at: vec4<u32>, inside: vec4<bool>) -> vec4<f32> {
    return select(vec4(0.0), vec4(src[at.x], src[at.y], src[at.z], src[at.w]), inside);
}

// dst [B, C, L] (+)= acc (+ bias) for (b, l) columns `first + cols`, channels c0.. (below
// `end`) of this workgroup.
fn store_blocked(acc: ptr<function, array<vec4<f32>, MAX_BR>>, cols: vec4<u32>, first: u32, c0: u32, end: u32, c: u32, l: u32) {
    let ncol = p.b * l;
    let adds = block_bias(c0, end);
    // channels innermost, as the sums were made: with the channel loop outside, the compiler
    // leaves it rolled and acc's index dynamic (lavapipe then keeps acc in lane-by-lane memory)
    for (var v = 0u; v < 4u; v++) {
        let col = cols[v];
        let at = first + col;
        let at0 = (at / l) * c * l + at % l;
        for (var u = 0u; u < BR; u++) {
            let ch = c0 + u;
            if col < ncol && ch < end {
                put_sum(at0 + ch * l, (*acc)[u][v], adds[u]);
            }
        }
    }
}

// bias_of for the block's channels c0 + u below `end` (0 past it).
fn block_bias(c0: u32, end: u32) -> array<f32, MAX_BR> {
    var adds: array<f32, MAX_BR>;
    for (var u = 0u; u < BR; u++) {
        if c0 + u < end {
            adds[u] = bias_of(c0 + u);
        }
    }
    return adds;
}

// Row offsets (times `stride`) of channels c0 .. c0 + BR, the last valid one repeated.
fn rows(c0: u32, c: u32, stride: u32) -> array<u32, MAX_BR> {
    var r: array<u32, MAX_BR>;
    for (var u = 0u; u < BR; u++) {
        r[u] = min(c0 + u, c - 1u) * stride;
    }
    return r;
}

// The window variants' invocation: the aligned vec4 of positions it owns in a row of `len`
// (a multiple of 4), its columns for `store_blocked` (past the end for idle invocations), and
// which of its neighbouring vec4s exist.
struct Window {
    b: u32,
    q4: u32,
    cols: vec4<u32>,
    has_lo: bool,
    has_hi: bool,
}

fn window(wid: vec3<u32>, lid: u32, len: u32) -> Window {
    let nq = len / 4u;
    let col = wid.x * WG + lid;
    let c = min(col, p.b * nq - 1u);
    var w: Window;
    w.b = c / nq;
    w.q4 = c % nq;
    let first = w.b * len + 4u * w.q4;
    w.cols = select(vec4(first) + vec4(0u, 1u, 2u, 3u), vec4(p.b * len), col >= p.b * nq);
    w.has_lo = w.q4 > 0u;
    w.has_hi = w.q4 + 1u < nq;
    return w;
}

// The 12 values around the window's vec4 in the row starting at vec4 index `row`: positions
// 4 q4 - 4 .. 4 q4 + 7, zero outside the row.
fn window12(w: Window, row: u32) -> array<f32, 12> {
    let lo = select(vec4(0.0), src4[row + max(w.q4, 1u) - 1u], w.has_lo);
    let mid = src4[row + w.q4];
    let hi = select(vec4(0.0), src4[row + select(w.q4, w.q4 + 1u, w.has_hi)], w.has_hi);
    return array<f32, 12>(lo.x, lo.y, lo.z, lo.w, mid.x, mid.y, mid.z, mid.w, hi.x, hi.y, hi.z, hi.w);
}

// Where each tap of an invocation's 4 columns reads: the source offset (clamped inside its
// row) and whether the position lies inside the row (zero padding otherwise).
struct Taps {
    pos: array<vec4<u32>, MAX_K>,
    inside: array<vec4<bool>, MAX_K>,
}

// `forward`'s taps of (b, l) columns over p.b * p.ly, in the x side [B, CX, LX].
fn forward_taps(cols: vec4<u32>) -> Taps {
    let c = min(cols, vec4(p.b * p.ly - 1u));
    let lcol = c % p.ly;
    let xbase = (c / p.ly) * (p.cx * p.lx);
    let last = vec4(i32(p.lx) - 1);
    var t: Taps;
    for (var j = 0u; j < KT; j++) {
        let q = vec4<i32>(lcol * p.stride + j) - i32(p.pad);
        t.inside[j] = q >= vec4(0) & q <= last;
        t.pos[j] = xbase + vec4<u32>(clamp(q, vec4(0), last));
    }
    return t;
}

// `transposed`'s taps of (b, m) columns over p.b * p.lx, in the y side [B, CY, LY].
fn transposed_taps(cols: vec4<u32>) -> Taps {
    let c = min(cols, vec4(p.b * p.lx - 1u));
    let mcol = c % p.lx;
    let gbase = (c / p.lx) * (p.cy * p.ly);
    var t: Taps;
    for (var j = 0u; j < KT; j++) {
        // m = l*STRIDE + j - PAD  <=>  l = (m + PAD - j) / STRIDE when it divides
        let num = vec4<i32>(mcol + p.pad) - i32(j);
        let un = vec4<u32>(max(num, vec4(0)));
        let l = un / p.stride;
        t.inside[j] = num >= vec4(0) & un % p.stride == vec4(0u) & l < vec4(p.ly);
        t.pos[j] = gbase + min(l, vec4(p.ly - 1u));
    }
    return t;
}

// The forward's sums of BR channels (weight rows at `wrow`) x 4 columns (taps `t`): input
// channels outer, taps inner, one fused multiply-add each; x and w from storage. Shared by
// forward_blocked and conv_norm.wgsl's storage entry, so the two sum alike.
fn forward_sums(t: Taps, wrow: array<u32, MAX_BR>) -> array<vec4<f32>, MAX_BR> {
    var acc: array<vec4<f32>, MAX_BR>;
    for (var i = 0u; i < p.cx; i++) {
        for (var j = 0u; j < KT; j++) {
            let xv = gather4(t.pos[j] + i * p.lx, t.inside[j]);
            for (var u = 0u; u < BR; u++) {
                acc[u] = fma(vec4(w[wrow[u] + i * KT + j]), xv, acc[u]);
            }
        }
    }
    return acc;
}

@compute @workgroup_size(WG)
fn forward_blocked(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o0 = wid.y * BR;
    let cols = columns4(wid, lid);
    var acc = forward_sums(forward_taps(cols), rows(o0, p.cy, p.cx * KT));
    store_blocked(&acc, cols, 0u, o0, p.cy, p.cy, p.ly);
}

@compute @workgroup_size(WG)
fn forward_window(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o0 = wid.y * BR;
    let win = window(wid, lid, p.ly);
    let nq = p.lx / 4u;
    let wrow = rows(o0, p.cy, p.cx * KT);
    var acc: array<vec4<f32>, MAX_BR>;
    for (var i = 0u; i < p.cx; i++) {
        let x = window12(win, (win.b * p.cx + i) * nq);
        for (var j = 0u; j < KT; j++) {
            // position 4 q4 + v + j - PT sits at window index v + j - PT + 4
            let s = j + 4u - PT;
            let xv = vec4(x[s], x[s + 1u], x[s + 2u], x[s + 3u]);
            for (var u = 0u; u < BR; u++) {
                acc[u] = fma(vec4(w[wrow[u] + i * KT + j]), xv, acc[u]);
            }
        }
    }
    store_blocked(&acc, win.cols, 0u, o0, p.cy, p.cy, p.ly);
}

@compute @workgroup_size(WG)
fn transposed_blocked(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i0 = wid.y * BR;
    let cols = columns4(wid, lid);
    let t = transposed_taps(cols);
    let wcol = rows(i0, p.cx, KT);
    var acc: array<vec4<f32>, MAX_BR>;
    for (var o = 0u; o < p.cy; o++) {
        for (var j = 0u; j < KT; j++) {
            let gv = gather4(t.pos[j] + o * p.ly, t.inside[j]);
            let wo = o * p.cx * KT + j;
            for (var u = 0u; u < BR; u++) {
                acc[u] = fma(vec4(w[wo + wcol[u]]), gv, acc[u]);
            }
        }
    }
    store_blocked(&acc, cols, 0u, i0, p.cx, p.cx, p.lx);
}

@compute @workgroup_size(WG)
fn transposed_window(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i0 = wid.y * BR;
    let win = window(wid, lid, p.lx);
    let nq = p.ly / 4u;
    let wcol = rows(i0, p.cx, KT);
    var acc: array<vec4<f32>, MAX_BR>;
    for (var o = 0u; o < p.cy; o++) {
        let g = window12(win, (win.b * p.cy + o) * nq);
        for (var j = 0u; j < KT; j++) {
            // l = m + PT - j for m = 4 q4 + v sits at window index v + PT - j + 4
            let s = PT + 4u - j;
            let gv = vec4(g[s], g[s + 1u], g[s + 2u], g[s + 3u]);
            let wo = o * p.cx * KT + j;
            for (var u = 0u; u < BR; u++) {
                acc[u] = fma(vec4(w[wo + wcol[u]]), gv, acc[u]);
            }
        }
    }
    store_blocked(&acc, win.cols, 0u, i0, p.cx, p.cx, p.lx);
}

// The weights of the `*_window_wt` entries, rearranged by `weights_ci_k_co` (forward) or
// `weights_co_k_ci` (transposed) so that the 4 neighbouring channels of one register block's
// (summed channel, tap) are one vec4: BR/4 vector loads where `*_window` makes BR scalar ones.
@group(0) @binding(9) var<storage, read> w4: array<vec4<f32>>;

// Element n of w [CY, CX, K] that invocation `gid` moves, with its (o, i, j).
struct WeightAt {
    n: u32,
    o: u32,
    i: u32,
    j: u32,
    inside: bool,
}

fn weight_at(gid: vec3<u32>, nwg: vec3<u32>) -> WeightAt {
    var a: WeightAt;
    a.n = gid.x + gid.y * nwg.x * 64u;
    a.inside = a.n < p.cy * p.cx * p.k;
    a.j = a.n % p.k;
    a.i = (a.n / p.k) % p.cx;
    a.o = a.n / (p.k * p.cx);
    return a;
}

// dst [CX, K, CY] := w [CY, CX, K].
@compute @workgroup_size(64)
fn weights_ci_k_co(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let a = weight_at(gid, nwg);
    if a.inside {
        dst[(a.i * p.k + a.j) * p.cy + a.o] = w[a.n];
    }
}

// dst [CY, K, CX] := w [CY, CX, K].
@compute @workgroup_size(64)
fn weights_co_k_ci(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let a = weight_at(gid, nwg);
    if a.inside {
        dst[(a.o * p.k + a.j) * p.cx + a.i] = w[a.n];
    }
}

// acc[4 q + l] += w4[row + min(q0 + q, last)][l] * v for q < BR / 4: `forward_window`'s
// multiply-adds, in its order, with the weights read as vec4s.
fn fma_block4(acc: ptr<function, array<vec4<f32>, MAX_BR>>, row: u32, q0: u32, last: u32, v: vec4<f32>) {
    for (var q = 0u; q < BR / 4u; q++) {
        let wv = w4[row + min(q0 + q, last)];
        (*acc)[4u * q] = fma(vec4(wv.x), v, (*acc)[4u * q]);
        (*acc)[4u * q + 1u] = fma(vec4(wv.y), v, (*acc)[4u * q + 1u]);
        (*acc)[4u * q + 2u] = fma(vec4(wv.z), v, (*acc)[4u * q + 2u]);
        (*acc)[4u * q + 3u] = fma(vec4(wv.w), v, (*acc)[4u * q + 3u]);
    }
}

// `forward_window` with w4 = w as [CX, K, CY] (CY and BR multiples of 4).
@compute @workgroup_size(WG)
fn forward_window_wt(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o0 = wid.y * BR;
    let win = window(wid, lid, p.ly);
    let nq = p.lx / 4u;
    let cq = p.cy / 4u;
    var acc: array<vec4<f32>, MAX_BR>;
    for (var i = 0u; i < p.cx; i++) {
        let x = window12(win, (win.b * p.cx + i) * nq);
        for (var j = 0u; j < KT; j++) {
            let s = j + 4u - PT;
            let xv = vec4(x[s], x[s + 1u], x[s + 2u], x[s + 3u]);
            fma_block4(&acc, (i * KT + j) * cq, o0 / 4u, cq - 1u, xv);
        }
    }
    store_blocked(&acc, win.cols, 0u, o0, p.cy, p.cy, p.ly);
}

// `transposed_window` with w4 = w as [CY, K, CX] (CX and BR multiples of 4).
@compute @workgroup_size(WG)
fn transposed_window_wt(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i0 = wid.y * BR;
    let win = window(wid, lid, p.lx);
    let nq = p.ly / 4u;
    let xq = p.cx / 4u;
    var acc: array<vec4<f32>, MAX_BR>;
    for (var o = 0u; o < p.cy; o++) {
        let g = window12(win, (win.b * p.cy + o) * nq);
        for (var j = 0u; j < KT; j++) {
            let s = PT + 4u - j;
            let gv = vec4(g[s], g[s + 1u], g[s + 2u], g[s + 3u]);
            fma_block4(&acc, (o * KT + j) * xq, i0 / 4u, xq - 1u, gv);
        }
    }
    store_blocked(&acc, win.cols, 0u, i0, p.cx, p.cx, p.lx);
}

@compute @workgroup_size(WG)
fn weight_grad_blocked(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o0 = wid.y * BR;
    let ncol = p.cx * p.k;
    let cols = columns4(wid, lid);
    let c = min(cols, vec4(ncol - 1u));
    let tap = c % p.k;
    let xrow = (c / p.k) * p.lx;
    let grow = rows(o0, p.cy, p.ly);
    var acc: array<vec4<f32>, MAX_BR>;
    let last = vec4(i32(p.lx) - 1);
    for (var b = 0u; b < p.b; b++) {
        let xb = b * p.cx * p.lx + xrow;
        let gb = b * p.cy * p.ly;
        for (var l = 0u; l < p.ly; l++) {
            let q = vec4<i32>(l * p.stride + tap) - i32(p.pad);
            let ok = q >= vec4(0) & q <= last;
            let at = xb + vec4<u32>(clamp(q, vec4(0), last));
            let xv = select(vec4(0.0), vec4(other[at.x], other[at.y], other[at.z], other[at.w]), ok);
            for (var u = 0u; u < BR; u++) {
                acc[u] = fma(vec4(src[gb + grow[u] + l]), xv, acc[u]);
            }
        }
    }
    store_weight_grad(&acc, cols, o0);
}

// gw[at] (+)= sum, or the running sum alone in a chunk that a later one resumes (PARTIAL).
fn put_weight_grad(at: u32, sum: f32) {
    var prev = 0.0;
    if (p.flags & 2u) != 0u {
        prev = dst[at];
    }
    if (p.flags & PARTIAL) != 0u {
        dst[at] = sum;
    } else {
        dst[at] = prev + sum;
    }
}

// gw [CY, CX * K] (+)= acc for (i, j) columns `cols`, channels o0.. of this workgroup.
fn store_weight_grad(acc: ptr<function, array<vec4<f32>, MAX_BR>>, cols: vec4<u32>, o0: u32) {
    let ncol = p.cx * p.k;
    for (var v = 0u; v < 4u; v++) {
        for (var u = 0u; u < BR; u++) {
            let o = o0 + u;
            if cols[v] < ncol && o < p.cy {
                put_weight_grad(o * ncol + cols[v], (*acc)[u][v]);
            }
        }
    }
}


// ---- Uniform-window variants (`*_uniform`, `Variant::Uniform`): the blocked entries' work
// split and summation order, with both operands read through uniform bindings of one 64 KiB
// window each. On a CPU adapter (lavapipe) a storage-buffer load runs lane by lane while a
// uniform one is a vector gather (docs/kernels.md has the measurement), so these entries load
// cheaply what the blocked ones load dearly. The host cuts a dispatch into chunks whose
// operands fit the windows (conv1d.rs): batch rows [b0, b0 + b) and channels [c0, c1); the
// windows start at the chunk's first row (and, for weights, its first channel). Where the sum
// itself is cut (summed channels of `transposed`, batch rows of `weight_grad`), every chunk
// but the last writes its running sums raw (PARTIAL) and every chunk but the first starts
// from them (RESUME): one chain of fused multiply-adds in the blocked entries' order, so the
// results agree with them bit for bit.
const WINDOW: u32 = 4096u;
@group(0) @binding(7) var<uniform> su: array<vec4<f32>, WINDOW>;
@group(0) @binding(8) var<uniform> wu: array<vec4<f32>, WINDOW>;

fn su_at(i: u32) -> f32 {
    return su[i >> 2u][i & 3u];
}

fn wu_at(i: u32) -> f32 {
    return wu[i >> 2u][i & 3u];
}

// acc = what the previous chunk wrote at the outputs of store_blocked(acc, cols, first, ...).
fn resume_blocked(acc: ptr<function, array<vec4<f32>, MAX_BR>>, cols: vec4<u32>, first: u32, c0: u32, c: u32, l: u32) {
    for (var v = 0u; v < 4u; v++) {
        let at = first + min(cols[v], p.b * l - 1u);
        for (var u = 0u; u < BR; u++) {
            (*acc)[u][v] = dst[((at / l) * c + min(c0 + u, c - 1u)) * l + at % l];
        }
    }
}

fn su_gather(at: vec4<u32>, inside: vec4<bool>) -> vec4<f32> {
    return select(vec4(0.0), vec4(su_at(at.x), su_at(at.y), su_at(at.z), su_at(at.w)), inside);
}

// forward_sums through the windows: su = the chunk's x rows, wu = its weight rows.
fn forward_sums_uniform(t: Taps, wrow: array<u32, MAX_BR>) -> array<vec4<f32>, MAX_BR> {
    var acc: array<vec4<f32>, MAX_BR>;
    for (var i = 0u; i < p.cx; i++) {
        for (var j = 0u; j < KT; j++) {
            let xv = su_gather(t.pos[j] + i * p.lx, t.inside[j]);
            for (var u = 0u; u < BR; u++) {
                acc[u] = fma(vec4(wu_at(wrow[u] + i * KT + j)), xv, acc[u]);
            }
        }
    }
    return acc;
}

// su = the chunk's x rows, wu = the weight rows of output channels c0..c1.
@compute @workgroup_size(WG)
fn forward_uniform(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o0 = p.c0 + wid.y * BR;
    let cols = columns4(wid, lid);
    var acc = forward_sums_uniform(forward_taps(cols), rows(o0 - p.c0, p.c1 - p.c0, p.cx * KT));
    store_blocked(&acc, cols, p.b0 * p.ly, o0, p.c1, p.cy, p.ly);
}

// `Rows` (forward_uniform's windows and chunks): an invocation owns a whole row of the chunk,
// LQ vec4s of positions (stride 1, same length in and out, 4 LQ long), for BR output channels.
// Every weight it gathers then feeds 4 LQ positions instead of 4: on lavapipe each such load is
// a gather although all lanes read the same weight (docs/kernels.md), so this is the load the
// block amortises. Each output sums channels outer, taps inner, as forward_blocked does, and
// taps past the row's ends multiply a zero as there: the two agree bit for bit.
const MAX_LQ: u32 = 4u;
override LQ: u32 = 4u;

// The row block's sums of tap j of one summed channel: weights wu_at(wrow[u] + wbase + j), the
// row's values in x (position m at index m + 4, zeros outside the row). `forward`: output m
// reads m + j - PT; the transposed entry: m + PT - j. Called once per tap with a constant j
// (rows_taps): a loop over taps is too large for the shader compiler to unroll at some block
// sizes, and x is then indexed at run time.
fn rows_tap(acc: ptr<function, array<array<vec4<f32>, MAX_BR>, MAX_LQ>>, x: array<f32, 24>, wrow: array<u32, MAX_BR>, wbase: u32, j: u32, forward: bool) {
    let s0 = select(PT + 4u - j, j + 4u - PT, forward);
    for (var u = 0u; u < BR; u++) {
        let wv = vec4(wu_at(wrow[u] + wbase + j));
        for (var q = 0u; q < LQ; q++) {
            let s = 4u * q + s0;
            (*acc)[q][u] = fma(wv, vec4(x[s], x[s + 1u], x[s + 2u], x[s + 3u]), (*acc)[q][u]);
        }
    }
}

// Every tap of one summed channel, in order (KT <= MAX_K = 8).
fn rows_taps(acc: ptr<function, array<array<vec4<f32>, MAX_BR>, MAX_LQ>>, x: array<f32, 24>, wrow: array<u32, MAX_BR>, wbase: u32, forward: bool) {
    rows_tap(acc, x, wrow, wbase, 0u, forward);
    if KT > 1u { rows_tap(acc, x, wrow, wbase, 1u, forward); }
    if KT > 2u { rows_tap(acc, x, wrow, wbase, 2u, forward); }
    if KT > 3u { rows_tap(acc, x, wrow, wbase, 3u, forward); }
    if KT > 4u { rows_tap(acc, x, wrow, wbase, 4u, forward); }
    if KT > 5u { rows_tap(acc, x, wrow, wbase, 5u, forward); }
    if KT > 6u { rows_tap(acc, x, wrow, wbase, 6u, forward); }
    if KT > 7u { rows_tap(acc, x, wrow, wbase, 7u, forward); }
}

// Channel c of chunk row `row` in su (or, `from_w`, wu: rows of `channels` channels of 4 LQ
// positions), with 4 zeros either side: position m at index m + 4.
fn row_window(row: u32, channels: u32, c: u32, from_w: bool) -> array<f32, 24> {
    var x: array<f32, 24>;
    for (var q = 0u; q < LQ; q++) {
        var v: vec4<f32>;
        if from_w {
            v = wu[(row * channels + c) * LQ + q];
        } else {
            v = su[(row * channels + c) * LQ + q];
        }
        x[4u * q + 4u] = v.x;
        x[4u * q + 5u] = v.y;
        x[4u * q + 6u] = v.z;
        x[4u * q + 7u] = v.w;
    }
    return x;
}

// The forward's sums of chunk row `row` (all 4 LQ positions) for the BR channels whose weight
// rows start at `wrow` (in wu): summed channels outer, taps inner. Shared with conv_norm.wgsl.
fn row_sums(row: u32, wrow: array<u32, MAX_BR>) -> array<array<vec4<f32>, MAX_BR>, MAX_LQ> {
    var acc: array<array<vec4<f32>, MAX_BR>, MAX_LQ>;
    for (var i = 0u; i < p.cx; i++) {
        rows_taps(&acc, row_window(row, p.cx, i, false), wrow, i * KT, true);
    }
    return acc;
}

// dst [B, C, L] (+)= acc (+ bias) for chunk row `row`, channels c0 + u below `end`.
fn store_row(acc: ptr<function, array<array<vec4<f32>, MAX_BR>, MAX_LQ>>, row: u32, c0: u32, end: u32, c: u32, l: u32) {
    let adds = block_bias(c0, end);
    for (var q = 0u; q < LQ; q++) {
        for (var u = 0u; u < BR; u++) {
            let ch = c0 + u;
            if ch < end {
                let at = ((p.b0 + row) * c + ch) * l + 4u * q;
                for (var v = 0u; v < 4u; v++) {
                    put_sum(at + v, (*acc)[q][u][v], adds[u]);
                }
            }
        }
    }
}

@compute @workgroup_size(WG)
fn forward_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o0 = p.c0 + wid.y * BR;
    let r = wid.x * WG + lid;
    var acc = row_sums(min(r, p.b - 1u), rows(o0 - p.c0, p.c1 - p.c0, p.cx * KT));
    if r < p.b {
        store_row(&acc, r, o0, p.c1, p.cy, p.ly);
    }
}

// `Rows` for the transposed entry (stride 1): su = the chunk's y rows, wu = the weight rows of
// summed channels c0..c1, which a later chunk resumes as transposed_uniform does.
@compute @workgroup_size(WG)
fn transposed_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i0 = wid.y * BR;
    let r = wid.x * WG + lid;
    let row = min(r, p.b - 1u);
    let wcol = rows(i0, p.cx, KT);
    var acc: array<array<vec4<f32>, MAX_BR>, MAX_LQ>;
    if (p.flags & RESUME) != 0u {
        for (var q = 0u; q < LQ; q++) {
            for (var u = 0u; u < BR; u++) {
                let at = ((p.b0 + row) * p.cx + min(i0 + u, p.cx - 1u)) * p.lx + 4u * q;
                acc[q][u] = vec4(dst[at], dst[at + 1u], dst[at + 2u], dst[at + 3u]);
            }
        }
    }
    for (var o = p.c0; o < p.c1; o++) {
        rows_taps(&acc, row_window(row, p.cy, o, false), wcol, (o - p.c0) * p.cx * KT, false);
    }
    if r < p.b {
        store_row(&acc, r, i0, p.cx, p.cx, p.lx);
    }
}

// `Rows` for the weight gradient (stride 1, rows of 4 LQ positions): an invocation owns one
// summed channel i x BR output channels x every tap, su = the chunk's y rows (gy), wu = its x
// rows. Per batch row it gathers the x row once and BR gy rows, each value then feeding KT
// sums (`weight_grad_uniform` gathers a gy value per 4 sums). Each output sums batch rows
// outer, positions inner, with taps past the row's ends multiplying a zero, as there.
fn wg_rows_tap(acc: ptr<function, array<array<f32, MAX_K>, MAX_BR>>, g: ptr<function, array<array<f32, 16>, MAX_BR>>, x: array<f32, 24>, j: u32) {
    for (var u = 0u; u < BR; u++) {
        var a = (*acc)[u][j];
        for (var l = 0u; l < 4u * LQ; l++) {
            // x position l + j - PT sits at index l + j - PT + 4
            a = fma((*g)[u][l], x[l + j + 4u - PT], a);
        }
        (*acc)[u][j] = a;
    }
}

@compute @workgroup_size(WG)
fn weight_grad_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o0 = wid.y * BR;
    let n = wid.x * WG + lid;
    let i = min(n, p.cx - 1u);
    let ncol = p.cx * KT;
    var acc: array<array<f32, MAX_K>, MAX_BR>;
    if (p.flags & RESUME) != 0u {
        for (var u = 0u; u < BR; u++) {
            for (var j = 0u; j < KT; j++) {
                acc[u][j] = dst[min(o0 + u, p.cy - 1u) * ncol + i * KT + j];
            }
        }
    }
    for (var b = 0u; b < p.b; b++) {
        let x = row_window(b, p.cx, i, true);
        var g: array<array<f32, 16>, MAX_BR>;
        for (var u = 0u; u < BR; u++) {
            for (var q = 0u; q < LQ; q++) {
                let v = su[(b * p.cy + min(o0 + u, p.cy - 1u)) * LQ + q];
                g[u][4u * q] = v.x;
                g[u][4u * q + 1u] = v.y;
                g[u][4u * q + 2u] = v.z;
                g[u][4u * q + 3u] = v.w;
            }
        }
        // the taps, each with a constant j (KT <= MAX_K = 8)
        wg_rows_tap(&acc, &g, x, 0u);
        if KT > 1u { wg_rows_tap(&acc, &g, x, 1u); }
        if KT > 2u { wg_rows_tap(&acc, &g, x, 2u); }
        if KT > 3u { wg_rows_tap(&acc, &g, x, 3u); }
        if KT > 4u { wg_rows_tap(&acc, &g, x, 4u); }
        if KT > 5u { wg_rows_tap(&acc, &g, x, 5u); }
        if KT > 6u { wg_rows_tap(&acc, &g, x, 6u); }
        if KT > 7u { wg_rows_tap(&acc, &g, x, 7u); }
    }
    if n < p.cx {
        for (var u = 0u; u < BR; u++) {
            let o = o0 + u;
            if o < p.cy {
                for (var j = 0u; j < KT; j++) {
                    put_weight_grad(o * ncol + i * KT + j, acc[u][j]);
                }
            }
        }
    }
}

// su = the chunk's y rows, wu = the weight rows of summed channels c0..c1.
@compute @workgroup_size(WG)
fn transposed_uniform(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i0 = wid.y * BR;
    let cols = columns4(wid, lid);
    let t = transposed_taps(cols);
    let wcol = rows(i0, p.cx, KT);
    var acc: array<vec4<f32>, MAX_BR>;
    if (p.flags & RESUME) != 0u {
        resume_blocked(&acc, cols, p.b0 * p.lx, i0, p.cx, p.lx);
    }
    for (var o = p.c0; o < p.c1; o++) {
        let wo = (o - p.c0) * p.cx * KT;
        for (var j = 0u; j < KT; j++) {
            let gv = su_gather(t.pos[j] + o * p.ly, t.inside[j]);
            for (var u = 0u; u < BR; u++) {
                acc[u] = fma(vec4(wu_at(wo + wcol[u] + j)), gv, acc[u]);
            }
        }
    }
    store_blocked(&acc, cols, p.b0 * p.lx, i0, p.cx, p.cx, p.lx);
}

// su = the chunk's y rows (gradient), wu = its x rows; columns (i, j) as weight_grad_blocked.
@compute @workgroup_size(WG)
fn weight_grad_uniform(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o0 = wid.y * BR;
    let cols = columns4(wid, lid);
    let c = min(cols, vec4(p.cx * p.k - 1u));
    let tap = c % p.k;
    let xrow = (c / p.k) * p.lx;
    let grow = rows(o0, p.cy, p.ly);
    let last = vec4(i32(p.lx) - 1);
    var acc: array<vec4<f32>, MAX_BR>;
    if (p.flags & RESUME) != 0u {
        // what the previous chunk wrote at these outputs (clamped like store_weight_grad's)
        let ncol = p.cx * p.k;
        for (var u = 0u; u < BR; u++) {
            let o = min(o0 + u, p.cy - 1u);
            for (var v = 0u; v < 4u; v++) {
                acc[u][v] = dst[o * ncol + c[v]];
            }
        }
    }
    for (var b = 0u; b < p.b; b++) {
        let xb = b * p.cx * p.lx + xrow;
        let gb = b * p.cy * p.ly;
        for (var l = 0u; l < p.ly; l++) {
            let q = vec4<i32>(l * p.stride + tap) - i32(p.pad);
            let at = xb + vec4<u32>(clamp(q, vec4(0), last));
            let xv = select(vec4(0.0), vec4(wu_at(at.x), wu_at(at.y), wu_at(at.z), wu_at(at.w)), q >= vec4(0) & q <= last);
            for (var u = 0u; u < BR; u++) {
                acc[u] = fma(vec4(su_at(gb + grow[u] + l)), xv, acc[u]);
            }
        }
    }
    store_weight_grad(&acc, cols, o0);
}


// The tiled forward (`Variant::Tiled`, meant for GPUs): a workgroup of 16 x 16 invocations owns
// TILE output channels x TILE columns. Each chunk of TCI input channels is staged in workgroup
// memory, the weights as [TCI][KT][TILE channels] and the columns' inputs as an im2col window
// [TCI][KT][TILE columns], loaded by all 256 invocations together (neighbouring invocations,
// neighbouring addresses); then each invocation adds its 4 x 4 outputs (channels ty + 16 u,
// columns tx + 16 v) from the tiles. The same sums in the same order with the same fused
// multiply-adds as `forward_blocked` (channels outer, taps inner), so the two agree bit for bit.
const TILE: u32 = 64u;
const TCI: u32 = 4u;
// taps a tile holds: KT <= TILE_K (conv1d.rs checks it)
const TILE_K: u32 = 5u;
var<workgroup> w_tile: array<f32, 1280>; // TCI * TILE_K * TILE
var<workgroup> x_tile: array<f32, 1280>;

@compute @workgroup_size(256)
fn forward_tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let tx = lid % 16u;
    let ty = lid / 16u;
    let col0 = wid.x * TILE;
    let o0 = wid.y * TILE;
    let ncol = p.b * p.ly;
    let staged = TCI * KT * TILE;
    var acc: array<vec4<f32>, 4>;
    for (var c0 = 0u; c0 < p.cx; c0 += TCI) {
        for (var e = lid; e < staged; e += 256u) {
            let n = e % TILE;
            let j = (e / TILE) % KT;
            let i = c0 + e / (TILE * KT);
            let o = o0 + n;
            var wv = 0.0;
            if i < p.cx && o < p.cy {
                wv = w[(o * p.cx + i) * KT + j];
            }
            w_tile[e] = wv;
            let col = col0 + n;
            var xv = 0.0;
            if i < p.cx && col < ncol {
                let q = i32((col % p.ly) * p.stride + j) - i32(p.pad);
                if q >= 0 && q < i32(p.lx) {
                    xv = src[((col / p.ly) * p.cx + i) * p.lx + u32(q)];
                }
            }
            x_tile[e] = xv;
        }
        workgroupBarrier();
        let nci = min(TCI, p.cx - c0);
        for (var ci = 0u; ci < nci; ci++) {
            for (var j = 0u; j < KT; j++) {
                let at = (ci * KT + j) * TILE;
                let xv = vec4(x_tile[at + tx], x_tile[at + tx + 16u], x_tile[at + tx + 32u], x_tile[at + tx + 48u]);
                for (var u = 0u; u < 4u; u++) {
                    acc[u] = fma(vec4(w_tile[at + ty + 16u * u]), xv, acc[u]);
                }
            }
        }
        workgroupBarrier();
    }
    for (var u = 0u; u < 4u; u++) {
        let ch = o0 + ty + 16u * u;
        for (var v = 0u; v < 4u; v++) {
            let col = col0 + tx + 16u * v;
            if col < ncol && ch < p.cy {
                put(((col / p.ly) * p.cy + ch) * p.ly + col % p.ly, ch, acc[u][v]);
            }
        }
    }
}
