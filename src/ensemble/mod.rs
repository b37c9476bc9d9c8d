//! The inverse-dynamics ensemble stage: training on dataset pairs.

pub mod train;
