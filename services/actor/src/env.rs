//! Real Meta-World v3 through pyo3: `gymnasium.make("Meta-World/MT1", ...)`
//! for any task name Meta-World knows.

use pyo3::prelude::*;
use pyo3::types::PyBytes;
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

fn floats(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

impl MetaWorld {
    /// A Meta-World MT1 env of `task`, seeded at creation (Meta-World
    /// ignores seeds given to reset). With `fixed_goal` the first goal is
    /// kept for every episode; otherwise each reset samples a new one.
    pub fn new(task: &str, seed: u64, fixed_goal: bool) -> Result<Self, EnvError> {
        Python::attach(|py| -> Result<Self, EnvError> {
            let code = CString::new(HELPER).expect("helper has no NUL");
            let module = PyModule::from_code(py, &code, c"roved_env.py", c"roved_env")?;
            let env = module.getattr("Env")?.call1((task, seed, fixed_goal))?;
            let obs_dim: usize = env.getattr("obs_dim")?.extract()?;
            let action_dim: usize = env.getattr("action_dim")?.extract()?;
            Ok(MetaWorld { env: env.unbind(), obs_dim, action_dim })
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
            let obs = floats(obs.cast::<PyBytes>().map_err(|e| EnvError::Python(e.to_string()))?.as_bytes());
            if obs.len() != self.obs_dim {
                return Err(EnvError::Shape { got: obs.len(), want: self.obs_dim });
            }
            Ok(obs)
        })
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        if action.len() != self.action_dim {
            return Err(EnvError::Shape { got: action.len(), want: self.action_dim });
        }
        let bytes: Vec<u8> = action.iter().flat_map(|a| a.to_le_bytes()).collect();
        Python::attach(|py| -> Result<Step, EnvError> {
            let out = self.env.bind(py).call_method1("step", (PyBytes::new(py, &bytes),))?;
            let (obs, reward, terminated, truncated, success): (Bound<PyBytes>, f64, bool, bool, f64) = out.extract()?;
            let obs = floats(obs.as_bytes());
            if obs.len() != self.obs_dim {
                return Err(EnvError::Shape { got: obs.len(), want: self.obs_dim });
            }
            Ok(Step { obs, reward: reward as f32, terminated, truncated, success: success >= 1.0 })
        })
    }
}
