// linear.wgsl's A and B as uniform windows of 64 KiB (the `linear_uniform` module).
@group(0) @binding(7) var<uniform> au: array<vec4<f32>, 4096>;
@group(0) @binding(8) var<uniform> bu: array<vec4<f32>, 4096>;
