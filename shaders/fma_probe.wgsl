// The adapter's FMA rate by where an operand comes from (host: src/bench/probe.rs). Each
// invocation keeps 4 dependent vec4 FMA chains (16 FMAs an iteration) and loads one vec4 an
// iteration: none (`no_load`), from a 64 KiB uniform window (`uniform_load`) or from storage
// (`storage_load`) at an address shared by the workgroup, or from storage at an address of
// each lane's own, neighbours contiguous (`storage_lanes`). The conv and GEMM kernels read
// their operands one of these two ways, so the two rates bound what each family can reach.

override ITERS: u32 = 1024u;

@group(0) @binding(1) var<uniform> win: array<vec4<f32>, 4096>;
@group(0) @binding(2) var<storage, read> src: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> dst: array<vec4<f32>>;

struct Sums {
    s0: vec4<f32>,
    s1: vec4<f32>,
    s2: vec4<f32>,
    s3: vec4<f32>,
}

fn fmas(x: vec4<f32>, y: vec4<f32>, s: Sums) -> Sums {
    var r = s;
    r.s0 = fma(vec4(x.x), y, r.s0); r.s0 = fma(vec4(x.y), y, r.s0);
    r.s0 = fma(vec4(x.z), y, r.s0); r.s0 = fma(vec4(x.w), y, r.s0);
    r.s1 = fma(vec4(y.x), x, r.s1); r.s1 = fma(vec4(y.y), x, r.s1);
    r.s1 = fma(vec4(y.z), x, r.s1); r.s1 = fma(vec4(y.w), x, r.s1);
    r.s2 = fma(vec4(x.x), x, r.s2); r.s2 = fma(vec4(x.y), x, r.s2);
    r.s2 = fma(vec4(x.z), x, r.s2); r.s2 = fma(vec4(x.w), x, r.s2);
    r.s3 = fma(vec4(y.x), y, r.s3); r.s3 = fma(vec4(y.y), y, r.s3);
    r.s3 = fma(vec4(y.z), y, r.s3); r.s3 = fma(vec4(y.w), y, r.s3);
    return r;
}

fn store(gid: vec3<u32>, s: Sums) {
    dst[gid.y * 256u + gid.x] = s.s0 + s.s1 + s.s2 + s.s3;
}

@compute @workgroup_size(64)
fn no_load(@builtin(global_invocation_id) gid: vec3<u32>) {
    var x = src[gid.x & 4095u];
    let y = src[gid.y & 4095u];
    var s = Sums();
    for (var k = 0u; k < ITERS; k++) {
        x = x * 0.999;
        s = fmas(x, y, s);
    }
    store(gid, s);
}

@compute @workgroup_size(64)
fn uniform_load(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
) {
    let y = src[gid.y & 4095u];
    var s = Sums();
    for (var k = 0u; k < ITERS; k++) {
        s = fmas(win[(wid.y * 1024u + k) & 4095u], y, s);
    }
    store(gid, s);
}

@compute @workgroup_size(64)
fn storage_load(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
) {
    let y = src[gid.y & 4095u];
    var s = Sums();
    for (var k = 0u; k < ITERS; k++) {
        s = fmas(src[(wid.y * 1024u + k) & 4095u], y, s);
    }
    store(gid, s);
}

@compute @workgroup_size(64)
fn storage_lanes(@builtin(global_invocation_id) gid: vec3<u32>) {
    let y = src[gid.y & 4095u];
    var s = Sums();
    for (var k = 0u; k < ITERS; k++) {
        s = fmas(src[(k * 256u + gid.x) & 4095u], y, s);
    }
    store(gid, s);
}
