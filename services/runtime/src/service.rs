//! [`Service`]: what a service's `main` gets after start-up — config, Zenoh
//! session, metrics endpoint, shutdown flag and a liveliness token — and the
//! one way every service talks: [`Service::subscribe`] (decode, count and
//! drop malformed), [`Service::serve`] (a queryable: decode, count and drop
//! malformed, reply) and [`Client::ask`] (typed request, timeout, typed reply
//! or typed error).

use crate::metrics::{Export, FigureExport, Metrics};
use crate::{args::session_config, RunConfig, ServiceArgs, Shutdown, StartError};
use prometheus::IntCounterVec;
use roved_proto::{DecodeError, ErrorReply, Heartbeat, Keys};
use serde::{de::DeserializeOwned, Serialize};
use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};

pub struct Service {
    pub name: &'static str,
    pub instance: String,
    pub config: RunConfig,
    pub run_dir: PathBuf,
    pub keys: Keys,
    pub session: zenoh::Session,
    pub metrics: Metrics,
    pub metrics_addr: SocketAddr,
    pub shutdown: Shutdown,
    started: Instant,
    _token: zenoh::liveliness::LivelinessToken,
}

/// Sets up `tracing` once per process (human or JSON lines on stderr).
pub fn init_tracing(format: crate::args::LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_env("ROVED_LOG").unwrap_or_else(|_| EnvFilter::new("info,zenoh=warn"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    let _ = match format {
        crate::args::LogFormat::Human => builder.try_init(),
        crate::args::LogFormat::Json => builder.json().try_init(),
    };
}

/// Decodes a payload; a bad one is counted under `topic`, logged and dropped.
pub fn decode_counted<T: DeserializeOwned>(malformed: &IntCounterVec, topic: &str, payload: &[u8]) -> Option<T> {
    match roved_proto::decode::<T>(payload) {
        Ok(v) => Some(v),
        Err(e) => {
            malformed.with_label_values(&[topic]).inc();
            log_dropped(topic, payload.len(), &e);
            None
        }
    }
}

fn log_dropped(topic: &str, len: usize, e: &DecodeError) {
    tracing::warn!(topic, bytes = len, error = %e, "dropped a malformed message");
}

/// The error reply to a request that does not decode as a `Q`.
fn malformed_request<Q>() -> String {
    format!("malformed {}", std::any::type_name::<Q>().rsplit("::").next().unwrap_or("request"))
}

/// The instance name when none is given: `$HOSTNAME` when set (a
/// container's hostname is its replica's name, and every replica is pid 1),
/// else service, host and pid.
pub fn default_instance(service: &str, hostname_env: Option<&str>, host: &str, pid: u32) -> String {
    match hostname_env.map(str::trim).filter(|h| !h.is_empty()) {
        Some(h) => h.to_string(),
        None => format!("{service}-{host}-{pid}"),
    }
}

fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").map(|h| h.trim().to_string()).unwrap_or_else(|_| "host".into())
}

/// Why a request got no answer.
#[derive(Debug, thiserror::Error)]
pub enum AskError {
    #[error("query {key}: {message}")]
    Query { key: String, message: String },
    #[error("no reply on {key} within {timeout:?}")]
    NoReply { key: String, timeout: Duration },
    #[error("{key} refused the request: {message}")]
    Refused { key: String, message: String },
    #[error("reply on {key}: {source}")]
    Malformed { key: String, source: DecodeError },
}

/// Asks queryables: cheap to clone into tasks. Malformed replies are
/// counted like malformed messages, under the key asked.
#[derive(Clone)]
pub struct Client {
    session: zenoh::Session,
    malformed: IntCounterVec,
}

impl Client {
    /// Sends `req` to the queryable on `key` and waits at most `timeout`
    /// for the first reply: the decoded reply, or why there is none (an
    /// [`ErrorReply`] from the server is [`AskError::Refused`]).
    pub async fn ask<Q: Serialize, R: DeserializeOwned>(&self, key: &str, req: &Q, timeout: Duration) -> Result<R, AskError> {
        let replies = self
            .session
            .get(key)
            .payload(roved_proto::encode(req))
            .timeout(timeout)
            .await
            .map_err(|e| AskError::Query { key: key.to_string(), message: e.to_string() })?;
        let reply = replies.recv_async().await.map_err(|_| AskError::NoReply { key: key.to_string(), timeout })?;
        match reply.result() {
            Ok(sample) => roved_proto::decode::<R>(&sample.payload().to_bytes()).map_err(|source| {
                self.malformed.with_label_values(&[key]).inc();
                AskError::Malformed { key: key.to_string(), source }
            }),
            Err(err) => {
                let message =
                    roved_proto::decode::<ErrorReply>(&err.payload().to_bytes()).map(|e| e.message).unwrap_or_else(|_| "unreadable error reply".into());
                Err(AskError::Refused { key: key.to_string(), message })
            }
        }
    }
}

impl Client {
    /// [`Client::ask`], asked again each second while no queryable answers
    /// at all (its service restarting), until `timeout` has passed since
    /// the first ask. A refusal, a malformed reply or a server that took
    /// the whole time ends it at once. Only for requests that are safe to
    /// repeat.
    pub async fn ask_until_served<Q: Serialize, R: DeserializeOwned>(&self, key: &str, req: &Q, timeout: Duration) -> Result<R, AskError> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(tokio::time::Instant::now());
            match self.ask(key, req, left).await {
                Err(AskError::NoReply { .. }) if deadline.saturating_duration_since(tokio::time::Instant::now()) > RETRY_PAUSE => {
                    tokio::time::sleep(RETRY_PAUSE).await;
                }
                Err(AskError::NoReply { key, .. }) => return Err(AskError::NoReply { key, timeout }),
                other => return other,
            }
        }
    }
}

