//! The real simulator through pyo3 (needs the venv made by deploy/setup.sh).

use roved_sim::{init_python, Env, MetaWorld};
use std::path::PathBuf;

fn venv() -> PathBuf {
    std::env::var_os("ROVED_VENV").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv"))
}

#[test]
fn real_meta_world_steps_any_task_and_errors_clearly() {
    init_python(&venv(), "egl").expect("venv with metaworld (run deploy/setup.sh)");
    for task in ["drawer-close-v3", "reach-v3"] {
        let mut env = MetaWorld::new(task, 3, false).unwrap();
        assert_eq!((env.obs_dim(), env.action_dim()), (39, 4));
        let o0 = env.reset().unwrap();
        let mut steps = 0;
        let last = loop {
            let s = env.step(&[0.5, -0.5, 0.1, 0.0]).unwrap();
            steps += 1;
            assert!((0.0..=10.0).contains(&s.reward), "reward {}", s.reward);
            if s.truncated {
                break s;
            }
        };
        assert_eq!(steps, 500, "{task}: episodes are 500 steps");
        assert_ne!(last.obs, o0);
    }
    // Seeded: the same seed gives the same first observation; random goals
    // change the goal (obs[36..39]) between resets, fixed goals do not.
    let (mut a, mut b) = (MetaWorld::new("door-open-v3", 5, false).unwrap(), MetaWorld::new("door-open-v3", 5, false).unwrap());
    let (oa, ob) = (a.reset().unwrap(), b.reset().unwrap());
    assert_eq!(oa, ob);
    assert_ne!(a.reset().unwrap()[36..39], oa[36..39]);
    let mut f = MetaWorld::new("door-open-v3", 5, true).unwrap();
    let g = f.reset().unwrap()[36..39].to_vec();
    assert_eq!(f.reset().unwrap()[36..39], g[..]);

    let err = MetaWorld::new("not-a-task-v3", 1, false).err().unwrap().to_string();
    assert!(err.contains("Invalid MT env name"), "{err}");
    assert!(env_error_on_bad_action());
}

fn env_error_on_bad_action() -> bool {
    let mut env = MetaWorld::new("reach-v3", 1, false).unwrap();
    env.reset().unwrap();
    env.step(&[0.0; 3]).is_err()
}
