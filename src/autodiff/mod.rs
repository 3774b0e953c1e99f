//! Reverse-mode autodiff at op granularity: a tape of GPU ops, each with a backward closure
//! that owns the tensors it saved. Models are written once as forward code on a `Graph`;
//! `Graph::backward` replays the tape in reverse and returns exact gradients.
//!
//! Frozen parameters and inputs enter the graph without `requires_grad`; an op none of whose
//! inputs requires a gradient records nothing, and a backward closure is told which inputs
//! need gradients so it skips the rest (a frozen ViT weight costs no backward matmul).
mod attn_ops;
mod fused_ops;
mod loss_ops;
mod ops;
mod token_ops;
pub use fused_ops::LinearVars;
pub use ops::LoraAdapter;
pub use token_ops::DropSeed;

use crate::kernels::elementwise;
use crate::tensor::Tensor;
use crate::Result;
use std::cell::{Cell, RefCell};
use std::rc::Rc;
use std::sync::atomic::{AtomicU64, Ordering};

/// A named model parameter. Its value is updated in place by the optimizer, so every clone
/// of `value` sees the new numbers.
#[derive(Clone, Debug)]
pub struct Param {
    pub id: u64,
    pub name: String,
    pub value: Tensor,
    pub trainable: bool,
}

static NEXT_PARAM: AtomicU64 = AtomicU64::new(1);

impl Param {
    pub fn new(name: impl Into<String>, value: Tensor, trainable: bool) -> Self {
        Param {
            id: NEXT_PARAM.fetch_add(1, Ordering::Relaxed),
            name: name.into(),
            value,
            trainable,
        }
    }
}

/// A value on the tape.
#[derive(Clone, Debug)]
pub struct Var {
    pub id: usize,
    pub value: Tensor,
    pub requires_grad: bool,
    /// The graph whose tape holds it (`Graph::id`): a var of another graph is an error.
    pub(crate) graph: u64,
}

impl Var {
    pub fn shape(&self) -> &[usize] {
        self.value.shape()
    }
}

/// Given the output gradient and which inputs need one, the gradients of the inputs.
pub(crate) type BackwardFn = Box<dyn FnOnce(&Tensor, &[bool]) -> Result<Vec<Option<Tensor>>>>;

struct Entry {
    inputs: Vec<usize>,
    backward: Option<BackwardFn>,
    /// The value's shape, which its gradient must have.
    shape: Vec<usize>,
    /// Where the op that made it was recorded (for errors); None for leaves.
    op: Option<&'static std::panic::Location<'static>>,
}

static NEXT_GRAPH: AtomicU64 = AtomicU64::new(1);

pub struct Graph {
    id: u64,
    tape: RefCell<Vec<Entry>>,
    /// Set by the first `backward`, which consumes the backward closures.
    consumed: Cell<bool>,
    /// The first op that was handed a var of another graph (reported by `backward`).
    foreign: RefCell<Option<String>>,
    /// (param id, var id) of every parameter that entered this graph.
    params: RefCell<Vec<(u64, usize)>>,
    /// Their names, in the same order (for errors).
    param_names: RefCell<Vec<String>>,
    /// Var ids of trainable leaves.
    trainable: RefCell<Vec<usize>>,
}

/// Gradients after `Graph::backward`, by var or by parameter.
pub struct Gradients {
    graph: u64,
    by_var: Vec<Option<Tensor>>,
    params: Vec<(u64, usize)>,
}

impl Gradients {
    /// The gradient of `v`; None when it needs none or `v` belongs to another graph.
    pub fn of(&self, v: &Var) -> Option<&Tensor> {
        if v.graph != self.graph {
            return None;
        }
        self.by_var.get(v.id).and_then(|g| g.as_ref())
    }
    pub fn param(&self, p: &Param) -> Option<&Tensor> {
        self.params
            .iter()
            .find(|(id, _)| *id == p.id)
            .and_then(|(_, v)| self.by_var[*v].as_ref())
    }
}

