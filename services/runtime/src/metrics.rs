//! Prometheus metrics and the `/metrics` + `/healthz` HTTP endpoint.

use crate::StartError;
use prometheus::{CounterVec, Encoder, GaugeVec, IntCounterVec, Opts, Registry, TextEncoder};
use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;

/// A service's metrics registry with the counters every service has.
#[derive(Clone)]
pub struct Metrics {
    /// The service's own metrics, named `roved_*`, labelled with `service`.
    pub registry: Registry,
    /// The process collector's `process_*` metrics (CPU seconds, resident
    /// memory, open files, threads), unprefixed as Prometheus names them.
    process: Registry,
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
        let process = Registry::new_custom(None, Some([("service".to_string(), service.to_string())].into())).expect("valid registry labels");
        process.register(Box::new(prometheus::process_collector::ProcessCollector::for_self())).expect("process collector registered once");
        Metrics { registry, process, malformed, received_bytes, rejected }
    }

    /// Registers a counter family and returns it.
    pub fn counter_vec(&self, name: &str, help: &str, labels: &[&str]) -> IntCounterVec {
        let c = IntCounterVec::new(Opts::new(name, help), labels).expect("valid metric");
        self.registry.register(Box::new(c.clone())).expect("metric registered once");
        c
    }

    /// Registers a counter of events and returns it.
    pub fn int_counter(&self, name: &str, help: &str) -> prometheus::IntCounter {
        let c = prometheus::IntCounter::new(name, help).expect("valid metric");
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

    /// Registers a histogram with `buckets` and returns it.
    pub fn histogram(&self, name: &str, help: &str, buckets: Vec<f64>) -> prometheus::Histogram {
        let h = prometheus::Histogram::with_opts(prometheus::HistogramOpts::new(name, help).buckets(buckets)).expect("valid metric");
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
        let mut families = self.registry.gather();
        families.extend(self.process.gather());
        TextEncoder::new().encode(&families, &mut buf).expect("text encoding");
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

/// Whether a figure is a running total (exported as a `_total` counter) or
/// a current value (a gauge).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Counter,
    Gauge,
}

/// How one heartbeat figure appears on `/metrics`: the heartbeat's figures
/// are what a service counts about its work, and each service lists which
/// of them an operator watches and under which Prometheus name.
#[derive(Debug, Clone, Copy)]
pub struct Export {
    /// The figure's name in the heartbeat.
    pub figure: &'static str,
    /// The metric's name without the `roved_` prefix.
    pub metric: &'static str,
    pub kind: Kind,
    /// One label of a family (e.g. `("part", "sac")`): figures that share a
    /// metric name share the label's name and differ in its value.
    pub label: Option<(&'static str, &'static str)>,
    pub help: &'static str,
}

impl Export {
    /// A running total, exported as a counter (`metric` ends in `_total`).
    pub const fn counter(figure: &'static str, metric: &'static str, help: &'static str) -> Self {
        Export { figure, metric, kind: Kind::Counter, label: None, help }
    }

    /// A current value, exported as a gauge.
    pub const fn gauge(figure: &'static str, metric: &'static str, help: &'static str) -> Self {
        Export { figure, metric, kind: Kind::Gauge, label: None, help }
    }

    /// The member `value` of the family labelled `name`.
    pub const fn label(self, name: &'static str, value: &'static str) -> Self {
        Export { label: Some((name, value)), ..self }
    }
}

/// Brings a service's heartbeat figures onto `/metrics` after a table of
/// [`Export`]s. Counters follow the running totals (a figure that went
/// down, as after a restart of what it counts, leaves its counter where it
/// is); gauges take the value. Figures that are not finite are skipped.
pub struct FigureExport {
    targets: Vec<(Export, Target)>,
}

enum Target {
    Counter(prometheus::Counter, f64),
    Gauge(prometheus::Gauge),
}

impl FigureExport {
    /// Registers the table's metrics in `metrics`. Fails when two entries
    /// name one metric with different kinds or label names, or when a
    /// counter's name does not end in `_total`.
    pub fn new(metrics: &Metrics, table: &[Export]) -> Result<Self, prometheus::Error> {
        // Each metric's kind and label name, as its first entry set them.
        let mut shapes: HashMap<&str, (Kind, Option<&str>)> = HashMap::new();
        let mut counters: HashMap<&str, CounterVec> = HashMap::new();
        let mut gauges: HashMap<&str, GaugeVec> = HashMap::new();
        let mut targets = Vec::with_capacity(table.len());
        for e in table {
            let label_name = e.label.map(|(n, _)| n);
            if e.kind == Kind::Counter && !e.metric.ends_with("_total") {
                return Err(prometheus::Error::Msg(format!("counter {} must end in _total", e.metric)));
            }
            if *shapes.entry(e.metric).or_insert((e.kind, label_name)) != (e.kind, label_name) {
                return Err(prometheus::Error::Msg(format!("metric {} is exported with two kinds or label names", e.metric)));
            }
            let names: Vec<&str> = label_name.into_iter().collect();
            let values: Vec<&str> = e.label.map(|(_, v)| v).into_iter().collect();
            let opts = || Opts::new(e.metric, e.help);
            let target = match e.kind {
                Kind::Counter => {
                    let family = match counters.get(e.metric) {
                        Some(f) => f.clone(),
                        None => {
                            let f = CounterVec::new(opts(), &names)?;
                            metrics.registry.register(Box::new(f.clone()))?;
                            counters.entry(e.metric).or_insert(f).clone()
                        }
                    };
                    Target::Counter(family.get_metric_with_label_values(&values)?, 0.0)
                }
                Kind::Gauge => {
                    let family = match gauges.get(e.metric) {
                        Some(f) => f.clone(),
                        None => {
                            let f = GaugeVec::new(opts(), &names)?;
                            metrics.registry.register(Box::new(f.clone()))?;
                            gauges.entry(e.metric).or_insert(f).clone()
                        }
                    };
                    Target::Gauge(family.get_metric_with_label_values(&values)?)
                }
            };
            targets.push((*e, target));
        }
        Ok(FigureExport { targets })
    }

    /// Takes the newest figures.
    pub fn update(&mut self, figures: &[(String, f64)]) {
        for (export, target) in &mut self.targets {
            let Some(&(_, value)) = figures.iter().find(|(name, _)| name == export.figure) else { continue };
            if !value.is_finite() {
                continue;
            }
            match target {
                Target::Counter(c, last) => {
                    if value > *last {
                        c.inc_by(value - *last);
                        *last = value;
                    }
                }
                Target::Gauge(g) => g.set(value),
            }
        }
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

    const TABLE: &[Export] = &[
        Export::counter("env_steps", "test_env_steps_total", "Steps"),
        Export::counter("sac_s", "test_compute_seconds_total", "Compute").label("part", "sac"),
        Export::counter("reward_s", "test_compute_seconds_total", "Compute").label("part", "reward"),
        Export::gauge("loss", "test_loss", "Loss"),
    ];

    fn figures(v: &[(&str, f64)]) -> Vec<(String, f64)> {
        v.iter().map(|(n, x)| (n.to_string(), *x)).collect()
    }

    #[test]
    fn figures_become_counters_that_follow_their_totals_and_gauges_that_take_their_values() {
        let m = Metrics::new("test");
        let mut e = FigureExport::new(&m, TABLE).unwrap();
        e.update(&figures(&[("env_steps", 100.0), ("sac_s", 1.5), ("loss", 0.7)]));
        e.update(&figures(&[("env_steps", 250.0), ("sac_s", 2.0), ("reward_s", 0.25), ("loss", f64::NAN)]));
        // A total that goes down (what it counts restarted) leaves the counter.
        e.update(&figures(&[("env_steps", 10.0), ("loss", 0.5)]));
        let text = m.render();
        for want in [
            "roved_test_env_steps_total{service=\"test\"} 250",
            "roved_test_compute_seconds_total{part=\"sac\",service=\"test\"} 2",
            "roved_test_compute_seconds_total{part=\"reward\",service=\"test\"} 0.25",
            "roved_test_loss{service=\"test\"} 0.5",
        ] {
            assert!(text.contains(want), "{want} not in\n{text}");
        }
    }

    #[test]
    fn a_table_that_names_a_counter_without_total_or_one_metric_two_ways_is_refused() {
        let m = Metrics::new("test");
        assert!(FigureExport::new(&m, &[Export::counter("a", "test_a", "A")]).is_err());
        let m = Metrics::new("test");
        assert!(FigureExport::new(&m, &[Export::gauge("a", "test_a", "A"), Export::gauge("b", "test_a", "A").label("x", "y")]).is_err());
        let m = Metrics::new("test");
        assert!(FigureExport::new(&m, &[Export::gauge("a", "test_a_total", "A"), Export::counter("b", "test_a_total", "A")]).is_err());
    }

    #[test]
    fn the_process_collector_is_on_metrics_unprefixed() {
        let text = Metrics::new("test").render();
        for want in ["process_cpu_seconds_total{service=\"test\"}", "process_resident_memory_bytes{service=\"test\"}", "process_open_fds{service=\"test\"}"] {
            assert!(text.contains(want), "{want} not in\n{text}");
        }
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
