//! The compute runtime: device choice, tensors, pipelines, dispatch and timing.

pub mod context;
pub mod lanes;
pub mod pipeline_cache;
pub mod shaders;
pub mod tensor;
pub mod timing;
pub mod tune;

pub use context::{GpuContext, GpuOptions};
pub use pipeline_cache::{Batch, Bind, Kernel, TIMED_DISPATCHES_PER_SET};
pub use tensor::{DType, Tensor};
pub use timing::KernelStat;
