//! The side-by-side table: results/bench.md for people, bench.json for programs.

use super::ab::Timing;
use super::plan::Size;
use crate::util::fsx::write_atomic;
use anyhow::Result;
use serde::Serialize;
use std::fmt::Write as _;
use std::path::Path;

/// One side of a case: its timing and the work one repetition does (in the row's unit).
#[derive(Clone, Debug, Serialize)]
pub struct Side {
    pub timing: Timing,
    pub work: f64,
}

impl Side {
    /// Units of work per second at the median.
    pub fn rate(&self) -> f64 {
        self.work / self.timing.median_s
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub family: String,
    pub case: String,
    /// What `work` counts: "env steps", "calls", ...
    pub unit: String,
    /// FLOPs per unit of work, where counted (networks).
    pub flops_per_unit: Option<f64>,
    pub adaplan: Side,
    pub reference: Option<Side>,
    /// How the two sides' outputs compare, where they can.
    pub check: Option<String>,
}

impl Row {
    /// A row whose unit of work is one call on both sides.
    pub fn calls(
        family: &str,
        case: String,
        flops: f64,
        (a, b): (Timing, Option<Timing>),
        check: Option<String>,
    ) -> Row {
        let side = |timing| Side { timing, work: 1.0 };
        Row {
            family: family.into(),
            case,
            unit: "calls".into(),
            flops_per_unit: Some(flops),
            adaplan: side(a),
            reference: b.map(side),
            check,
        }
    }

    pub fn gflops(&self, s: &Side) -> Option<f64> {
        self.flops_per_unit.map(|f| f * s.rate() / 1e9)
    }

