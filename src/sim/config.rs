//! `EnvConfig`: highway-env's config keys, names and defaults, starting from a preset.
//!
//! In TOML (`[env]` of the experiment config) a section names a `preset` and any keys that
//! differ; nested `observation` / `action` tables are merged key by key over the preset's.
//! Unknown keys and unsupported values are errors that name the key.

use anyhow::{Context, Result, anyhow, bail};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The presets: highway-env's two registered ids, and the paper's setup.
pub const PRESETS: [&str; 3] = ["highway-v0", "highway-fast-v0", "paper"];

/// Kinematics features this port computes.
pub const FEATURES: [&str; 8] = [
    "presence", "x", "y", "vx", "vy", "heading", "cos_h", "sin_h",
];

/// The whole environment, resolved (every key has its value).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EnvConfig {
    /// Preset the other keys start from: "highway-v0", "highway-fast-v0" or "paper" (= highway-v0
    /// with `lanes_count` 4, `vehicles_count` 200, `duration` 100). Default: "highway-v0".
    pub preset: String,
    /// Kinematics observation options (highway-env's `KinematicObservation`).
    pub observation: ObservationConfig,
    /// DiscreteMetaAction options (highway-env's `DiscreteMetaAction`).
    pub action: ActionConfig,
    /// Simulation substeps per second, Hz. Default: 15 (highway-fast-v0: 5).
    pub simulation_frequency: u32,
    /// Policy decisions per second, Hz; substeps per step = simulation // policy. Default: 1.
    pub policy_frequency: u32,
    /// Number of lanes. Default: 4 (highway-fast-v0: 3).
    pub lanes_count: usize,
    /// Number of *other* vehicles (the road holds one more). Default: 50 (fast: 20, paper: 200).
    pub vehicles_count: usize,
    /// Controlled (ego) vehicles; only 1 is supported. Default: 1.
    pub controlled_vehicles: usize,
    /// Ego lane at reset; absent = random (drawn from the seed). Default: absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_lane_id: Option<usize>,
    /// Episode length, seconds of simulated time; truncation when `time >= duration`.
    /// Default: 40 (fast: 30, paper: 100).
    pub duration: f64,
    /// Spacing factor of the ego at reset. Default: 2 (fast: 1.5).
    pub ego_spacing: f64,
    /// Traffic density; others are spawned with spacing 1/density. Default: 1.
    pub vehicles_density: f64,
    /// Reward weight of a crash. Default: -1.
    pub collision_reward: f64,
    /// Reward weight of driving on the right-most lane. Default: 0.1.
    pub right_lane_reward: f64,
    /// Reward weight of driving fast. Default: 0.4.
    pub high_speed_reward: f64,
    /// Kept for highway-env compatibility: the reward never uses it. Default: 0.
    pub lane_change_reward: f64,
    /// Forward speeds mapped to high-speed reward 0 and 1, m/s. Default: [20, 30].
    pub reward_speed_range: [f64; 2],
    /// Map the reward to [0, 1]. Default: true.
    pub normalize_reward: bool,
    /// Terminate when the ego leaves the road. Default: false.
    pub offroad_terminal: bool,
    /// Whether other vehicles check collisions among themselves (not a highway-env key:
    /// highway-fast-v0 turns it off after creating the vehicles). Default: true (fast: false).
    pub other_vehicles_check_collisions: bool,
}

/// `observation` sub-table: `Kinematics` only.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ObservationConfig {
    /// Observation type; only "Kinematics". Default: "Kinematics".
    #[serde(rename = "type")]
    pub kind: String,
    /// Rows, ego included. Default: 5.
    pub vehicles_count: usize,
    /// Columns, from presence, x, y, vx, vy, heading, cos_h, sin_h.
    /// Default: ["presence", "x", "y", "vx", "vy"].
    pub features: Vec<String>,
    /// Normalisation ranges per feature; absent = computed (x ±200, y ±4·lanes, vx/vy ±80).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub features_range: Option<BTreeMap<String, [f64; 2]>>,
    /// Other rows in absolute values instead of relative to the ego. Default: false.
    pub absolute: bool,
    /// Row order of the other vehicles; only "sorted" (by longitudinal distance). Default: "sorted".
    pub order: String,
    /// Map features to [-1, 1] with their ranges. Default: true.
    pub normalize: bool,
    /// Clip normalised features to [-1, 1]. Default: true.
    pub clip: bool,
    /// Also observe vehicles more than 10 m behind the ego. Default: false.
    pub see_behind: bool,
    /// Not supported (must be false). Default: false.
    pub observe_intentions: bool,
    /// No effect on highway (there are no road objects). Default: true.
    pub include_obstacles: bool,
}

