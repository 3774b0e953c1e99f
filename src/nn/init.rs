//! Parameter initialisers, deterministic by seed.
use crate::autodiff::Param;
use crate::rng::Rng;
use crate::tensor::{numel, Tensor};

#[derive(Clone, Copy, Debug)]
pub enum Init {
    Zeros,
    Ones,
    Constant(f32),
    /// N(0, std^2)
    Normal(f32),
    /// U(-b, b) with b = sqrt(6 / ((1 + a^2) fan_in)), a = sqrt(5): PyTorch's default for
    /// Linear weights and LoRA's A.
    KaimingUniform {
        fan_in: usize,
    },
    /// U(-b, b) with b = sqrt(6 / (fan_in + fan_out)): PyTorch's `xavier_uniform_`
    /// (nn.MultiheadAttention's in_proj_weight).
    XavierUniform {
        fan_in: usize,
        fan_out: usize,
    },
    /// U(-1/sqrt(fan_in), 1/sqrt(fan_in)): PyTorch's default Linear bias.
    FanInUniform {
        fan_in: usize,
    },
}

impl Init {
    pub fn values(self, n: usize, rng: &mut Rng) -> Vec<f32> {
        match self {
            Init::Zeros => vec![0.0; n],
            Init::Ones => vec![1.0; n],
            Init::Constant(c) => vec![c; n],
            Init::Normal(std) => (0..n).map(|_| rng.normal() * std).collect(),
            Init::KaimingUniform { fan_in } => {
                let b = (6.0 / (6.0 * fan_in.max(1) as f32)).sqrt();
                (0..n).map(|_| rng.range(-b, b)).collect()
            }
            Init::XavierUniform { fan_in, fan_out } => {
                let b = (6.0 / (fan_in + fan_out).max(1) as f32).sqrt();
                (0..n).map(|_| rng.range(-b, b)).collect()
            }
            Init::FanInUniform { fan_in } => {
                let b = 1.0 / (fan_in.max(1) as f32).sqrt();
                (0..n).map(|_| rng.range(-b, b)).collect()
            }
        }
    }

    /// A parameter named `name`, its values drawn from `rng.fork(name)`.
    pub fn param(self, name: &str, shape: &[usize], rng: &Rng, trainable: bool) -> Param {
        let v = self.values(numel(shape), &mut rng.fork(name));
        Param::new(
            name,
            Tensor::from_slice(&v, shape).expect("init shape"),
            trainable,
        )
    }
}
