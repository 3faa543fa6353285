//! A labeller's worker renders a job's frames from simulator state in its
//! own Meta-World and embeds them: the embeddings equal those of the frames
//! the acting env rendered at the time. (Its own test binary: one
//! rendering env per process.)

use roved_labeller::Worker;
use roved_proto::{Doubles, FrameJob, FrameState};
use roved_sim::{init_python, Camera, Env, MetaWorld};
use roved_vle::preprocess::Rgb8;
use roved_vle::Backbone;
use std::path::{Path, PathBuf};

fn venv() -> PathBuf {
    std::env::var_os("ROVED_VENV").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv"))
}

fn tiny_clip() -> Box<dyn Backbone> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../vle/fixtures/clip-tiny");
    Box::new(roved_vle::Clip::vit(&dir, &candle_core::Device::Cpu).unwrap())
}

#[test]
fn a_jobs_embeddings_are_those_of_the_frames_the_actor_saw() {
    init_python(&venv(), "egl").expect("venv with metaworld (run deploy/setup.sh)");
    let cam = Camera::square("corner", 64);
    let mut worker = Worker::new("drawer-close-v3", cam.clone(), tiny_clip(), "test").unwrap();
    // The "actor": a render-less env of the same task with another seed.
    let mut actor = MetaWorld::new("drawer-close-v3", 11, false).unwrap();
    actor.reset().unwrap();
    let scene = actor.snapshot().unwrap().scene;
    let mut frames = Vec::new();
    for i in 0..12 {
        frames.push(FrameState { seq: 100 + i, state: Doubles(actor.snapshot().unwrap().state) });
        actor.step(&[0.9, -0.4, (i as f32 * 0.5).cos(), 1.0]).unwrap();
    }
    let job = FrameJob { job_id: 5, actor: 0, episode: 0, scene: Doubles(scene), frames, learner_epoch: 0 };
    let rendered: Vec<Rgb8> = worker.render(&job).unwrap();
    let e = worker.embed(&job).unwrap();
    assert_eq!((e.job_id, e.dim, e.seqs.clone()), (5, 16, (100..112).collect::<Vec<_>>()));
    assert!(e.is_consistent());
    assert_eq!((e.backbone.as_str(), e.replica.as_str()), ("clip-vit-b32", "test"));
    // Rendering is deterministic: the same job again gives the same bytes.
    assert_eq!(worker.render(&job).unwrap(), rendered);
    // The arm moved: first and last frames differ.
    let differ = rendered[0].data.iter().zip(&rendered[11].data).filter(|(a, b)| a != b).count();
    assert!(differ > 100, "{differ}");
    // Embeddings are the backbone's of exactly these frames.
    let direct = tiny_clip().embed_frames(&rendered).unwrap();
    assert!(e.data.0.iter().zip(&direct).all(|(a, b)| (a - b).abs() < 1e-6));
    assert_eq!((worker.time.frames, worker.time.jobs), (12, 1));
    // A state of another model's size is an error, not a crash.
    let mut bad = job.clone();
    bad.frames[3].state.0.pop();
    assert!(worker.embed(&bad).unwrap_err().to_string().contains("state of"));
}
