//! The optimizer the authors' trainer uses, written out so that it matches PyTorch and can be
//! checkpointed by parameter name: `torch.optim.Adam` with *coupled* L2 weight decay
//! (g ← g + λθ before the moments; not AdamW), after `clip_grad_norm_` on the **global** L2
//! norm of all gradients (burn's `GradientClipping::Norm` clips each tensor on its own,
//! rust-stack.md §1.3). Also the Polyak/EMA update of target networks.
//!
//! State is keyed by the parameter's module path (`blocks.0.attn.c_attn.weight`), the same
//! names as the safetensors weights, so that a checkpoint restores into a freshly built module
//! whatever its `ParamId`s are.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::prelude::*;
use burn::tensor::TensorData;
use safetensors::tensor::{Dtype, TensorView};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Adam's settings (PyTorch's names and defaults, except where noted).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamSettings {
    /// β₁. PyTorch: 0.9.
    pub beta1: f64,
    /// β₂. PyTorch: 0.999.
    pub beta2: f64,
    /// ε. PyTorch: 1e-8 (burn's Adam defaults to 1e-5).
    pub eps: f64,
    /// Coupled L2 weight decay λ.
    pub weight_decay: f64,
    /// Clip the global gradient norm to this before the step (`clip_grad_norm_`).
    pub max_grad_norm: Option<f64>,
}

impl Default for AdamSettings {
    fn default() -> Self {
        AdamSettings { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0, max_grad_norm: None }
    }
}

/// Adam state for one module.
#[derive(Debug, Clone)]
pub struct Adam {
    settings: AdamSettings,
    /// Steps taken (PyTorch keeps one count per parameter; every parameter here gets a
    /// gradient every step, so one count is the same).
    steps: u64,
    moments: HashMap<String, (Tensor<1>, Tensor<1>)>,
    /// When set, the next steps keep each parameter's gradients (parity tests).
    recorded: Option<RecordedGradients>,
}

/// The gradients of the last recorded step, by parameter name.
#[derive(Debug, Clone, Default)]
pub struct RecordedGradients {
    /// As backpropagation gave them.
    pub raw: BTreeMap<String, Vec<f32>>,
    /// After the global-norm clipping (what the moments see, before the weight decay).
    pub clipped: BTreeMap<String, Vec<f32>>,
    /// The global L2 norm before clipping.
    pub norm: f64,
}

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// Global L2 norm of the gradients before clipping.
    pub grad_norm: f64,
}

impl Adam {
    /// Fresh state.
    pub fn new(settings: AdamSettings) -> Adam {
        Adam { settings, steps: 0, moments: HashMap::new(), recorded: None }
    }

    /// Keep the gradients of the following steps (raw and clipped, by name; each step
    /// replaces the last's).
    pub fn record_gradients(&mut self) {
        self.recorded = Some(RecordedGradients::default());
    }

    /// The gradients of the last step since [`Adam::record_gradients`].
    pub fn recorded_gradients(&self) -> Option<&RecordedGradients> {
        self.recorded.as_ref()
    }

    /// The settings.
    pub fn settings(&self) -> AdamSettings {
        self.settings
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// One update of `module` from the gradients of `loss` (a scalar on an autodiff device).
    pub fn step<M: Module>(&mut self, module: M, loss: Tensor<1>, lr: f64) -> (M, StepInfo) {
        let grads = GradientsParams::from_grads(loss.backward(), &module);
        self.step_grads(module, grads, lr)
    }

    /// One update from already computed gradients.
    pub fn step_grads<M: Module>(&mut self, module: M, mut grads: GradientsParams, lr: f64) -> (M, StepInfo) {
        let mut norm = GradNorm { grads: &grads, sum: None };
        module.visit(&mut norm);
        let grad_norm = norm.sum.map(|s| f64::from(s.into_scalar::<f32>()).sqrt()).unwrap_or(0.0);
        let mut scale = 1.0;
        if let Some(max) = self.settings.max_grad_norm {
            // torch: clip_coef = max_norm / (total_norm + 1e-6), applied when below 1.
            let coef = max / (grad_norm + 1e-6);
            if coef < 1.0 {
                scale = coef;
            }
        }
        self.steps += 1;
        let t = self.steps as i32;
        let s = self.settings;
        if let Some(rec) = self.recorded.as_mut() {
            *rec = RecordedGradients { norm: grad_norm, ..Default::default() };
        }
        let mut mapper = AdamMapper {
            grads: &mut grads,
            moments: &mut self.moments,
            recorded: self.recorded.as_mut(),
            path: Vec::new(),
            scale,
            lr,
            bias1: 1.0 - s.beta1.powi(t),
            bias2: 1.0 - s.beta2.powi(t),
            settings: s,
        };
        (module.map(&mut mapper), StepInfo { grad_norm })
    }

    /// Writes the moments and the step count to a safetensors file (temp file + rename).
    pub fn save(&self, path: &Path) -> std::io::Result<()> {
        let mut tensors = BTreeMap::new();
        for (name, (m, v)) in &self.moments {
            tensors.insert(format!("m.{name}"), tensor_values(m));
            tensors.insert(format!("v.{name}"), tensor_values(v));
        }
        let meta = HashMap::from([("steps".to_string(), self.steps.to_string())]);
        write_safetensors(path, &tensors, meta)
    }

    /// Reads what [`Adam::save`] wrote, onto `device`.
    pub fn load(settings: AdamSettings, path: &Path, device: &Device) -> std::io::Result<Adam> {
        let (tensors, meta) = read_safetensors(path)?;
        let steps =
            meta.get("steps").and_then(|s| s.parse().ok()).ok_or_else(|| bad(path, "no step count"))?;
        let mut ms: HashMap<String, Tensor<1>> = HashMap::new();
        let mut vs: HashMap<String, Tensor<1>> = HashMap::new();
        for (key, values) in tensors {
            let n = values.len();
            let t = Tensor::<1>::from_data(TensorData::new(values, [n]), device);
            if let Some(name) = key.strip_prefix("m.") {
                ms.insert(name.to_string(), t);
            } else if let Some(name) = key.strip_prefix("v.") {
                vs.insert(name.to_string(), t);
            }
        }
        let mut moments = HashMap::new();
        for (name, m) in ms {
            let v = vs.remove(&name).ok_or_else(|| bad(path, &format!("no second moment for {name}")))?;
            moments.insert(name, (m, v));
        }
        Ok(Adam { settings, steps, moments, recorded: None })
    }
}

fn bad(path: &Path, what: &str) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::InvalidData, format!("{}: {what}", path.display()))
}

