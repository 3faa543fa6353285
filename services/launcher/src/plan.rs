//! Which processes a run starts and how they find each other on loopback.

use roved_runtime::config::RunConfig;

/// Processes in start order as (service, instance): labeller replicas,
/// the oracle and router first, so that the learner finds them; the actor
/// last. The router runs when labels are asked for or frames embedded.
pub fn services(cfg: &RunConfig) -> Vec<(&'static str, String)> {
    let mut out: Vec<(&'static str, String)> = (0..cfg.vle.replicas).map(|i| ("labeller", format!("labeller-{i}"))).collect();
    let mut named = |s: &'static str| out.push((s, s.to_string()));
    if cfg.run.method.needs_oracle() {
        named("oracle");
    }
    if cfg.run.method.needs_oracle() || cfg.renders_frames() {
        named("router");
    }
    named("learner");
    named("actor");
    out
}

/// One process of the run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Proc {
    /// The service (binary `roved-<service>`).
    pub service: String,
    /// The instance name (the service's, or `labeller-<i>` for a replica).
    pub name: String,
    pub listen: String,
    pub connect: Vec<String>,
    pub metrics_addr: String,
}

/// Every service (and the launcher's own monitor session, named
/// "launcher") listens on its own loopback port and connects to every
/// process started before it: a full mesh that needs no scouting, with one
/// opener per pair. (When both ends of a pair open links to each other at
/// once and links authenticate, Zenoh can refuse both.) A process that
/// restarts opens its links again; those opened to it are reopened by
/// their openers, which retry their configured endpoints.
pub fn loopback(cfg: &RunConfig) -> Vec<Proc> {
    let mut names = services(cfg);
    names.push(("launcher", "launcher".into()));
    let endpoint = |i: usize| format!("tcp/127.0.0.1:{}", cfg.zenoh.base_port as usize + i);
    names
        .iter()
        .enumerate()
        .map(|(i, (service, name))| Proc {
            service: service.to_string(),
            name: name.clone(),
            listen: endpoint(i),
            connect: (0..i).map(endpoint).chain(cfg.zenoh.connect.iter().cloned()).collect(),
            metrics_addr: format!("127.0.0.1:{}", cfg.zenoh.metrics_base_port as usize + i),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use roved_runtime::config::Method;

    #[test]
    fn every_pair_is_linked_once_by_the_later_process_and_ports_are_distinct() {
        let cfg = RunConfig::default();
        let p = loopback(&cfg);
        assert_eq!(p.iter().map(|p| p.name.as_str()).collect::<Vec<_>>(), ["oracle", "router", "learner", "actor", "launcher"]);
        for (i, x) in p.iter().enumerate() {
            for (j, y) in p.iter().enumerate() {
                let opens = x.connect.contains(&y.listen);
                assert_eq!(opens, j < i, "{} opens a link to {}: {opens}", x.name, y.name);
            }
        }
        let mut ports: Vec<_> = p.iter().map(|x| x.metrics_addr.clone()).collect();
        ports.dedup();
        assert_eq!(ports.len(), 5);
        let sac = RunConfig { run: roved_runtime::config::RunSection { method: Method::SacGt, ..Default::default() }, ..Default::default() };
        assert_eq!(loopback(&sac).iter().map(|p| p.name.as_str()).collect::<Vec<_>>(), ["learner", "actor", "launcher"]);
    }

    #[test]
    fn labeller_replicas_start_first_and_bring_the_router() {
        let mut cfg = RunConfig { run: roved_runtime::config::RunSection { method: Method::SacGt, ..Default::default() }, ..Default::default() };
        cfg.vle.replicas = 2;
        let p = loopback(&cfg);
        let names: Vec<_> = p.iter().map(|p| (p.service.as_str(), p.name.as_str())).collect();
        assert_eq!(
            names,
            [
                ("labeller", "labeller-0"),
                ("labeller", "labeller-1"),
                ("router", "router"),
                ("learner", "learner"),
                ("actor", "actor"),
                ("launcher", "launcher")
            ]
        );
    }
}
