//! The Python side: bench/worker.py as a child process speaking one JSON object per line on
//! stdin/stdout (see that file). Its stderr (pip, highway-env warnings) passes through.

use anyhow::{Context, Result, anyhow, bail};
use serde_json::{Value, json};
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

pub struct PyWorker {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    /// The worker's `hello` answer: Python, torch, highway-env and numpy versions, threads.
    pub versions: Value,
    /// The case set up last, named in errors.
    case: String,
    /// Fields added to every setup request (e.g. `device`).
    pub defaults: serde_json::Map<String, Value>,
}

/// A case on the Python side: the worker (set up) and its answer, or why there is none.
pub struct Setup<'a> {
    pub worker: Option<&'a mut PyWorker>,
    pub answer: Value,
    /// Why the Python side does not run this case (None: it does, or there is no Python side).
    pub failed: Option<String>,
}

/// Sets a case up where there is a Python side. A case it cannot run (highway-env missing on
/// a GPU machine's own Python, say) leaves adaplan's side to run alone, and says why.
pub fn setup<'a>(py: Option<&'a mut PyWorker>, name: &str, req: Value) -> Setup<'a> {
    let Some(w) = py else {
        return Setup {
            worker: None,
            answer: Value::Null,
            failed: None,
        };
    };
    match w.setup(name, req) {
        Ok(answer) => Setup {
            worker: Some(w),
            answer,
            failed: None,
        },
        Err(e) => {
            eprintln!("bench: {name}: running adaplan's side alone: {e:#}");
            Setup {
                worker: None,
                answer: Value::Null,
                failed: Some(format!("reference not run: {e:#}")),
            }
        }
    }
}

/// Times a case both ways: adaplan's repetition `a` and, where given, the Python side (its case
/// set up already), alternating; errors name the case.
pub fn time_against(
    a: &mut super::ab::RepFn,
    py: Option<&mut PyWorker>,
    plan: &super::Plan,
    name: &str,
) -> Result<(super::Timing, Option<super::Timing>)> {
    let mut b = py.map(|p| move || p.rep());
    super::alternate(
        a,
        b.as_mut().map(|f| f as &mut super::ab::RepFn),
        plan.warmup,
        plan.reps,
    )
    .with_context(|| format!("case {name}"))
}

impl PyWorker {
    /// Starts `program args...` (e.g. `python3 bench/worker.py`) and greets it.
    pub fn start(program: &str, args: &[String]) -> Result<PyWorker> {
        let what = format!("{program} {}", args.join(" "));
        let mut child = Command::new(program)
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting the Python side `{what}`"))?;
        let (Some(stdin), Some(stdout)) = (child.stdin.take(), child.stdout.take()) else {
            bail!("`{what}`: no pipes to the child");
        };
        let mut w = PyWorker {
            child,
            stdin,
            stdout: BufReader::new(stdout),
            versions: Value::Null,
            case: "hello".into(),
            defaults: serde_json::Map::new(),
        };
        w.versions = w
            .call(&json!({"op": "hello"}))
            .with_context(|| format!("Python side `{what}`"))?;
        Ok(w)
    }

    /// Sends one request and reads one answer; an `error` answer is an error naming the case.
    pub fn call(&mut self, req: &Value) -> Result<Value> {
        let case = self.case.clone();
        writeln!(self.stdin, "{req}")
            .and_then(|_| self.stdin.flush())
            .with_context(|| format!("Python side, case {case}: the worker has gone"))?;
        let mut line = String::new();
        let n = self
            .stdout
            .read_line(&mut line)
            .with_context(|| format!("Python side, case {case}: reading its answer"))?;
        if n == 0 {
            bail!("Python side, case {case}: the worker exited without answering");
        }
        let v: Value = serde_json::from_str(&line).with_context(|| {
            format!(
                "Python side, case {case}: answer is not JSON: {:?}",
                line.trim()
            )
        })?;
        if let Some(e) = v.get("error") {
            bail!("Python side, case {case}: {}", e.as_str().unwrap_or("?"));
        }
        Ok(v)
    }

    /// Builds a case (`req` holds `case` and its fields) and returns the worker's answer.
    pub fn setup(&mut self, name: &str, req: Value) -> Result<Value> {
        self.case = name.to_string();
        let mut req = req;
        for (k, v) in &self.defaults {
            req[k] = v.clone();
        }
        req["op"] = json!("setup");
        self.call(&req)
    }

    /// One timed repetition of the case set up last: the seconds it measured.
    pub fn rep(&mut self) -> Result<f64> {
        let v = self.call(&json!({"op": "rep"}))?;
        v.get("seconds").and_then(Value::as_f64).ok_or_else(|| {
            anyhow!(
                "Python side, case {}: answer {v} has no `seconds`",
                self.case
            )
        })
    }
}

impl Drop for PyWorker {
    fn drop(&mut self) {
        // Ask politely, then make sure the child does not outlive us.
        let _ = writeln!(self.stdin, "{}", json!({"op": "quit"}));
        let _ = self.stdin.flush();
        for _ in 0..50 {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