    /// adaplan's rate over the reference's: > 1 where adaplan is faster.
    pub fn speedup(&self) -> Option<f64> {
        self.reference
            .as_ref()
            .map(|r| self.adaplan.rate() / r.rate())
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub command: String,
    pub date_utc: String,
    pub adapter: String,
    pub software_adapter: bool,
    pub cpu: String,
    pub cores: usize,
    pub size: Size,
    pub sizes_note: String,
    pub reps: usize,
    pub warmup: usize,
    /// The Python side's versions, or why it did not run.
    pub reference: Result<serde_json::Value, String>,
    /// The machine's 1-minute load average before and after (other processes compete).
    pub load_average: [f64; 2],
    /// The adapter's FMA rates (`bench::probe`), the ceiling of the network rows.
    pub fma_gflops: Option<super::probe::FmaRates>,
    pub rows: Vec<Row>,
    /// Cases left out, and why.
    pub omitted: Vec<String>,
}

fn time_str(s: f64) -> String {
    match s {
        s if s >= 10.0 => format!("{s:.1} s"),
        s if s >= 1.0 => format!("{s:.2} s"),
        s if s >= 1e-3 => format!("{:.1} ms", s * 1e3),
        s => format!("{:.0} us", s * 1e6),
    }
}

/// Three significant figures, no exponent for ordinary magnitudes.
fn num(x: f64) -> String {
    let a = x.abs();
    if a == 0.0 || (1e-3..1e6).contains(&a) {
        let digits = (2 - a.log10().floor() as i32).clamp(0, 6) as usize;
        format!("{x:.digits$}")
    } else {
        format!("{x:.2e}")
    }
}

impl Report {
    pub fn markdown(&self) -> String {
        let mut m = String::new();
        let _ = writeln!(m, "# Benchmarks: adaplan beside highway-env and PyTorch\n");
        let _ = writeln!(m, "Command: `{}` ({} UTC)\n", self.command, self.date_utc);
        let _ = writeln!(
            m,
            "Machine: {} ({} cores; 1-minute load average {:.1} before, {:.1} after: other \
             processes share the cores); adapter: {}\n",
            self.cpu, self.cores, self.load_average[0], self.load_average[1], self.adapter
        );
        if self.software_adapter {
            let _ = writeln!(
                m,
                "This run used a software adapter (Mesa lavapipe: the WGSL kernels run on these \
                 CPU cores), so the network rows compare our shaders on a CPU emulation of a GPU \
                 with PyTorch's native CPU kernels. `scripts/gpu-check.sh` makes the GPU run \
                 when a machine with a GPU is lent.\n"
            );
        }
        if let Some(f) = &self.fma_gflops {
            let _ = writeln!(
                m,
                "{}",
                f.markdown().replace("Family rates", "Network rows")
            );
        }
        let _ = writeln!(m, "Sizes: {}.\n", self.sizes_note);
        match &self.reference {
            Ok(v) => {
                let g = |k: &str| v.get(k).map_or("?".into(), |x| x.to_string());
                let _ = writeln!(
                    m,
                    "Reference side: Python {}, highway-env {}, PyTorch {} (eager, on {}, CPU threads: {}), \
                     numpy {}.\n",
                    g("python").trim_matches('"'),
                    g("highway_env").trim_matches('"'),
                    g("torch").trim_matches('"'),
                    g("device").trim_matches('"'),
                    g("torch_threads"),
                    g("numpy").trim_matches('"'),
                );
            }
            Err(e) => {
                let _ = writeln!(m, "Reference side: not run ({e}).\n");
            }
        }
        let _ = writeln!(
            m,
            "Method: {} warm-up and {} timed repetitions per side, the two sides alternating \
             (A B, B A, ...); medians; rates are units of work per second at the median; \
             GFLOP/s from FLOP counts of the layer shapes (2 x multiply-accumulates of the \
             convolutions and linear layers). The speed-up is adaplan's rate over the \
             reference's (below 1: adaplan is slower).\n",
            self.warmup, self.reps
        );
        let _ = writeln!(
            m,
            "| case | work per rep | adaplan median | reference median | adaplan rate | \
             reference rate | adaplan GFLOP/s | reference GFLOP/s | speed-up | outputs |"
        );
        let _ = writeln!(m, "|---|---|---:|---:|---:|---:|---:|---:|---:|---|");
        for r in &self.rows {
            let refw = r
                .reference
                .as_ref()
                .filter(|s| s.work != r.adaplan.work)
                .map_or(String::new(), |s| format!(" (reference {})", num(s.work)));
            let dash = || "-".to_string();
            let _ = writeln!(
                m,
                "| {}: {} | {} {}{} | {} | {} | {} {}/s | {} | {} | {} | {} | {} |",
                r.family,
                r.case,
                num(r.adaplan.work),
                r.unit,
                refw,
                time_str(r.adaplan.timing.median_s),
                r.reference
                    .as_ref()
                    .map_or_else(dash, |s| time_str(s.timing.median_s)),
                num(r.adaplan.rate()),
                r.unit,
                r.reference.as_ref().map_or_else(dash, |s| format!(
                    "{} {}/s",
                    num(s.rate()),
                    r.unit
                )),
                r.gflops(&r.adaplan)
                    .map_or_else(dash, |g| match &self.fma_gflops {
                        Some(f) => format!("{} ({:.0} %)", num(g), 100.0 * g / f.uniform),
                        None => num(g),
                    }),
                r.reference
                    .as_ref()
                    .and_then(|s| r.gflops(s))
                    .map_or_else(dash, num),
                r.speedup().map_or_else(dash, |x| format!("{}x", num(x))),
                r.check.clone().unwrap_or_default(),
            );
        }
        if !self.omitted.is_empty() {
            let _ = writeln!(m, "\nLeft out:\n");
            for o in &self.omitted {
                let _ = writeln!(m, "- {o}");
            }
        }
        m
    }

    /// Writes `bench.md` and `bench.json` into `dir` (created if missing), atomically.
    pub fn write(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir)?;
        write_atomic(&dir.join("bench.md"), self.markdown().as_bytes())?;
        let json = serde_json::to_string_pretty(self)?;
        write_atomic(&dir.join("bench.json"), json.as_bytes())
    }
}

/// The CPU's model name from /proc/cpuinfo ("unknown CPU" elsewhere).
pub fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

/// The 1-minute load average from /proc/loadavg (NaN where there is none).
pub fn load_average() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(f64::NAN)
}

/// `YYYY-MM-DD HH:MM` (UTC) of a Unix time.
pub fn utc(secs: u64) -> String {
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // civil-from-days (Howard Hinnant's algorithm), days since 1970-01-01
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let mo = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + (mo <= 2) as i64;
    format!(
        "{y:04}-{mo:02}-{d:02} {:02}:{:02}",
        rem / 3600,
        rem % 3600 / 60
    )
}
