//! Reports: the Table 1 markdown, SVG plots and Perfetto traces.

pub mod plot;
pub mod table;
pub mod trace;
pub mod write;
