"""What one load costs on the adapter, by where it reads from (docs/kernels.md, "Uniform windows").

A probe kernel keeps 4 dependent vec4 FMA chains per invocation over 256 x 1024 invocations and
1024 iterations, with one load per iteration from storage, workgroup or uniform memory, at an
address that is the same across the workgroup, contiguous across lanes or strided. It prints
the FMA rate and the loads per second. Needs `pip install wgpu numpy` (wgpu-native picks the
same Vulkan adapter adaplan does; on a machine without a GPU, lavapipe).
    python3 bench/lavapipe_loads.py
"""
import time

import numpy as np
import wgpu

INVOCATIONS = 256 * 1024
ITERS = 1024
FLOPS = INVOCATIONS * ITERS * 16 * 4 * 2

KERNEL = """
@group(0) @binding(0) var<{space}> a: {atype};
@group(0) @binding(1) var<storage, read> b: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> c: array<vec4<f32>>;
var<workgroup> sh: array<vec4<f32>, 1024>;
@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {{
  var x = a[gid.x & 4095u]; var y = b[gid.y];
  {fill}
  var s0 = vec4<f32>(); var s1 = vec4<f32>(); var s2 = vec4<f32>(); var s3 = vec4<f32>();
  for (var k = 0u; k < {iters}u; k++) {{
    {load}
    s0 = fma(vec4(x.x), y, s0); s0 = fma(vec4(x.y), y, s0); s0 = fma(vec4(x.z), y, s0); s0 = fma(vec4(x.w), y, s0);
    s1 = fma(vec4(y.x), x, s1); s1 = fma(vec4(y.y), x, s1); s1 = fma(vec4(y.z), x, s1); s1 = fma(vec4(y.w), x, s1);
    s2 = fma(vec4(x.x), x, s2); s2 = fma(vec4(x.y), x, s2); s2 = fma(vec4(x.z), x, s2); s2 = fma(vec4(x.w), x, s2);
    s3 = fma(vec4(y.x), y, s3); s3 = fma(vec4(y.y), y, s3); s3 = fma(vec4(y.z), y, s3); s3 = fma(vec4(y.w), y, s3);
  }}
  c[gid.y * 256u + gid.x] = s0 + s1 + s2 + s3;
}}
"""

FILL = "for (var i = lid; i < 1024u; i += 64u) { sh[i] = a[(wid.y * 1024u + i) & 4095u]; } workgroupBarrier();"

# (name, memory of a, load, fill of workgroup memory)
CASES = [
    ("no load", "storage", "x = x * 0.999;", ""),
    ("storage vec4, same address", "storage", "x = a[(wid.y * 1024u + k) & 4095u];", ""),
    ("storage vec4, contiguous", "storage", "x = a[(k * 256u + gid.x) & 4095u];", ""),
    ("storage vec4, strided", "storage", "x = a[(gid.x * 1024u + k) & 4095u];", ""),
    ("storage scalar, same address", "storage", "x = vec4(a[(wid.y * 1024u + k) & 4095u].x);", ""),
    ("storage scalar, strided", "storage", "x = vec4(a[(gid.x * 1024u + k) & 4095u].x);", ""),
    ("workgroup vec4, same address", "storage", "x = sh[k & 1023u];", FILL),
    ("workgroup vec4, divergent", "storage", "x = sh[(k + lid * 16u) & 1023u];", FILL),
    ("uniform vec4, same address", "uniform", "x = a[(wid.y * 1024u + k) & 4095u];", ""),
    ("uniform vec4, divergent", "uniform", "x = a[(gid.x * 7u + k) & 4095u];", ""),
    ("uniform scalar, same address", "uniform", "x = vec4(a[(wid.y * 1024u + k) & 4095u].x);", ""),
]


def main():
    adapter = wgpu.gpu.request_adapter_sync(power_preference="high-performance")
    dev = adapter.request_device_sync()
    print(f"adapter: {adapter.info['device']} ({adapter.info['backend_type']})")
    print("| load per iteration | s | GFLOP/s | G lane-loads/s |\n|---|---:|---:|---:|")
    rng = np.random.default_rng(0)
    usage = wgpu.BufferUsage
    a = dev.create_buffer_with_data(data=rng.random(16384, np.float32), usage=usage.STORAGE | usage.UNIFORM)
    b = dev.create_buffer_with_data(data=rng.random(4 * 1024, np.float32), usage=usage.STORAGE)
    c = dev.create_buffer(size=16 * INVOCATIONS, usage=usage.STORAGE | usage.COPY_SRC)
    for name, space, load, fill in CASES:
        atype = "array<vec4<f32>, 4096>" if space == "uniform" else "array<vec4<f32>>"
        src = KERNEL.format(space="uniform" if space == "uniform" else "storage, read", atype=atype,
                            load=load, fill=fill, iters=ITERS)
        pipe = dev.create_compute_pipeline(layout="auto", compute={"module": dev.create_shader_module(code=src), "entry_point": "main"})
        group = dev.create_bind_group(layout=pipe.get_bind_group_layout(0),
                                      entries=[{"binding": i, "resource": {"buffer": t}} for i, t in enumerate([a, b, c])])
        best = float("inf")
        for _ in range(3):
            enc = dev.create_command_encoder()
            p = enc.begin_compute_pass()
            p.set_pipeline(pipe)
            p.set_bind_group(0, group)
            p.dispatch_workgroups(256 // 64, 1024)
            p.end()
            t0 = time.perf_counter()
            dev.queue.submit([enc.finish()])
            dev.queue.read_buffer(c)
            best = min(best, time.perf_counter() - t0)
        print(f"| {name} | {best:.3f} | {FLOPS / best / 1e9:.1f} | {INVOCATIONS * ITERS / best / 1e9:.2f} |")


if __name__ == "__main__":
    main()
