use super::*;
use roved_sim::{SimSnapshot, Step};

/// A 5-step episodic toy env: obs = [t], reward = t, success at t >= 3;
/// its "simulator state" is [t], its scene [resets so far].
struct Toy {
    t: u32,
    actions: Vec<Vec<f32>>,
    resets: u32,
}

impl Env for Toy {
    fn obs_dim(&self) -> usize {
        39
    }
    fn action_dim(&self) -> usize {
        4
    }
    fn reset(&mut self) -> Result<Vec<f32>, EnvError> {
        self.t = 0;
        self.resets += 1;
        Ok(vec![0.0; 39])
    }
    fn snapshot(&self) -> Result<SimSnapshot, EnvError> {
        Ok(SimSnapshot { scene: vec![self.resets as f64], state: vec![self.t as f64] })
    }
    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        self.actions.push(action.to_vec());
        self.t += 1;
        Ok(Step { obs: vec![self.t as f32; 39], reward: self.t as f32, terminated: false, truncated: self.t == 5, success: self.t >= 3 })
    }
}

fn cfg() -> RunConfig {
    let mut c = RunConfig::default();
    c.run.total_env_steps = 23;
    c.actor.num_seed_steps = 7;
    c.actor.eval_every = 10;
    c.actor.eval_episodes = 2;
    c.actor.transition_batch = 4;
    c.sac.hidden = 8;
    c
}

fn toy() -> Toy {
    Toy { t: 0, actions: vec![], resets: 0 }
}

/// Controls that allow every step.
fn unlimited() -> Controls {
    let c = Controls::default();
    c.allowed_env_steps.store(u64::MAX, Ordering::Relaxed);
    c
}

fn never() -> bool {
    false
}

#[test]
fn streams_every_step_once_in_order_with_episodes_and_evals() {
    let cfg = cfg();
    let controls = unlimited();
    let mut actor = Actor::new(&cfg, 0, 39, 4, &controls, &never).unwrap();
    let (mut env, mut eval) = (toy(), toy());
    let (mut seqs, mut episodes, mut evals) = (vec![], vec![], vec![]);
    let steps = actor
        .run(&mut env, &mut eval, &mut |o| match o {
            Outgoing::Transitions(b) => {
                assert!(b.transitions.len() <= 4);
                seqs.extend(b.transitions.iter().map(|t| (t.seq, t.episode, t.t, t.gt_reward)));
            }
            Outgoing::Episode(e) => episodes.push(e),
            Outgoing::Eval(e) => evals.push(e),
            Outgoing::States(_) => panic!("no states without labellers"),
        })
        .unwrap();
    assert_eq!(steps, 23);
    assert_eq!(seqs.iter().map(|s| s.0).collect::<Vec<_>>(), (0..23).collect::<Vec<_>>());
    assert_eq!(seqs[5], (5, 1, 0, 1.0), "second episode starts at t = 0");
    assert_eq!(episodes.len(), 4);
    assert!(episodes.iter().all(|e| e.length == 5 && e.success && e.gt_return == 15.0));
    // Evaluations at 10, 20 and the final 23 steps, 2 episodes each.
    assert_eq!(evals.iter().map(|e| e.env_steps).collect::<Vec<_>>(), vec![10, 20, 23]);
    assert!(evals.iter().all(|e| e.success_rate == 1.0 && e.mean_return == 15.0));
    assert_eq!(eval.actions.len(), 3 * 2 * 5);
    // Seed steps act uniformly at random in [-1, 1].
    assert!(env.actions[..7].iter().flatten().all(|a| (-1.0..=1.0).contains(a)));
}

#[test]
fn waits_at_the_allowance_after_flushing() {
    let cfg = cfg();
    let controls = Controls::default();
    controls.allowed_env_steps.store(6, Ordering::Relaxed);
    let sent = std::sync::atomic::AtomicU64::new(0);
    let calls = std::sync::atomic::AtomicU64::new(0);
    // Stop once the actor has been waiting a while at the allowance.
    let stop = || calls.fetch_add(1, Ordering::Relaxed) > 200;
    let mut actor = Actor::new(&cfg, 0, 39, 4, &controls, &stop).unwrap();
    let (mut env, mut eval) = (toy(), toy());
    let steps = actor
        .run(&mut env, &mut eval, &mut |o| {
            if let Outgoing::Transitions(b) = o {
                sent.fetch_add(b.transitions.len() as u64, Ordering::Relaxed);
            }
        })
        .unwrap();
    assert_eq!(steps, 6);
    assert_eq!(sent.load(Ordering::Relaxed), 6, "a partial batch must be flushed before waiting");
}

