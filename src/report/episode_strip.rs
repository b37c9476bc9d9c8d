//! An episode of a planner as a time strip: panels of the road at chosen steps, each with the
//! ego's planned path (the plan in force, in world coordinates) beside its real path, where
//! plans were made, and the crash; under them the per-step chart (`step_chart`).

use super::step_chart;
use crate::eval::watch::{Crash, Watched};
use crate::sim::render::{View, draw_road, draw_vehicles, xml_escape};
use crate::sim::road::LANE_WIDTH;
use anyhow::{Result, bail};
use std::fmt::Write;
use std::path::{Path, PathBuf};

/// Metres of road shown behind and ahead of the ego, and pixels per metre.
const BEHIND: f64 = 30.0;
const AHEAD: f64 = 220.0;
const SCALE: f64 = 4.0;
pub const WIDTH: f64 = (BEHIND + AHEAD) * SCALE;
/// Caption line above each panel's road, gap below it.
const CAPTION: f64 = 16.0;
const GAP: f64 = 10.0;
const HEADER: f64 = 40.0;
const PLAN: &str = "#e7298a";

/// Panel steps: `n` evenly spaced over 0..=len (the state after the last step included).
pub fn panel_steps(len: usize, n: usize) -> Vec<usize> {
    let mut v: Vec<usize> = match n {
        0 => Vec::new(),
        1 => vec![len],
        _ => (0..n).map(|k| k * len / (n - 1)).collect(),
    };
    v.dedup();
    v
}

/// Pixels per panel: caption, road, gap.
pub fn panel_height(lanes: usize) -> f64 {
    CAPTION + LANE_WIDTH * lanes as f64 * SCALE + GAP
}

/// The strip for `panels` (steps in 0..=len, ascending) as an SVG document.
pub fn svg(w: &Watched, panels: &[usize]) -> String {
    let lanes = w.view.lanes;
    let chart_top = HEADER + panels.len() as f64 * panel_height(lanes);
    let h = chart_top + step_chart::HEIGHT;
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{h}" viewBox="0 0 {WIDTH} {h}" font-family="sans-serif" font-size="11">"#
    );
    let _ = writeln!(s, r#"<rect width="{WIDTH}" height="{h}" fill="white"/>"#);
    header(&mut s, w);
    let marks: Vec<(usize, char)> = panels.iter().zip(letters()).map(|(&t, l)| (t, l)).collect();
    for (k, &(t, letter)) in marks.iter().enumerate() {
        let top = HEADER + k as f64 * panel_height(lanes);
        panel(&mut s, w, t, top, letter);
    }
    step_chart::draw(&mut s, w, chart_top, WIDTH, &marks);
    s.push_str("</svg>\n");
    s
}

fn letters() -> impl Iterator<Item = char> {
    ('a'..='z').chain(std::iter::repeat('+'))
}

fn header(s: &mut String, w: &Watched) {
    let r = &w.record;
    let outcome = match w.crash() {
        Some(c) => format!("crashed at step {}", c.step),
        None if r.crashed => "crashed".into(),
        None => "no crash".into(),
    };
    let line1 = format!(
        "{}: evaluation episode {} (seed {}): {} steps, {outcome}, {} plans, return {:.2}",
        w.kind.label(),
        r.index,
        r.seed,
        r.len,
        r.plans,
        r.ret
    );
    let line2 = "blue: ego, gold: traffic, red: crashed; black line: the ego's real path (dots each step, \
                 white diamonds where a plan was made); pink: the plan in force (ring: where it expects the ego now)";
    let _ = writeln!(
        s,
        r#"<text x="6" y="16" font-size="13" font-weight="bold">{}</text><text x="6" y="32" font-size="10">{}</text>"#,
        xml_escape(&line1),
        xml_escape(line2)
    );
}