impl Default for Graph {
    fn default() -> Self {
        Graph {
            id: NEXT_GRAPH.fetch_add(1, Ordering::Relaxed),
            tape: RefCell::default(),
            consumed: Cell::new(false),
            foreign: RefCell::default(),
            params: RefCell::default(),
            param_names: RefCell::default(),
            trainable: RefCell::default(),
        }
    }
}

impl Graph {
    pub fn new() -> Self {
        Self::default()
    }

    /// This graph's identity, which its vars carry.
    pub fn id(&self) -> u64 {
        self.id
    }

    fn push(
        &self,
        inputs: Vec<usize>,
        backward: Option<BackwardFn>,
        value: &Tensor,
        op: Option<&'static std::panic::Location<'static>>,
    ) -> usize {
        let mut tape = self.tape.borrow_mut();
        tape.push(Entry {
            inputs,
            backward,
            shape: value.shape().to_vec(),
            op,
        });
        tape.len() - 1
    }

    fn leaf(&self, t: &Tensor, requires_grad: bool) -> Var {
        Var {
            id: self.push(vec![], None, t, None),
            value: t.clone(),
            requires_grad,
            graph: self.id,
        }
    }

    /// A value that needs no gradient (data, frozen weights).
    pub fn input(&self, t: &Tensor) -> Var {
        self.leaf(t, false)
    }

    /// A parameter leaf; a parameter entering twice gets the same var, so its gradients add.
    /// Its first entry decides whether this graph trains it (`checkpoint` relies on that).
    pub fn param(&self, p: &Param) -> Var {
        if let Some(&(_, v)) = self.params.borrow().iter().find(|(id, _)| *id == p.id) {
            return Var {
                id: v,
                value: p.value.clone(),
                requires_grad: self.trainable.borrow().contains(&v),
                graph: self.id,
            };
        }
        let var = self.leaf(&p.value, p.trainable);
        self.params.borrow_mut().push((p.id, var.id));
        self.param_names.borrow_mut().push(p.name.clone());
        if p.trainable {
            self.trainable.borrow_mut().push(var.id);
        }
        var
    }

    /// Stop-gradient: the same value, cut from the tape.
    pub fn detach(&self, v: &Var) -> Var {
        self.input(&v.value)
    }

    /// Record an op's output. When no input needs a gradient nothing is kept for backward.
    /// An input of another graph poisons this one: `backward` reports the op (by the source
    /// line that recorded it).
    #[track_caller]
    pub(crate) fn record(&self, value: Tensor, inputs: &[&Var], backward: BackwardFn) -> Var {
        let op = std::panic::Location::caller();
        if let Some(k) = inputs.iter().position(|v| v.graph != self.id) {
            let mut foreign = self.foreign.borrow_mut();
            if foreign.is_none() {
                *foreign = Some(format!(
                    "the op recorded at {op} got input {k} (var {}) from another graph",
                    inputs[k].id
                ));
            }
        }
        let requires_grad = inputs.iter().any(|v| v.requires_grad);
        let ids = inputs.iter().map(|v| v.id).collect();
        let id = self.push(ids, requires_grad.then_some(backward), &value, Some(op));
        Var {
            id,
            value,
            requires_grad,
            graph: self.id,
        }
    }

    /// Gradient checkpointing: `f(graph, inputs)` runs now without keeping its intermediates
    /// for backward, and runs again during backward, whose pass through the re-run gives the
    /// gradients. The numbers are the same as recording `f` op by op (kernels are
    /// deterministic, dropout masks come from counters); memory held between forward and
    /// backward drops to the segment's inputs and output. `params` lists every parameter `f`
    /// uses, so their gradients reach this graph.
    pub fn checkpoint<F>(&self, inputs: &[&Var], params: &[&Param], f: F) -> Result<Var>
    where
        F: Fn(&Graph, &[Var]) -> Result<Var> + 'static,
    {
        let mut ys = self.checkpoint_multi(inputs, params, move |g, xs| Ok(vec![f(g, xs)?]))?;
        Ok(ys.pop().expect("one output"))
    }

