//! The service runtime shared by all roved services.
//!
//! - [`config`]: the run configuration (one TOML file, every default the
//!   paper's), loaded with `key=value` overrides;
//! - [`args`]: the command-line/environment flags every service takes, and
//!   the one path from them to a Zenoh config;
//! - [`metrics`]: a Prometheus registry served on `/metrics`, with
//!   `/healthz`;
//! - [`shutdown`]: SIGINT/SIGTERM handling;
//! - [`priority`]: a thread's scheduling priority (niceness);
//! - [`service`]: [`Service`], which wires the above together for a service's
//!   `main`.

pub mod access;
pub mod args;
pub mod config;
pub mod metrics;
pub mod priority;
pub mod service;
pub mod shutdown;

pub use args::ServiceArgs;
pub use config::RunConfig;
pub use service::Service;
pub use shutdown::Shutdown;

/// Errors that stop a service at start-up.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error("config file {path}: {message}")]
    Config { path: String, message: String },
    #[error("invalid setting: {0}")]
    Invalid(String),
    #[error("invalid setting: {0}")]
    Setting(#[from] config::ConfigError),
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("cannot serve metrics on {addr}: {source}")]
    Bind { addr: String, source: std::io::Error },
}
