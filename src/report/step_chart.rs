//! The per-step chart under an episode strip: the gate's total and epistemic uncertainty
//! against epsilon, the action taken, and the steps where a plan was made.

use crate::eval::watch::Watched;
use crate::plan::decision::Replan;
use crate::plan::gate::{Prediction, Uncertainty};
use crate::sim::render::xml_escape;
use std::fmt::Write;

/// Pixels left of the plot for the row labels, and right of it.
pub const LEFT: f64 = 78.0;
const RIGHT: f64 = 12.0;
const PLOT_H: f64 = 110.0;
const ROW_H: f64 = 16.0;
/// Total height: plot, action and plan rows, axis, two legend lines.
pub const HEIGHT: f64 = 14.0 + PLOT_H + 6.0 + 2.0 * (ROW_H + 4.0) + 20.0 + 36.0;

pub const ACTION_COLORS: [&str; 5] = ["#1f77b4", "#bbbbbb", "#2ca02c", "#ff7f0e", "#9467bd"];
const TOTAL: &str = "#d62728";
const EPISTEMIC: &str = "#6a3d9a";

pub fn replan_color(r: Replan) -> &'static str {
    match r {
        Replan::Start => "#333333",
        Replan::Exhausted => "#17becf",
        Replan::Clock => "#8c564b",
        Replan::EveryStep => "#7f7f7f",
        Replan::Gate => "#e31a1c",
    }
}

pub fn replan_name(r: Replan) -> &'static str {
    match r {
        Replan::Start => "start",
        Replan::Exhausted => "plan used up",
        Replan::Clock => "clock",
        Replan::EveryStep => "every step",
        Replan::Gate => "gate",
    }
}

/// One letter for an action name: LANE_LEFT -> L, FASTER -> F.
pub fn action_letter(name: &str) -> &str {
    let n = name.strip_prefix("LANE_").unwrap_or(name);
    n.get(..1).unwrap_or("?")
}

/// Step t's column: its centre in pixels, for a chart `width` wide over `len` steps.
pub fn step_x(t: f64, len: usize, width: f64) -> f64 {
    LEFT + (t + 0.5) * (width - LEFT - RIGHT) / len.max(1) as f64
}

/// Draws the chart at pixel row `top`; `marks` are (step, letter) of the panels above, drawn
/// as dotted lines so a panel can be found on the time axis.
pub fn draw(s: &mut String, w: &Watched, top: f64, width: f64, marks: &[(usize, char)]) {
    let checks: Vec<Option<&Prediction>> =
        w.steps.iter().map(|s| s.decision.check.as_ref()).collect();
    let gate = w.gate();
    let f = Frame::new(w, &checks, gate, top, width);
    draw_plot_frame(s, &f, gate, top);
    draw_panel_marks(s, &f, marks);
    draw_uncertainty_series(s, &f, &checks);
    draw_fresh_plan_rings(s, &f, w);
    let plans_top = draw_action_and_plan_rows(s, &f, w);
    let axis_y = draw_step_axis(s, &f, plans_top);
    legend(s, w, axis_y + 16.0);
    s.push_str("</g>\n");
}

/// The plot's geometry: step columns along x, uncertainty (nats) up to `top_value` along y.
struct Frame {
    len: usize,
    width: f64,
    /// One step's column width in pixels.
    col: f64,
    plot_top: f64,
    top_value: f64,
}

impl Frame {
    /// Scales y to the largest finite uncertainty or epsilon shown (at least 0.05), plus 15 %.
    fn new(
        w: &Watched,
        checks: &[Option<&Prediction>],
        gate: Option<(f32, Uncertainty)>,
        top: f64,
        width: f64,
    ) -> Frame {
        let len = w.steps.len();
        let top_value = checks
            .iter()
            .flatten()
            .map(|p| p.entropy)
            .chain(w.steps.iter().map(|s| s.decision.executed.entropy))
            .chain(gate.map(|g| g.0))
            .filter(|v| v.is_finite())
            .fold(0.05f32, f32::max) as f64
            * 1.15;
        Frame {
            len,
            width,
            col: (width - LEFT - RIGHT) / len.max(1) as f64,
            plot_top: top + 14.0,
            top_value,
        }
    }

    /// Step t's column centre in pixels.
    fn x(&self, t: usize) -> f64 {
        step_x(t as f64, self.len, self.width)
    }

    /// Uncertainty v's pixel row, clamped to the plot.
    fn y(&self, v: f32) -> f64 {
        self.plot_top + PLOT_H * (1.0 - (f64::from(v) / self.top_value).clamp(0.0, 1.0))
    }
}

