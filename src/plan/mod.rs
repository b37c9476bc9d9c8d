//! Planning: the uncertainty gate and the planners that decide, per environment and step,
//! whether to keep executing the current plan or to ask for a new one.

pub mod decision;
pub mod gate;
pub mod planner;
pub mod sources;
