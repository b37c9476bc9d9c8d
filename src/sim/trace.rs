//! Golden traces recorded from highway-env (format: `tests/fixtures/highway/README.md`): load one, replay its actions from
//! the reset snapshot (or from the seed), and compare every column after every step and
//! substep, the observation, the reward and its parts, and the flags.

use super::config::EnvConfig;
use super::env::{HighwayEnv, Step};
use super::reward::RewardParts;
use super::rng::Pcg64;
use super::vehicle::{Driver, LENGTH, Vehicle, WIDTH};
use anyhow::{Context, Result, anyhow, bail};
use serde_json::Value;
use std::path::Path;

/// One recorded policy step.
#[derive(Clone, Debug)]
pub struct TraceStep {
    pub action: usize,
    pub vehicles: Vec<Vehicle>,
    pub obs: Vec<f32>,
    pub reward: f64,
    pub rewards: RewardParts,
    pub terminated: bool,
    pub truncated: bool,
    pub speed: f64,
    pub crashed: bool,
    /// `(sim_step, vehicles)` after each substep, where the file has them.
    pub substeps: Vec<(u64, Vec<Vehicle>)>,
}

/// One numpy draw made during the reset.
#[derive(Clone, Debug, PartialEq)]
pub enum Draw {
    /// `choice(n)` of an integer, or of a list of `n` items (`index` is then the position).
    Choice {
        n: u64,
        index: u64,
    },
    Uniform {
        low: f64,
        high: f64,
        value: f64,
    },
}

/// The `rng` block: numpy's generator state after seeding and the reset's draws.
#[derive(Clone, Debug)]
pub struct RngRecord {
    pub initial_state: u128,
    pub initial_inc: u128,
    pub first_raw_u64: Vec<u64>,
    pub reset_draws: Vec<Draw>,
}

#[derive(Clone, Debug)]
pub struct Trace {
    pub name: String,
    pub env_id: String,
    pub seed: u64,
    pub cfg: EnvConfig,
    pub reset: Vec<Vehicle>,
    pub reset_obs: Vec<f32>,
    pub rng: RngRecord,
    pub steps: Vec<TraceStep>,
}

fn get<'a>(v: &'a Value, key: &str) -> Result<&'a Value> {
    v.get(key).ok_or_else(|| anyhow!("missing key `{key}`"))
}

fn arr<'a>(v: &'a Value, key: &str) -> Result<&'a Vec<Value>> {
    get(v, key)?
        .as_array()
        .ok_or_else(|| anyhow!("key `{key}`: expected an array"))
}

fn f64_of(v: &Value, what: &str) -> Result<f64> {
    v.as_f64()
        .ok_or_else(|| anyhow!("{what}: expected a number, got {v}"))
}

fn bool_of(v: &Value, what: &str) -> Result<bool> {
    v.as_bool()
        .ok_or_else(|| anyhow!("{what}: expected a boolean, got {v}"))
}

fn u64_of(v: &Value, what: &str) -> Result<u64> {
    v.as_u64()
        .ok_or_else(|| anyhow!("{what}: expected a non-negative integer, got {v}"))
}

fn dec_of<T: std::str::FromStr>(v: &Value, what: &str) -> Result<T> {
    v.as_str()
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| anyhow!("{what}: expected a decimal string, got {v}"))
}

/// A column of `n` values, each read by `f` (named `key[i]` in errors).
fn column<T>(
    cols: &Value,
    key: &str,
    n: usize,
    f: impl Fn(&Value, &str) -> Result<T>,
) -> Result<Vec<T>> {
    let a = arr(cols, key)?;
    if a.len() != n {
        bail!("key `{key}`: {} entries for {n} vehicles", a.len());
    }
    a.iter()
        .enumerate()
        .map(|(i, v)| f(v, &format!("{key}[{i}]")))
        .collect()
}

fn opt<T>(v: &Value, what: &str, f: impl Fn(&Value, &str) -> Result<T>) -> Result<Option<T>> {
    if v.is_null() {
        Ok(None)
    } else {
        f(v, what).map(Some)
    }
}

