//! Files of `runs/<name>/`.

use roved_proto::{EvalResult, Heartbeat};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

pub const METRICS_HEADER: &str = "env_steps,eval_success_rate,mean_episode_return,oracle_labels_used,wall_s,policy_version,vle_trusted,vle_flipped,vle_uncertain,vle_oracle,trusted_precision,flipped_precision,vle_label_accuracy";

/// The header before ROVED's columns (older runs' files read the same).
const METRICS_HEADER_V1: &str = "env_steps,eval_success_rate,mean_episode_return,oracle_labels_used,wall_s,policy_version";

/// ROVED's columns of a row: the learner's counts of the router's
/// decisions so far and, with the scripted oracle, the agreement of the
/// trusted, flipped and VLE labels with the ground truth (diagnostics that
/// never reach the learner). Empty where a run has none.
pub const VLE_FIGURES: [(&str, &str); 7] = [
    ("learner", "vle_trusted"),
    ("learner", "vle_flipped"),
    ("learner", "vle_uncertain"),
    ("learner", "vle_oracle"),
    ("router", "trusted_precision"),
    ("router", "flipped_precision"),
    ("router", "vle_label_accuracy"),
];

/// `metrics.csv`: one row per evaluation.
pub struct MetricsCsv {
    file: std::fs::File,
}

impl MetricsCsv {
    pub fn create(path: &Path) -> std::io::Result<Self> {
        let mut file = std::fs::File::create(path)?;
        writeln!(file, "{METRICS_HEADER}")?;
        Ok(MetricsCsv { file })
    }

    /// Opens an existing file to add rows (a resumed run).
    pub fn append(path: &Path) -> std::io::Result<Self> {
        Ok(MetricsCsv { file: std::fs::OpenOptions::new().append(true).open(path)? })
    }

    /// One evaluation's row; `vle` holds the [`VLE_FIGURES`] (none: empty).
    pub fn row(&mut self, e: &EvalResult, oracle_used: u64, wall_s: f64, vle: &[Option<f64>]) -> std::io::Result<()> {
        let extra: Vec<String> =
            (0..VLE_FIGURES.len()).map(|i| vle.get(i).copied().flatten().filter(|v| v.is_finite()).map(|v| format!("{v}")).unwrap_or_default()).collect();
        writeln!(
            self.file,
            "{},{:.4},{:.3},{},{:.1},{},{}",
            e.env_steps,
            e.success_rate,
            e.mean_return,
            oracle_used,
            wall_s,
            e.policy_version,
            extra.join(",")
        )?;
        self.file.flush()
    }
}

/// One parsed row of `metrics.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub env_steps: u64,
    pub success: f64,
    pub mean_return: f64,
    pub oracle_used: u64,
    pub wall_s: f64,
}

pub fn read_metrics(path: &Path) -> Result<Vec<Row>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut lines = text.lines();
    if !matches!(lines.next(), Some(METRICS_HEADER | METRICS_HEADER_V1)) {
        return Err(format!("{}: not a roved metrics.csv (header differs)", path.display()));
    }
    lines
        .enumerate()
        .map(|(i, l)| {
            let f: Vec<&str> = l.split(',').collect();
            let bad = || format!("{} line {}: {l:?}", path.display(), i + 2);
            if f.len() < 5 {
                return Err(bad());
            }
            Ok(Row {
                env_steps: f[0].parse().map_err(|_| bad())?,
                success: f[1].parse().map_err(|_| bad())?,
                mean_return: f[2].parse().map_err(|_| bad())?,
                oracle_used: f[3].parse().map_err(|_| bad())?,
                wall_s: f[4].parse().map_err(|_| bad())?,
            })
        })
        .collect()
}

/// One line of `roved report`'s table: what a run reached and at what cost.
pub fn report_line(name: &str, rows: &[Row], threshold: f64) -> String {
    let last = rows.last();
    let best = rows.iter().map(|r| r.success).fold(f64::NAN, f64::max);
    let reached = rows.iter().find(|r| r.success >= threshold);
    let fmt_reached = reached.map(|r| format!("{} steps / {:.0} s / {} labels", r.env_steps, r.wall_s, r.oracle_used)).unwrap_or_else(|| "not reached".into());
    match last {
        None => format!("| {name} | no evaluations | | | |"),
        Some(l) => format!("| {name} | {} | {:.2} | {:.2} | {fmt_reached} | {} | {:.0} |", l.env_steps, l.success, best, l.oracle_used, l.wall_s),
    }
}

pub const REPORT_HEADER: &str = "| run | env steps | final success | best success | first >= threshold (steps / wall / labels) | oracle labels | wall s |\n| --- | --- | --- | --- | --- | --- | --- |";

/// The service that runs as replicas with instance names of their own.
pub const REPLICATED: &str = "labeller";

/// The latest heartbeat of each service of the run, as written to
/// `summary.json`.
#[derive(Default)]
pub struct Summary {
    pub latest: BTreeMap<String, Heartbeat>,
    /// Instance name to service of every process the run is known to have.
    known: BTreeMap<String, String>,
    /// How many labeller replicas of other names are kept (a deployment's,
    /// whose replicas are named by their hosts).
    max_replicas: usize,
    /// Heartbeats of instances that are not the run's.
    pub refused: u64,
}

impl Summary {
    /// A summary of the (instance, service) pairs the launcher starts.
    pub fn new(instances: impl IntoIterator<Item = (String, String)>) -> Self {
        Summary { known: instances.into_iter().collect(), ..Default::default() }
    }

