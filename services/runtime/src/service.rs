//! [`Service`]: what a service's `main` gets after start-up — config, Zenoh
//! session, metrics endpoint, shutdown flag and a liveliness token.

use crate::{args::zenoh_config, metrics::Metrics, RunConfig, ServiceArgs, Shutdown, StartError};
use prometheus::IntCounterVec;
use roved_proto::{DecodeError, ErrorReply, Heartbeat, Keys};
use serde::de::DeserializeOwned;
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

impl Service {
    /// Loads the config, sets up logs, opens the Zenoh session, serves
    /// metrics and declares this instance's liveliness token. Any failure
    /// is a [`StartError`] that names what to fix.
    pub async fn start(name: &'static str, args: &ServiceArgs) -> Result<Service, StartError> {
        init_tracing(args.log_format);
        let config = args.load_config()?;
        let keys = Keys::new(&config.run.name).map_err(|e| StartError::Invalid(e.to_string()))?;
        let run_dir = args.run_dir(&config);
        let instance = args.instance.clone().unwrap_or_else(|| format!("{name}-{}", std::process::id()));
        let metrics = Metrics::new(name);
        let metrics_addr = metrics.serve(&args.metrics_addr).await?;
        let zconf = zenoh_config(&config.zenoh)?;
        let session = zenoh::open(zconf).await.map_err(|e| StartError::Zenoh(e.to_string()))?;
        let token = session
            .liveliness()
            .declare_token(keys.alive(name, &instance))
            .await
            .map_err(|e| StartError::Zenoh(e.to_string()))?;
        let shutdown = Shutdown::new();
        shutdown.on_signals();
        tracing::info!(service = name, %instance, run = %config.run.name, metrics = %metrics_addr, "started");
        Ok(Service { name, instance, config, run_dir, keys, session, metrics, metrics_addr, shutdown, started: Instant::now(), _token: token })
    }

    /// [`decode_counted`] with this service's malformed-message counter.
    pub fn decode<T: DeserializeOwned>(&self, topic: &str, payload: &[u8]) -> Option<T> {
        decode_counted(&self.metrics.malformed, topic, payload)
    }

    /// Subscribes to `key`: each well-formed message goes to `f` (on a Zenoh
    /// thread); a malformed one is counted under `key`, logged and dropped.
    /// Keep the returned subscriber alive for as long as messages matter.
    pub async fn subscribe<T, F>(&self, key: String, f: F) -> Result<zenoh::pubsub::Subscriber<()>, StartError>
    where
        T: DeserializeOwned,
        F: Fn(T) + Send + Sync + 'static,
    {
        let (malformed, topic) = (self.metrics.malformed.clone(), key.clone());
        self.session
            .declare_subscriber(key.clone())
            .callback(move |sample| {
                if let Some(msg) = decode_counted::<T>(&malformed, &topic, &sample.payload().to_bytes()) {
                    f(msg);
                }
            })
            .await
            .map_err(|e| StartError::Zenoh(format!("subscribe {key}: {e}")))
    }

    /// Publishes a [`Heartbeat`] every second with the figures `f` returns
    /// (and whether the service is finished), until shutdown.
    pub fn spawn_heartbeat<F>(&self, f: F)
    where
        F: Fn() -> (Vec<(String, f64)>, bool) + Send + 'static,
    {
        let session = self.session.clone();
        let key = self.keys.status(self.name);
        let (service, instance, started, shutdown) =
            (self.name.to_string(), self.instance.clone(), self.started, self.shutdown.clone());
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            while !shutdown.is_triggered() {
                tokio::select! { _ = tick.tick() => {}, _ = shutdown.wait() => break }
                let (figures, finished) = f();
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

    /// The next well-formed request on `queryable` (declared on `topic`),
    /// or `None` at shutdown or when the queryable closes. A malformed
    /// request is counted, logged and answered with an [`ErrorReply`].
    pub async fn next_request<T: DeserializeOwned>(&self, queryable: &Queryable, topic: &str) -> Option<(zenoh::query::Query, T)> {
        loop {
            let query = tokio::select! {
                q = queryable.recv_async() => q.ok()?,
                _ = self.shutdown.wait() => return None,
            };
            let payload = query.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default();
            match self.decode::<T>(topic, &payload) {
                Some(req) => return Some((query, req)),
                None => {
                    let message = format!("malformed {}", std::any::type_name::<T>().rsplit("::").next().unwrap_or("request"));
                    let _ = query.reply_err(roved_proto::encode(&ErrorReply { message })).await;
                }
            }
        }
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

/// The decoded body of a query reply, or the message of its error reply.
pub fn decode_reply<T: DeserializeOwned>(reply: &zenoh::query::Reply) -> Result<T, String> {
    match reply.result() {
        Ok(sample) => roved_proto::decode::<T>(&sample.payload().to_bytes()).map_err(|e| e.to_string()),
        Err(err) => Err(roved_proto::decode::<ErrorReply>(&err.payload().to_bytes())
            .map(|e| e.message)
            .unwrap_or_else(|_| "unreadable error reply".into())),
    }
}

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
