//! A multi-layer perceptron.

use candle_core::{Result, Tensor};
use candle_nn::{linear, Linear, Module, VarBuilder};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Relu,
    /// LeakyReLU with slope 0.01, written `0.99 relu(x) + 0.01 x` (one
    /// cheap backward instead of candle's composite one).
    LeakyRelu,
    Tanh,
    Identity,
}

impl Activation {
    pub fn apply(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Activation::Relu => x.relu(),
            Activation::LeakyRelu => (x.relu()? * 0.99)? + (x * 0.01)?,
            Activation::Tanh => x.tanh(),
            Activation::Identity => Ok(x.clone()),
        }
    }
}

/// `input -> hidden x layers -> output`, `hidden_act` between layers and
/// `output_act` at the end. Layer `i` is stored under `l{i}.weight/bias`.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
    hidden_act: Activation,
    output_act: Activation,
}

impl Mlp {
    pub fn new(vb: VarBuilder, input: usize, hidden: usize, layers: usize, output: usize, hidden_act: Activation, output_act: Activation) -> Result<Self> {
        let mut dims = vec![input];
        dims.extend(std::iter::repeat_n(hidden, layers));
        dims.push(output);
        let layers = dims.windows(2).enumerate().map(|(i, w)| linear(w[0], w[1], vb.pp(format!("l{i}")))).collect::<Result<Vec<_>>>()?;
        Ok(Mlp { layers, hidden_act, output_act })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h)?;
            h = if i == last { self.output_act.apply(&h)? } else { self.hidden_act.apply(&h)? };
        }
        Ok(h)
    }
}
