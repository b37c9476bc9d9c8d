//! A picture of an episode: an SVG time strip, one panel per chosen step, each a window of road
//! around the ego with the lanes, every vehicle as its rotated rectangle, the ego in blue and
//! crashed vehicles in red.

use super::road::LANE_WIDTH;
use super::vehicle::Vehicle;
use std::fmt::Write;

/// Metres of road shown behind and ahead of the ego in each panel.
const BEHIND: f64 = 40.0;
const AHEAD: f64 = 160.0;
/// Pixels per metre.
const SCALE: f64 = 5.0;
const MARGIN: f64 = 4.0;

/// One panel: the caption and the vehicles at that moment (ego = index 0).
pub struct Frame {
    pub caption: String,
    pub vehicles: Vec<Vehicle>,
}

/// The SVG document for `frames` on a road of `lanes` lanes.
pub fn svg(frames: &[Frame], lanes: usize) -> String {
    let road_h = LANE_WIDTH * lanes as f64 * SCALE;
    let panel_h = road_h + 2.0 * MARGIN * SCALE;
    let width = (BEHIND + AHEAD) * SCALE;
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{h}" viewBox="0 0 {width} {h}" font-family="sans-serif" font-size="11">"#,
        h = panel_h * frames.len() as f64
    );
    for (k, f) in frames.iter().enumerate() {
        let top = k as f64 * panel_h + MARGIN * SCALE;
        let x0 = f.vehicles.first().map_or(0.0, |e| e.x) - BEHIND;
        let _ = writeln!(
            s,
            r#"<g class="frame"><rect x="0" y="{top}" width="{width}" height="{road_h}" fill="dimgray"/>"#
        );
        for l in 0..=lanes {
            let y = top + l as f64 * LANE_WIDTH * SCALE;
            let dash = if l == 0 || l == lanes {
                ""
            } else {
                r#" stroke-dasharray="15,15""#
            };
            let _ = writeln!(
                s,
                r#"<line x1="0" y1="{y}" x2="{width}" y2="{y}" stroke="white"{dash}/>"#
            );
        }
        for (i, v) in f.vehicles.iter().enumerate() {
            if v.x < x0 - 5.0 || v.x > x0 + BEHIND + AHEAD + 5.0 {
                continue;
            }
            let fill = match (i, v.crashed) {
                (_, true) => "crimson",
                (0, false) => "dodgerblue",
                _ => "gold",
            };
            let pts: Vec<String> = v.polygon()[..4]
                .iter()
                .map(|p| {
                    let px = (p[0] - x0) * SCALE;
                    // Lane 0's left edge (y = -2) at the panel's top.
                    let py = top + (p[1] + LANE_WIDTH / 2.0) * SCALE;
                    format!("{px:.1},{py:.1}")
                })
                .collect();
            let class = if i == 0 { "ego" } else { "vehicle" };
            let _ = writeln!(
                s,
                r#"<polygon class="{class}" points="{}" fill="{fill}" stroke="black"/>"#,
                pts.join(" ")
            );
        }
        let _ = writeln!(
            s,
            r#"<text x="4" y="{}" fill="black">{}</text></g>"#,
            top - 3.0,
            xml_escape(&f.caption)
        );
    }
    s.push_str("</svg>\n");
    s
}

fn xml_escape(t: &str) -> String {
    t.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn panels_hold_the_vehicles_in_view_with_the_ego_marked() {
        let mut ego = Vehicle::test_at(100.0, 4.0);
        ego.driver = super::super::vehicle::Driver::Mdp { speed_index: 1 };
        let mut crashed = Vehicle::test_at(150.0, 8.0);
        crashed.crashed = true;
        let far = Vehicle::test_at(900.0, 0.0);
        let frames = [
            Frame {
                caption: "t=0 <start>".into(),
                vehicles: vec![ego.clone(), crashed, far],
            },
            Frame {
                caption: "t=1".into(),
                vehicles: vec![ego],
            },
        ];
        let s = svg(&frames, 4);
        assert!(s.starts_with("<svg") && s.ends_with("</svg>\n"));
        assert_eq!(s.matches(r#"<g class="frame">"#).count(), 2);
        assert_eq!(s.matches(r#"class="ego""#).count(), 2);
        assert_eq!(
            s.matches("<polygon").count(),
            3,
            "the far vehicle is out of view"
        );
        assert_eq!(s.matches("crimson").count(), 1);
        assert!(s.contains("t=0 &lt;start&gt;"));
    }
}