/// The pause between asks of [`Client::ask_until_served`].
const RETRY_PAUSE: Duration = Duration::from_secs(1);

/// How often [`Service::spawn_heartbeat`] publishes a heartbeat.
pub const HEARTBEAT_PERIOD: Duration = Duration::from_secs(1);

impl Service {
    /// Loads the config, sets up logs, opens the Zenoh session, serves
    /// metrics and declares this instance's liveliness token. Any failure
    /// is a [`StartError`] that names what to fix.
    pub async fn start(name: &'static str, args: &ServiceArgs) -> Result<Service, StartError> {
        init_tracing(args.log_format);
        let config = args.load_config()?;
        let keys = Keys::new(&config.run.name).map_err(|e| StartError::Invalid(e.to_string()))?;
        let run_dir = args.run_dir(&config);
        let instance =
            args.instance.clone().unwrap_or_else(|| default_instance(name, std::env::var("HOSTNAME").ok().as_deref(), &host_name(), std::process::id()));
        let metrics = Metrics::new(name);
        let metrics_addr = metrics.serve(&args.metrics_addr).await?;
        let zconf = session_config(&config, name, &crate::args::process_env)?;
        let session = zenoh::open(zconf).await.map_err(|e| StartError::Zenoh(e.to_string()))?;
        let token = session.liveliness().declare_token(keys.alive(name, &instance)).await.map_err(|e| StartError::Zenoh(e.to_string()))?;
        let shutdown = Shutdown::new();
        shutdown.on_signals();
        tracing::info!(service = name, %instance, run = %config.run.name, metrics = %metrics_addr, "started");
        Ok(Service { name, instance, config, run_dir, keys, session, metrics, metrics_addr, shutdown, started: Instant::now(), _token: token })
    }

    /// [`decode_counted`] with this service's malformed-message counter.
    pub fn decode<T: DeserializeOwned>(&self, topic: &str, payload: &[u8]) -> Option<T> {
        decode_counted(&self.metrics.malformed, topic, payload)
    }

    /// A [`Client`] on this service's session.
    pub fn client(&self) -> Client {
        Client { session: self.session.clone(), malformed: self.metrics.malformed.clone() }
    }

    /// [`Client::ask`] on this service's session.
    pub async fn ask<Q: Serialize, R: DeserializeOwned>(&self, key: &str, req: &Q, timeout: Duration) -> Result<R, AskError> {
        self.client().ask(key, req, timeout).await
    }

