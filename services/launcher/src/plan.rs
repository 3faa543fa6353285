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
/// "launcher") listens on its own loopback port and connects to all the
/// others: a full mesh that needs no scouting.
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
            connect: (0..names.len()).filter(|&j| j != i).map(endpoint).chain(cfg.zenoh.connect.iter().cloned()).collect(),
            metrics_addr: format!("127.0.0.1:{}", cfg.zenoh.metrics_base_port as usize + i),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use roved_runtime::config::Method;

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
