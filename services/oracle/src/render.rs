//! Frames for the oracles that judge images: a thread that owns this
//! process's Meta-World env (and its GL context) re-renders simulator
//! snapshots from the run's camera, by the same rules as the labeller
//! (corner cameras upright, no shadows or reflections), and encodes them
//! as PNG. Nothing is rendered for the scripted teacher.

use roved_sim::{Camera, Env, EnvError, MetaWorld, SimSnapshot};
use std::path::Path;
use std::sync::mpsc;

/// One frame as an RGB image, `height x width x 3` bytes, upright.
pub struct Rgb {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

/// Encodes an RGB image as PNG.
pub fn png(img: &Rgb) -> Result<Vec<u8>, String> {
    if img.data.len() != img.width * img.height * 3 {
        return Err(format!("an RGB image of {}x{} holds {} bytes, not {}", img.width, img.height, img.width * img.height * 3, img.data.len()));
    }
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, img.width as u32, img.height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(|e| e.to_string())?;
    w.write_image_data(&img.data).map_err(|e| e.to_string())?;
    w.finish().map_err(|e| e.to_string())?;
    Ok(out)
}

type Reply = tokio::sync::oneshot::Sender<Result<Vec<Vec<u8>>, String>>;

/// The render thread's handle; cheap to clone.
#[derive(Clone)]
pub struct Renderer {
    jobs: mpsc::Sender<(Vec<SimSnapshot>, Reply)>,
    /// Doubles in a step's state and an episode's scene of this task.
    pub state_len: usize,
    pub scene_len: usize,
}

impl Renderer {
    /// Starts the thread, which starts Python with the venv's packages
    /// (Python and Meta-World run on one thread only) and an env of `task`
    /// rendering from `camera`; returns once it renders (a missing venv, an
    /// unknown task or camera stops here).
    pub fn start(task: &str, camera: Camera, venv: &Path, mujoco_gl: &str) -> Result<Renderer, EnvError> {
        let (jobs, inbox) = mpsc::channel::<(Vec<SimSnapshot>, Reply)>();
        let (ready_tx, ready_rx) = mpsc::channel::<Result<(usize, usize), EnvError>>();
        let (task, venv, mujoco_gl) = (task.to_string(), venv.to_path_buf(), mujoco_gl.to_string());
        std::thread::Builder::new()
            .name("oracle-render".into())
            .spawn(move || {
                let made = (|| -> Result<MetaWorld, EnvError> {
                    roved_sim::init_python(&venv, &mujoco_gl)?;
                    let mut env = MetaWorld::with_camera(&task, 0, false, &camera)?;
                    env.reset()?;
                    Ok(env)
                })();
                let mut env = match made.and_then(|env| Ok((env.snapshot()?, env))) {
                    Ok((snap, env)) => {
                        let _ = ready_tx.send(Ok((snap.state.len(), snap.scene.len())));
                        env
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                for (snaps, reply) in inbox {
                    let frames = snaps
                        .iter()
                        .map(|s| {
                            let data = env.render_snapshot(s).map_err(|e| e.to_string())?;
                            png(&Rgb { width: camera.width, height: camera.height, data })
                        })
                        .collect();
                    let _ = reply.send(frames);
                }
            })
            .map_err(|e| EnvError::Python(format!("cannot start the render thread: {e}")))?;
        let (state_len, scene_len) = ready_rx.recv().map_err(|_| EnvError::Python("the render thread stopped at start".into()))??;
        Ok(Renderer { jobs, state_len, scene_len })
    }

    /// The PNG frames of `snaps`, in order.
    pub async fn pngs(&self, snaps: Vec<SimSnapshot>) -> Result<Vec<Vec<u8>>, String> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        self.jobs.send((snaps, tx)).map_err(|_| "the render thread stopped".to_string())?;
        rx.await.map_err(|_| "the render thread stopped".to_string())?
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_rgb_image_becomes_a_png_that_decodes_to_the_same_pixels() {
        let data: Vec<u8> = (0..4 * 3 * 3).map(|i| (i * 7) as u8).collect();
        let bytes = png(&Rgb { width: 4, height: 3, data: data.clone() }).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        let mut reader = png::Decoder::new(std::io::Cursor::new(bytes)).read_info().unwrap();
        let mut back = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut back).unwrap();
        assert_eq!((info.width, info.height, info.color_type), (4, 3, png::ColorType::Rgb));
        assert_eq!(&back[..info.buffer_size()], &data[..]);
        assert!(png(&Rgb { width: 4, height: 4, data }).is_err(), "a buffer of the wrong size");
    }
}
