//! burn modules and the compute device. The device is chosen at run time (burn 0.22 has no
//! backend type parameter, rust-stack.md §1.1): `flex` (pure-Rust CPU, the default: the faster
//! of the two CPU backends here), `ndarray` (burn's older CPU backend, deprecated upstream), and
//! `wgpu` / `cuda` when built with those cargo features.

pub mod critic;
pub mod dropout;
pub mod dt;
pub mod fused;
mod mlp;

pub use mlp::{RewardMlp, RewardMlpConfig};

use burn::tensor::Device;
use serde::{Deserialize, Serialize};

/// Seeds `device` and runs `init` while holding one process-wide lock. burn-flex keeps its
/// RNG in a process-wide static, so two trainers initializing at once (tests, the server's
/// jobs) would draw from each other's stream; one lock shared by every trainer keeps each
/// initialization a function of its seed.
///
/// burn initializes parameters lazily (a `Param` draws its values on first use), so `init`
/// must [`materialize`] what it builds: otherwise the draws happen later, outside the lock,
/// interleaved with another trainer's.
pub fn seeded_init<T>(device: &Device, seed: u64, init: impl FnOnce() -> T) -> T {
    static INIT_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _guard = INIT_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    device.seed(seed);
    init()
}

/// Draws every lazily initialized parameter of `m` now (see [`seeded_init`]).
pub fn materialize<M: burn::module::Module>(m: &M) {
    use burn::module::{ModuleVisitor, Param};
    use burn::tensor::Tensor;
    struct Touch;
    impl ModuleVisitor for Touch {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let _ = param.val();
        }
    }
    m.visit(&mut Touch);
}

/// What can go wrong building a network or its device.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// A shape or setting no network can be built with; the message names it.
    #[error("{0}")]
    Invalid(String),
    /// The device is not available in this build or on this machine.
    #[error("device {name}: {problem}")]
    Device {
        /// The backend asked for.
        name: String,
        /// Why it is not available.
        problem: String,
    },
}

impl Error {
    /// [`Error::Invalid`] from a message.
    pub fn invalid(message: impl Into<String>) -> Error {
        Error::Invalid(message.into())
    }
}

/// Result of the network layer.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// A compute backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Backend {
    /// burn-flex, pure-Rust CPU (SIMD + rayon).
    #[default]
    Flex,
    /// burn-ndarray CPU.
    Ndarray,
    /// wgpu (Vulkan/Metal/DX12), with the `wgpu` feature.
    Wgpu,
    /// CUDA device 0, with the `cuda` feature.
    Cuda,
}

impl std::str::FromStr for Backend {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        serde_json::from_value(serde_json::Value::String(s.into())).map_err(|_| Error::Device {
            name: s.into(),
            problem: "unknown; one of flex, ndarray, wgpu, cuda".into(),
        })
    }
}

impl Backend {
    /// The device, or why this build cannot make it.
    pub fn device(self) -> Result<Device> {
        match self {
            Backend::Flex => Ok(Device::flex()),
            // ndarray is deprecated in burn 0.22 but the project keeps it selectable, measured
            // against flex (`preflab bench reward`).
            #[allow(deprecated)]
            Backend::Ndarray => Ok(Device::ndarray()),
            #[cfg(feature = "wgpu")]
            Backend::Wgpu => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
            #[cfg(not(feature = "wgpu"))]
            Backend::Wgpu => Err(Error::Device {
                name: "wgpu".into(),
                problem: "this build has no wgpu backend: rebuild with `--features wgpu`".into(),
            }),
            #[cfg(feature = "cuda")]
            Backend::Cuda => Ok(Device::cuda(0)),
            #[cfg(not(feature = "cuda"))]
            Backend::Cuda => Err(Error::Device {
                name: "cuda".into(),
                problem: "this build has no CUDA backend: rebuild with `--features cuda`".into(),
            }),
        }
    }
}