    /// `checkpoint` for a segment with several outputs (a decoder layer's two streams). On
    /// the tape the segment is one entry with a [1] placeholder value, and each output an
    /// entry after it that hands its upstream gradient to the segment; the segment's backward
    /// re-runs `f` and goes back from all the outputs that got a gradient at once.
    pub fn checkpoint_multi<F>(&self, inputs: &[&Var], params: &[&Param], f: F) -> Result<Vec<Var>>
    where
        F: Fn(&Graph, &[Var]) -> Result<Vec<Var>> + 'static,
    {
        let ps: Vec<Param> = params.iter().map(|p| (*p).clone()).collect();
        // forward with nothing requiring a gradient: no op keeps saved tensors
        let ys: Vec<Tensor> = {
            let g = Graph::new();
            let xs: Vec<Var> = inputs.iter().map(|v| g.input(&v.value)).collect();
            g.enter_params(&ps, |_| false);
            let declared = g.param_names.borrow().len();
            let ys = f(&g, &xs)?;
            // a parameter missing from `params` would silently get no gradient
            let missing: Vec<String> = g.param_names.borrow()[declared..].to_vec();
            if !missing.is_empty() {
                return Err(crate::Error::Misuse(format!(
                    "checkpoint: the segment uses parameters not passed in `params`: {}",
                    missing.join(", ")
                )));
            }
            ys.into_iter().map(|y| y.value).collect()
        };
        let mut vars: Vec<Var> = inputs.iter().map(|v| (*v).clone()).collect();
        vars.extend(params.iter().map(|p| self.param(p)));
        let refs: Vec<&Var> = vars.iter().collect();
        let xs: Vec<Tensor> = inputs.iter().map(|v| v.value.clone()).collect();
        // upstream gradients of the outputs, filled by their entries before the segment's runs
        let upstream: Rc<RefCell<Vec<Option<Tensor>>>> =
            Rc::new(RefCell::new(vec![None; ys.len()]));
        let slots = upstream.clone();
        let placeholder = Tensor::zeros(&[1])?;
        let segment = self.record(
            placeholder.clone(),
            &refs,
            Box::new(move |_, need| {
                let g = Graph::new();
                // leaves that need a gradient enter as trainable stand-ins
                let leaves: Vec<Option<Param>> = xs
                    .iter()
                    .zip(need)
                    .map(|(x, &n)| n.then(|| Param::new("checkpoint.input", x.clone(), true)))
                    .collect();
                let in_vars: Vec<Var> = xs
                    .iter()
                    .zip(&leaves)
                    .map(|(x, l)| l.as_ref().map_or_else(|| g.input(x), |p| g.param(p)))
                    .collect();
                g.enter_params(&ps, |i| need[xs.len() + i]);
                let ys = f(&g, &in_vars)?;
                let roots: Vec<(Var, Tensor)> = ys
                    .into_iter()
                    .zip(slots.borrow_mut().iter_mut())
                    .filter_map(|(y, dy)| dy.take().map(|dy| (y, dy)))
                    .collect();
                let grads = g.backward_roots(&roots)?;
                let mut out: Vec<Option<Tensor>> = leaves
                    .iter()
                    .map(|l| l.as_ref().and_then(|p| grads.param(p).cloned()))
                    .collect();
                out.extend(ps.iter().map(|p| grads.param(p).cloned()));
                Ok(out)
            }),
        );
        Ok(ys
            .into_iter()
            .enumerate()
            .map(|(k, y)| {
                let (slots, token) = (upstream.clone(), placeholder.clone());
                self.record(
                    y,
                    &[&segment],
                    Box::new(move |dy, _| {
                        slots.borrow_mut()[k] = Some(dy.clone());
                        Ok(vec![Some(token)])
                    }),
                )
            })
            .collect())
    }

