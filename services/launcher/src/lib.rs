//! The launcher's plain parts: the loopback port plan, the run directory's
//! files (`metrics.csv`, `summary.json`) and the progress line, and the
//! checks before and after services run.

pub mod plan;
pub mod preflight;
pub mod rundir;