/// Host values of a tensor, f32.
pub fn tensor_values<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.clone().into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 tensor")
}

/// Writes f32 vectors (1-D) to a safetensors file, atomically.
pub fn write_safetensors(
    path: &Path,
    tensors: &BTreeMap<String, Vec<f32>>,
    meta: HashMap<String, String>,
) -> std::io::Result<()> {
    let bytes: Vec<(String, Vec<u8>, usize)> = tensors
        .iter()
        .map(|(k, v)| (k.clone(), v.iter().flat_map(|x| x.to_le_bytes()).collect(), v.len()))
        .collect();
    let views: Vec<(String, TensorView<'_>)> = bytes
        .iter()
        .map(|(k, b, n)| (k.clone(), TensorView::new(Dtype::F32, vec![*n], b).expect("consistent view")))
        .collect();
    let data = safetensors::serialize(views, Some(meta)).map_err(std::io::Error::other)?;
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, data)?;
    std::fs::rename(tmp, path)
}

/// Tensors by name, flattened.
pub type NamedTensors = BTreeMap<String, Vec<f32>>;

/// A safetensors file's metadata (its header's `__metadata__`).
pub type Metadata = HashMap<String, String>;

/// Reads every f32 tensor of a safetensors file, flattened, with the file's metadata.
pub fn read_safetensors(path: &Path) -> std::io::Result<(NamedTensors, Metadata)> {
    let data = std::fs::read(path)?;
    let (_, header) =
        safetensors::SafeTensors::read_metadata(&data).map_err(|e| bad(path, &e.to_string()))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let st = safetensors::SafeTensors::deserialize(&data).map_err(|e| bad(path, &e.to_string()))?;
    let mut out = BTreeMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(bad(path, &format!("{name} is {:?}, expected F32", view.dtype())));
        }
        let values =
            view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        out.insert(name, values);
    }
    Ok((out, meta))
}

struct GradNorm<'a> {
    grads: &'a GradientsParams,
    sum: Option<Tensor<1>>,
}

impl ModuleVisitor for GradNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            let sq = g.square().sum();
            self.sum = Some(match self.sum.take() {
                Some(s) => s + sq,
                None => sq,
            });
        }
    }
}

struct AdamMapper<'a> {
    grads: &'a mut GradientsParams,
    moments: &'a mut HashMap<String, (Tensor<1>, Tensor<1>)>,
    recorded: Option<&'a mut RecordedGradients>,
    path: Vec<String>,
    scale: f64,
    lr: f64,
    bias1: f64,
    bias2: f64,
    settings: AdamSettings,
}