/// The static columns: which vehicle is the ego, IDM exponents, collision flags.
struct Static {
    is_ego: Vec<bool>,
    delta: Vec<Option<f64>>,
    check_collisions: Vec<bool>,
    enable_lane_change: Vec<bool>,
}

fn read_static(s: &Value, n: usize) -> Result<Static> {
    let cls = column(s, "cls", n, |v, w| match v.as_str() {
        Some("MDP") => Ok(true),
        Some("IDM") => Ok(false),
        _ => bail!("{w}: expected \"MDP\" or \"IDM\", got {v}"),
    })?;
    for (key, want) in [("length", LENGTH), ("width", WIDTH)] {
        for (i, got) in column(s, key, n, f64_of)?.into_iter().enumerate() {
            if got != want {
                bail!("key `{key}[{i}]`: {got}, but this port has vehicles of {key} {want}");
            }
        }
    }
    Ok(Static {
        is_ego: cls,
        delta: column(s, "delta", n, |v, w| opt(v, w, f64_of))?,
        check_collisions: column(s, "check_collisions", n, bool_of)?,
        enable_lane_change: column(s, "enable_lane_change", n, |v, w| {
            Ok(opt(v, w, bool_of)?.unwrap_or(false))
        })?,
    })
}

/// The dynamic columns into vehicles.
fn read_vehicles(cols: &Value, st: &Static) -> Result<Vec<Vehicle>> {
    let n = st.is_ego.len();
    let x = column(cols, "x", n, f64_of)?;
    let y = column(cols, "y", n, f64_of)?;
    let heading = column(cols, "heading", n, f64_of)?;
    let speed = column(cols, "speed", n, f64_of)?;
    let lane = column(cols, "lane_id", n, u64_of)?;
    let target_lane = column(cols, "target_lane_id", n, u64_of)?;
    let target_speed = column(cols, "target_speed", n, f64_of)?;
    let speed_index = column(cols, "speed_index", n, |v, w| opt(v, w, u64_of))?;
    let timer = column(cols, "timer", n, |v, w| opt(v, w, f64_of))?;
    let crashed = column(cols, "crashed", n, bool_of)?;
    let steering = column(cols, "steering", n, f64_of)?;
    let acceleration = column(cols, "acceleration", n, f64_of)?;
    let impact = column(cols, "impact", n, |v, w| {
        opt(v, w, |v, w| match v.as_array().map(|a| a.as_slice()) {
            Some([a, b]) => Ok([f64_of(a, w)?, f64_of(b, w)?]),
            _ => bail!("{w}: expected [dx, dy]"),
        })
    })?;
    (0..n)
        .map(|i| {
            let driver = if st.is_ego[i] {
                let speed_index =
                    speed_index[i].ok_or_else(|| anyhow!("speed_index[{i}]: null for the ego"))?;
                Driver::Mdp {
                    speed_index: speed_index as usize,
                }
            } else {
                Driver::Idm {
                    timer: timer[i]
                        .ok_or_else(|| anyhow!("timer[{i}]: null for an IDM vehicle"))?,
                    delta: st.delta[i]
                        .ok_or_else(|| anyhow!("delta[{i}]: null for an IDM vehicle"))?,
                    enable_lane_change: st.enable_lane_change[i],
                }
            };
            Ok(Vehicle {
                x: x[i],
                y: y[i],
                heading: heading[i],
                speed: speed[i],
                lane: lane[i] as usize,
                target_lane: target_lane[i] as usize,
                target_speed: target_speed[i],
                steering: steering[i],
                acceleration: acceleration[i],
                crashed: crashed[i],
                impact: impact[i],
                check_collisions: st.check_collisions[i],
                driver,
            })
        })
        .collect()
}

fn read_obs(v: &Value) -> Result<Vec<f32>> {
    let rows = v.as_array().ok_or_else(|| anyhow!("obs: expected rows"))?;
    let mut out = Vec::new();
    for (r, row) in rows.iter().enumerate() {
        let row = row
            .as_array()
            .ok_or_else(|| anyhow!("obs[{r}]: expected a row"))?;
        for (c, x) in row.iter().enumerate() {
            // 9 significant digits identify a float32 exactly.
            out.push(f64_of(x, &format!("obs[{r}][{c}]"))? as f32);
        }
    }
    Ok(out)
}

