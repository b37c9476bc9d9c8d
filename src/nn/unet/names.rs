//! Names of the U-Net's workspace activations. The forward pass writes each activation under
//! one of these names and the backward pass reads it back and writes its gradient under
//! `grad(name)`, so the two passes call the same functions instead of spelling ~30 strings
//! twice. (Parameter names, `<layer>.weight` / `.bias`, are the checkpoint's and stay with
//! `param_shapes`.)

/// A conv -> GroupNorm -> Mish block whose activations live under `pre`; its layers' parameters
/// are `<pre>.conv.*` and `<pre>.norm.*`.
pub struct Block(pub String);

impl Block {
    /// The conv's output (GroupNorm's input).
    pub fn conv_out(&self) -> String {
        format!("{}.z", self.0)
    }
    /// GroupNorm's per-group mean and inverse std.
    pub fn stats(&self) -> String {
        format!("{}.stats", self.0)
    }
    /// GroupNorm's output (Mish's input).
    pub fn norm_out(&self) -> String {
        format!("{}.n", self.0)
    }
    /// The block's output.
    pub fn out(&self) -> String {
        format!("{}.m", self.0)
    }
    /// The conv layer (parameter prefix).
    pub fn conv(&self) -> String {
        format!("{}.conv", self.0)
    }
}

/// The two blocks of residual block `res`.
pub fn block(res: &str, i: usize) -> Block {
    Block(format!("{res}.block{i}"))
}

/// The final block before the output conv.
pub fn final_block() -> Block {
    Block("final.block".into())
}

/// The embedding projection of residual block `res` (its parameters are `<res>.emb.*`).
pub fn emb_out(res: &str) -> String {
    format!("{res}.ep")
}

/// The 1x1 residual conv's output of `res` (its parameters are `<res>.residual.*`).
pub fn residual_out(res: &str) -> String {
    format!("{res}.resid")
}

/// Level i's stride-2 downsampling conv (output and parameter prefix).
pub fn downsample(i: usize) -> String {
    format!("down.{i}.downsample")
}

/// Up level j's transposed conv (output and parameter prefix).
pub fn upsample(j: usize) -> String {
    format!("up.{j}.upsample")
}

/// Up level j's concat of the current path and the skip.
pub fn up_cat(j: usize) -> String {
    format!("up.{j}.cat")
}

/// The gradient of activation `name`.
pub fn grad(name: &str) -> String {
    format!("g.{name}")
}
