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

/// Where a panel's road lies in the picture: world x `x0` at pixel 0, lane 0's left edge at
/// pixel row `top`, `scale` pixels per metre.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    pub x0: f64,
    pub top: f64,
    pub scale: f64,
}

impl View {
    pub fn px(&self, x: f64) -> f64 {
        (x - self.x0) * self.scale
    }

    pub fn py(&self, y: f64) -> f64 {
        // Lane 0's left edge (y = -LANE_WIDTH / 2) at the panel's top.
        self.top + (y + LANE_WIDTH / 2.0) * self.scale
    }

    /// World x at pixel column `px` (the inverse of `px`).
    pub fn world_x(&self, px: f64) -> f64 {
        self.x0 + px / self.scale
    }

    /// World y at pixel row `py` (the inverse of `py`).
    pub fn world_y(&self, py: f64) -> f64 {
        (py - self.top) / self.scale - LANE_WIDTH / 2.0
    }
}

/// The road of `lanes` lanes, `width` pixels wide: asphalt, solid edges, dashed lane lines.
pub fn draw_road(s: &mut String, v: &View, width: f64, lanes: usize) {
    let road_h = LANE_WIDTH * lanes as f64 * v.scale;
    let _ = writeln!(
        s,
        r#"<rect x="0" y="{}" width="{width}" height="{road_h}" fill="dimgray"/>"#,
        v.top
    );
    for l in 0..=lanes {
        let y = v.top + l as f64 * LANE_WIDTH * v.scale;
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
}

/// Every vehicle within `width` pixels as its rotated rectangle: the ego (index 0) blue,
/// crashed vehicles red, the others gold.
pub fn draw_vehicles(s: &mut String, v: &View, width: f64, vehicles: &[Vehicle]) {
    let margin = 5.0 * v.scale;
    for (i, veh) in vehicles.iter().enumerate() {
        let px = v.px(veh.x);
        if px < -margin || px > width + margin {
            continue;
        }
        let fill = match (i, veh.crashed) {
            (_, true) => "crimson",
            (0, false) => "dodgerblue",
            _ => "gold",
        };
        let pts: Vec<String> = veh.polygon()[..4]
            .iter()
            .map(|p| format!("{:.1},{:.1}", v.px(p[0]), v.py(p[1])))
            .collect();
        let class = if i == 0 { "ego" } else { "vehicle" };
        let _ = writeln!(
            s,
            r#"<polygon class="{class}" points="{}" fill="{fill}" stroke="black"/>"#,
            pts.join(" ")
        );
    }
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
        let view = View {
            x0: f.vehicles.first().map_or(0.0, |e| e.x) - BEHIND,
            top: k as f64 * panel_h + MARGIN * SCALE,
            scale: SCALE,
        };
        s.push_str(r#"<g class="frame">"#);
        draw_road(&mut s, &view, width, lanes);
        draw_vehicles(&mut s, &view, width, &f.vehicles);
        let _ = writeln!(
            s,
            r#"<text x="4" y="{}" fill="black">{}</text></g>"#,
            view.top - 3.0,
            xml_escape(&f.caption)
        );
    }
    s.push_str("</svg>\n");
    s
}

/// Text safe inside an SVG element or attribute value.
pub fn xml_escape(t: &str) -> String {
    t.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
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