fn read_rewards(v: &Value) -> Result<RewardParts> {
    let f = |k: &str| f64_of(get(v, k)?, k);
    Ok(RewardParts {
        collision_reward: f("collision_reward")?,
        right_lane_reward: f("right_lane_reward")?,
        high_speed_reward: f("high_speed_reward")?,
        on_road_reward: f("on_road_reward")?,
    })
}

fn read_draw(d: &Value) -> Result<Draw> {
    let a = get(d, "a")?;
    match get(d, "m")?.as_str() {
        Some("choice") => {
            let r = get(d, "r")?;
            if let Some(list) = a.as_array() {
                let index = list
                    .iter()
                    .position(|x| x == r)
                    .ok_or_else(|| anyhow!("choice result {r} not in {a}"))?;
                Ok(Draw::Choice {
                    n: list.len() as u64,
                    index: index as u64,
                })
            } else {
                Ok(Draw::Choice {
                    n: u64_of(a, "a")?,
                    index: u64_of(r, "r")?,
                })
            }
        }
        Some("uniform") => match a.as_array().map(|x| x.as_slice()) {
            Some([lo, hi]) => Ok(Draw::Uniform {
                low: f64_of(lo, "a[0]")?,
                high: f64_of(hi, "a[1]")?,
                value: f64_of(get(d, "r")?, "r")?,
            }),
            _ => bail!("uniform: expected [low, high], got {a}"),
        },
        m => bail!("unknown draw method {m:?}"),
    }
}

fn read_rng(r: &Value) -> Result<RngRecord> {
    Ok(RngRecord {
        initial_state: dec_of(get(r, "initial_state")?, "initial_state")?,
        initial_inc: dec_of(get(r, "initial_inc")?, "initial_inc")?,
        first_raw_u64: arr(r, "first_raw_uint64")?
            .iter()
            .map(|v| dec_of(v, "first_raw_uint64"))
            .collect::<Result<_>>()?,
        reset_draws: arr(r, "reset_draws")?
            .iter()
            .enumerate()
            .map(|(i, d)| read_draw(d).with_context(|| format!("reset_draws[{i}]")))
            .collect::<Result<_>>()?,
    })
}

fn read_step(s: &Value, st: &Static) -> Result<TraceStep> {
    let info = get(s, "info")?;
    let substeps = match s.get("substeps") {
        None => Vec::new(),
        Some(subs) => subs
            .as_array()
            .ok_or_else(|| anyhow!("key `substeps`: expected an array"))?
            .iter()
            .map(|ss| {
                Ok((
                    u64_of(get(ss, "sim_step")?, "sim_step")?,
                    read_vehicles(get(ss, "vehicles")?, st)?,
                ))
            })
            .collect::<Result<_>>()?,
    };
    Ok(TraceStep {
        action: u64_of(get(s, "action")?, "action")? as usize,
        vehicles: read_vehicles(get(s, "vehicles")?, st)?,
        obs: read_obs(get(s, "obs")?)?,
        reward: f64_of(get(s, "reward")?, "reward")?,
        rewards: read_rewards(get(s, "rewards")?)?,
        terminated: bool_of(get(s, "terminated")?, "terminated")?,
        truncated: bool_of(get(s, "truncated")?, "truncated")?,
        speed: f64_of(get(info, "speed")?, "info.speed")?,
        crashed: bool_of(get(info, "crashed")?, "info.crashed")?,
        substeps,
    })
}

