//! The inverse-dynamics ensemble stage: training on dataset pairs, and the planner's view of
//! the trained model.

pub mod source;
pub mod train;
