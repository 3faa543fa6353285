//! Flags shared by every service, and the one path from flags, environment
//! and config file to a Zenoh configuration.

use crate::{config::ZenohSection, RunConfig, StartError};
use clap::{Args, ValueEnum};
use std::path::PathBuf;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Human,
    Json,
}

/// Flags every service binary takes (flatten into its own clap parser).
#[derive(Debug, Clone, Args)]
pub struct ServiceArgs {
    /// Run config (TOML). Without it, the built-in defaults.
    #[arg(long, env = "ROVED_CONFIG")]
    pub config: Option<PathBuf>,
    /// Override a config field: `--set section.field=value` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Zenoh mode: peer or client (overrides zenoh.mode).
    #[arg(long, env = "ROVED_ZENOH_MODE")]
    pub zenoh_mode: Option<String>,
    /// Zenoh endpoint to listen on (repeatable; replaces zenoh.listen).
    #[arg(long, env = "ROVED_ZENOH_LISTEN", value_delimiter = ',')]
    pub listen: Vec<String>,
    /// Zenoh endpoint to connect to (repeatable; replaces zenoh.connect).
    #[arg(long, env = "ROVED_ZENOH_CONNECT", value_delimiter = ',')]
    pub connect: Vec<String>,
    /// Authenticate every Zenoh link (overrides zenoh.auth).
    #[arg(long, env = "ROVED_ZENOH_AUTH")]
    pub zenoh_auth: Option<bool>,
    /// Zenoh user:password dictionary (overrides zenoh.users_file).
    #[arg(long, env = "ROVED_ZENOH_USERS_FILE")]
    pub zenoh_users_file: Option<PathBuf>,
    /// Zenoh JSON5 config file used as the base (overrides zenoh.config_file).
    #[arg(long, env = "ROVED_ZENOH_CONFIG")]
    pub zenoh_config: Option<PathBuf>,
    /// Address of the /metrics and /healthz HTTP endpoint.
    #[arg(long, env = "ROVED_METRICS_ADDR", default_value = "127.0.0.1:0")]
    pub metrics_addr: String,
    #[arg(long, env = "ROVED_LOG_FORMAT", value_enum, default_value = "human")]
    pub log_format: LogFormat,
    /// Instance name of this replica (default: $HOSTNAME when set, as in a
    /// container, where every replica is pid 1; else service, host and pid).
    #[arg(long, env = "ROVED_INSTANCE")]
    pub instance: Option<String>,
    /// Directory of the run (ledgers, checkpoints). Default: runs_dir/name.
    #[arg(long, env = "ROVED_RUN_DIR")]
    pub run_dir: Option<PathBuf>,
}

impl ServiceArgs {
    pub fn load_config(&self) -> Result<RunConfig, StartError> {
        let mut config = RunConfig::load(self.config.as_deref(), &self.overrides)?;
        let z = &mut config.zenoh;
        if let Some(m) = &self.zenoh_mode {
            z.mode = m.clone();
        }
        if !self.listen.is_empty() {
            z.listen = self.listen.clone();
        }
        if !self.connect.is_empty() {
            z.connect = self.connect.clone();
        }
        if let Some(a) = self.zenoh_auth {
            z.auth = a;
        }
        if let Some(f) = &self.zenoh_users_file {
            z.users_file = f.display().to_string();
        }
        if let Some(f) = &self.zenoh_config {
            z.config_file = Some(f.display().to_string());
        }
        config.validate()?;
        Ok(config)
    }

    pub fn run_dir(&self, config: &RunConfig) -> PathBuf {
        self.run_dir.clone().unwrap_or_else(|| config.run_dir())
    }
}

/// The largest message Zenoh reassembles: the wire format's payload limit
/// and room for Zenoh's own headers.
pub const MAX_ZENOH_MESSAGE: usize = roved_proto::MAX_MESSAGE_BYTES + 64 * 1024;

/// How long a client tries to reach its router before it stops.
pub const CLIENT_CONNECT_TIMEOUT_MS: u64 = 30_000;

/// Where a peer listens when neither `--listen`, `zenoh.listen` nor a
/// Zenoh config file says: loopback only, a port the system picks.
pub const LOOPBACK_LISTEN: &str = "tcp/127.0.0.1:0";