impl Trace {
    pub fn load(path: &Path) -> Result<Trace> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("trace {}: cannot read", path.display()))?;
        Self::parse(
            &text,
            &path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
        )
        .with_context(|| format!("trace {}", path.display()))
    }

    pub fn parse(text: &str, name: &str) -> Result<Trace> {
        let j: Value = serde_json::from_str(text).context("not JSON")?;
        let format = get(&j, "format")?.as_str().unwrap_or_default();
        if format != "highway-golden-trace/1" {
            bail!("key `format`: {format:?}, expected \"highway-golden-trace/1\"");
        }
        if let Some(mode) = j
            .pointer("/runtime/numpy_simd_mode")
            .and_then(|v| v.as_str())
            && mode != "libm"
        {
            bail!(
                "key `runtime.numpy_simd_mode`: {mode:?}; only \"libm\" traces can match bit for bit"
            );
        }
        if let Some(d) = j.get("digits").and_then(|v| v.as_u64())
            && d < 17
        {
            bail!(
                "key `digits`: {d}; floats rounded to fewer than 17 digits cannot be compared bit for bit (record with --digits 17)"
            );
        }
        let env_id = get(&j, "env_id")?
            .as_str()
            .ok_or_else(|| anyhow!("key `env_id`: expected a string"))?
            .to_string();
        let cfg =
            EnvConfig::from_highway_json(&env_id, get(&j, "config")?).context("key `config`")?;
        let reset = get(&j, "reset")?;
        let st_cols = get(reset, "static")?;
        let n = arr(st_cols, "cls")?.len();
        let st = read_static(st_cols, n).context("key `reset.static`")?;
        let vehicles =
            read_vehicles(get(reset, "vehicles")?, &st).context("key `reset.vehicles`")?;
        let steps = arr(&j, "steps")?
            .iter()
            .enumerate()
            .map(|(k, s)| read_step(s, &st).with_context(|| format!("steps[{k}]")))
            .collect::<Result<_>>()?;
        Ok(Trace {
            name: name.into(),
            env_id,
            seed: u64_of(get(&j, "seed")?, "seed")?,
            cfg,
            reset: vehicles,
            reset_obs: read_obs(get(reset, "obs")?).context("key `reset.obs`")?,
            rng: read_rng(get(&j, "rng")?).context("key `rng`")?,
            steps,
        })
    }
}

/// Where a field first differed: policy step (0 = the reset), substep, vehicle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct At {
    pub step: usize,
    pub substep: Option<u64>,
    pub vehicle: Option<usize>,
}

/// One compared field over a whole replay.
#[derive(Clone, Debug)]
pub struct FieldDiff {
    pub name: &'static str,
    pub compared: usize,
    pub mismatches: usize,
    pub max_abs: f64,
    pub first: Option<At>,
}

/// The outcome of replaying one trace.
#[derive(Clone, Debug)]
pub struct Report {
    pub name: String,
    pub from_seed: bool,
    pub steps: usize,
    pub substeps: usize,
    pub fields: Vec<FieldDiff>,
}

impl Report {
    fn new(name: &str, from_seed: bool) -> Self {
        Report {
            name: name.into(),
            from_seed,
            steps: 0,
            substeps: 0,
            fields: Vec::new(),
        }
    }

    pub fn exact(&self) -> bool {
        self.fields.iter().all(|f| f.mismatches == 0)
    }

    /// The first difference of all fields (earliest step, then substep).
    pub fn first_difference(&self) -> Option<(&'static str, At)> {
        self.fields
            .iter()
            .filter_map(|f| f.first.map(|a| (f.name, a)))
            .min_by_key(|(_, a)| (a.step, a.substep.unwrap_or(u64::MAX)))
    }

    fn record(&mut self, name: &'static str, at: At, diff: f64) {
        let i = match self.fields.iter().position(|f| f.name == name) {
            Some(i) => i,
            None => {
                self.fields.push(FieldDiff {
                    name,
                    compared: 0,
                    mismatches: 0,
                    max_abs: 0.0,
                    first: None,
                });
                self.fields.len() - 1
            }
        };
        let f = &mut self.fields[i];
        f.compared += 1;
        if diff != 0.0 || diff.is_nan() {
            f.mismatches += 1;
            f.max_abs = if diff.is_nan() || f.max_abs.is_nan() {
                f64::NAN
            } else {
                f.max_abs.max(diff)
            };
            f.first.get_or_insert(at);
        }
    }

