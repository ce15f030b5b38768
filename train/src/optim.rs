//! Named parameter access, AdamW with PyTorch's semantics, gradient clipping and the learning-rate
//! schedule. State is keyed by parameter path (not burn's random parameter ids), so a model
//! loaded from safetensors resumes with its optimizer state exactly.

use std::collections::BTreeMap;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};

/// A tensor taken out of a module: shape and row-major f32 values.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedTensor {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

/// Batch-norm running statistics: stored with the weights, never trained.
pub fn is_buffer(name: &str) -> bool {
    name.ends_with("running_mean") || name.ends_with("running_var")
}

struct Collect {
    path: Vec<String>,
    out: BTreeMap<String, NamedTensor>,
}

impl ModuleVisitor for Collect {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let tensor = param.val();
        let shape = tensor.dims().to_vec();
        let values = tensor
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .expect("f32 after convert");
        self.out
            .insert(self.path.join("."), NamedTensor { shape, values });
    }
}

/// Every float tensor of `module` (parameters and running statistics) by its path.
pub fn named_tensors<M: Module>(module: &M) -> BTreeMap<String, NamedTensor> {
    let mut c = Collect {
        path: Vec::new(),
        out: BTreeMap::new(),
    };
    module.visit(&mut c);
    c.out
}

/// Number of trainable scalars (running statistics excluded).
pub fn trainable_count<M: Module>(module: &M) -> usize {
    named_tensors(module)
        .iter()
        .filter(|(n, _)| !is_buffer(n))
        .map(|(_, t)| t.values.len())
        .sum()
}

struct Load<'a> {
    path: Vec<String>,
    tensors: &'a BTreeMap<String, NamedTensor>,
    missing: Vec<String>,
    wrong_shape: Vec<String>,
    non_finite: Vec<String>,
    seen: Vec<String>,
}

impl ModuleMapper for Load<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let name = self.path.join(".");
        let dims = tensor.dims();
        let tensor = match self.tensors.get(&name) {
            None => {
                self.missing.push(name);
                tensor
            }
            Some(t) if t.shape != dims => {
                self.wrong_shape
                    .push(format!("{name}: file {:?}, model {:?}", t.shape, dims));
                tensor
            }
            Some(t) if t.values.iter().any(|v| !v.is_finite()) => {
                let i = t.values.iter().position(|v| !v.is_finite()).unwrap_or(0);
                self.non_finite
                    .push(format!("{name}: value {} at flat index {i}", t.values[i]));
                self.seen.push(name);
                tensor
            }
            Some(t) => {
                self.seen.push(name);
                let require_grad = tensor.is_require_grad();
                let loaded = Tensor::<D>::from_data(
                    TensorData::new(t.values.clone(), dims),
                    &tensor.device(),
                );
                loaded.set_require_grad(require_grad)
            }
        };
        Param::from_mapped_value(id, tensor, mapper)
    }
}

/// Replaces every tensor of `module` by the one of the same name. Errors list the non-finite,
/// missing, unexpected and mis-shaped names.
pub fn load_named<M: Module>(
    module: M,
    tensors: &BTreeMap<String, NamedTensor>,
) -> Result<M, String> {
    let mut load = Load {
        path: Vec::new(),
        tensors,
        missing: Vec::new(),
        wrong_shape: Vec::new(),
        non_finite: Vec::new(),
        seen: Vec::new(),
    };
    let module = module.map(&mut load);
    let unexpected: Vec<&String> = tensors
        .keys()
        .filter(|k| {
            !load.seen.contains(k)
                && !load
                    .wrong_shape
                    .iter()
                    .any(|w| w.starts_with(&format!("{k}:")))
        })
        .collect();
    if !load.non_finite.is_empty() {
        return Err(format!("non-finite weights: {:?}", load.non_finite));
    }
    if load.missing.is_empty() && load.wrong_shape.is_empty() && unexpected.is_empty() {
        Ok(module)
    } else {
        Err(format!(
            "missing {:?}; unexpected {:?}; wrong shape {:?}",
            load.missing, unexpected, load.wrong_shape
        ))
    }
}

/// AdamW hyper-parameters; defaults are PyTorch's (`torch.optim.AdamW`), not burn's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

/// First and second moments of one parameter, flattened.
#[derive(Debug, Clone)]
struct Moments {
    m: Tensor<1>,
    v: Tensor<1>,
}

/// AdamW state: step count and moments by parameter path.
#[derive(Debug, Default)]
pub struct AdamW {
    pub config: AdamWConfig,
    pub step: u64,
    moments: BTreeMap<String, Moments>,
}

impl AdamW {
    pub fn new(config: AdamWConfig) -> Self {
        Self {
            config,
            step: 0,
            moments: BTreeMap::new(),
        }
    }

    /// One update of every parameter that has a gradient, after scaling the gradients by
    /// `grad_scale` (clipping). Torch's AdamW: decoupled decay p *= 1 - lr wd, then
    /// p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps).
    pub fn step<M: Module>(
        &mut self,
        module: M,
        grads: &mut GradientsParams,
        lr: f64,
        grad_scale: f64,
    ) -> M {
        self.step += 1;
        let mut mapper = AdamWMapper {
            path: Vec::new(),
            grads,
            opt: self,
            lr,
            grad_scale,
        };
        module.map(&mut mapper)
    }

