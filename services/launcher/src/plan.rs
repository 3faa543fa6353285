//! Which processes a run starts and how they find each other on loopback.

use roved_runtime::config::{Method, RunConfig};

/// Services in start order (the oracle and router first, so that the
/// learner finds them; the actor last).
pub fn services(method: Method) -> Vec<&'static str> {
    match method {
        Method::Pebble => vec!["oracle", "router", "learner", "actor"],
        Method::SacGt => vec!["learner", "actor"],
    }
}

/// One process of the run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Proc {
    pub name: String,
    pub listen: String,
    pub connect: Vec<String>,
    pub metrics_addr: String,
}

/// Every service (and the launcher's own monitor session, named
/// "launcher") listens on its own loopback port and connects to all the
/// others: a full mesh that needs no scouting.
pub fn loopback(cfg: &RunConfig) -> Vec<Proc> {
    let mut names: Vec<&str> = services(cfg.run.method);
    names.push("launcher");
    let endpoint = |i: usize| format!("tcp/127.0.0.1:{}", cfg.zenoh.base_port as usize + i);
    names
        .iter()
        .enumerate()
        .map(|(i, name)| Proc {
            name: name.to_string(),
            listen: endpoint(i),
            connect: (0..names.len()).filter(|&j| j != i).map(endpoint).chain(cfg.zenoh.connect.iter().cloned()).collect(),
            metrics_addr: format!("127.0.0.1:{}", cfg.zenoh.metrics_base_port as usize + i),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn full_mesh_without_self_and_distinct_ports() {
        let cfg = RunConfig::default();
        let p = loopback(&cfg);
        assert_eq!(p.iter().map(|p| p.name.as_str()).collect::<Vec<_>>(), ["oracle", "router", "learner", "actor", "launcher"]);
        for x in &p {
            assert_eq!(x.connect.len(), 4);
            assert!(!x.connect.contains(&x.listen));
        }
        let mut ports: Vec<_> = p.iter().map(|x| x.metrics_addr.clone()).collect();
        ports.dedup();
        assert_eq!(ports.len(), 5);
    }
}
