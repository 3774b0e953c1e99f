//! Linear (with optional LoRA adapters on column ranges), LayerNorm and a two-layer MLP.
use super::{Init, Module};
use crate::autodiff::{Graph, LoraAdapter, Param, Var};
use crate::rng::Rng;
use crate::Result;

/// A rank-r adapter on output columns `col..col + out` of a Linear: y[:, cols] += x A^T B^T.
/// A is kaiming-uniform, B zeros, so training starts from the base model (scale 1).
#[derive(Clone)]
pub struct Lora {
    pub a: Param,
    pub b: Param,
    pub col: usize,
}

#[derive(Clone)]
pub struct Linear {
    pub weight: Param,
    pub bias: Option<Param>,
    pub lora: Vec<Lora>,
}

impl Linear {
    /// `name.weight` (out, in) and `name.bias` with PyTorch's default init.
    pub fn new(name: &str, inp: usize, out: usize, bias: bool, rng: &Rng, trainable: bool) -> Self {
        Linear {
            weight: Init::KaimingUniform { fan_in: inp }.param(
                &format!("{name}.weight"),
                &[out, inp],
                rng,
                trainable,
            ),
            bias: bias.then(|| {
                Init::FanInUniform { fan_in: inp }.param(
                    &format!("{name}.bias"),
                    &[out],
                    rng,
                    trainable,
                )
            }),
            lora: Vec::new(),
        }
    }

    pub fn in_features(&self) -> usize {
        self.weight.value.shape()[1]
    }

    /// Add a trainable adapter of `rank` on output columns `col..col + width`.
    pub fn add_lora(&mut self, name: &str, rank: usize, col: usize, width: usize, rng: &Rng) {
        let inp = self.in_features();
        self.lora.push(Lora {
            a: Init::KaimingUniform { fan_in: inp }.param(
                &format!("{name}.lora_a"),
                &[rank, inp],
                rng,
                true,
            ),
            b: Init::Zeros.param(&format!("{name}.lora_b"), &[width, rank], rng, true),
            col,
        });
    }

    pub fn forward(&self, g: &Graph, x: &Var) -> Result<Var> {
        let w = g.param(&self.weight);
        let b = self.bias.as_ref().map(|b| g.param(b));
        let vars: Vec<(Var, Var, usize)> = self
            .lora
            .iter()
            .map(|l| (g.param(&l.a), g.param(&l.b), l.col))
            .collect();
        let adapters: Vec<LoraAdapter> = vars
            .iter()
            .map(|(a, b, col)| LoraAdapter { a, b, col: *col })
            .collect();
        g.linear_lora(x, &w, b.as_ref(), &adapters)
    }
}

impl Module for Linear {
    fn params(&self) -> Vec<&Param> {
        let mut p = vec![&self.weight];
        p.extend(self.bias.as_ref());
        for l in &self.lora {
            p.push(&l.a);
            p.push(&l.b);
        }
        p
    }
}

#[derive(Clone)]
pub struct LayerNorm {
    pub weight: Param,
    pub bias: Param,
    pub eps: f32,
}

impl LayerNorm {
    pub fn new(name: &str, d: usize, eps: f32, rng: &Rng, trainable: bool) -> Self {
        LayerNorm {
            weight: Init::Ones.param(&format!("{name}.weight"), &[d], rng, trainable),
            bias: Init::Zeros.param(&format!("{name}.bias"), &[d], rng, trainable),
            eps,
        }
    }
    pub fn forward(&self, g: &Graph, x: &Var) -> Result<Var> {
        g.layernorm(x, &g.param(&self.weight), &g.param(&self.bias), self.eps)
    }
}

impl Module for LayerNorm {
    fn params(&self) -> Vec<&Param> {
        vec![&self.weight, &self.bias]
    }
}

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