/// `action` sub-table: `DiscreteMetaAction` only.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ActionConfig {
    /// Action type; only "DiscreteMetaAction". Default: "DiscreteMetaAction".
    #[serde(rename = "type")]
    pub kind: String,
    /// Offer FASTER / SLOWER. Default: true.
    pub longitudinal: bool,
    /// Offer LANE_LEFT / LANE_RIGHT. Default: true.
    pub lateral: bool,
    /// Ego target speeds, m/s, evenly spaced; absent = [20, 25, 30]. Default: absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_speeds: Option<Vec<f64>>,
}

impl Default for ObservationConfig {
    fn default() -> Self {
        Self {
            kind: "Kinematics".into(),
            vehicles_count: 5,
            features: ["presence", "x", "y", "vx", "vy"]
                .map(String::from)
                .to_vec(),
            features_range: None,
            absolute: false,
            order: "sorted".into(),
            normalize: true,
            clip: true,
            see_behind: false,
            observe_intentions: false,
            include_obstacles: true,
        }
    }
}

impl Default for ActionConfig {
    fn default() -> Self {
        Self {
            kind: "DiscreteMetaAction".into(),
            longitudinal: true,
            lateral: true,
            target_speeds: None,
        }
    }
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self::preset("highway-v0").expect("highway-v0 is a preset")
    }
}

/// highway-env keys that only concern rendering or manual driving; ignored when a trace's
/// config is read.
const RENDER_KEYS: [&str; 10] = [
    "screen_width",
    "screen_height",
    "centering_position",
    "scaling",
    "show_trajectories",
    "render_agent",
    "offscreen_rendering",
    "real_time_rendering",
    "manual_control",
    "neighbour_vehicles_connected_lanes",
];

impl EnvConfig {
    /// A preset's full config.
    pub fn preset(name: &str) -> Result<EnvConfig> {
        let highway = EnvConfig {
            preset: name.into(),
            observation: ObservationConfig::default(),
            action: ActionConfig::default(),
            simulation_frequency: 15,
            policy_frequency: 1,
            lanes_count: 4,
            vehicles_count: 50,
            controlled_vehicles: 1,
            initial_lane_id: None,
            duration: 40.0,
            ego_spacing: 2.0,
            vehicles_density: 1.0,
            collision_reward: -1.0,
            right_lane_reward: 0.1,
            high_speed_reward: 0.4,
            lane_change_reward: 0.0,
            reward_speed_range: [20.0, 30.0],
            normalize_reward: true,
            offroad_terminal: false,
            other_vehicles_check_collisions: true,
        };
        Ok(match name {
            "highway-v0" => highway,
            "highway-fast-v0" => EnvConfig {
                simulation_frequency: 5,
                lanes_count: 3,
                vehicles_count: 20,
                duration: 30.0,
                ego_spacing: 1.5,
                other_vehicles_check_collisions: false,
                ..highway
            },
            "paper" => EnvConfig {
                vehicles_count: 200,
                duration: 100.0,
                ..highway
            },
            _ => bail!("key `preset`: unknown preset {name:?}, expected one of {PRESETS:?}"),
        })
    }