/// One panel: the scene at step `t`, the plan in force, the real path and the plan marks.
pub fn panel(s: &mut String, w: &Watched, t: usize, top: f64, letter: char) {
    let scene = w.scene(t);
    let Some(ego) = scene.first() else { return };
    let view = View {
        x0: ego.x - BEHIND,
        top: top + CAPTION,
        scale: SCALE,
    };
    let _ = writeln!(
        s,
        r#"<g class="panel" data-step="{t}" data-x0="{}" data-top="{}" data-scale="{SCALE}">"#,
        view.x0, view.top
    );
    draw_road(s, &view, WIDTH, w.view.lanes);
    // The real path: the ego's centre before every step and after the last.
    let real: Vec<[f64; 2]> = (0..=w.steps.len())
        .filter_map(|k| w.scene(k).first().map(|e| [e.x, e.y]))
        .collect();
    let _ = writeln!(
        s,
        r#"<polyline class="real" points="{}" fill="none" stroke="black" stroke-width="1.5"/>"#,
        points(&view, &real)
    );
    for p in &real {
        dot(s, &view, *p, "real-step", 1.6, "black", "none");
    }
    for p in &w.plans {
        let Some(&at) = real.get(p.step) else {
            continue;
        };
        let (x, y) = (view.px(at[0]), view.py(at[1]));
        if (-10.0..WIDTH + 10.0).contains(&x) {
            let _ = writeln!(
                s,
                r#"<polygon class="replan-at" points="{:.1},{:.1} {:.1},{:.1} {:.1},{:.1} {:.1},{:.1}" fill="white" stroke="black"/>"#,
                x,
                y - 4.0,
                x + 4.0,
                y,
                x,
                y + 4.0,
                x - 4.0,
                y
            );
        }
    }
    draw_vehicles(s, &view, WIDTH, scene);
    let plan = w.plan_at(t).and_then(|i| w.plans.get(i));
    if let Some(p) = plan {
        let _ = writeln!(
            s,
            r#"<polyline class="plan" points="{}" fill="none" stroke="{PLAN}" stroke-width="2" stroke-dasharray="5,3"/>"#,
            points(&view, &p.path)
        );
        for q in &p.path {
            dot(s, &view, *q, "plan-state", 2.2, PLAN, "none");
        }
        // Where the plan expects the ego at this step (after the end: one state further).
        let now = t.saturating_sub(p.step).min(p.path.len().saturating_sub(1));
        if let Some(q) = p.path.get(now) {
            dot(s, &view, *q, "plan-now", 4.5, "none", PLAN);
        }
    }
    let crash = w.crash().filter(|c| t > c.step);
    if let Some(c) = &crash {
        mark_crash(s, &view, w, t, c);
    }
    let _ = writeln!(
        s,
        r#"<text x="4" y="{:.1}">{}</text></g>"#,
        view.top - 4.0,
        xml_escape(&caption(w, t, letter, crash.as_ref()))
    );
}

fn points(v: &View, pts: &[[f64; 2]]) -> String {
    pts.iter()
        .map(|p| format!("{:.2},{:.2}", v.px(p[0]), v.py(p[1])))
        .collect::<Vec<_>>()
        .join(" ")
}

fn dot(s: &mut String, v: &View, p: [f64; 2], class: &str, r: f64, fill: &str, stroke: &str) {
    let x = v.px(p[0]);
    if (-10.0..WIDTH + 10.0).contains(&x) {
        let _ = writeln!(
            s,
            r#"<circle class="{class}" cx="{x:.2}" cy="{:.2}" r="{r}" fill="{fill}" stroke="{stroke}" stroke-width="1.5"/>"#,
            v.py(p[1])
        );
    }
}

/// Rings around the ego and the vehicle it hit, the other labelled with its number.
fn mark_crash(s: &mut String, v: &View, w: &Watched, t: usize, c: &Crash) {
    let scene = w.scene(t);
    let mut ring = |i: usize| {
        if let Some(veh) = scene.get(i) {
            let _ = writeln!(
                s,
                r#"<circle class="crash" cx="{:.1}" cy="{:.1}" r="14" fill="none" stroke="red" stroke-width="2.5"/>"#,
                v.px(veh.x),
                v.py(veh.y)
            );
        }
    };
    ring(0);
    if let Some(j) = c.other {
        ring(j);
        if let Some(veh) = scene.get(j) {
            let _ = writeln!(
                s,
                r#"<text x="{:.1}" y="{:.1}" fill="red" font-weight="bold">#{j}</text>"#,
                v.px(veh.x) + 16.0,
                v.py(veh.y) + 4.0
            );
        }
    }
}

