//! Plots written with plotters as SVG (line charts for curves and sweeps, bar charts, scatter
//! plots), each rasterised to a PNG beside it with resvg (text in the system's fonts; where
//! the machine has none the PNG has the marks without the labels, the SVG has everything).

use anyhow::{Result, anyhow};
use plotters::prelude::*;
use std::path::Path;

/// One named series of (x, y) points, with a vertical whisker (lo, hi) per point where
/// `whiskers` is not empty (e.g. a percentile CI, which need not be symmetric).
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub whiskers: Vec<(f64, f64)>,
}

impl Series {
    pub fn new(name: &str, points: Vec<(f64, f64)>) -> Series {
        Series {
            name: name.into(),
            points,
            whiskers: Vec::new(),
        }
    }
}

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

fn range(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = v
        .filter(|x| x.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-9);
    (lo - pad, hi + pad)
}

fn err<E: std::fmt::Debug>(path: &Path) -> impl FnOnce(E) -> anyhow::Error + '_ {
    move |e| anyhow!("plot {}: {e:?}", path.display())
}

/// Lines with markers, one per series; `scatter` draws markers only.
pub fn lines(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    scatter: bool,
) -> Result<()> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (720, 450)).into_drawing_area();
        root.fill(&WHITE).map_err(err(path))?;
        let (x0, x1) = range(series.iter().flat_map(|s| s.points.iter().map(|p| p.0)));
        let (y0, y1) = range(series.iter().flat_map(|s| {
            let ends = s.whiskers.iter().flat_map(|w| [w.0, w.1]);
            s.points.iter().map(|p| p.1).chain(ends)
        }));
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(err(path))?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .draw()
            .map_err(err(path))?;
        for (i, s) in series.iter().enumerate() {
            let c = COLORS[i % COLORS.len()];
            let pts: Vec<(f64, f64)> = s
                .points
                .iter()
                .copied()
                .filter(|p| p.0.is_finite() && p.1.is_finite())
                .collect();
            if !scatter {
                chart
                    .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))
                    .map_err(err(path))?
                    .label(s.name.as_str())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2))
                    });
            }
            // Whiskers: a vertical segment per point whose ends are finite.
            let whiskers = s
                .points
                .iter()
                .zip(&s.whiskers)
                .filter(|(p, w)| [p.0, w.0, w.1].iter().all(|v| v.is_finite()))
                .map(|(p, w)| PathElement::new(vec![(p.0, w.0), (p.0, w.1)], c.stroke_width(1)));
            chart.draw_series(whiskers).map_err(err(path))?;
            let marks = chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 4, c.filled())))
                .map_err(err(path))?;
            if scatter {
                marks
                    .label(s.name.as_str())
                    .legend(move |(x, y)| Circle::new((x + 8, y), 4, c.filled()));
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(err(path))?;
        root.present().map_err(err(path))?;
    }
    save(path, &svg)
}

/// One bar: its name (drawn under it), value, and the whisker's ends (e.g. a percentile CI,
/// which need not be symmetric).
pub struct Bar {
    pub name: String,
    pub value: f64,
    pub lo: f64,
    pub hi: f64,
}

/// Vertical bars with error whiskers, each named on the x axis.
pub fn bars(path: &Path, title: &str, y_label: &str, bars: &[Bar]) -> Result<()> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (720, 450)).into_drawing_area();
        root.fill(&WHITE).map_err(err(path))?;
        let top = bars
            .iter()
            .map(|b| b.hi.max(b.value))
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::max)
            .max(1e-9)
            * 1.1;
        let n = bars.len() as i32;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d((0..n).into_segmented(), 0f64..top)
            .map_err(err(path))?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(bars.len().max(1))
            .x_label_formatter(&|x| match x {
                SegmentValue::CenterOf(i) => usize::try_from(*i)
                    .ok()
                    .and_then(|i| bars.get(i))
                    .map_or(String::new(), |b| b.name.clone()),
                _ => String::new(),
            })
            .y_desc(y_label)
            .draw()
            .map_err(err(path))?;
        for (i, b) in bars.iter().enumerate() {
            let c = COLORS[i % COLORS.len()];
            let i = i as i32;
            chart
                .draw_series(
                    Histogram::vertical(&chart)
                        .margin(20)
                        .style(c.filled())
                        .data([(i, b.value)]),
                )
                .map_err(err(path))?;
            chart
                .draw_series([PathElement::new(
                    vec![
                        (SegmentValue::CenterOf(i), b.lo),
                        (SegmentValue::CenterOf(i), b.hi),
                    ],
                    BLACK.stroke_width(2),
                )])
                .map_err(err(path))?;
        }
        root.present().map_err(err(path))?;
    }
    save(path, &svg)
}

