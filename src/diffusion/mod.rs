//! The Decision-Diffuser state model: DDPM schedule, counter-based noise, training windows,
//! training, and batched sampling.

pub mod change;
pub mod config;
pub mod denoiser;
pub mod init;
mod micro;
pub mod noise;
pub mod sample;
pub mod schedule;
pub mod train;
pub mod validate;
pub mod windows;

pub use config::DiffusionConfig;