fn caption(w: &Watched, t: usize, letter: char, crash: Option<&Crash>) -> String {
    let len = w.steps.len();
    if t >= len {
        let end = match crash {
            Some(c) => format!("CRASH in step {}: {}", c.step, crash_words(c)),
            None if w.record.crashed => "crashed".into(),
            None => "no crash".into(),
        };
        return format!("({letter}) after the last step ({len} steps): {end}");
    }
    let st = &w.steps[t];
    let d = &st.decision;
    let made = match (d.replan, w.plan_at(t).and_then(|i| w.plans.get(i))) {
        (Some(r), _) => format!(
            "plan {} made now ({})",
            d.plans_so_far,
            step_chart::replan_name(r)
        ),
        (None, Some(p)) => format!(
            "plan {} (made at step {}), at its state {}",
            d.plans_so_far, p.step, d.index
        ),
        (None, None) => "no plan".into(),
    };
    let gate = match (&d.check, w.gate()) {
        (Some(p), Some((eps, _))) => format!(
            "; gate: total {:.3}, epistemic {:.3} vs epsilon {eps}",
            p.entropy,
            p.epistemic()
        ),
        (Some(p), None) => format!(
            "; ensemble: total {:.3}, epistemic {:.3}",
            p.entropy,
            p.epistemic()
        ),
        _ => String::new(),
    };
    let action = w.view.actions.get(d.action).copied().unwrap_or("?");
    let speed = st.vehicles.first().map_or(0.0, |e| e.speed);
    format!("({letter}) step {t}: {made}; action {action}; speed {speed:.1} m/s{gate}")
}

/// "the ego ran into the back of #12 (5.1 m ahead, 0.3 m to the right)" and the like.
pub fn crash_words(c: &Crash) -> String {
    let Some(j) = c.other else {
        return "the ego crashed (no other vehicle crashed with it)".into();
    };
    let [dx, dy] = c.offset;
    let what = if dy.abs() >= 0.75 * crate::sim::vehicle::WIDTH
        && dx.abs() < crate::sim::vehicle::LENGTH
    {
        format!("the ego and #{j} collided side by side")
    } else if dx > 0.0 {
        format!("the ego ran into the back of #{j}")
    } else {
        format!("#{j} ran into the back of the ego")
    };
    let side = if dy < 0.0 { "left" } else { "right" };
    let along = if dx >= 0.0 { "ahead" } else { "behind" };
    format!(
        "{what} ({:.1} m {along}, {:.1} m to the {side})",
        dx.abs(),
        dy.abs()
    )
}

/// A file name for the planner label: `adaptive(eps=0.1)` -> `adaptive-eps-0.1`.
pub fn slug(label: &str) -> String {
    let mut out = String::new();
    for c in label.chars() {
        if c.is_ascii_alphanumeric() || c == '.' {
            out.push(c);
        } else if !out.ends_with('-') {
            out.push('-');
        }
    }
    out.trim_matches('-').to_string()
}

