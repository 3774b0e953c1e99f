//! LayerNorm over the last dimension.
use super::{Init, Module};
use crate::autodiff::{Graph, Param, Var};
use crate::rng::Rng;
use crate::Result;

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
