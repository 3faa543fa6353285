//! The launcher's plain parts: the loopback port plan, the run directory's
//! files (`metrics.csv`, `summary.json`) and the progress line.

pub mod plan;
pub mod rundir;