    /// Subscribes to `key`: each well-formed message goes to `f` (on a Zenoh
    /// thread); a malformed one is counted under `key`, logged and dropped.
    /// Payload bytes are counted per key. Keep the returned subscriber
    /// alive for as long as messages matter.
    pub async fn subscribe<T, F>(&self, key: String, f: F) -> Result<zenoh::pubsub::Subscriber<()>, StartError>
    where
        T: DeserializeOwned,
        F: Fn(T) + Send + Sync + 'static,
    {
        let (malformed, topic) = (self.metrics.malformed.clone(), key.clone());
        let bytes = self.metrics.received_bytes.with_label_values(&[&key]);
        self.session
            .declare_subscriber(key.clone())
            .callback(move |sample| {
                let payload = sample.payload().to_bytes();
                bytes.inc_by(payload.len() as u64);
                if let Some(msg) = decode_counted::<T>(&malformed, &topic, &payload) {
                    f(msg);
                }
            })
            .await
            .map_err(|e| StartError::Zenoh(format!("subscribe {key}: {e}")))
    }

    /// Declares the queryable on `key` (then [`Service::serve_on`] it).
    /// Separate from serving for a service that must announce it is ready
    /// only once the queryable is up.
    pub async fn queryable(&self, key: &str) -> Result<Queryable, StartError> {
        self.session.declare_queryable(key).await.map_err(|e| StartError::Zenoh(format!("declare queryable {key}: {e}")))
    }

    /// Serves requests on `key` until shutdown: [`Service::queryable`] and
    /// [`Service::serve_on`].
    pub async fn serve<Q, R, F, Fut>(&self, key: &str, handle: F) -> Result<(), StartError>
    where
        Q: DeserializeOwned,
        R: Serialize,
        F: FnMut(Q) -> Fut,
        Fut: Future<Output = Result<R, String>>,
    {
        let q = self.queryable(key).await?;
        self.serve_on(q, key, handle).await;
        Ok(())
    }

    /// Serves requests on `key` from Zenoh's own threads, for a service
    /// whose task is busy with other work (the actor's loop): `handle` must
    /// answer at once. Malformed requests are counted and answered with an
    /// [`ErrorReply`]. Serves until the returned queryable is dropped.
    pub async fn serve_in_callback<Q, R, F>(&self, key: &str, handle: F) -> Result<zenoh::query::Queryable<()>, StartError>
    where
        Q: DeserializeOwned,
        R: Serialize,
        F: Fn(Q) -> Result<R, String> + Send + Sync + 'static,
    {
        use zenoh::Wait;
        let (malformed, topic) = (self.metrics.malformed.clone(), key.to_string());
        self.session
            .declare_queryable(key)
            .callback(move |query| {
                let payload = query.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default();
                let answer = match decode_counted::<Q>(&malformed, &topic, &payload) {
                    Some(req) => handle(req),
                    None => Err(malformed_request::<Q>()),
                };
                let sent = match answer {
                    Ok(reply) => query.reply(query.key_expr().clone(), roved_proto::encode(&reply)).wait(),
                    Err(message) => query.reply_err(roved_proto::encode(&ErrorReply { message })).wait(),
                };
                if let Err(e) = sent {
                    tracing::warn!(key = %topic, error = %e, "reply not sent");
                }
            })
            .await
            .map_err(|e| StartError::Zenoh(format!("declare queryable {key}: {e}")))
    }

    /// Serves `queryable` (declared on `key`) until shutdown, one request at
    /// a time: a well-formed request goes to `handle`, whose answer is the
    /// reply (an `Err` goes back as an [`ErrorReply`]); a malformed one is
    /// counted, logged and answered with an [`ErrorReply`].
    pub async fn serve_on<Q, R, F, Fut>(&self, queryable: Queryable, key: &str, mut handle: F)
    where
        Q: DeserializeOwned,
        R: Serialize,
        F: FnMut(Q) -> Fut,
        Fut: Future<Output = Result<R, String>>,
    {
        loop {
            let query = tokio::select! {
                q = queryable.recv_async() => match q { Ok(q) => q, Err(_) => return },
                _ = self.shutdown.wait() => return,
            };
            let payload = query.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default();
            let sent = match self.decode::<Q>(key, &payload) {
                Some(req) => match handle(req).await {
                    Ok(reply) => query.reply(query.key_expr().clone(), roved_proto::encode(&reply)).await,
                    Err(message) => query.reply_err(roved_proto::encode(&ErrorReply { message })).await,
                },
                None => query.reply_err(roved_proto::encode(&ErrorReply { message: malformed_request::<Q>() })).await,
            };
            if let Err(e) = sent {
                tracing::warn!(key, error = %e, "reply not sent");
            }
        }
    }