    /// Floats compare by bits (so -0.0 differs from 0.0 with difference 0).
    fn float(&mut self, name: &'static str, at: At, got: f64, want: f64) {
        if got.to_bits() == want.to_bits() {
            self.record(name, at, 0.0);
        } else {
            let d = (got - want).abs();
            self.record(name, at, if d == 0.0 { f64::MIN_POSITIVE } else { d });
        }
    }

    fn flag(&mut self, name: &'static str, at: At, got: bool, want: bool) {
        self.record(name, at, if got == want { 0.0 } else { 1.0 });
    }

    fn vehicles(&mut self, step: usize, substep: Option<u64>, got: &[Vehicle], want: &[Vehicle]) {
        if got.len() != want.len() {
            self.record(
                "vehicle_count",
                At {
                    step,
                    substep,
                    vehicle: None,
                },
                f64::INFINITY,
            );
            return;
        }
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            let at = At {
                step,
                substep,
                vehicle: Some(i),
            };
            self.float("x", at, g.x, w.x);
            self.float("y", at, g.y, w.y);
            self.float("heading", at, g.heading, w.heading);
            self.float("speed", at, g.speed, w.speed);
            self.float("lane_id", at, g.lane as f64, w.lane as f64);
            self.float(
                "target_lane_id",
                at,
                g.target_lane as f64,
                w.target_lane as f64,
            );
            self.float("target_speed", at, g.target_speed, w.target_speed);
            match (&g.driver, &w.driver) {
                (Driver::Mdp { speed_index: a }, Driver::Mdp { speed_index: b }) => {
                    self.float("speed_index", at, *a as f64, *b as f64)
                }
                (
                    Driver::Idm {
                        timer: a,
                        delta: da,
                        ..
                    },
                    Driver::Idm {
                        timer: b,
                        delta: db,
                        ..
                    },
                ) => {
                    self.float("timer", at, *a, *b);
                    self.float("delta", at, *da, *db);
                }
                _ => self.record("cls", at, f64::INFINITY),
            }
            self.flag("crashed", at, g.crashed, w.crashed);
            self.float("steering", at, g.steering, w.steering);
            self.float("acceleration", at, g.acceleration, w.acceleration);
            match (g.impact, w.impact) {
                (None, None) => self.record("impact", at, 0.0),
                (Some(a), Some(b)) => {
                    self.float("impact", at, a[0], b[0]);
                    self.float("impact", at, a[1], b[1]);
                }
                _ => self.record("impact", at, f64::INFINITY),
            }
            self.flag(
                "check_collisions",
                at,
                g.check_collisions,
                w.check_collisions,
            );
        }
    }

    fn obs(&mut self, step: usize, got: &[f32], want: &[f32]) {
        let at = At {
            step,
            substep: None,
            vehicle: None,
        };
        if got.len() != want.len() {
            self.record("obs", at, f64::INFINITY);
            return;
        }
        for (g, w) in got.iter().zip(want) {
            self.float("obs", at, *g as f64, *w as f64);
        }
    }

    fn step(&mut self, k: usize, got: &Step, want: &TraceStep) {
        let at = At {
            step: k,
            substep: None,
            vehicle: None,
        };
        self.obs(k, &got.obs, &want.obs);
        self.float("reward", at, got.reward, want.reward);
        let (g, w) = (&got.info.rewards, &want.rewards);
        self.float(
            "collision_reward",
            at,
            g.collision_reward,
            w.collision_reward,
        );
        self.float(
            "right_lane_reward",
            at,
            g.right_lane_reward,
            w.right_lane_reward,
        );
        self.float(
            "high_speed_reward",
            at,
            g.high_speed_reward,
            w.high_speed_reward,
        );
        self.float("on_road_reward", at, g.on_road_reward, w.on_road_reward);
        self.flag("terminated", at, got.terminated, want.terminated);
        self.flag("truncated", at, got.truncated, want.truncated);
        self.float("info.speed", at, got.info.speed, want.speed);
        self.flag("info.crashed", at, got.info.crashed, want.crashed);
    }

    /// `name: exact (...)` or `name: DIFFERS at ...; max |diff| per differing field`.
    pub fn line(&self) -> String {
        let mode = if self.from_seed {
            "from seed"
        } else {
            "from snapshot"
        };
        let base = format!(
            "{}: {} steps, {} substeps, {mode}",
            self.name, self.steps, self.substeps
        );
        match self.first_difference() {
            None => format!("{base}: exact ({} fields)", self.fields.len()),
            Some((field, at)) => {
                let sub = at
                    .substep
                    .map_or(String::new(), |s| format!(" substep {s}"));
                let veh = at
                    .vehicle
                    .map_or(String::new(), |v| format!(" vehicle {v}"));
                let diffs: Vec<String> = self
                    .fields
                    .iter()
                    .filter(|f| f.mismatches > 0)
                    .map(|f| {
                        format!(
                            "{}={:.3e} ({}/{})",
                            f.name, f.max_abs, f.mismatches, f.compared
                        )
                    })
                    .collect();
                format!(
                    "{base}: DIFFERS, first at step {}{sub}{veh} in `{field}`; max |diff|: {}",
                    at.step,
                    diffs.join(", ")
                )
            }
        }
    }
}