/// The system fonts, loaded once per process.
fn fonts() -> std::sync::Arc<resvg::usvg::fontdb::Database> {
    static DB: std::sync::OnceLock<std::sync::Arc<resvg::usvg::fontdb::Database>> =
        std::sync::OnceLock::new();
    DB.get_or_init(|| {
        let mut db = resvg::usvg::fontdb::Database::new();
        db.load_system_fonts();
        // plotters writes font-family="sans-serif", which fontdb maps to Arial; point it at a
        // face this machine has (DejaVu Sans where setup.sh installed it).
        let names: Vec<String> = db
            .faces()
            .filter_map(|f| Some(f.families.first()?.0.clone()))
            .collect();
        let pick = names
            .iter()
            .find(|n| *n == "DejaVu Sans")
            .or_else(|| names.iter().find(|n| n.contains("Sans")))
            .or(names.first());
        if let Some(name) = pick.cloned() {
            db.set_sans_serif_family(name);
        }
        std::sync::Arc::new(db)
    })
    .clone()
}

/// Rasterises an SVG document to PNG bytes at its own size.
pub fn png(svg: &str) -> Result<Vec<u8>> {
    let opt = resvg::usvg::Options {
        fontdb: fonts(),
        ..Default::default()
    };
    let tree = resvg::usvg::Tree::from_str(svg, &opt).map_err(|e| anyhow!("svg: {e}"))?;
    let size = tree.size().to_int_size();
    let mut pixmap = resvg::tiny_skia::Pixmap::new(size.width(), size.height())
        .ok_or_else(|| anyhow!("svg of size {size:?} has no pixels"))?;
    pixmap.fill(resvg::tiny_skia::Color::WHITE);
    resvg::render(
        &tree,
        resvg::tiny_skia::Transform::default(),
        &mut pixmap.as_mut(),
    );
    pixmap.encode_png().map_err(|e| anyhow!("png: {e}"))
}

/// Writes a PNG beside every SVG in `dir` (the report step of `adaplan run`, so a report's
/// PNGs follow its SVGs even when the stages that drew them were skipped). Returns how many.
pub fn rasterize_dir(dir: &Path) -> Result<usize> {
    let mut n = 0;
    let mut paths: Vec<_> = std::fs::read_dir(dir)?
        .filter_map(|e| Some(e.ok()?.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "svg"))
        .collect();
    paths.sort();
    for p in paths {
        let svg = std::fs::read_to_string(&p)?;
        let bytes = png(&svg).map_err(|e| anyhow!("plot {}: {e}", p.display()))?;
        crate::util::fsx::write_atomic(&p.with_extension("png"), &bytes)?;
        n += 1;
    }
    Ok(n)
}