    /// Enter `params` first, parameter i trained here when `trainable(i)` (the first entry
    /// decides, so the segment's own `param` calls see these flags).
    fn enter_params(&self, params: &[Param], trainable: impl Fn(usize) -> bool) {
        for (i, p) in params.iter().enumerate() {
            self.param(&Param {
                trainable: trainable(i),
                ..p.clone()
            });
        }
    }

    /// Gradients of the scalar `loss` ([1]) with respect to every var that requires one.
    pub fn backward(&self, loss: &Var) -> Result<Gradients> {
        if loss.value.numel() != 1 {
            return crate::error::shape_err(
                "backward",
                format!("loss must have one element, got {:?}", loss.shape()),
            );
        }
        self.backward_from(loss, elementwise::full(loss.shape(), 1.0)?)
    }

    /// Gradients given the upstream gradient `dy` of `y` (any shape; `dy` has y's shape).
    pub fn backward_from(&self, y: &Var, dy: Tensor) -> Result<Gradients> {
        self.backward_roots(&[(y.clone(), dy)])
    }

    /// Gradients given upstream gradients of several values at once (a checkpointed
    /// segment's outputs); each `dy` has its value's shape.
    pub fn backward_roots(&self, roots: &[(Var, Tensor)]) -> Result<Gradients> {
        for (y, dy) in roots {
            if dy.shape() != y.shape() {
                return crate::error::shape_err(
                    "backward_from",
                    format!(
                        "gradient {:?} for a value of shape {:?}",
                        dy.shape(),
                        y.shape()
                    ),
                );
            }
            if y.graph != self.id {
                return Err(crate::Error::Misuse(format!(
                    "backward: var {} belongs to another graph",
                    y.id
                )));
            }
        }
        if let Some(e) = self.foreign.borrow().as_ref() {
            return Err(crate::Error::Misuse(format!("backward: {e}")));
        }
        if self.consumed.replace(true) {
            return Err(crate::Error::Misuse(
                "backward: this graph's backward already ran (its tape is consumed); \
                 build a new graph"
                    .into(),
            ));
        }
        let mut tape = self.tape.borrow_mut();
        let mut grads: Vec<Option<Tensor>> = vec![None; tape.len()];
        // A var needs a gradient when it is a trainable leaf or an op output that depends on one.
        let mut needs: Vec<bool> = tape.iter().map(|e| e.backward.is_some()).collect();
        for &v in self.trainable.borrow().iter() {
            needs[v] = true;
        }
        for (y, dy) in roots {
            grads[y.id] = Some(match grads[y.id].take() {
                None => dy.clone(),
                Some(acc) => elementwise::add(&acc, dy)?,
            });
        }
        let last = roots.iter().map(|(y, _)| y.id).max().unwrap_or(0);
        for i in (0..=last).rev() {
            let Some(backward) = tape[i].backward.take() else {
                continue;
            };
            let Some(dy) = grads[i].take() else {
                continue;
            };
            let inputs = tape[i].inputs.clone();
            let mask: Vec<bool> = inputs.iter().map(|&j| needs[j]).collect();
            let dxs = backward(&dy, &mask)?;
            for (k, (&j, dx)) in inputs.iter().zip(dxs).enumerate() {
                // an op may compute a gradient it was not asked for (shared kernels)
                let Some(dx) = dx.filter(|_| needs[j]) else {
                    continue;
                };
                if dx.shape() != tape[j].shape.as_slice() {
                    let op = tape[i].op.map_or("?".into(), |l| l.to_string());
                    return crate::error::shape_err(
                        "backward",
                        format!(
                            "the op recorded at {op} gave input {k} a gradient of shape {:?}; \
                             the input has shape {:?}",
                            dx.shape(),
                            tape[j].shape
                        ),
                    );
                }
                grads[j] = Some(match grads[j].take() {
                    None => dx,
                    // out of place: backward closures may hand the same buffer to two inputs
                    Some(acc) => elementwise::add(&acc, &dx)?,
                });
            }
        }
        Ok(Gradients {
            graph: self.id,
            by_var: grads,
            params: self.params.borrow().clone(),
        })
    }
}
