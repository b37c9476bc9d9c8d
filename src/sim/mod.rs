//! The highway simulator: a bit-exact Rust port of highway-env 1.12.1's `highway-v0` (and
//! `highway-fast-v0`), operation for operation. Nothing here knows about the GPU.
//!
//! ```no_run
//! use adaplan::sim::{EnvConfig, HighwayEnv, VecEnv};
//! let cfg = EnvConfig::preset("paper")?;
//! let mut env = HighwayEnv::new(&cfg)?;
//! let obs: Vec<f32> = env.reset(7);            // 5 x 5 Kinematics, row-major (vehicles x features)
//! let step = env.step(1)?;                      // 0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER
//! let (_r, _done, _crashed) = (step.reward, step.done(), step.info.crashed);
//! let mut envs = VecEnv::new(&cfg, 8)?;         // 8 environments, stepped with rayon
//! let _obs: Vec<Vec<f32>> = envs.reset(&[0, 1, 2, 3, 4, 5, 6, 7])?; // one seed each
//! let _steps = envs.step(&[1; 8])?;             // ordered like the environments
//! # anyhow::Ok(())
//! ```
//!
//! The API other stages use:
//! - `HighwayEnv::new(&cfg) -> Result<HighwayEnv>`; `reset(seed) -> Vec<f32>` (numpy-identical
//!   traffic for the seed); `reset_unseeded()` (the generator goes on, as highway-env's
//!   `reset()`); `step(action) -> Result<Step>` (an action outside `0..n_actions()` is an error);
//!   `observe()`, `obs_shape()` (`[5, 5]` by default), `vehicles()` (ego = index 0), `time()`.
//! - `Step { obs, reward, terminated, truncated, info: Info { speed, crashed, action, rewards:
//!   RewardParts { collision_reward, right_lane_reward, high_speed_reward, on_road_reward } },
//!   final_obs }`; `step.done()`.
//! - `VecEnv::new(&cfg, n)`, `.with_auto_reset(true)`, `reset(&seeds) -> Result<Vec<Vec<f32>>>`,
//!   `step(&actions) -> Result<Vec<Step>>`; `vec_env::env_seeds(master, n)` gives per-env seeds,
//!   `vec_env::stack_obs(&steps)` the `[N, 5, 5]` float32 batch, `vec_env::Batch::from_steps`
//!   obs + rewards + flags as flat arrays.
//! - `EnvConfig::preset("highway-v0" | "highway-fast-v0" | "paper")`, or `Config.env` (`[env]`).
//!
//! Layout, as in highway-env: `road` (lanes, neighbour index), `vehicle` (kinematic bicycle),
//! `control` (ego controller, meta-actions), `idm` (IDM + MOBIL), `collision` (prefilter +
//! SAT), `observe` (Kinematics), `reward`, `rng` (numpy's SeedSequence + PCG64), `env` (reset,
//! step), `vec_env` (many environments), `trace` (golden-trace replay), `config` (`EnvConfig`).
//! `num` holds the scalar helpers with Python's rounding and tie rules; `x_order` the vehicles'
//! order along the road, kept between substeps for the neighbour index and the collision sweep.

pub mod collision;
pub mod config;
pub mod control;
pub mod env;
pub mod idm;
pub mod num;
pub mod observe;
pub mod render;
pub mod reward;
pub mod rng;
pub mod road;
pub mod trace;
pub mod vec_env;
pub mod vehicle;
pub mod x_order;

pub use config::EnvConfig;
pub use env::{HighwayEnv, Info, Step};
pub use reward::RewardParts;
pub use vec_env::VecEnv;
