//! Frames re-rendered from a snapshot (scene + state) are the frames
//! rendered at the time (labellers re-render what the actor saw).
//! Its own test binary: one rendering env per process.

use roved_sim::{init_python, Camera, Env, MetaWorld};
use std::path::PathBuf;

fn venv() -> PathBuf {
    std::env::var_os("ROVED_VENV").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv"))
}

#[test]
fn a_frame_re_rendered_from_its_snapshot_is_pixel_identical() {
    init_python(&venv(), "egl").expect("venv with metaworld (run deploy/setup.sh)");
    let cam = Camera::square("corner", 96);
    let mut env = MetaWorld::with_camera("drawer-close-v3", 7, false, &cam).unwrap();
    env.reset().unwrap();
    for i in 0..40 {
        env.step(&[0.8, (i as f32 * 0.3).sin(), -0.3, 0.5]).unwrap();
    }
    let (frame, snap) = (env.frame().unwrap(), env.snapshot().unwrap());
    assert_eq!(frame.len(), 96 * 96 * 3);
    // A new episode: a new random drawer placement and goal, another arm pose.
    env.reset().unwrap();
    for _ in 0..25 {
        env.step(&[-0.7, 0.6, 0.4, -1.0]).unwrap();
    }
    let elsewhere = env.frame().unwrap();
    let differ = frame.iter().zip(&elsewhere).filter(|(a, b)| a != b).count();
    assert!(differ > 500, "the scene should look different by now ({differ} bytes differ)");
    let again = env.render_snapshot(&snap).unwrap();
    let wrong = frame.iter().zip(&again).filter(|(a, b)| a != b).count();
    assert_eq!(wrong, 0, "{wrong} of {} bytes differ after restoring the snapshot", frame.len());
    // A snapshot of another model's size is refused.
    let mut bad = snap.clone();
    bad.state.pop();
    assert!(env.render_snapshot(&bad).unwrap_err().to_string().contains("state of"));
}
