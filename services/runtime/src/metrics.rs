//! Prometheus metrics and the `/metrics` + `/healthz` HTTP endpoint.

use crate::StartError;
use prometheus::{Encoder, IntCounterVec, Opts, Registry, TextEncoder};
use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;

/// A service's metrics registry with the counters every service has.
#[derive(Clone)]
pub struct Metrics {
    pub registry: Registry,
    /// Messages that could not be decoded, by topic.
    pub malformed: IntCounterVec,
    /// Payload bytes received on subscriptions, by topic.
    pub received_bytes: IntCounterVec,
    /// Well-formed messages whose contents were refused, by topic and reason.
    pub rejected: Rejections,
}

/// Counts well-formed messages whose contents a service refused
/// (`roved_rejected_messages_total{topic,reason}`) and logs each
/// (topic, reason) at most once per [`Rejections::LOG_EVERY`], so that a
/// flood of hostile messages cannot flood the log.
#[derive(Clone)]
pub struct Rejections {
    counter: IntCounterVec,
    /// When each (topic, reason) was last logged; reasons are a fixed set
    /// of static strings, so this stays small.
    logged: Arc<Mutex<HashMap<(String, &'static str), Instant>>>,
}

impl Rejections {
    pub const LOG_EVERY: Duration = Duration::from_secs(10);

    /// Counts one refused message and logs `detail` unless this (topic,
    /// reason) was logged within [`Rejections::LOG_EVERY`].
    pub fn reject(&self, topic: &str, reason: &'static str, detail: impl std::fmt::Display) {
        self.counter.with_label_values(&[topic, reason]).inc();
        let now = Instant::now();
        let mut logged = self.logged.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let due = logged.get(&(topic.to_string(), reason)).is_none_or(|t| now.duration_since(*t) >= Self::LOG_EVERY);
        if due {
            logged.insert((topic.to_string(), reason), now);
            let total = self.count(topic, reason);
            tracing::warn!(topic, reason, total, "refused a message: {detail}");
        }
    }

    /// How many messages were refused on `topic` for `reason`.
    pub fn count(&self, topic: &str, reason: &str) -> u64 {
        self.counter.with_label_values(&[topic, reason]).get()
    }
}

impl Metrics {
    pub fn new(service: &str) -> Self {
        let registry = Registry::new_custom(Some("roved".into()), Some([("service".to_string(), service.to_string())].into())).expect("valid registry labels");
        let malformed = IntCounterVec::new(Opts::new("malformed_messages_total", "Messages that failed to decode and were dropped"), &["topic"]).unwrap();
        registry.register(Box::new(malformed.clone())).unwrap();
        let received_bytes = IntCounterVec::new(Opts::new("received_bytes_total", "Payload bytes received on subscriptions"), &["topic"]).unwrap();
        registry.register(Box::new(received_bytes.clone())).unwrap();
        let counter =
            IntCounterVec::new(Opts::new("rejected_messages_total", "Well-formed messages whose contents were refused and dropped"), &["topic", "reason"])
                .unwrap();
        registry.register(Box::new(counter.clone())).unwrap();
        let rejected = Rejections { counter, logged: Arc::default() };
        Metrics { registry, malformed, received_bytes, rejected }
    }

    /// Registers a counter family and returns it.
    pub fn counter_vec(&self, name: &str, help: &str, labels: &[&str]) -> IntCounterVec {
        let c = IntCounterVec::new(Opts::new(name, help), labels).expect("valid metric");
        self.registry.register(Box::new(c.clone())).expect("metric registered once");
        c
    }

    /// Registers a counter of a real quantity (e.g. seconds) and returns it.
    pub fn counter(&self, name: &str, help: &str) -> prometheus::Counter {
        let c = prometheus::Counter::new(name, help).expect("valid metric");
        self.registry.register(Box::new(c.clone())).expect("metric registered once");
        c
    }