/// Writes `path` (.svg) and the same plot as .png beside it.
fn save(path: &Path, svg: &str) -> Result<()> {
    crate::util::fsx::write_atomic(path, svg.as_bytes())?;
    let bytes = png(svg).map_err(|e| anyhow!("plot {}: {e}", path.display()))?;
    crate::util::fsx::write_atomic(&path.with_extension("png"), &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The contents of every `<text>` element of an SVG, trimmed.
    fn texts(svg: &str) -> Vec<String> {
        svg.split("<text")
            .skip(1)
            .filter_map(|t| {
                let body = &t[t.find('>')? + 1..];
                Some(body[..body.find("</text>")?].trim().to_string())
            })
            .collect()
    }

    #[test]
    fn writes_svg_files_with_the_labels() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("l.svg");
        let mut s = [Series::new(
            "adaptive",
            vec![(0.0, 1.0), (1.0, 2.0), (2.0, f64::NAN)],
        )];
        lines(&p, "title here", "epsilon", "length", &s, false).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(
            text.starts_with("<svg") && text.contains("title here") && text.contains("adaptive")
        );
        // One whisker per point with finite ends (the NaN point draws none), and the axis
        // reaches the whiskers' ends.
        let polylines = |t: &str| t.matches("<polyline").count();
        s[0].whiskers = vec![(0.5, 1.5), (1.2, 9.0), (0.0, 1.0)];
        lines(&p, "title here", "epsilon", "length", &s, false).unwrap();
        let with = std::fs::read_to_string(&p).unwrap();
        assert_eq!(polylines(&with), polylines(&text) + 2, "{with}");
        let top_tick = |t: &str| {
            t.split("</text>")
                .filter_map(|e| e.rsplit('>').next()?.trim().parse::<f64>().ok())
                .fold(f64::MIN, f64::max)
        };
        assert!(
            top_tick(&text) < 3.0 && top_tick(&with) >= 8.0,
            "y axis reaches 9"
        );
        let b = dir.path().join("b.svg");
        let bar = |name: &str, value, lo, hi| Bar {
            name: name.into(),
            value,
            lo,
            hi,
        };
        let names = ["continuous", "no-replan", "adaptive(eps=0.1)", "fixed(k=3)"];
        let data: Vec<Bar> = names
            .iter()
            .enumerate()
            .map(|(i, n)| bar(n, 3.0 + i as f64, 2.0 + i as f64, 3.5 + i as f64))
            .collect();
        bars(&b, "bars", "length", &data).unwrap();
        let text = std::fs::read_to_string(&b).unwrap();
        assert!(text.contains("<rect"));
        // every bar's name is drawn as a text element, once
        let drawn = texts(&text);
        for n in names {
            let k = drawn.iter().filter(|t| t.as_str() == n).count();
            assert_eq!(k, 1, "{n} drawn {k} times: {drawn:?}");
        }
        // each SVG has its PNG: the signature, the plot's size, and more than one colour
        for p in [&p, &b] {
            let bytes = std::fs::read(p.with_extension("png")).unwrap();
            assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
            let (w, h) = (
                u32::from_be_bytes(bytes[16..20].try_into().unwrap()),
                u32::from_be_bytes(bytes[20..24].try_into().unwrap()),
            );
            assert_eq!((w, h), (720, 450));
        }
        let px =
            resvg::tiny_skia::Pixmap::decode_png(&std::fs::read(b.with_extension("png")).unwrap())
                .unwrap();
        let white = px
            .pixels()
            .iter()
            .filter(|c| c.red() == 255 && c.green() == 255)
            .count();
        assert!(white > 0 && white < px.pixels().len(), "a blank PNG");
        assert_eq!(rasterize_dir(dir.path()).unwrap(), 2);
    }

    #[test]
    fn labels_are_drawn_where_the_machine_has_a_font() {
        if fonts().is_empty() {
            eprintln!("no system font: PNG labels cannot be checked here");
            return;
        }
        let svg = r#"<svg xmlns="http://www.w3.org/2000/svg" width="200" height="40"><text x="5" y="30" font-family="sans-serif" font-size="24">epsilon</text></svg>"#;
        let px = resvg::tiny_skia::Pixmap::decode_png(&png(svg).unwrap()).unwrap();
        let inked = px.pixels().iter().filter(|c| c.red() < 128).count();
        assert!(inked > 50, "the text left {inked} dark pixels");
    }
}
