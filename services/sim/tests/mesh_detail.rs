//! Frames drawn with simplified meshes (`Camera::mesh_detail`) look like
//! the full model's, and the physics does not change. Its own test binary:
//! rendering envs in one process share their GL objects, so the full
//! model's frames are all rendered before the simplified env exists.

use roved_sim::{init_python, Camera, Env, MetaWorld, SimSnapshot};
use std::path::PathBuf;

fn venv() -> PathBuf {
    std::env::var_os("ROVED_VENV").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv"))
}

/// Observations and snapshots of a rollout of fixed actions.
fn rollout(env: &mut MetaWorld) -> (Vec<Vec<f32>>, Vec<SimSnapshot>) {
    let (mut obs, mut snaps) = (vec![env.reset().unwrap()], Vec::new());
    for i in 0..60 {
        let a = [(i as f32 * 0.21).sin(), (i as f32 * 0.13).cos(), -0.4, if i % 20 < 10 { 1.0 } else { -1.0 }];
        obs.push(env.step(&a).unwrap().obs);
        if i % 6 == 5 {
            snaps.push(env.snapshot().unwrap());
        }
    }
    (obs, snaps)
}

#[test]
fn simplified_meshes_draw_nearly_the_same_frames_and_leave_the_physics_alone() {
    init_python(&venv(), "egl").expect("venv with metaworld (run deploy/setup.sh)");
    let full_cam = Camera::square("corner", 64);
    let mut full = MetaWorld::with_camera("drawer-close-v3", 5, false, &full_cam).unwrap();
    let (obs_full, snaps) = rollout(&mut full);
    let frames_full: Vec<Vec<u8>> = snaps.iter().map(|s| full.render_snapshot(s).unwrap()).collect();

    let bad = Camera { mesh_detail: 0.0, ..full_cam.clone() };
    let e = MetaWorld::with_camera("drawer-close-v3", 5, false, &bad).err().expect("a mesh detail of 0 is refused").to_string();
    assert!(e.contains("mesh detail 0"), "{e}");

    let simple_cam = Camera { mesh_detail: 0.2, ..full_cam };
    let mut simple = MetaWorld::with_camera("drawer-close-v3", 5, false, &simple_cam).unwrap();
    let (obs_simple, _) = rollout(&mut simple);
    assert_eq!(obs_full, obs_simple, "the same seed and actions must give the same observations whatever the mesh detail");

    let (mut changed, mut far, mut sum) = (0usize, 0usize, 0u64);
    let mut bytes = 0usize;
    for (snap, want) in snaps.iter().zip(&frames_full) {
        let got = simple.render_snapshot(snap).unwrap();
        assert_eq!(got.len(), want.len());
        for (px_got, px_want) in got.chunks(3).zip(want.chunks(3)) {
            let d = px_got.iter().zip(px_want).map(|(a, b)| a.abs_diff(*b)).max().unwrap_or(0);
            changed += usize::from(d > 0);
            far += usize::from(d > 32);
            sum += px_got.iter().zip(px_want).map(|(a, b)| u64::from(a.abs_diff(*b))).sum::<u64>();
        }
        bytes += got.len();
    }
    let pixels = bytes / 3;
    let mean = sum as f64 / bytes as f64;
    println!("{changed} of {pixels} pixels changed, {far} by more than 32 levels; mean difference {mean:.2} levels");
    // The simplified meshes are drawn (some pixels change), and the frames
    // stay close: a mean difference of a few levels, fewer than 5 % of the
    // pixels (the arm's edges) far off.
    assert!(changed > pixels / 100, "only {changed} of {pixels} pixels changed: the simplified meshes were not drawn");
    assert!(mean < 4.0, "mean difference {mean:.2} levels per channel");
    assert!(far * 20 < pixels, "{far} of {pixels} pixels off by more than 32 levels");
}
