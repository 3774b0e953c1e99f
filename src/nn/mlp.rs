//! A two-layer MLP (the ViT's, and DrivoR's heads with ReLU).
use super::{Linear, Module};
use crate::autodiff::{Graph, LinearVars, Param, Var};
use crate::rng::Rng;
use crate::Result;

/// The nonlinearity between an `Mlp`'s two layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    Gelu,
    Relu,
}

/// fc1 -> activation -> fc2.
#[derive(Clone)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
    pub act: Activation,
}

impl Mlp {
    /// `layers` names the two layers under `name` (timm's `fc1`, `fc2`; DrivoR's heads `lin0`,
    /// `lin1`): the names of their parameters, which also seed their init. `dims` is
    /// [input, hidden, output].
    pub fn new(
        name: &str,
        layers: [&str; 2],
        dims: [usize; 3],
        act: Activation,
        rng: &Rng,
        trainable: bool,
    ) -> Self {
        let [d, hidden, out] = dims;
        let [first, second] = layers.map(|l| format!("{name}.{l}"));
        Mlp {
            fc1: Linear::new(&first, d, hidden, true, rng, trainable),
            fc2: Linear::new(&second, hidden, out, true, rng, trainable),
            act,
        }
    }
    pub fn forward(&self, g: &Graph, x: &Var) -> Result<Var> {
        if self.act == Activation::Gelu && self.fc1.lora.is_empty() && self.fc2.lora.is_empty() {
            // the fused op: the same numbers, two kernels fewer each way
            let lin = |l: &Linear| (g.param(&l.weight), l.bias.as_ref().map(|b| g.param(b)));
            let ((w1, b1), (w2, b2)) = (lin(&self.fc1), lin(&self.fc2));
            let fc1 = LinearVars {
                w: &w1,
                b: b1.as_ref(),
            };
            let fc2 = LinearVars {
                w: &w2,
                b: b2.as_ref(),
            };
            return g.mlp_gelu(x, fc1, fc2);
        }
        let h = self.fc1.forward(g, x)?;
        let h = match self.act {
            Activation::Gelu => g.gelu(&h)?,
            Activation::Relu => g.relu(&h)?,
        };
        self.fc2.forward(g, &h)
    }
}

impl Module for Mlp {
    fn params(&self) -> Vec<&Param> {
        let mut p = self.fc1.params();
        p.extend(self.fc2.params());
        p
    }
}
