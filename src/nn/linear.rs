//! Linear, with optional LoRA adapters on column ranges.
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
