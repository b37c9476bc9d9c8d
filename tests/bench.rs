//! The benchmark's pieces on the host: FLOP counts against an independent tool, the A/B order,
//! medians, the Python worker protocol (with a stand-in worker) and the report.

use adaplan::bench::ab::{Timing, alternate};
use adaplan::bench::flops;
use adaplan::bench::plan::{Plan, Size};
use adaplan::bench::py::{self, PyWorker};
use adaplan::bench::report::{Report, Row, Side};
use adaplan::nn::unet::UnetConfig;
use anyhow::bail;
use std::cell::RefCell;

fn cfg(obs: usize, dim: usize, mults: &[usize], h: usize, cond: bool) -> UnetConfig {
    UnetConfig {
        obs_dim: obs,
        dim,
        dim_mults: mults.to_vec(),
        horizon: h,
        returns_condition: cond,
        kernel_size: 5,
        n_groups: 8,
    }
}

#[test]
fn flop_counts_match_the_reference_tool() {
    // counted on the PyTorch reference model (torch's FlopCounterMode agrees), batch 1
    let cases = [
        (cfg(25, 128, &[1, 4, 8], 32, true), 1_031_921_920.0),
        (cfg(25, 32, &[1, 2, 4], 32, true), 18_659_392.0),
        (cfg(7, 8, &[1, 2], 8, true), 133_264.0),
        (cfg(25, 16, &[1, 4, 8], 32, false), 16_249_856.0),
        // odd lengths inside (12 -> 6 -> 3) and an uneven width plan
        (cfg(5, 8, &[1, 2, 3], 12, false), 328_384.0),
    ];
    for (c, want) in cases {
        assert_eq!(flops::unet_forward(&c, 1), want, "{c:?}");
        assert_eq!(flops::unet_forward(&c, 7), 7.0 * want);
        assert_eq!(flops::unet_train(&c, 2), 6.0 * want);
    }
    // conditioned: K forwards of the 2B CFG batch; unconditioned: of B
    let dd = cfg(25, 128, &[1, 4, 8], 32, true);
    assert_eq!(
        flops::unet_sample(&dd, 16, 100),
        100.0 * 32.0 * 1_031_921_920.0
    );
    let b = cfg(25, 16, &[1, 4, 8], 32, false);
    assert_eq!(flops::unet_sample(&b, 16, 10), 160.0 * 16_249_856.0);
    assert_eq!(flops::ensemble(5, 4096, 25, 256, 5), 3_261_071_360.0);
}

#[test]
fn medians_and_bad_samples() {
    let t = Timing::from_samples(vec![3.0, 1.0, 2.0]).unwrap();
    assert_eq!((t.median_s, t.min_s, t.max_s), (2.0, 1.0, 3.0));
    assert_eq!(t.samples_s, vec![3.0, 1.0, 2.0], "kept in run order");
    let t = Timing::from_samples(vec![4.0, 1.0, 2.0, 10.0]).unwrap();
    assert_eq!(t.median_s, 3.0);
    assert!(Timing::from_samples(vec![]).is_err());
    assert!(Timing::from_samples(vec![1.0, f64::NAN]).is_err());
}

#[test]
fn sides_alternate_after_the_warm_up() {
    let log = RefCell::new(String::new());
    let mut n = 0.0;
    let mut a = || {
        log.borrow_mut().push('a');
        n += 1.0;
        Ok(n)
    };
    let mut b = || {
        log.borrow_mut().push('b');
        Ok(0.5)
    };
    let (ta, tb) = alternate(&mut a, Some(&mut b), 2, 4).unwrap();
    assert_eq!(*log.borrow(), "abab".to_string() + "abbaabba");
    // warm-ups are not timed: A's samples are its 3rd..6th calls
    assert_eq!(ta.samples_s, vec![3.0, 4.0, 5.0, 6.0]);
    assert_eq!(tb.unwrap().samples_s, vec![0.5; 4]);

    log.borrow_mut().clear();
    let mut a = || {
        log.borrow_mut().push('a');
        Ok(1.0)
    };
    let (_, tb) = alternate(&mut a, None, 1, 3).unwrap();
    assert!(tb.is_none());
    assert_eq!(*log.borrow(), "aaaa");

    let mut calls = 0;
    let mut failing = || {
        calls += 1;
        if calls == 3 {
            bail!("boom")
        }
        Ok(1.0)
    };
    let e = alternate(&mut failing, None, 1, 3).unwrap_err();
    assert_eq!(format!("{e:#}"), "adaplan side, repetition 1: boom");
    assert!(alternate(&mut || Ok(1.0), None, 0, 0).is_err());
}

