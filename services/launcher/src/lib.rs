//! The launcher's plain parts: the loopback port plan, the run directory's
//! files (`metrics.csv`, `summary.json`), following a run (the monitor),
//! and the checks before services run.

pub mod monitor;
pub mod plan;
pub mod preflight;
pub mod rundir;