    /// A summary of a deployment: each of `singletons` with its instance
    /// named after its service, and up to `max_replicas` labeller replicas
    /// of any other names.
    pub fn deployment(singletons: &[&str], max_replicas: usize) -> Self {
        Summary { known: singletons.iter().map(|s| (s.to_string(), s.to_string())).collect(), max_replicas, ..Default::default() }
    }

    /// Keeps the latest heartbeat per known instance (each singleton's is
    /// named after its service, `learner`, `actor`, ...; the launcher's
    /// replicas `labeller-<i>`) and per replica within the deployment's
    /// limit; any other is counted and dropped, so foreign peers cannot
    /// grow the summary.
    pub fn observe(&mut self, hb: Heartbeat) {
        let known = self.known.get(&hb.instance) == Some(&hb.service);
        let replica = hb.service == REPLICATED
            && !self.known.contains_key(&hb.instance)
            && match self.latest.get(&hb.instance) {
                Some(seen) => seen.service == REPLICATED,
                None => self.latest.values().filter(|h| h.service == REPLICATED && !self.known.contains_key(&h.instance)).count() < self.max_replicas,
            };
        if !known && !replica {
            self.refused += 1;
            return;
        }
        self.latest.insert(hb.instance.clone(), hb);
    }

    pub fn figure(&self, service: &str, name: &str) -> Option<f64> {
        self.latest.get(service).and_then(|h| h.figure(name))
    }

    pub fn finished(&self, service: &str) -> bool {
        self.latest.get(service).is_some_and(|h| h.finished)
    }

    pub fn to_json(&self, wall_s: f64, exit: &BTreeMap<String, Option<i32>>, restarts: &BTreeMap<String, u32>) -> serde_json::Value {
        let mut services = serde_json::Map::new();
        for (name, hb) in &self.latest {
            let figures: serde_json::Map<String, serde_json::Value> =
                hb.figures.iter().map(|(k, v)| (k.clone(), if v.is_finite() { serde_json::json!(v) } else { serde_json::Value::Null })).collect();
            services.insert(name.clone(), serde_json::json!({ "finished": hb.finished, "figures": figures }));
        }
        serde_json::json!({ "wall_s": wall_s, "services": services, "exit_codes": exit, "restarts": restarts, "refused_heartbeats": self.refused })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heartbeats_of_instances_the_launcher_did_not_start_are_refused() {
        let mut s = Summary::new([("learner".to_string(), "learner".to_string()), ("labeller-0".into(), "labeller".into())]);
        let hb = |service: &str, instance: &str| Heartbeat {
            service: service.into(),
            instance: instance.into(),
            uptime_s: 1.0,
            figures: vec![("x".into(), 1.0)],
            finished: false,
        };
        s.observe(hb("learner", "learner"));
        s.observe(hb("labeller", "labeller-0"));
        for i in 0..2000 {
            s.observe(hb("actor", &format!("fake-{i}")));
        }
        s.observe(hb("actor", "learner"));
        assert_eq!((s.latest.len(), s.refused), (2, 2001));
        assert_eq!(s.figure("learner", "x"), Some(1.0));
    }

    #[test]
    fn a_deployment_keeps_its_singletons_and_replicas_up_to_the_limit() {
        let mut s = Summary::deployment(&["learner", "actor"], 3);
        let hb =
            |service: &str, instance: &str| Heartbeat { service: service.into(), instance: instance.into(), uptime_s: 1.0, figures: vec![], finished: false };
        s.observe(hb("learner", "learner"));
        for i in 0..10 {
            s.observe(hb("labeller", &format!("c0ffee{i}")));
        }
        // A replica seen before is kept up to date; one named like a
        // singleton is not a replica.
        s.observe(hb("labeller", "c0ffee0"));
        s.observe(hb("labeller", "actor"));
        s.observe(hb("router", "c0ffee1"));
        assert_eq!(s.latest.keys().collect::<Vec<_>>(), ["c0ffee0", "c0ffee1", "c0ffee2", "learner"]);
        assert_eq!(s.refused, 9);
        assert_eq!(s.latest["c0ffee1"].service, "labeller");
    }

    #[test]
    fn metrics_round_trip() {
        let dir = std::env::temp_dir().join(format!("roved-rundir-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("metrics.csv");
        let mut m = MetricsCsv::create(&p).unwrap();
        let e = EvalResult { actor: 0, env_steps: 10_000, policy_version: 9, episodes: 10, success_rate: 0.8, mean_return: 1234.5 };
        m.row(&e, 250, 61.0, &[Some(10.0), Some(2.0), None, Some(3.0), Some(0.9), Some(f64::NAN), Some(0.5)]).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.ends_with(",9,10,2,,3,0.9,,0.5\n"), "{text}");
        let rows = read_metrics(&p).unwrap();
        assert_eq!(rows, vec![Row { env_steps: 10_000, success: 0.8, mean_return: 1234.5, oracle_used: 250, wall_s: 61.0 }]);
        let line = report_line("a", &rows, 0.8);
        assert_eq!(line, "| a | 10000 | 0.80 | 0.80 | 10000 steps / 61 s / 250 labels | 250 | 61 |");
        assert!(report_line("b", &rows, 0.9).contains("not reached"));
        std::fs::write(&p, "x,y\n").unwrap();
        assert!(read_metrics(&p).unwrap_err().contains("header"));
    }
}
