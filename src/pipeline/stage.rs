//! Skipping what is up to date. A stage runs unless its marker records the same key: the
//! config sections it depends on, the content digests of its input folders and the stage
//! format. Markers live in the run folder (`runs/<name>/stages/`, never committed), so results
//! committed from another machine are a record and never make a fresh clone skip its own
//! evaluation; each stage's folder keeps a `stage.json` with the key it was made under.

use crate::util::digest;
use anyhow::Result;
use serde_json::{Map, Value, json};
use std::path::{Path, PathBuf};

/// Bumped when what every stage writes changes shape, so old markers stop matching (a change
/// in one stage's outputs bumps that stage's own key instead, e.g. `REPORT_FORMAT`).
pub const STAGE_FORMAT: u32 = 2;

/// One step of the pipeline: its short id (the marker's name), what the log calls it, the
/// folder it writes, and the key of everything it reads.
pub struct Stage<'a> {
    pub id: &'a str,
    pub name: &'a str,
    pub output: PathBuf,
    pub key: Value,
}

/// The content digest of a finished stage's folder, for the keys of the stages that read it.
pub fn contents(dir: &Path) -> Result<Value> {
    Ok(json!(digest::stage(dir)?))
}

fn read_json(path: &Path) -> Option<Value> {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|s| serde_json::from_str::<Value>(&s).ok())
}

fn write_json(path: &Path, v: &Value) -> Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d)?;
    }
    crate::util::fsx::write_atomic(path, serde_json::to_string_pretty(v)?.as_bytes())
}

/// The markers of one run and how long each stage took (`null`: skipped).
pub struct Markers {
    dir: PathBuf,
    pub times: Map<String, Value>,
    /// Of each stage's time, the seconds spent tuning kernels (`gpu::tune`).
    pub tuning: Map<String, Value>,
}

impl Markers {
    pub fn new(dir: PathBuf) -> Markers {
        Markers {
            dir,
            times: Map::new(),
            tuning: Map::new(),
        }
    }

    /// Takes the stage times of markers that ran beside these (in the same folder).
    pub fn absorb(&mut self, other: Markers) {
        self.times.extend(other.times);
        self.tuning.extend(other.tuning);
    }

    /// Whether any stage ran (rather than being skipped).
    pub fn any_ran(&self) -> bool {
        self.times.values().any(|v| !v.is_null())
    }

    /// Whether the stage's marker says its output matches its key (`run` would skip it).
    pub fn up_to_date(&self, s: &Stage) -> bool {
        let key = json!({"format": STAGE_FORMAT, "stage": s.id, "key": s.key});
        read_json(&self.dir.join(format!("{}.json", s.id))).is_some_and(|v| v == key)
    }

    /// Runs `f` unless the stage is up to date.
    pub fn run(&mut self, s: Stage, f: impl FnOnce() -> Result<()>) -> Result<()> {
        let key = json!({"format": STAGE_FORMAT, "stage": s.id, "key": s.key});
        let marker = self.dir.join(format!("{}.json", s.id));
        let (name, dir) = (s.name, &s.output);
        if self.up_to_date(&s) {
            eprintln!("== {name}: up to date ({}), skipped", dir.display());
            self.times.insert(s.id.to_string(), Value::Null);
            return Ok(());
        }
        eprintln!("== {name}");
        // A partial result made under another key (e.g. a half-trained model) is dropped, not
        // resumed; one made under this key is resumed by the stage itself.
        let started = dir.join("stage.started.json");
        if dir.exists() && read_json(&started).is_none_or(|v| v != key) {
            std::fs::remove_dir_all(dir)?;
        }
        std::fs::create_dir_all(dir)?;
        let _ = std::fs::remove_file(&marker);
        write_json(&started, &key)?;
        let t0 = std::time::Instant::now();
        let tuned0 = crate::gpu::tune::spent_s();
        f()?;
        write_json(&dir.join("stage.json"), &key)?;
        write_json(&marker, &key)?;
        let secs = t0.elapsed().as_secs_f64();
        let tuning = crate::gpu::tune::spent_s() - tuned0;
        eprintln!("== {name}: done in {secs:.1} s ({tuning:.1} s of it tuning kernels)");
        self.times.insert(s.id.to_string(), json!(secs));
        self.tuning.insert(s.id.to_string(), json!(tuning));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stage(out: &Path, key: u32) -> Stage<'static> {
        Stage {
            id: "t",
            name: "test stage",
            output: out.to_path_buf(),
            key: json!(key),
        }
    }

    #[test]
    fn a_stage_reruns_only_when_its_key_changes() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        let mut m = Markers::new(dir.path().join("stages"));
        let mut calls = 0;
        for key in [1, 1, 2] {
            m.run(stage(&out, key), || {
                calls += 1;
                Ok(())
            })
            .unwrap();
        }
        assert_eq!(calls, 2);
        assert!(m.any_ran());
        // A failed stage leaves no marker: the next run does it again.
        let fail = m.run(stage(&out, 3), || anyhow::bail!("boom"));
        assert!(fail.is_err());
        m.run(stage(&out, 3), || {
            calls += 1;
            Ok(())
        })
        .unwrap();
        assert_eq!(calls, 3);
    }
}