#[test]
fn policy_is_hot_swapped_by_version() {
    let cfg = cfg();
    let mut holder = PolicyHolder::new(&cfg, 39, 4).unwrap();
    let other = PolicyHolder::new(&cfg, 39, 4).unwrap();
    let snap = |v| WeightSnapshot { kind: roved_proto::ModelKind::Policy, version: v, env_steps: 0, tensors: snapshot::export(&other.vars).unwrap() };
    assert!(holder.offer(&snap(3)).unwrap());
    assert!(!holder.offer(&snap(2)).unwrap(), "older snapshots are ignored");
    assert_eq!(holder.version(), Some(3));
    let obs = vec![0.1; 39];
    assert_eq!(holder.mean(&obs).unwrap(), other.mean(&obs).unwrap());
    let bad = WeightSnapshot { tensors: vec![], ..snap(9) };
    assert!(holder.offer(&bad).is_err());
    assert_eq!(holder.version(), Some(3));

    // Offered weights are picked up by the running actor.
    let controls = unlimited();
    *controls.weights.lock().unwrap() = Some(snap(1));
    let mut actor = Actor::new(&cfg, 0, 39, 4, &controls, &never).unwrap();
    let (mut env, mut eval) = (toy(), toy());
    actor.run(&mut env, &mut eval, &mut |_| {}).unwrap();
    assert_eq!(actor.policy.version(), Some(1));
}

#[test]
fn snapshots_of_another_shape_or_from_the_far_future_are_refused_before_the_actor_sees_them() {
    let cfg = cfg();
    let check = SnapshotCheck::new(&cfg, 39, 4).unwrap();
    let other = PolicyHolder::new(&cfg, 39, 4).unwrap();
    let good = WeightSnapshot { kind: roved_proto::ModelKind::Policy, version: 5, env_steps: 0, tensors: snapshot::export(&other.vars).unwrap() };
    let n = cfg.run.total_env_steps;
    assert_eq!(check.refusal(&good, n), None);
    let with = |f: &dyn Fn(&mut WeightSnapshot)| {
        let mut s = good.clone();
        f(&mut s);
        check.refusal(&s, n)
    };
    assert_eq!(with(&|s| s.tensors.clear()), Some("tensor_names"));
    assert_eq!(with(&|s| s.tensors[1] = s.tensors[0].clone()), Some("tensor_names"), "a name twice, another missing");
    assert_eq!(with(&|s| s.tensors[0].name = "critic.w".into()), Some("tensor_names"));
    assert_eq!(with(&|s| s.tensors[0].shape.push(1)), Some("tensor_shape"));
    assert_eq!(
        with(&|s| {
            s.tensors[0].data.0.pop();
        }),
        Some("tensor_data")
    );
    assert_eq!(with(&|s| s.tensors[0].data.0[0] = f32::NAN), Some("tensor_data"));
    assert_eq!(with(&|s| s.kind = roved_proto::ModelKind::RewardEnsemble), Some("wrong_kind"));
    assert_eq!(with(&|s| s.version = u64::MAX), Some("version_beyond_horizon"));
    // The run's last update (23 steps, one update each, plus the reset's) is fine.
    assert_eq!(with(&|s| s.version = 23 + cfg.sac.reset_updates), None);
    // A version the learner cannot have reached in the steps it allowed.
    let ahead = WeightSnapshot { version: 10 + cfg.sac.reset_updates + 2, ..good.clone() };
    assert_eq!(check.refusal(&ahead, 10), Some("version_ahead_of_run"));
    assert_eq!(check.refusal(&ahead, 11), None);
}

#[test]
fn a_snapshot_the_policy_cannot_load_is_dropped_and_the_actor_runs_on() {
    let cfg = cfg();
    let controls = unlimited();
    *controls.weights.lock().unwrap() = Some(WeightSnapshot { kind: roved_proto::ModelKind::Policy, version: 9, env_steps: 0, tensors: vec![] });
    let mut actor = Actor::new(&cfg, 0, 39, 4, &controls, &never).unwrap();
    let (mut env, mut eval) = (toy(), toy());
    assert_eq!(actor.run(&mut env, &mut eval, &mut |_| {}).unwrap(), 23);
    assert_eq!(actor.policy.version(), None);
}