impl ModuleMapper for AdamMapper<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let Some(grad) = self.grads.remove::<D>(id) else {
            // No gradient: PyTorch's Adam skips the parameter (no decay either).
            return Param::from_mapped_value(id, tensor, mapper);
        };
        let require_grad = tensor.is_require_grad();
        let shape = tensor.shape();
        let theta = tensor.inner();
        let s = self.settings;
        let mut g = grad.reshape([-1]);
        let name = self.path.join(".");
        if let Some(rec) = self.recorded.as_deref_mut() {
            rec.raw.insert(name.clone(), tensor_values(&g));
        }
        if self.scale != 1.0 {
            g = g.mul_scalar(self.scale);
        }
        if let Some(rec) = self.recorded.as_deref_mut() {
            rec.clipped.insert(name.clone(), tensor_values(&g));
        }
        let flat = theta.clone().reshape([-1]);
        if s.weight_decay != 0.0 {
            g = g + flat.clone().mul_scalar(s.weight_decay);
        }
        let (m, v) = match self.moments.remove(&name) {
            Some((m, v)) => (
                m.mul_scalar(s.beta1) + g.clone().mul_scalar(1.0 - s.beta1),
                v.mul_scalar(s.beta2) + g.square().mul_scalar(1.0 - s.beta2),
            ),
            None => (g.clone().mul_scalar(1.0 - s.beta1), g.square().mul_scalar(1.0 - s.beta2)),
        };
        // θ ← θ − lr · m̂ / (√v̂ + ε), m̂ = m/(1 − β₁ᵗ), v̂ = v/(1 − β₂ᵗ) (PyTorch's order).
        let eps = if crate::learn::mutations::active(crate::learn::mutations::Mutation::AdamEpsilon) {
            1e-5
        } else {
            s.eps
        };
        let denom = v.clone().div_scalar(self.bias2).sqrt().add_scalar(eps);
        let update = m.clone().div_scalar(self.bias1).div(denom).mul_scalar(self.lr);
        let new = (flat - update).reshape(shape);
        self.moments.insert(name, (m, v));
        let mut out = Tensor::from_inner(new);
        if require_grad {
            out = out.require_grad();
        }
        Param::from_mapped_value(id, out, mapper)
    }
}

/// θ' ← τ·θ + (1 − τ)·θ' for every parameter `target` shares (by `ParamId`) with `online`:
/// the critic targets' Polyak update and the actor's EMA (β = 1 − τ). `target` is a
/// non-autodiff copy made with `online.valid()`, which keeps the ids (rust-stack.md §1.5).
pub fn soft_update<M: Module, N: Module>(target: M, online: &N, tau: f64) -> M {
    struct Collect(HashMap<ParamId, Tensor<1>>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            self.0.insert(p.id, p.val().inner().reshape([-1]));
        }
    }
    struct Blend<'a> {
        src: &'a HashMap<ParamId, Tensor<1>>,
        tau: f64,
    }
    impl ModuleMapper for Blend<'_> {
        fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let Some(src) = self.src.get(&p.id).cloned() else { return p };
            let tau = self.tau;
            p.map(|t| {
                let shape = t.shape();
                t.mul_scalar(1.0 - tau) + src.reshape(shape).mul_scalar(tau)
            })
        }
    }
    let mut c = Collect(HashMap::new());
    online.visit(&mut c);
    target.map(&mut Blend { src: &c.0, tau })
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};

    #[test]
    fn adam_matches_pytorch_on_a_hand_example() {
        // torch: w = [[1.], [2.]] (Linear(2,1) weight, here [in, out]), bias 0.5, x = [3, 4],
        // loss = (x·w + b)², Adam(lr=0.1, weight_decay=0.01), one step, clip_grad_norm_(1.0).
        // y = 11.5, dL/dw = 2·11.5·x = [69, 92], dL/db = 23; norm = √(69²+92²+23²) = 117.2774;
        // clip coef 1/117.2774 → g = [0.58833, 0.78444], 0.19611; then + 0.01·θ; Adam's first
        // step moves every parameter by lr·sign(g) (m̂/√v̂ = ±1) → w = [0.9, 1.9], b = 0.4.
        let device = Device::flex().autodiff();
        let mut lin: Linear = LinearConfig::new(2, 1).init(&device);
        lin.weight =
            Param::from_tensor(Tensor::from_data(TensorData::new(vec![1.0f32, 2.0], [2, 1]), &device));
        lin.bias = Some(Param::from_tensor(Tensor::from_data(TensorData::new(vec![0.5f32], [1]), &device)));
        let x = Tensor::<2>::from_data(TensorData::new(vec![3.0f32, 4.0], [1, 2]), &device);
        let loss = lin.forward(x).square().sum();
        let mut adam =
            Adam::new(AdamSettings { weight_decay: 0.01, max_grad_norm: Some(1.0), ..Default::default() });
        let (lin, info) = adam.step(lin, loss, 0.1);
        assert!((info.grad_norm - 117.2774).abs() < 1e-3, "{}", info.grad_norm);
        let w = tensor_values(&lin.weight.val());
        let b = tensor_values(&lin.bias.as_ref().unwrap().val());
        assert!(
            (w[0] - 0.9).abs() < 1e-6 && (w[1] - 1.9).abs() < 1e-6 && (b[0] - 0.4).abs() < 1e-6,
            "{w:?} {b:?}"
        );
        let dir = std::env::temp_dir().join(format!("preflab-adam-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        adam.save(&dir.join("o.safetensors")).unwrap();
        let back = Adam::load(adam.settings, &dir.join("o.safetensors"), &device).unwrap();
        assert_eq!(back.steps, 1);
        assert_eq!(tensor_values(&back.moments["weight"].0), tensor_values(&adam.moments["weight"].0));
        std::fs::remove_dir_all(dir).ok();
    }
}