    /// Registers a histogram family with `buckets` and returns it.
    pub fn histogram_vec(&self, name: &str, help: &str, labels: &[&str], buckets: Vec<f64>) -> prometheus::HistogramVec {
        let h = prometheus::HistogramVec::new(prometheus::HistogramOpts::new(name, help).buckets(buckets), labels).expect("valid metric");
        self.registry.register(Box::new(h.clone())).expect("metric registered once");
        h
    }

    /// Registers a gauge and returns it.
    pub fn gauge(&self, name: &str, help: &str) -> prometheus::Gauge {
        let g = prometheus::Gauge::new(name, help).expect("valid metric");
        self.registry.register(Box::new(g.clone())).expect("metric registered once");
        g
    }

    /// Registers a gauge family and returns it.
    pub fn gauge_vec(&self, name: &str, help: &str, labels: &[&str]) -> prometheus::GaugeVec {
        let g = prometheus::GaugeVec::new(Opts::new(name, help), labels).expect("valid metric");
        self.registry.register(Box::new(g.clone())).expect("metric registered once");
        g
    }

    /// The text exposition of every metric.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        TextEncoder::new().encode(&self.registry.gather(), &mut buf).expect("text encoding");
        String::from_utf8(buf).expect("utf-8 exposition")
    }

    /// Serves `/metrics` and `/healthz` on `addr` until the task is dropped.
    /// Returns the bound address (useful with port 0).
    pub async fn serve(&self, addr: &str) -> Result<SocketAddr, StartError> {
        let listener = TcpListener::bind(addr).await.map_err(|source| StartError::Bind { addr: addr.to_string(), source })?;
        let bound = listener.local_addr().map_err(|source| StartError::Bind { addr: addr.to_string(), source })?;
        let metrics = self.clone();
        tokio::spawn(async move {
            loop {
                let Ok((mut stream, _)) = listener.accept().await else { continue };
                let metrics = metrics.clone();
                tokio::spawn(async move {
                    let mut buf = [0u8; 2048];
                    let n = match tokio::time::timeout(std::time::Duration::from_secs(5), stream.read(&mut buf)).await {
                        Ok(Ok(n)) => n,
                        _ => return,
                    };
                    let request = String::from_utf8_lossy(&buf[..n]);
                    let path = request.split_whitespace().nth(1).unwrap_or("");
                    let (status, ctype, body) = match path {
                        "/metrics" => ("200 OK", "text/plain; version=0.0.4", metrics.render()),
                        "/healthz" => ("200 OK", "text/plain", "ok\n".to_string()),
                        _ => ("404 Not Found", "text/plain", "not found\n".to_string()),
                    };
                    let head = format!("HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", body.len());
                    let _ = stream.write_all(head.as_bytes()).await;
                    let _ = stream.write_all(body.as_bytes()).await;
                    let _ = stream.shutdown().await;
                });
            }
        });
        Ok(bound)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejections_are_counted_by_topic_and_reason() {
        let m = Metrics::new("test");
        for _ in 0..3 {
            m.rejected.reject("transitions", "seq_beyond_horizon", "seq 18446744073709551615");
        }
        m.rejected.reject("transitions", "unknown_actor", "actor 7");
        assert_eq!(m.rejected.count("transitions", "seq_beyond_horizon"), 3);
        assert_eq!(m.rejected.count("transitions", "unknown_actor"), 1);
        assert!(m.render().contains("roved_rejected_messages_total{reason=\"seq_beyond_horizon\",topic=\"transitions\",service=\"test\"} 3"), "{}", m.render());
    }

    #[tokio::test]
    async fn serves_metrics_and_health() {
        let m = Metrics::new("test");
        m.malformed.with_label_values(&["x"]).inc();
        let addr = m.serve("127.0.0.1:0").await.unwrap();
        for (path, want) in [("/metrics", "roved_malformed_messages_total{topic=\"x\",service=\"test\"} 1"), ("/healthz", "ok")] {
            let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
            s.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes()).await.unwrap();
            let mut out = String::new();
            s.read_to_string(&mut out).await.unwrap();
            assert!(out.starts_with("HTTP/1.1 200"), "{out}");
            assert!(out.contains(want), "{out}");
        }
    }
}
