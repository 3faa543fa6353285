//! Real Meta-World v3 through pyo3: `gymnasium.make("Meta-World/MT1", ...)`
//! for any task name Meta-World knows, its camera frames, and simulator
//! snapshots (episode scene + step state) that another process re-renders
//! pixel-identically. The actor steps it; labellers (and any service that
//! needs frames) re-render from snapshots.
//!
//! Frames follow one rule everywhere: the corner cameras are turned
//! upright (both axes reversed), and shadows, reflections and
//! multisampling are off, so a frame depends only on the state and camera.

use pyo3::prelude::*;
use pyo3::types::PyBytes;
use roved_proto::le;
use std::ffi::CString;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("python.venv {path}: no lib/python3*/site-packages in it; create it with deploy/setup.sh (python3 -m venv .venv && .venv/bin/pip install metaworld packaging)")]
    NoVenv { path: PathBuf },
    #[error("Meta-World: {0}")]
    Python(String),
    #[error("Meta-World returned {got} values where {want} were expected")]
    Shape { got: usize, want: usize },
}

impl From<PyErr> for EnvError {
    fn from(e: PyErr) -> Self {
        EnvError::Python(e.to_string())
    }
}

/// The outcome of one step.
#[derive(Debug, Clone)]
pub struct Step {
    pub obs: Vec<f32>,
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
    pub success: bool,
}

/// What the actor loop needs from an environment.
pub trait Env {
    fn obs_dim(&self) -> usize;
    fn action_dim(&self) -> usize;
    fn reset(&mut self) -> Result<Vec<f32>, EnvError>;
    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError>;
    /// The current episode's scene and step's simulator state, from which
    /// another process re-renders the current frame.
    fn snapshot(&self) -> Result<SimSnapshot, EnvError> {
        Err(EnvError::Python("this environment has no simulator state to snapshot".into()))
    }
    /// The step's simulator state alone (the scene changes only at reset).
    fn sim_state(&self) -> Result<Vec<f64>, EnvError> {
        Ok(self.snapshot()?.state)
    }
}

/// Makes the venv's packages importable and sets MUJOCO_GL; call before
/// the first [`MetaWorld::new`].
pub fn init_python(venv: &Path, mujoco_gl: &str) -> Result<(), EnvError> {
    let site = std::fs::read_dir(venv.join("lib"))
        .ok()
        .and_then(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.path().join("site-packages"))
                .find(|p| p.is_dir() && p.parent().is_some_and(|v| v.file_name().is_some_and(|n| n.to_string_lossy().starts_with("python3"))))
        })
        .ok_or_else(|| EnvError::NoVenv { path: venv.to_path_buf() })?;
    // SAFETY of intent: set before the interpreter (and mujoco) starts, from
    // the one thread that runs Python.
    std::env::set_var("MUJOCO_GL", mujoco_gl);
    std::env::set_var("PYOPENGL_PLATFORM", mujoco_gl);
    Python::attach(|py| -> PyResult<()> {
        py.import("site")?.call_method1("addsitedir", (site.display().to_string(),))?;
        Ok(())
    })?;
    Ok(())
}

pub struct MetaWorld {
    env: Py<PyAny>,
    obs_dim: usize,
    action_dim: usize,
}

const HELPER: &str = include_str!("../python/roved_env.py");

/// Where frames are rendered from: a MuJoCo camera of the task's model,
/// the frame size and how finely meshes are drawn.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub name: String,
    pub width: usize,
    pub height: usize,
    /// Share of the faces kept in each mesh of more than 500 faces when
    /// drawn (quadric simplification, made once when the env is built);
    /// 1.0 draws the model as it is. The physics never sees it.
    pub mesh_detail: f64,
}

impl Camera {
    /// Square frames of `side` pixels from camera `name`, meshes as they are.
    pub fn square(name: &str, side: usize) -> Camera {
        Camera { name: name.into(), width: side, height: side, mesh_detail: 1.0 }
    }
}

/// What reproduces a frame in another process: the episode's scene (the
/// task's randomised placements) and the step's simulator state, as MuJoCo
/// float64 arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct SimSnapshot {
    pub scene: Vec<f64>,
    pub state: Vec<f64>,
}

impl MetaWorld {
    /// A Meta-World MT1 env of `task`, seeded at creation (Meta-World
    /// ignores seeds given to reset). With `fixed_goal` the first goal is
    /// kept for every episode; otherwise each reset samples a new one.
    pub fn new(task: &str, seed: u64, fixed_goal: bool) -> Result<Self, EnvError> {
        Self::make(task, seed, fixed_goal, None)
    }

    /// The same, able to render frames from `camera`. Keep one rendering env
    /// per process: a render env garbage-collected after another made its
    /// GL context leaves the new one rendering black.
    pub fn with_camera(task: &str, seed: u64, fixed_goal: bool, camera: &Camera) -> Result<Self, EnvError> {
        Self::make(task, seed, fixed_goal, Some(camera))
    }