/// Replays `t`'s draws on a fresh generator and checks numpy's seeding state and outputs.
fn check_rng(t: &Trace, rep: &mut Report) {
    let at = At {
        step: 0,
        substep: None,
        vehicle: None,
    };
    let g = Pcg64::from_seed(t.seed);
    rep.flag(
        "rng.state",
        at,
        g.state == t.rng.initial_state && g.inc == t.rng.initial_inc,
        true,
    );
    let mut g2 = g.clone();
    let raw: Vec<u64> = (0..t.rng.first_raw_u64.len())
        .map(|_| g2.next_u64())
        .collect();
    rep.flag("rng.first_raw", at, raw == t.rng.first_raw_u64, true);
    let mut g = g;
    for d in &t.rng.reset_draws {
        match *d {
            Draw::Choice { n, index } => {
                rep.float("rng.reset_draws", at, g.choice(n) as f64, index as f64)
            }
            Draw::Uniform { low, high, value } => {
                rep.float("rng.reset_draws", at, g.uniform(low, high), value)
            }
        }
    }
}

/// Replays a trace: from its reset snapshot, or (`from_seed`) from `reset(seed)`, whose state
/// and observation are then compared with the snapshot too (as step 0).
pub fn replay(t: &Trace, from_seed: bool) -> Result<Report> {
    let mut rep = Report::new(&t.name, from_seed);
    let mut env = if from_seed {
        check_rng(t, &mut rep);
        let mut env = HighwayEnv::new(&t.cfg)?;
        let obs = env.reset(t.seed);
        rep.vehicles(0, None, env.vehicles(), &t.reset);
        rep.obs(0, &obs, &t.reset_obs);
        env
    } else {
        let env = HighwayEnv::from_state(&t.cfg, t.reset.clone())?;
        rep.obs(0, &env.observe(), &t.reset_obs);
        env
    };
    for (k, want) in t.steps.iter().enumerate() {
        let mut subs: Vec<(u64, Vec<Vehicle>)> = Vec::new();
        let keep = !want.substeps.is_empty();
        let got = env.step_observed(want.action, |s, vs| {
            if keep {
                subs.push((s, vs.to_vec()));
            }
        })?;
        for (sim_step, wv) in &want.substeps {
            match subs.iter().find(|(s, _)| s == sim_step) {
                Some((_, gv)) => rep.vehicles(k + 1, Some(*sim_step), gv, wv),
                None => rep.record(
                    "sim_step",
                    At {
                        step: k + 1,
                        substep: Some(*sim_step),
                        vehicle: None,
                    },
                    f64::INFINITY,
                ),
            }
            rep.substeps += 1;
        }
        rep.vehicles(k + 1, None, env.vehicles(), &want.vehicles);
        rep.step(k + 1, &got, want);
        rep.steps += 1;
    }
    Ok(rep)
}
