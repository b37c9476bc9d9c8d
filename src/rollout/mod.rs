//! Episodes played on many environments at once: the environment interface (`env`) and the
//! seeded, vectorised runner (`runner`) that the expert's training, the dataset, the expert's
//! evaluation and the planners' evaluation all play through.

pub mod env;
pub mod runner;
