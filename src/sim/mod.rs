//! The highway simulator: a bit-exact Rust port of highway-env 1.12.1's `highway-v0` (and
//! `highway-fast-v0`), following `shared/spec/highway-env.md`. Nothing here knows about the GPU.
//!
//! ```no_run
//! use adaplan::sim::{EnvConfig, HighwayEnv, VecEnv};
//! let cfg = EnvConfig::preset("paper")?;
//! let mut env = HighwayEnv::new(&cfg)?;
//! let obs: Vec<f32> = env.reset(7);            // 5 x 5 Kinematics, row-major (vehicles x features)
//! let step = env.step(1)?;                      // 0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER
//! let (_r, _done, _crashed) = (step.reward, step.done(), step.info.crashed);
//! let mut envs = VecEnv::new(&cfg, 8)?;         // 8 environments, stepped with rayon
//! let _obs: Vec<Vec<f32>> = envs.reset(&[0, 1, 2, 3, 4, 5, 6, 7]);
//! let _steps = envs.step(&[1; 8])?;             // ordered like the environments
//! # anyhow::Ok(())
//! ```
//!
//! Layout, as in highway-env: `road` (lanes, neighbour index), `vehicle` (kinematic bicycle),
//! `control` (ego controller, meta-actions), `idm` (IDM + MOBIL), `collision` (prefilter +
//! SAT), `observe` (Kinematics), `reward`, `rng` (numpy's SeedSequence + PCG64), `env` (reset,
//! step), `vec_env` (many environments), `trace` (golden-trace replay), `config` (`EnvConfig`).
//! `num` holds the scalar helpers with Python's rounding and tie rules.

pub mod collision;
pub mod config;
pub mod control;
pub mod env;
pub mod idm;
pub mod num;
pub mod observe;
pub mod reward;
pub mod rng;
pub mod road;
pub mod trace;
pub mod vec_env;
pub mod vehicle;

pub use config::EnvConfig;
pub use env::{HighwayEnv, Info, Step};
pub use reward::RewardParts;
pub use vec_env::VecEnv;