/// Builds the Zenoh config: the optional base file, then mode and explicit
/// endpoints (a peer without any listens on loopback only). Multicast scouting is always off (it fails in containers and
/// is not wanted on loopback); gossip stays on, unless `zenoh.gossip` is
/// false, so that peers given one seed endpoint still form a full mesh.
pub fn zenoh_config(z: &ZenohSection) -> Result<zenoh::Config, StartError> {
    let zerr = |e: Box<dyn std::error::Error + Send + Sync>| StartError::Zenoh(e.to_string());
    let mut config = match &z.config_file {
        Some(path) => {
            zenoh::Config::from_file(path).map_err(|e| StartError::Config { path: path.clone(), message: format!("not a valid zenoh config: {e}") })?
        }
        None => zenoh::Config::default(),
    };
    config.insert_json5("mode", &serde_json::to_string(&z.mode).unwrap()).map_err(zerr)?;
    config.insert_json5("scouting/multicast/enabled", "false").map_err(zerr)?;
    if !z.gossip {
        config.insert_json5("scouting/gossip/enabled", "false").map_err(zerr)?;
    }
    // Zenoh reassembles up to 1 GiB per message by default; nothing roved
    // decodes is larger than the wire format's limit, so a larger message
    // is dropped by Zenoh before it is buffered whole.
    config.insert_json5("transport/link/rx/max_message_size", &MAX_ZENOH_MESSAGE.to_string()).map_err(zerr)?;
    if !z.listen.is_empty() {
        config.insert_json5("listen/endpoints", &serde_json::to_string(&z.listen).unwrap()).map_err(zerr)?;
    } else if z.config_file.is_none() && z.mode != "client" {
        // Zenoh's own default listens on every interface; a service given no
        // endpoint is reachable from this machine only.
        config.insert_json5("listen/endpoints", &serde_json::to_string(&[LOOPBACK_LISTEN]).unwrap()).map_err(zerr)?;
    }
    if !z.connect.is_empty() {
        config.insert_json5("connect/endpoints", &serde_json::to_string(&z.connect).unwrap()).map_err(zerr)?;
    }
    if z.mode == "client" {
        // A client started with (or before) its router keeps trying for a
        // while, instead of Zenoh's single attempt.
        config.insert_json5("connect/timeout_ms", &CLIENT_CONNECT_TIMEOUT_MS.to_string()).map_err(zerr)?;
    }
    Ok(config)
}

/// [`zenoh_config`] for the session of `service` in the run of `config`,
/// with authentication when `zenoh.auth` is on (credentials from `env`,
/// see [`crate::access`]). A users file that is missing or malformed, or
/// a password that cannot be found, stops here with the fix.
pub fn session_config(config: &RunConfig, service: &str, env: &dyn Fn(&str) -> Option<String>) -> Result<zenoh::Config, StartError> {
    let z = &config.zenoh;
    let mut zconf = zenoh_config(z)?;
    if z.auth {
        let users = (!z.users_file.is_empty()).then(|| crate::access::UsersFile::read(std::path::Path::new(&z.users_file))).transpose()?;
        let creds = crate::access::Credentials::resolve(service, users.as_ref(), env)?;
        crate::access::authenticate(&mut zconf, &creds, users.as_ref())?;
    }
    Ok(zconf)
}

/// The process environment, for [`session_config`].
pub fn process_env(key: &str) -> Option<String> {
    std::env::var(key).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zenoh_config_has_endpoints_and_no_multicast() {
        let z = ZenohSection { listen: vec!["tcp/127.0.0.1:7601".into()], connect: vec!["tcp/127.0.0.1:7600".into()], ..Default::default() };
        let c = zenoh_config(&z).unwrap();
        let text = format!("{c}");
        assert!(text.contains("tcp/127.0.0.1:7601") && text.contains("tcp/127.0.0.1:7600"), "{text}");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(c.get_json("mode").unwrap(), "\"peer\"");
        assert_eq!(c.get_json("transport/link/rx/max_message_size").unwrap(), MAX_ZENOH_MESSAGE.to_string());
    }

    #[test]
    fn a_peer_given_no_endpoint_listens_on_loopback_only() {
        let c = zenoh_config(&ZenohSection::default()).unwrap();
        assert_eq!(c.get_json("listen/endpoints").unwrap(), format!("[\"{LOOPBACK_LISTEN}\"]"));
        let client = ZenohSection { mode: "client".into(), ..Default::default() };
        assert_ne!(zenoh_config(&client).unwrap().get_json("listen/endpoints").unwrap(), format!("[\"{LOOPBACK_LISTEN}\"]"));
    }

    #[test]
    fn a_client_keeps_trying_to_reach_its_router() {
        let client = ZenohSection { mode: "client".into(), connect: vec!["tcp/zenohd:7447".into()], ..Default::default() };
        let timeout = zenoh_config(&client).unwrap().get_json("connect/timeout_ms").unwrap();
        assert!(timeout.contains(&CLIENT_CONNECT_TIMEOUT_MS.to_string()), "{timeout}");
    }

    #[test]
    fn gossip_is_on_unless_turned_off() {
        let on = zenoh_config(&ZenohSection::default()).unwrap();
        assert_ne!(on.get_json("scouting/gossip/enabled").unwrap(), "false");
        let off = zenoh_config(&ZenohSection { gossip: false, ..Default::default() }).unwrap();
        assert_eq!(off.get_json("scouting/gossip/enabled").unwrap(), "false");
    }

    #[test]
    fn bad_endpoint_is_an_error() {
        let z = ZenohSection { listen: vec!["nonsense".into()], ..Default::default() };
        assert!(zenoh_config(&z).is_err());
    }
}