/// A stand-in for bench/worker.py: the same protocol, canned answers.
fn fake_worker(script: &str) -> anyhow::Result<PyWorker> {
    PyWorker::start("bash", &["-c".to_string(), script.to_string()])
}

#[test]
fn the_python_worker_protocol() {
    let script = r#"
        while read -r line; do
          case "$line" in
            *hello*) echo '{"python": "3.x", "torch": "t"}' ;;
            *'"case":"bad"'*) echo '{"error": "ValueError: no such preset"}' ;;
            *'"device":"cuda"'*) echo '{"ok": true, "on": "cuda"}' ;;
            *setup*) echo '{"ok": true, "first_loss": 0.5}' ;;
            *rep*) echo '{"seconds": 0.25}' ;;
            *quit*) exit 0 ;;
          esac
        done"#;
    let mut w = fake_worker(script).unwrap();
    assert_eq!(w.versions["python"], "3.x");
    let v = w
        .setup("unet train", serde_json::json!({"case": "unet_train"}))
        .unwrap();
    assert_eq!(v["first_loss"], 0.5);
    assert_eq!(w.rep().unwrap(), 0.25);
    let e = w
        .setup("sim paper", serde_json::json!({"case": "bad"}))
        .unwrap_err();
    assert!(
        e.to_string()
            .contains("case sim paper: ValueError: no such preset"),
        "{e}"
    );
    // a case the Python side cannot run leaves adaplan alone on it, with the reason
    let s = py::setup(
        Some(&mut w),
        "sim paper",
        serde_json::json!({"case": "bad"}),
    );
    assert!(s.worker.is_none());
    assert!(
        s.failed
            .unwrap()
            .contains("reference not run: Python side, case sim paper")
    );
    let s = py::setup(None, "x", serde_json::json!({}));
    assert!(s.worker.is_none() && s.failed.is_none());
    // defaults go into every setup request
    w.defaults.insert("device".into(), "cuda".into());
    let s = py::setup(
        Some(&mut w),
        "fwd",
        serde_json::json!({"case": "unet_forward"}),
    );
    assert_eq!(s.answer["on"], "cuda");
    assert!(s.worker.is_some());
    drop(w);

    // garbage, a missing field, and a worker that dies
    let mut w = fake_worker(
        r#"read -r l; echo '{}'; read -r l; echo '{"ok": true}'; read -r l; echo '{"seconds": "x"}'; read -r l; echo 'not json'"#,
    )
    .unwrap();
    w.setup("c1", serde_json::json!({"case": "sim"})).unwrap();
    let e = w.rep().unwrap_err();
    assert!(e.to_string().contains("has no `seconds`"), "{e}");
    let e = w.rep().unwrap_err();
    assert!(e.to_string().contains("not JSON"), "{e}");
    let e = w.rep().unwrap_err();
    assert!(format!("{e:#}").contains("c1"), "{e:#}");
    assert!(fake_worker("exit 3").is_err());
    assert!(PyWorker::start("/nonexistent/python", &[]).is_err());
}

fn side(median: f64, work: f64) -> Side {
    Side {
        timing: Timing::from_samples(vec![median]).unwrap(),
        work,
    }
}

