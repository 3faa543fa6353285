//! A labeller replica's work, free of messaging: restore each frame's
//! simulator state in this process's own Meta-World, render it from the
//! configured camera, embed the frames with the frozen image tower F_I
//! (paper Eq. 3). Replicas hold no run state, so any number can come and go.

pub mod episodes;
pub mod report;
pub mod rollouts;

use roved_proto::{Floats, FrameEmbeddings, FrameJob};
use roved_runtime::config::RunConfig;
use roved_runtime::metrics::Export;
use roved_sim::{Camera, EnvError, MetaWorld, SimSnapshot};
use roved_vle::preprocess::Rgb8;
use roved_vle::{Backbone, BackboneSpec};
use std::path::Path;
use std::time::{Duration, Instant};

#[derive(Debug, thiserror::Error)]
pub enum LabelError {
    #[error("rendering: {0}")]
    Render(#[from] EnvError),
    #[error("embedding: {0}")]
    Embed(#[from] roved_vle::BackboneError),
}

/// The backbone a run's config asks for.
pub fn backbone_spec(cfg: &RunConfig) -> BackboneSpec {
    BackboneSpec::named(cfg.vle.backbone.as_str(), Path::new(&cfg.vle.weights), Path::new(&cfg.python.venv)).expect("every BackboneKind has a spec")
}

/// The camera a run's config fixes.
pub fn camera(cfg: &RunConfig) -> Camera {
    let side = cfg.vle.frame_size();
    Camera { mesh_detail: cfg.vle.mesh_detail, ..Camera::square(&cfg.vle.camera, side) }
}

/// The replica's heartbeat figures on `/metrics` (its frames are counted
/// by backbone as each job is answered: `roved_labeller_frames_total`).
pub const EXPORTS: &[Export] = &[
    Export::counter("jobs", "labeller_jobs_total", "Frame jobs rendered and embedded"),
    Export::counter("render_s", "labeller_render_seconds_total", "Time spent rendering frames from their simulator states"),
    Export::counter("embed_s", "labeller_embed_seconds_total", "Time spent embedding frames with the image tower"),
];

/// Time spent, for the heartbeat and the throughput report.
#[derive(Debug, Default, Clone, Copy)]
pub struct WorkTime {
    pub frames: u64,
    pub jobs: u64,
    pub render: Duration,
    pub embed: Duration,
}

pub struct Worker {
    env: MetaWorld,
    backbone: Box<dyn Backbone>,
    instance: String,
    camera: Camera,
    pub time: WorkTime,
}

impl Worker {
    /// A worker on `task` (any seed: every frame's scene comes with its job).
    pub fn new(task: &str, camera: Camera, backbone: Box<dyn Backbone>, instance: &str) -> Result<Self, EnvError> {
        let mut env = MetaWorld::with_camera(task, 0, false, &camera)?;
        // gymnasium renders only after a reset.
        roved_sim::Env::reset(&mut env)?;
        Ok(Worker { env, backbone, instance: instance.to_string(), camera, time: WorkTime::default() })
    }

    pub fn backbone(&self) -> &dyn Backbone {
        self.backbone.as_ref()
    }

    /// Renders the frames of `job`.
    pub fn render(&mut self, job: &FrameJob) -> Result<Vec<Rgb8>, EnvError> {
        let (w, h) = (self.camera.width, self.camera.height);
        job.frames
            .iter()
            .map(|f| {
                let snap = SimSnapshot { scene: job.scene.0.clone(), state: f.state.0.clone() };
                Ok(Rgb8 { width: w, height: h, data: self.env.render_snapshot(&snap)? })
            })
            .collect()
    }

    /// Renders and embeds `job`'s frames.
    pub fn embed(&mut self, job: &FrameJob) -> Result<FrameEmbeddings, LabelError> {
        let t = Instant::now();
        let frames = self.render(job)?;
        let t2 = Instant::now();
        let data = self.backbone.embed_frames(&frames).map_err(roved_vle::BackboneError::from)?;
        self.time.render += t2 - t;
        self.time.embed += t2.elapsed();
        self.time.frames += frames.len() as u64;
        self.time.jobs += 1;
        Ok(FrameEmbeddings {
            job_id: job.job_id,
            actor: job.actor,
            seqs: job.frames.iter().map(|f| f.seq).collect(),
            dim: self.backbone.embed_dim() as u32,
            data: Floats(data),
            replica: self.instance.clone(),
            backbone: self.backbone.name().to_string(),
            learner_epoch: job.learner_epoch,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use roved_runtime::metrics::{FigureExport, Metrics};

    #[test]
    fn the_replicas_figures_register_under_their_metric_names() {
        let m = Metrics::new("labeller");
        let mut e = FigureExport::new(&m, EXPORTS).unwrap();
        e.update(&[("jobs".into(), 4.0), ("render_s".into(), 0.5), ("embed_s".into(), 1.25)]);
        let text = m.render();
        for want in [
            "roved_labeller_jobs_total{service=\"labeller\"} 4",
            "roved_labeller_render_seconds_total{service=\"labeller\"} 0.5",
            "roved_labeller_embed_seconds_total{service=\"labeller\"} 1.25",
        ] {
            assert!(text.contains(want), "{want} not in\n{text}");
        }
    }
}