/// The plot's box, its title (what the gate thresholds, if anything), y ticks and epsilon line.
fn draw_plot_frame(s: &mut String, f: &Frame, gate: Option<(f32, Uncertainty)>, top: f64) {
    let (width, plot_top, top_value) = (f.width, f.plot_top, f.top_value);
    let _ = writeln!(
        s,
        r##"<g class="chart"><rect x="{LEFT}" y="{plot_top}" width="{}" height="{PLOT_H}" fill="white" stroke="#999"/>"##,
        width - LEFT - RIGHT
    );
    let title = match gate {
        Some((_, u)) => format!(
            "gate uncertainty per step (nats); the planner replans when the {} reaches epsilon",
            match u {
                Uncertainty::Total => "total",
                Uncertainty::Epistemic => "epistemic part",
            }
        ),
        None => "gate uncertainty per step (nats); this planner does not threshold it".into(),
    };
    let _ = writeln!(s, r#"<text x="{LEFT}" y="{}">{title}</text>"#, top + 10.0);
    for v in [0.0, top_value / 2.0, top_value / 1.15] {
        let _ = writeln!(
            s,
            r#"<text x="{}" y="{}" text-anchor="end" font-size="10">{v:.2}</text>"#,
            LEFT - 4.0,
            f.y(v as f32) + 3.0
        );
    }
    if let Some((eps, _)) = gate.filter(|g| g.0 >= 0.0) {
        let _ = writeln!(
            s,
            r#"<line class="epsilon" x1="{LEFT}" y1="{y}" x2="{}" y2="{y}" stroke="{TOTAL}" stroke-dasharray="6,4"/><text x="{}" y="{}" text-anchor="end" fill="{TOTAL}" font-size="10">epsilon = {eps}</text>"#,
            width - RIGHT,
            width - RIGHT - 4.0,
            f.y(eps) - 3.0,
            y = f.y(eps)
        );
    }
}

/// Dotted lines at the steps of the panels above, each labelled with its panel's letter.
fn draw_panel_marks(s: &mut String, f: &Frame, marks: &[(usize, char)]) {
    let plot_top = f.plot_top;
    for &(t, letter) in marks {
        let px = step_x(t as f64 - 0.5, f.len, f.width).clamp(LEFT, f.width - RIGHT);
        let _ = writeln!(
            s,
            r##"<line x1="{px}" y1="{plot_top}" x2="{px}" y2="{}" stroke="#555" stroke-dasharray="1,3"/><text x="{px}" y="{}" text-anchor="middle" font-size="10">{letter}</text>"##,
            plot_top + PLOT_H + 2.0 * (ROW_H + 4.0) + 6.0,
            plot_top + 10.0
        );
    }
}

/// A line per uncertainty through consecutive checked steps, broken where none was made, and
/// a dot at every checked step.
fn draw_uncertainty_series(s: &mut String, f: &Frame, checks: &[Option<&Prediction>]) {
    type Of = fn(&Prediction) -> f32;
    let series: [(&str, &str, Of); 2] = [
        ("u-total", TOTAL, |p| p.entropy),
        ("u-epistemic", EPISTEMIC, Prediction::epistemic),
    ];
    for (class, color, of) in series {
        let mut segment: Vec<String> = Vec::new();
        for (t, p) in checks.iter().chain([&None]).enumerate() {
            match p {
                Some(p) => segment.push(format!("{:.1},{:.1}", f.x(t), f.y(of(p)))),
                None => {
                    if segment.len() > 1 {
                        let _ = writeln!(
                            s,
                            r#"<polyline class="{class}" points="{}" fill="none" stroke="{color}" stroke-width="1.5"/>"#,
                            segment.join(" ")
                        );
                    }
                    segment.clear();
                }
            }
        }
        for (t, p) in checks.iter().enumerate() {
            if let Some(p) = p {
                let _ = writeln!(
                    s,
                    r#"<circle class="{class}-point" cx="{:.1}" cy="{:.1}" r="2" fill="{color}"/>"#,
                    f.x(t),
                    f.y(of(p))
                );
            }
        }
    }
}

/// A ring at what the ensemble thought of a fresh plan's first action (executed unchecked).
fn draw_fresh_plan_rings(s: &mut String, f: &Frame, w: &Watched) {
    for (t, st) in w.steps.iter().enumerate() {
        if st.decision.replan.is_some() {
            let _ = writeln!(
                s,
                r##"<circle class="u-fresh" cx="{:.1}" cy="{:.1}" r="3" fill="none" stroke="#555"/>"##,
                f.x(t),
                f.y(st.decision.executed.entropy)
            );
        }
    }
}

/// The rows under the plot: each step's action as a coloured cell (lettered where wide
/// enough), and a dot where a plan was made; returns the plan row's top.
fn draw_action_and_plan_rows(s: &mut String, f: &Frame, w: &Watched) -> f64 {
    let col = f.col;
    let actions_top = f.plot_top + PLOT_H + 6.0;
    let plans_top = actions_top + ROW_H + 4.0;
    for (row_top, label) in [(actions_top, "action"), (plans_top, "plan made")] {
        let _ = writeln!(
            s,
            r#"<text x="{}" y="{}" text-anchor="end" font-size="10">{label}</text>"#,
            LEFT - 4.0,
            row_top + ROW_H - 4.0
        );
    }
    let names = &w.view.actions;
    for (t, st) in w.steps.iter().enumerate() {
        let a = st.decision.action;
        let name = names.get(a).copied().unwrap_or("?");
        let left = f.x(t) - col / 2.0;
        let _ = write!(
            s,
            r#"<rect class="action" x="{left:.1}" y="{actions_top}" width="{:.1}" height="{ROW_H}" fill="{}"><title>step {t}: {name}</title></rect>"#,
            (col - 1.0).max(0.5),
            ACTION_COLORS[a % ACTION_COLORS.len()]
        );
        if col >= 7.0 {
            let _ = write!(
                s,
                r#"<text x="{:.1}" y="{}" text-anchor="middle" font-size="9">{}</text>"#,
                f.x(t),
                actions_top + ROW_H - 4.0,
                action_letter(name)
            );
        }
        s.push('\n');
        if let Some(r) = st.decision.replan {
            let _ = writeln!(
                s,
                r#"<circle class="replan" cx="{:.1}" cy="{}" r="{:.1}" fill="{}"><title>step {t}: plan {} ({})</title></circle>"#,
                f.x(t),
                plans_top + ROW_H / 2.0,
                (col / 2.0 - 0.5).clamp(1.0, 5.0),
                replan_color(r),
                st.decision.plans_so_far,
                replan_name(r)
            );
        }
    }
    plans_top
}

/// Step numbers at a round interval (at most about 12 labels) under the rows; returns their
/// baseline's pixel row.
fn draw_step_axis(s: &mut String, f: &Frame, plans_top: f64) -> f64 {
    let len = f.len;
    let axis_y = plans_top + ROW_H + 14.0;
    let every = [1, 2, 5, 10, 20, 50, 100, 200, 500]
        .into_iter()
        .find(|&e| (len / e) <= 12)
        .unwrap_or(1000);
    for t in (0..=len).step_by(every) {
        let _ = writeln!(
            s,
            r#"<text x="{:.1}" y="{axis_y}" text-anchor="middle" font-size="10">{t}</text>"#,
            step_x(t as f64 - 0.5, len, f.width)
        );
    }
    let _ = writeln!(
        s,
        r#"<text x="{}" y="{axis_y}" text-anchor="end" font-size="10">step</text>"#,
        LEFT - 4.0
    );
    axis_y
}

/// Two legend lines: the chart's marks, then the action and replan colours.
fn legend(s: &mut String, w: &Watched, y: f64) {
    let mut x = LEFT;
    for (color, text) in [
        (TOTAL, "total uncertainty (entropy of the mean)"),
        (EPISTEMIC, "epistemic (total - mean member entropy)"),
        ("none", "fresh plan's first action"),
    ] {
        legend_item(s, &mut x, y, color, text);
    }
    x = LEFT;
    for (a, name) in w.view.actions.iter().enumerate() {
        legend_item(
            s,
            &mut x,
            y + 16.0,
            ACTION_COLORS[a % ACTION_COLORS.len()],
            name,
        );
    }
    for r in [
        Replan::Start,
        Replan::Exhausted,
        Replan::Gate,
        Replan::Clock,
        Replan::EveryStep,
    ] {
        if w.steps.iter().any(|st| st.decision.replan == Some(r)) {
            let text = format!("plan: {}", replan_name(r));
            legend_item(s, &mut x, y + 16.0, replan_color(r), &text);
        }
    }
}

/// A swatch (a ring for "none") and its text at (x, y); moves x past them.
fn legend_item(s: &mut String, x: &mut f64, y: f64, color: &str, text: &str) {
    let swatch = if color == "none" {
        format!(
            r##"<circle cx="{:.1}" cy="{:.1}" r="3" fill="none" stroke="#555"/>"##,
            *x + 4.0,
            y - 4.0
        )
    } else {
        format!(
            r#"<rect x="{:.1}" y="{:.1}" width="10" height="8" fill="{color}"/>"#,
            *x,
            y - 8.0
        )
    };
    let _ = writeln!(
        s,
        r#"{swatch}<text x="{:.1}" y="{y}" font-size="10">{}</text>"#,
        *x + 14.0,
        xml_escape(text)
    );
    *x += 14.0 + 5.6 * text.len() as f64 + 12.0;
}