#[test]
fn with_frames_each_batch_is_followed_by_its_states_and_episode_scene_stamped_with_the_learners_epoch() {
    let mut cfg = cfg();
    cfg.run.total_env_steps = 12;
    let controls = unlimited();
    controls.learner_epoch.store(77, Ordering::Relaxed);
    let run = |cfg: &RunConfig| {
        let mut actor = Actor::new(cfg, 0, 39, 4, &controls, &never).unwrap();
        let mut sent = vec![];
        actor
            .run(&mut toy(), &mut toy(), &mut |o| match o {
                Outgoing::Transitions(b) => sent.push((b, None)),
                Outgoing::States(s) => sent.last_mut().expect("states follow their transitions").1 = Some(s),
                _ => {}
            })
            .unwrap();
        sent
    };
    // Without labeller replicas no states are sent.
    assert!(run(&cfg).iter().all(|(_, s)| s.is_none()));
    cfg.vle.replicas = 2;
    let sent = run(&cfg);
    for (b, s) in &sent {
        // A batch never spans episodes; its states are those of its steps'
        // observations (the toy's state before step t is [t]) with that
        // episode's scene (the toy's scene is the reset count: episode e
        // had reset e + 1).
        let e = b.transitions[0].episode;
        assert!(b.transitions.iter().all(|t| t.episode == e));
        let s = s.as_ref().expect("every batch has its states");
        assert_eq!((s.actor, s.episode, &s.scene), (b.actor, e, &Doubles(vec![(e + 1) as f64])));
        assert_eq!((b.learner_epoch, s.learner_epoch), (77, 77), "both name the learner the actor steps for");
        let want: Vec<FrameState> = b.transitions.iter().map(|t| FrameState { seq: t.seq, state: Doubles(vec![t.t as f64]) }).collect();
        assert_eq!(s.frames, want);
    }
    assert_eq!(sent.iter().map(|(b, _)| b.transitions.len()).sum::<usize>(), 12);
}

#[test]
fn run_controls_past_the_runs_length_are_refused() {
    let cfg = cfg();
    let check = ControlCheck::new(&cfg);
    let n = cfg.run.total_env_steps;
    let ok = RunControl { allowed_env_steps: n, start_seq: 10, start_episode: 2, stop: false, learner_epoch: 1 };
    assert_eq!(check.refusal(&ok), None);
    assert_eq!(check.refusal(&RunControl { stop: true, ..ok.clone() }), None);
    assert_eq!(check.refusal(&RunControl { allowed_env_steps: u64::MAX, ..ok.clone() }), Some("beyond_horizon"));
    assert_eq!(check.refusal(&RunControl { start_seq: n + 1, ..ok.clone() }), Some("beyond_horizon"));
    assert_eq!(check.refusal(&RunControl { start_episode: n + 1, ..ok }), Some("beyond_horizon"));
}

#[test]
fn a_control_from_a_new_learner_stops_the_actor_and_changes_nothing_else() {
    let c = Controls::default();
    let first = RunControl { allowed_env_steps: 500, start_seq: 0, start_episode: 0, stop: false, learner_epoch: 7 };
    assert_eq!(c.take(&first), Take::Taken);
    assert_eq!(c.take(&RunControl { allowed_env_steps: 900, start_seq: 400, ..first.clone() }), Take::Taken);
    assert_eq!((c.allowed_env_steps.load(Ordering::Relaxed), c.start_seq.load(Ordering::Relaxed)), (900, 400));
    assert!(!c.stop.load(Ordering::Relaxed));
    // A learner resumed from an earlier checkpoint, with a new epoch.
    let resumed = RunControl { allowed_env_steps: 1200, start_seq: 300, start_episode: 1, stop: false, learner_epoch: 8 };
    assert_eq!(c.take(&resumed), Take::NowSuperseded);
    assert_eq!(c.take(&resumed), Take::Superseded);
    assert!(c.stop.load(Ordering::Relaxed) && c.superseded.load(Ordering::Relaxed));
    assert_eq!((c.allowed_env_steps.load(Ordering::Relaxed), c.start_seq.load(Ordering::Relaxed)), (900, 400), "the old learner's grant stands");
}

#[test]
fn a_finished_actor_waits_for_the_learner_to_confirm_its_last_steps() {
    let c = std::sync::Arc::new(Controls::default());
    let control = RunControl { allowed_env_steps: 1000, start_seq: 950, start_episode: 1, stop: false, learner_epoch: 7 };
    c.take(&control);
    assert!(!c.wait_received(1000, Duration::from_millis(100), &never), "950 of 1000 confirmed: it gives up after the timeout");
    let (c2, later) = (c.clone(), RunControl { start_seq: 1000, ..control });
    let confirm = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(100));
        c2.take(&later);
    });
    assert!(c.wait_received(1000, Duration::from_secs(10), &never));
    confirm.join().unwrap();
    let stopped = Controls::default();
    stopped.stop.store(true, Ordering::Relaxed);
    assert!(!stopped.wait_received(1000, Duration::from_secs(10), &never), "a stopped run ends the wait at once");
}
