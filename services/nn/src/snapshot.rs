//! Model weights to and from [`roved_proto::NamedTensor`]s.

use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use roved_proto::{Floats, NamedTensor};
use std::collections::HashMap;

#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    #[error("snapshot lacks tensor {0}")]
    Missing(String),
    #[error("tensor {name}: snapshot shape {got:?}, model shape {want:?}")]
    Shape { name: String, got: Vec<usize>, want: Vec<usize> },
    #[error("tensor {name}: {len} values for shape {shape:?}")]
    Length { name: String, len: usize, shape: Vec<u32> },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Every variable of `vars`, sorted by name.
pub fn export(vars: &VarMap) -> candle_core::Result<Vec<NamedTensor>> {
    let data = vars.data().lock().expect("varmap lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    names
        .into_iter()
        .map(|name| {
            let t = data[name].as_tensor();
            Ok(NamedTensor { name: name.clone(), shape: t.dims().iter().map(|&d| d as u32).collect(), data: Floats(t.flatten_all()?.to_vec1::<f32>()?) })
        })
        .collect()
}

/// Sets every variable of `vars` from `tensors`; names and shapes must match.
pub fn import(vars: &VarMap, tensors: &[NamedTensor]) -> Result<(), SnapshotError> {
    let data = vars.data().lock().expect("varmap lock");
    // Check everything before changing anything.
    let mut updates = Vec::with_capacity(data.len());
    for (name, var) in data.iter() {
        let nt = tensors.iter().find(|t| &t.name == name).ok_or_else(|| SnapshotError::Missing(name.clone()))?;
        let want = var.dims().to_vec();
        let got: Vec<usize> = nt.shape.iter().map(|&d| d as usize).collect();
        if got != want {
            return Err(SnapshotError::Shape { name: name.clone(), got, want });
        }
        if nt.data.0.len() != want.iter().product::<usize>() {
            return Err(SnapshotError::Length { name: name.clone(), len: nt.data.0.len(), shape: nt.shape.clone() });
        }
        updates.push((var, Tensor::from_vec(nt.data.0.clone(), want, var.device())?));
    }
    for (var, t) in updates {
        var.set(&t)?;
    }
    Ok(())
}

/// Every variable of `vars` as `{prefix}{name}`, copied to the CPU, into
/// `out` (checkpoints: several networks in one map).
pub fn insert_prefixed(vars: &VarMap, prefix: &str, out: &mut HashMap<String, Tensor>) -> candle_core::Result<()> {
    for (k, v) in vars.data().lock().expect("varmap lock").iter() {
        out.insert(format!("{prefix}{k}"), v.as_tensor().to_device(&Device::Cpu)?);
    }
    Ok(())
}

/// The values `tensors` holds for every variable of `vars` (named
/// `{prefix}{name}`), moved to `device`, checked but not yet set: a caller
/// restoring several networks checks them all before changing any.
pub fn stage_prefixed(vars: &VarMap, prefix: &str, tensors: &HashMap<String, Tensor>, device: &Device) -> candle_core::Result<Vec<(Var, Tensor)>> {
    let mut staged = Vec::new();
    for (k, v) in vars.data().lock().expect("varmap lock").iter() {
        let key = format!("{prefix}{k}");
        let src = tensors.get(&key).ok_or_else(|| candle_core::Error::Msg(format!("no tensor {key}")))?;
        if src.dims() != v.dims() {
            return Err(candle_core::Error::Msg(format!("tensor {key}: shape {:?}, network wants {:?}", src.dims(), v.dims())));
        }
        staged.push((v.clone(), src.to_device(device)?));
    }
    Ok(staged)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Activation, Mlp};
    use candle_core::{DType, Device};
    use candle_nn::VarBuilder;

    fn mlp(vm: &VarMap) -> Mlp {
        Mlp::new(VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu), 3, 4, 2, 1, Activation::Relu, Activation::Tanh).unwrap()
    }

    #[test]
    fn export_import_round_trip_gives_same_outputs() {
        let (a, b) = (VarMap::new(), VarMap::new());
        let (ma, mb) = (mlp(&a), mlp(&b));
        let x = Tensor::new(&[[0.3f32, -1.0, 2.0]], &Device::Cpu).unwrap();
        let before: Vec<f32> = mb.forward(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        import(&b, &export(&a).unwrap()).unwrap();
        let ya: Vec<f32> = ma.forward(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let yb: Vec<f32> = mb.forward(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(ya, yb);
        assert_ne!(before, yb);
    }

    #[test]
    fn mismatched_snapshots_are_refused() {
        let a = VarMap::new();
        mlp(&a);
        let mut t = export(&a).unwrap();
        t[0].shape = vec![9, 9];
        assert!(matches!(import(&a, &t), Err(SnapshotError::Shape { .. })));
        t.remove(0);
        assert!(matches!(import(&a, &t), Err(SnapshotError::Missing(_))));
    }
}