#[test]
fn report_rates_speedups_and_files() {
    let rows = vec![
        Row {
            family: "simulator".into(),
            case: "paper, 1 env".into(),
            unit: "env steps".into(),
            flops_per_unit: None,
            adaplan: side(0.5, 100.0),
            reference: Some(side(4.0, 2.0)),
            check: None,
        },
        Row {
            family: "U-Net".into(),
            case: "forward, batch 8".into(),
            unit: "calls".into(),
            flops_per_unit: Some(2e9),
            adaplan: side(2.0, 1.0),
            reference: Some(side(0.5, 1.0)),
            check: Some("y: agree".into()),
        },
    ];
    // 200 steps/s vs 0.5 steps/s; 0.5 calls/s vs 2 calls/s (adaplan slower)
    assert_eq!(rows[0].speedup(), Some(400.0));
    assert_eq!(rows[1].speedup(), Some(0.25));
    assert_eq!(rows[1].gflops(&rows[1].adaplan), Some(1.0));
    let report = Report {
        command: "adaplan bench all".into(),
        date_utc: adaplan::bench::report::utc(1_700_000_000),
        adapter: "llvmpipe".into(),
        software_adapter: true,
        cpu: "cpu".into(),
        cores: 2,
        size: Size::Software,
        sizes_note: Plan::new(Size::Software).note,
        reps: 3,
        warmup: 1,
        reference: Err("--no-python".into()),
        load_average: [1.5, 2.25],
        fma_gflops: Some(adaplan::bench::probe::FmaRates {
            no_load: 100.0,
            uniform: 10.0,
            storage: 1.0,
            storage_lanes: 0.5,
        }),
        rows,
        omitted: vec!["end to end: no eval command".into()],
    };
    assert_eq!(report.date_utc, "2023-11-14 22:13");
    let md = report.markdown();
    assert!(md.contains("This run used a software adapter"), "{md}");
    // the network rows' GFLOP/s as shares of the uniform-fed FMA rate (1 of 10 GFLOP/s)
    assert!(md.contains("**10.0 from a uniform window**"), "{md}");
    assert!(md.contains("| 1.00 (10 %) |"), "{md}");
    assert!(md.contains("Reference side: not run (--no-python)"));
    assert!(md.contains("| 400x |") && md.contains("| 0.250x |"), "{md}");
    assert!(md.contains("55x fewer FLOPs"), "{md}");
    assert!(md.contains("- end to end: no eval command"));
    assert!(md.contains("load average 1.5 before, 2.2 after"), "{md}");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("nested");
    report.write(&out).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("bench.json")).unwrap()).unwrap();
    assert_eq!(json["rows"][1]["adaplan"]["timing"]["median_s"], 2.0);
    assert_eq!(json["size"], "software");
    assert_eq!(std::fs::read_to_string(out.join("bench.md")).unwrap(), md);
}

#[test]
fn plans_shrink_on_software_and_small() {
    let (g, s, t) = (
        Plan::new(Size::Gpu),
        Plan::new(Size::Software),
        Plan::new(Size::Small),
    );
    let f = |p: &Plan| flops::unet_forward(&p.unet, 1);
    assert!(f(&g) > 50.0 * f(&s) && f(&s) > 50.0 * f(&t));
    assert_eq!((g.k, s.k), (100, 20));
    for p in [&g, &s, &t] {
        p.unet.validate().unwrap();
        assert_eq!(p.forward_batches, vec![1, 8, 64]);
        assert_eq!(p.sample_batches, vec![1, 16, 64]);
        assert_eq!(p.ensemble, [5, 4096, 25, 256, 5]);
    }
}

#[test]
fn end_to_end_rows_come_from_the_evaluations_metrics() {
    use adaplan::bench::eval::rows_from_metrics;
    let json = r#"{"planners": [{"planner": "continuous", "wall_ms_per_step": 250.0, "episodes": 2},
                   {"planner": "adaptive(eps=0.1)", "wall_ms_per_step": 40.0}], "paired": []}"#;
    let rows = rows_from_metrics(json, "m.json", "configs/ci.toml").unwrap();
    assert_eq!(rows.len(), 2);
    // 250 ms per step: 250 s per 1000 steps, 4 steps/s
    assert_eq!(rows[0].adaplan.timing.median_s, 250.0);
    assert_eq!(rows[0].adaplan.rate(), 4.0);
    assert!(rows[1].case.contains("adaptive(eps=0.1)") && rows[1].reference.is_none());
    for bad in ["{}", "[]", r#"{"planners": [{"planner": "x"}]}"#, "nope"] {
        let e = rows_from_metrics(bad, "m.json", "c").unwrap_err();
        assert!(e.to_string().contains("m.json"), "{e}");
    }
}