    /// Publishes a [`Heartbeat`] every [`HEARTBEAT_PERIOD`] with the figures `f` returns
    /// (and whether the service is finished), until shutdown, and brings
    /// the figures that `exports` lists onto `/metrics`.
    pub fn spawn_heartbeat<F>(&self, exports: &'static [Export], f: F)
    where
        F: Fn() -> (Vec<(String, f64)>, bool) + Send + 'static,
    {
        let session = self.session.clone();
        let key = self.keys.status(self.name);
        let (service, instance, started, shutdown) = (self.name.to_string(), self.instance.clone(), self.started, self.shutdown.clone());
        // The tables are constants, each registered by its service's tests.
        let mut export = FigureExport::new(&self.metrics, exports).expect("a service's export table registers");
        let beat = self.metrics.gauge("heartbeat_timestamp_seconds", "Unix time of the service's latest heartbeat");
        let done = self.metrics.gauge("finished", "1 once the service has finished its part of the run");
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(HEARTBEAT_PERIOD);
            while !shutdown.is_triggered() {
                tokio::select! { _ = tick.tick() => {}, _ = shutdown.wait() => break }
                let (figures, finished) = f();
                export.update(&figures);
                beat.set(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64()));
                done.set(f64::from(u8::from(finished)));
                let hb = Heartbeat { service: service.clone(), instance: instance.clone(), uptime_s: started.elapsed().as_secs_f64(), figures, finished };
                if let Err(e) = session.put(&key, roved_proto::encode(&hb)).await {
                    tracing::debug!(error = %e, "heartbeat not sent");
                }
            }
        });
    }

    /// Waits until at least one instance of each named service is alive.
    /// Returns false if shutdown came first.
    pub async fn wait_for_services(&self, names: &[&str]) -> bool {
        for name in names {
            let mut logged = false;
            loop {
                if self.shutdown.is_triggered() {
                    return false;
                }
                if is_alive(&self.session, &self.keys, name).await {
                    break;
                }
                if !logged {
                    tracing::info!(waiting_for = name, "waiting for service");
                    logged = true;
                }
                tokio::time::sleep(Duration::from_millis(250)).await;
            }
        }
        true
    }

    pub fn uptime(&self) -> Duration {
        self.started.elapsed()
    }

    /// Closes the Zenoh session (after the service flushed its state).
    pub async fn close(self) {
        let Service { session, _token, name, .. } = self;
        drop(_token);
        if let Err(e) = session.close().await {
            tracing::warn!(error = %e, "zenoh session close");
        }
        tracing::info!(service = name, "stopped");
    }
}

/// A queryable with the default FIFO handler.
pub type Queryable = zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>;

/// Whether any instance of `name` has a liveliness token.
pub async fn is_alive(session: &zenoh::Session, keys: &Keys, name: &str) -> bool {
    match session.liveliness().get(keys.alive_any(name)).timeout(Duration::from_millis(500)).await {
        Ok(replies) => {
            while let Ok(reply) = replies.recv_async().await {
                if reply.result().is_ok() {
                    return true;
                }
            }
            false
        }
        Err(_) => false,
    }
}

#[cfg(test)]
mod tests {
    use super::default_instance;

    #[test]
    fn the_instance_name_is_the_hostname_in_a_container_else_host_and_pid() {
        assert_eq!(default_instance("labeller", Some("roved-labeller-2"), "box", 1), "roved-labeller-2");
        assert_eq!(default_instance("labeller", None, "box", 4242), "labeller-box-4242");
        assert_eq!(default_instance("labeller", Some("  "), "box", 7), "labeller-box-7");
    }
}