/// Writes `<dir>/<stem>.svg`, the PNG beside it and, with `animate`, `<stem>.html` (a frame
/// per step and a slider); returns the paths written.
pub fn write(
    w: &Watched,
    panels: usize,
    animate: bool,
    dir: &Path,
    stem: &str,
) -> Result<Vec<PathBuf>> {
    if panels == 0 {
        bail!("--panels: must be at least 1");
    }
    let doc = svg(w, &panel_steps(w.steps.len(), panels));
    let svg_path = dir.join(format!("{stem}.svg"));
    crate::util::fsx::write_atomic(&svg_path, doc.as_bytes())?;
    let png = super::plot::png(&doc)
        .map_err(|e| anyhow::anyhow!("rasterising {}: {e}", svg_path.display()))?;
    let png_path = svg_path.with_extension("png");
    crate::util::fsx::write_atomic(&png_path, &png)?;
    let mut out = vec![svg_path, png_path];
    if animate {
        let html_path = dir.join(format!("{stem}.html"));
        crate::util::fsx::write_atomic(&html_path, super::episode_html::html(w).as_bytes())?;
        out.push(html_path);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::watch::stand_in::{self, planned_world};
    use crate::plan::planner::PlannerKind;

    /// The values of attribute `name` on every element of `class` in an SVG.
    fn attrs<'a>(svg: &'a str, class: &str, name: &str) -> Vec<&'a str> {
        let key = format!(r#"{name}=""#);
        svg.split(&format!(r#"class="{class}""#))
            .skip(1)
            .filter_map(|rest| {
                let tag = &rest[..rest.find('>')?];
                let v = &tag[tag.find(&key)? + key.len()..];
                Some(&v[..v.find('"')?])
            })
            .collect()
    }

    #[test]
    fn the_strip_draws_every_plan_and_every_step() {
        for kind in [
            stand_in::adaptive(),
            PlannerKind::Continuous,
            PlannerKind::NoReplan,
        ] {
            let (w, _) = stand_in::watched(kind, 3);
            let doc = svg(&w, &panel_steps(w.steps.len(), 4));
            let len = w.steps.len();
            assert_eq!(
                doc.matches(r#"class="replan""#).count() as u64,
                w.record.plans
            );
            assert_eq!(doc.matches(r#"class="action""#).count(), len);
            assert_eq!(attrs(&doc, "panel", "data-step"), ["0", "4", "8", "12"]);
            // Each panel marks where every plan was made (the stand-in ego stands still, so
            // all marks fall in view).
            let at = doc.matches(r#"class="replan-at""#).count() as u64;
            assert_eq!(at, 4 * w.record.plans, "{}", kind.label());
            // The gate's line exists only where the ensemble was asked.
            let checks = w
                .steps
                .iter()
                .filter(|s| s.decision.check.is_some())
                .count();
            assert_eq!(doc.matches(r#"class="u-total-point""#).count(), checks);
            assert_eq!(doc.contains(r#"class="epsilon""#), w.gate().is_some());
            assert!(crate::report::plot::png(&doc).is_ok());
        }
    }

    #[test]
    fn the_plan_overlay_is_the_plans_world_path() {
        let (w, _) = stand_in::watched(stand_in::adaptive(), 1);
        let doc = svg(&w, &panel_steps(w.steps.len(), 3));
        let x0 = attrs(&doc, "panel", "data-x0");
        let top = attrs(&doc, "panel", "data-top");
        let lines = attrs(&doc, "plan", "points");
        assert_eq!(lines.len(), 3);
        for ((x0, top), pts) in x0.iter().zip(&top).zip(&lines) {
            let view = View {
                x0: x0.parse().unwrap(),
                top: top.parse().unwrap(),
                scale: SCALE,
            };
            let drawn: Vec<[f64; 2]> = pts
                .split(' ')
                .map(|p| {
                    let (x, y) = p.split_once(',').unwrap();
                    let (x, y): (f64, f64) = (x.parse().unwrap(), y.parse().unwrap());
                    [view.world_x(x), view.world_y(y)]
                })
                .collect();
            assert_eq!(drawn.len(), stand_in::H);
            for (j, q) in drawn.iter().enumerate() {
                let want = planned_world(j);
                // Two decimals of a pixel at 4 px/m.
                assert!(
                    (q[0] - want[0]).abs() < 0.01 && (q[1] - want[1]).abs() < 0.01,
                    "state {j}: drawn {q:?}, planned {want:?}"
                );
            }
        }
    }

    #[test]
    fn a_crash_names_the_vehicle_hit() {
        use crate::sim::vehicle::{Driver, Vehicle};
        let (mut w, _) = stand_in::watched(stand_in::adaptive(), 0);
        let idm = Driver::Idm {
            timer: 0.0,
            delta: 4.0,
            enable_lane_change: true,
        };
        let car = |x, y, crashed| Vehicle {
            crashed,
            ..Vehicle::new(4, x, y, 0.0, 20.0, idm.clone())
        };
        // An old wreck far behind, and the car just ahead that the ego hits in the last step.
        let len = w.steps.len();
        w.steps[len - 1]
            .vehicles
            .extend([car(10.0, 0.0, true), car(56.0, 4.0, false)]);
        let mut ego = w.steps[len - 1].vehicles[0].clone();
        ego.crashed = true;
        w.last = vec![ego, car(10.0, 0.0, true), car(55.5, 4.2, true)];
        let c = w.crash().unwrap();
        assert_eq!((c.step, c.other), (len - 1, Some(2)));
        let words = crash_words(&c);
        assert_eq!(
            words,
            "the ego ran into the back of #2 (5.5 m ahead, 0.2 m to the right)"
        );
        let doc = svg(&w, &[len - 1, len]);
        assert!(doc.contains(&words));
        // Rings around the ego and #2 in the end panel only.
        assert_eq!(doc.matches(r#"class="crash""#).count(), 2);
        assert!(doc.contains(">#2</text>"));
    }

    #[test]
    fn files_are_named_after_the_planner() {
        assert_eq!(slug("adaptive(eps=0.1)"), "adaptive-eps-0.1");
        assert_eq!(slug("fixed(k=4)"), "fixed-k-4");
        assert_eq!(panel_steps(10, 3), [0, 5, 10]);
        assert_eq!(panel_steps(2, 6), [0, 1, 2]);
        let (w, _) = stand_in::watched(PlannerKind::Continuous, 0);
        let dir = tempfile::tempdir().unwrap();
        let files = write(&w, 2, true, dir.path(), "continuous-episode-0").unwrap();
        assert_eq!(files[2], dir.path().join("continuous-episode-0.html"));
        assert_eq!(files[0], dir.path().join("continuous-episode-0.svg"));
        let png = std::fs::read(&files[1]).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        assert!(write(&w, 0, false, dir.path(), "x").is_err());
    }
}