    /// The moments as named tensors `m.<path>` / `v.<path>` for checkpoints.
    pub fn export(&self) -> BTreeMap<String, NamedTensor> {
        let mut out = BTreeMap::new();
        for (name, mo) in &self.moments {
            for (prefix, t) in [("m", &mo.m), ("v", &mo.v)] {
                let values = t
                    .clone()
                    .into_data()
                    .convert::<f32>()
                    .try_to_vec::<f32>()
                    .expect("f32 after convert");
                out.insert(
                    format!("{prefix}.{name}"),
                    NamedTensor {
                        shape: vec![values.len()],
                        values,
                    },
                );
            }
        }
        out
    }

    /// Restores moments written by [`AdamW::export`].
    pub fn import(
        config: AdamWConfig,
        step: u64,
        tensors: &BTreeMap<String, NamedTensor>,
        device: &burn::tensor::Device,
    ) -> Result<Self, String> {
        let mut moments = BTreeMap::new();
        for (name, t) in tensors {
            let Some(path) = name.strip_prefix("m.") else {
                continue;
            };
            let v = tensors
                .get(&format!("v.{path}"))
                .ok_or_else(|| format!("optimizer state has m.{path} but no v.{path}"))?;
            let to = |x: &NamedTensor| {
                Tensor::<1>::from_data(TensorData::new(x.values.clone(), [x.values.len()]), device)
            };
            moments.insert(path.to_string(), Moments { m: to(t), v: to(v) });
        }
        Ok(Self {
            config,
            step,
            moments,
        })
    }
}

struct AdamWMapper<'a> {
    path: Vec<String>,
    grads: &'a mut GradientsParams,
    opt: &'a mut AdamW,
    lr: f64,
    grad_scale: f64,
}

impl ModuleMapper for AdamWMapper<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let Some(grad) = self.grads.remove::<D>(id) else {
            return Param::from_mapped_value(id, tensor, mapper);
        };
        let cfg = self.opt.config;
        let name = self.path.join(".");
        let dims = tensor.dims();
        let n: usize = dims.iter().product();
        let require_grad = tensor.is_require_grad();
        let p = tensor.inner();
        let g = if self.grad_scale == 1.0 {
            grad
        } else {
            grad.mul_scalar(self.grad_scale)
        }
        .reshape([n]);
        let (m, v) = match self.opt.moments.remove(&name) {
            Some(mo) => (
                mo.m.mul_scalar(cfg.beta1) + g.clone().mul_scalar(1.0 - cfg.beta1),
                mo.v.mul_scalar(cfg.beta2) + g.square().mul_scalar(1.0 - cfg.beta2),
            ),
            None => (
                g.clone().mul_scalar(1.0 - cfg.beta1),
                g.square().mul_scalar(1.0 - cfg.beta2),
            ),
        };
        let t = self.opt.step as i32;
        let bias1 = 1.0 - cfg.beta1.powi(t);
        let bias2 = 1.0 - cfg.beta2.powi(t);
        let denom = v
            .clone()
            .sqrt()
            .div_scalar(bias2.sqrt())
            .add_scalar(cfg.eps);
        let update = (m.clone() / denom)
            .mul_scalar(self.lr / bias1)
            .reshape(dims);
        let decayed = if cfg.weight_decay == 0.0 {
            p
        } else {
            p.mul_scalar(1.0 - self.lr * cfg.weight_decay)
        };
        let updated = Tensor::from_inner(decayed - update).set_require_grad(require_grad);
        self.opt.moments.insert(name, Moments { m, v });
        Param::from_mapped_value(id, updated, mapper)
    }
}

struct GradNorm<'a> {
    grads: &'a GradientsParams,
    sum_sq: f64,
}

impl ModuleVisitor for GradNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            self.sum_sq += f64::from(g.square().sum().into_scalar::<f32>());
        }
    }
}

/// Global L2 norm of all gradients of `module`.
pub fn grad_norm<M: Module>(module: &M, grads: &GradientsParams) -> f64 {
    let mut v = GradNorm { grads, sum_sq: 0.0 };
    module.visit(&mut v);
    v.sum_sq.sqrt()
}

/// Learning-rate schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Schedule {
    Constant,
    /// Linear warm-up then cosine decay to zero at the last step.
    Cosine,
}

impl std::str::FromStr for Schedule {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "constant" => Ok(Self::Constant),
            "cosine" => Ok(Self::Cosine),
            other => Err(format!(
                "unknown schedule {other:?}: expected constant or cosine"
            )),
        }
    }
}

/// Learning rate at optimizer step `step` (0-based) of `total`, with `warmup` linear steps.
pub fn learning_rate(schedule: Schedule, base: f64, step: u64, total: u64, warmup: u64) -> f64 {
    if step < warmup {
        return base * (step + 1) as f64 / warmup as f64;
    }
    match schedule {
        Schedule::Constant => base,
        Schedule::Cosine => {
            let span = total.saturating_sub(warmup).max(1) as f64;
            let progress = ((step - warmup) as f64 / span).min(1.0);
            0.5 * base * (1.0 + (std::f64::consts::PI * progress).cos())
        }
    }
}
