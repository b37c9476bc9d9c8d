//! The episode strip's animated form: one self-contained HTML page with a road panel per step
//! (the state after the last step included), a slider over them, and the per-step chart with
//! a cursor on the step shown. No scripts or styles from elsewhere.

use super::episode_strip::{WIDTH, panel, panel_height};
use super::step_chart;
use crate::eval::watch::Watched;
use crate::sim::render::xml_escape;
use std::fmt::Write;

pub fn html(w: &Watched) -> String {
    let len = w.steps.len();
    let ph = panel_height(w.view.lanes);
    let title = format!("{} — evaluation episode {}", w.kind.label(), w.record.index);
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{t}</title>
<style>body{{font-family:sans-serif;margin:12px}} .f{{display:none}} .f.on{{display:block}}</style>
</head><body>
<h3>{t}</h3>
<p><button id="play">play</button> <input id="t" type="range" min="0" max="{len}" value="0" style="width:{w}px"> <span id="label"></span></p>"#,
        t = xml_escape(&title),
        w = WIDTH as u32 - 120
    );
    for t in 0..=len {
        let _ = writeln!(
            s,
            r#"<svg class="f" xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{ph}" font-family="sans-serif" font-size="11">"#
        );
        panel(&mut s, w, t, 0.0, '>');
        s.push_str("</svg>\n");
    }
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{}" font-family="sans-serif" font-size="11">"#,
        step_chart::HEIGHT
    );
    step_chart::draw(&mut s, w, 0.0, WIDTH, &[]);
    // The cursor sits on the left edge of the shown step's column (after the end: the right).
    let edges: Vec<String> = (0..=len)
        .map(|t| format!("{:.1}", step_chart::step_x(t as f64 - 0.5, len, WIDTH)))
        .collect();
    let _ = writeln!(
        s,
        r#"<line id="cursor" x1="0" y1="0" x2="0" y2="{}" stroke="black" stroke-width="2"/></svg>
<script>
const xs = [{}];
const frames = document.querySelectorAll('.f');
const slider = document.getElementById('t');
const label = document.getElementById('label');
const cursor = document.getElementById('cursor');
function show(t) {{
  frames.forEach((f, i) => f.classList.toggle('on', i === t));
  cursor.setAttribute('x1', xs[t]); cursor.setAttribute('x2', xs[t]);
  label.textContent = t < {len} ? 'step ' + t : 'after the last step';
}}
slider.oninput = () => show(+slider.value);
let timer = null;
document.getElementById('play').onclick = () => {{
  if (timer) {{ clearInterval(timer); timer = null; return; }}
  timer = setInterval(() => {{
    const t = (+slider.value + 1) % ({len} + 1);
    slider.value = t; show(t);
  }}, 500);
}};
show(0);
</script></body></html>"#,
        step_chart::HEIGHT - 40.0,
        edges.join(",")
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::watch::stand_in;

    #[test]
    fn one_frame_per_step_and_the_chart_once() {
        let (w, _) = stand_in::watched(stand_in::adaptive(), 2);
        let page = html(&w);
        let len = w.steps.len();
        assert_eq!(page.matches(r#"<svg class="f""#).count(), len + 1);
        let steps: Vec<String> = (0..=len).map(|t| format!(r#"data-step="{t}""#)).collect();
        assert!(steps.iter().all(|s| page.matches(s.as_str()).count() == 1));
        assert_eq!(
            page.matches(r#"class="replan""#).count() as u64,
            w.record.plans
        );
        assert!(page.contains(&format!(r#"max="{len}""#)));
        assert!(
            !page.contains("src=") && !page.contains("href="),
            "self-contained"
        );
    }
}
