//! Reports: the Table 1 markdown, SVG plots, Perfetto traces and episode strips.

pub mod episode_html;
pub mod episode_strip;
pub mod perfetto;
pub mod plot;
pub mod step_chart;
pub mod table;
pub mod write;
