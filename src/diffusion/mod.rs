//! The Decision-Diffuser state model: DDPM schedule, counter-based noise, sampling, training.

pub mod noise;
pub mod sample;
pub mod schedule;