    /// The preset named by `table.preset` (default highway-v0) with the table's other keys
    /// over it. Errors name the key as `env.<key>`.
    pub fn from_table(table: &toml::Table) -> Result<EnvConfig> {
        let preset = match table.get("preset") {
            None => "highway-v0",
            Some(toml::Value::String(s)) => s.as_str(),
            Some(v) => bail!("key `env.preset`: expected a string, got {v}"),
        };
        let base = Self::preset(preset)
            .map_err(|e| anyhow!("{}", e.to_string().replace("`preset`", "`env.preset`")))?;
        let mut merged = toml::Table::try_from(&base).context("serialising the preset")?;
        for (k, v) in table {
            match (merged.get_mut(k), v) {
                (Some(toml::Value::Table(old)), toml::Value::Table(new)) => {
                    for (nk, nv) in new {
                        old.insert(nk.clone(), nv.clone());
                    }
                }
                _ => {
                    merged.insert(k.clone(), v.clone());
                }
            }
        }
        let cfg: EnvConfig =
            serde_path_to_error::deserialize(toml::Value::Table(merged)).map_err(|e| {
                let key = e.path().to_string();
                let msg = e.into_inner().to_string();
                anyhow!(
                    "key `env.{key}`: {}",
                    msg.lines().next().unwrap_or_default()
                )
            })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// A golden trace's highway-env config (JSON) for `env_id`: the matching preset, then every
    /// dynamics key of the JSON (rendering keys are ignored, nulls mean "absent").
    pub fn from_highway_json(env_id: &str, config: &serde_json::Value) -> Result<EnvConfig> {
        if !matches!(env_id, "highway-v0" | "highway-fast-v0") {
            bail!("env_id {env_id:?}: only highway-v0 and highway-fast-v0 are ported");
        }
        let obj = config
            .as_object()
            .ok_or_else(|| anyhow!("config: expected an object"))?;
        let mut table = toml::Table::new();
        table.insert("preset".into(), toml::Value::String(env_id.into()));
        for (k, v) in obj {
            if RENDER_KEYS.contains(&k.as_str()) || v.is_null() {
                continue;
            }
            if k == "other_vehicles_type" {
                if v.as_str() != Some("highway_env.vehicle.behavior.IDMVehicle") {
                    bail!("config key `other_vehicles_type`: only IDMVehicle is ported, got {v}");
                }
                continue;
            }
            let tv = json_to_toml(v).with_context(|| format!("config key `{k}`"))?;
            table.insert(k.clone(), tv);
        }
        if obj.get("manual_control").and_then(|v| v.as_bool()) == Some(true) {
            bail!("config key `manual_control`: must be false");
        }
        Self::from_table(&table)
    }

    /// Substeps per policy step (`simulation_frequency // policy_frequency`).
    pub fn frames(&self) -> usize {
        (self.simulation_frequency / self.policy_frequency) as usize
    }

    /// The ego's target speeds (default [20, 25, 30]).
    pub fn target_speeds(&self) -> Vec<f64> {
        self.action
            .target_speeds
            .clone()
            .unwrap_or_else(|| vec![20.0, 25.0, 30.0])
    }

    /// Value checks serde's types cannot express.
    pub fn validate(&self) -> Result<()> {
        let o = &self.observation;
        let a = &self.action;
        let checks: [(bool, &str, String); 17] = [
            (
                self.simulation_frequency >= 1,
                "simulation_frequency",
                "must be >= 1".into(),
            ),
            (
                self.policy_frequency >= 1 && self.policy_frequency <= self.simulation_frequency,
                "policy_frequency",
                "must be in 1..=simulation_frequency".into(),
            ),
            (self.lanes_count >= 1, "lanes_count", "must be >= 1".into()),
            (
                self.controlled_vehicles == 1,
                "controlled_vehicles",
                "only 1 is supported".into(),
            ),
            (
                self.initial_lane_id.is_none_or(|l| l < self.lanes_count),
                "initial_lane_id",
                format!("must be below lanes_count {}", self.lanes_count),
            ),
            (
                self.duration.is_finite() && self.duration > 0.0,
                "duration",
                "must be a positive number of seconds".into(),
            ),
            (
                self.ego_spacing.is_finite() && self.ego_spacing > 0.0,
                "ego_spacing",
                "must be positive".into(),
            ),
            (
                self.vehicles_density.is_finite() && self.vehicles_density > 0.0,
                "vehicles_density",
                "must be positive".into(),
            ),
            (
                self.reward_speed_range[0] < self.reward_speed_range[1],
                "reward_speed_range",
                "must be [low, high] with low < high".into(),
            ),
            (
                !self.normalize_reward
                    || self.collision_reward != self.high_speed_reward + self.right_lane_reward,
                "collision_reward",
                "must differ from high_speed_reward + right_lane_reward when normalize_reward"
                    .into(),
            ),
            (
                o.kind == "Kinematics",
                "observation.type",
                "only \"Kinematics\" is supported".into(),
            ),
            (
                o.vehicles_count >= 1,
                "observation.vehicles_count",
                "must be >= 1".into(),
            ),
            (
                !o.features.is_empty() && o.features.iter().all(|f| FEATURES.contains(&f.as_str())),
                "observation.features",
                format!("must be a non-empty list from {FEATURES:?}"),
            ),
            (
                o.order == "sorted",
                "observation.order",
                "only \"sorted\" is supported".into(),
            ),
            (
                !o.observe_intentions,
                "observation.observe_intentions",
                "not supported".into(),
            ),
            (
                a.kind == "DiscreteMetaAction",
                "action.type",
                "only \"DiscreteMetaAction\" is supported".into(),
            ),
            (
                a.target_speeds
                    .as_ref()
                    .is_none_or(|t| t.len() >= 2 && t.windows(2).all(|w| w[0] < w[1])),
                "action.target_speeds",
                "must be at least 2 increasing speeds".into(),
            ),
        ];
        for (ok, key, why) in checks {
            if !ok {
                bail!("key `env.{key}`: {why}");
            }
        }
        if let Some(r) = &o.features_range {
            for (f, [lo, hi]) in r {
                if lo.partial_cmp(hi) != Some(std::cmp::Ordering::Less) {
                    bail!(
                        "key `env.observation.features_range.{f}`: must be [low, high] with low < high"
                    );
                }
            }
        }
        Ok(())
    }
}

fn json_to_toml(v: &serde_json::Value) -> Result<toml::Value> {
    use serde_json::Value as J;
    Ok(match v {
        J::Bool(b) => toml::Value::Boolean(*b),
        J::Number(n) => match n.as_i64() {
            Some(i) => toml::Value::Integer(i),
            None => toml::Value::Float(n.as_f64().ok_or_else(|| anyhow!("bad number {n}"))?),
        },
        J::String(s) => toml::Value::String(s.clone()),
        J::Array(a) => toml::Value::Array(a.iter().map(json_to_toml).collect::<Result<_>>()?),
        J::Object(o) => {
            let mut t = toml::Table::new();
            for (k, v) in o {
                if !v.is_null() {
                    t.insert(k.clone(), json_to_toml(v)?);
                }
            }
            toml::Value::Table(t)
        }
        J::Null => bail!("null has no TOML form"),
    })
}

/// serde `deserialize_with` for the `[env]` section of the experiment config.
pub fn deserialize_section<'de, D: serde::Deserializer<'de>>(d: D) -> Result<EnvConfig, D::Error> {
    let table = toml::Table::deserialize(d)?;
    EnvConfig::from_table(&table).map_err(serde::de::Error::custom)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(s: &str) -> toml::Table {
        toml::from_str(s).unwrap()
    }

    #[test]
    fn presets_differ_where_highway_env_does() {
        let p = EnvConfig::from_table(&table("preset = \"paper\"")).unwrap();
        assert_eq!(
            (p.lanes_count, p.vehicles_count, p.duration),
            (4, 200, 100.0)
        );
        let f = EnvConfig::preset("highway-fast-v0").unwrap();
        assert_eq!(
            (f.simulation_frequency, f.lanes_count, f.vehicles_count),
            (5, 3, 20)
        );
        assert!(!f.other_vehicles_check_collisions);
        assert_eq!(EnvConfig::default().frames(), 15);
    }

    #[test]
    fn overrides_merge_over_the_preset() {
        let c = EnvConfig::from_table(&table(
            "preset = \"paper\"\nlanes_count = 3\n[observation]\nvehicles_count = 7",
        ))
        .unwrap();
        assert_eq!(
            (
                c.lanes_count,
                c.vehicles_count,
                c.observation.vehicles_count
            ),
            (3, 200, 7)
        );
        assert_eq!(c.observation.features.len(), 5);
    }

    #[test]
    fn unknown_and_bad_keys_are_named() {
        let err = |s: &str| EnvConfig::from_table(&table(s)).unwrap_err().to_string();
        for (text, key) in [
            ("lanes_cont = 3", "env.lanes_cont"),
            ("[observation]\nbogus = 1", "env.observation.bogus"),
            ("preset = \"nope\"", "env.preset"),
            ("initial_lane_id = 4", "env.initial_lane_id"),
            ("duration = \"x\"", "env.duration"),
            (
                "[action]\ntarget_speeds = [30.0, 20.0]",
                "env.action.target_speeds",
            ),
        ] {
            let e = err(text);
            assert!(e.contains(key) && !e.contains('\n'), "{text}: {e}");
        }
        assert!(
            err("preset = \"nope\"").contains("paper"),
            "lists the presets"
        );
    }

    #[test]
    fn resolved_config_round_trips() {
        let c = EnvConfig::from_table(&table("preset = \"highway-fast-v0\"\ninitial_lane_id = 1"))
            .unwrap();
        let back = EnvConfig::from_table(&toml::Table::try_from(&c).unwrap()).unwrap();
        assert_eq!(c, back);
    }
}