    fn make(task: &str, seed: u64, fixed_goal: bool, camera: Option<&Camera>) -> Result<Self, EnvError> {
        Python::attach(|py| -> Result<Self, EnvError> {
            let code = CString::new(HELPER).expect("helper has no NUL");
            let module = PyModule::from_code(py, &code, c"roved_env.py", c"roved_env")?;
            let (name, w, h, detail) = camera.map(|c| (c.name.as_str(), c.width, c.height, c.mesh_detail)).unwrap_or(("", 0, 0, 1.0));
            let env = module.getattr("Env")?.call1((task, seed, fixed_goal, name, w, h, detail))?;
            let obs_dim: usize = env.getattr("obs_dim")?.extract()?;
            let action_dim: usize = env.getattr("action_dim")?.extract()?;
            Ok(MetaWorld { env: env.unbind(), obs_dim, action_dim })
        })
    }
}

impl MetaWorld {
    /// The current episode's scene and step's state.
    fn snapshot_now(&self) -> Result<SimSnapshot, EnvError> {
        Ok(SimSnapshot { scene: self.doubles("scene")?, state: self.doubles("state")? })
    }

    /// The float64 bytes a helper method returns.
    fn doubles(&self, method: &str) -> Result<Vec<f64>, EnvError> {
        Python::attach(|py| -> Result<Vec<f64>, EnvError> {
            let b = self.env.bind(py).call_method0(method)?;
            Ok(le::decode(b.cast::<PyBytes>().map_err(|e| EnvError::Python(e.to_string()))?.as_bytes()))
        })
    }

    /// The current frame, `height x width x 3` RGB bytes, upright.
    pub fn frame(&self) -> Result<Vec<u8>, EnvError> {
        Python::attach(|py| -> Result<Vec<u8>, EnvError> {
            let b = self.env.bind(py).call_method0("frame")?;
            Ok(b.cast::<PyBytes>().map_err(|e| EnvError::Python(e.to_string()))?.as_bytes().to_vec())
        })
    }

    /// The action of Meta-World's scripted expert for this task
    /// (`metaworld.policies`) at `obs`.
    pub fn expert_action(&self, obs: &[f32]) -> Result<Vec<f32>, EnvError> {
        let bytes = le::encode(obs);
        Python::attach(|py| -> Result<Vec<f32>, EnvError> {
            let b = self.env.bind(py).call_method1("expert_action", (PyBytes::new(py, &bytes),))?;
            Ok(le::decode::<f32>(b.cast::<PyBytes>().map_err(|e| EnvError::Python(e.to_string()))?.as_bytes()))
        })
    }

    /// The frame of a snapshot taken in another env of the same task.
    pub fn render_snapshot(&mut self, snap: &SimSnapshot) -> Result<Vec<u8>, EnvError> {
        Python::attach(|py| -> Result<Vec<u8>, EnvError> {
            let (scene, state) = (PyBytes::new(py, &le::encode(&snap.scene)), PyBytes::new(py, &le::encode(&snap.state)));
            let b = self.env.bind(py).call_method1("render_state", (scene, state))?;
            Ok(b.cast::<PyBytes>().map_err(|e| EnvError::Python(e.to_string()))?.as_bytes().to_vec())
        })
    }
}

impl Env for MetaWorld {
    fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    fn action_dim(&self) -> usize {
        self.action_dim
    }

    fn reset(&mut self) -> Result<Vec<f32>, EnvError> {
        Python::attach(|py| -> Result<Vec<f32>, EnvError> {
            let obs = self.env.bind(py).call_method0("reset")?;
            let obs = le::decode::<f32>(obs.cast::<PyBytes>().map_err(|e| EnvError::Python(e.to_string()))?.as_bytes());
            if obs.len() != self.obs_dim {
                return Err(EnvError::Shape { got: obs.len(), want: self.obs_dim });
            }
            Ok(obs)
        })
    }

    fn snapshot(&self) -> Result<SimSnapshot, EnvError> {
        self.snapshot_now()
    }

    fn sim_state(&self) -> Result<Vec<f64>, EnvError> {
        self.doubles("state")
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        if action.len() != self.action_dim {
            return Err(EnvError::Shape { got: action.len(), want: self.action_dim });
        }
        let bytes = le::encode(action);
        Python::attach(|py| -> Result<Step, EnvError> {
            let out = self.env.bind(py).call_method1("step", (PyBytes::new(py, &bytes),))?;
            let (obs, reward, terminated, truncated, success): (Bound<PyBytes>, f64, bool, bool, f64) = out.extract()?;
            let obs = le::decode::<f32>(obs.as_bytes());
            if obs.len() != self.obs_dim {
                return Err(EnvError::Shape { got: obs.len(), want: self.obs_dim });
            }
            Ok(Step { obs, reward: reward as f32, terminated, truncated, success: success >= 1.0 })
        })
    }
}
