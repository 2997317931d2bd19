//! Adam over one flat parameter buffer.
//!
//! libtorch's Adam runs about ten kernels per parameter tensor; on this 46 k-parameter network
//! that per-op overhead cost more than the LSTM's forward pass. Here every trainable variable of
//! the [`nn::VarStore`] is re-pointed into one contiguous buffer, and so is its gradient (autograd
//! accumulates in place into an existing gradient), so the update, the gradient norm and the
//! clipping are a handful of kernels on one tensor. The state (`m`, `v`, step) is plain tensors
//! that checkpoints save and restore.

use crate::error::{AgentError, Result};
use std::path::Path;
use tch::{nn, Kind, Tensor};

pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";

pub struct FlatAdam {
    vars: Vec<Tensor>,
    /// (name, numel) of each variable in buffer order: what a saved state must match.
    layout: Vec<(String, i64)>,
    params: Tensor,
    grads: Tensor,
    m: Tensor,
    v: Tensor,
    pub step: u64,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl FlatAdam {
    /// Takes over the trainable variables of `vs` (their values are kept).
    pub fn new(vs: &nn::VarStore, lr: f64, eps: f64) -> Self {
        let vars = vs.trainable_variables();
        let named = vs.variables();
        let layout: Vec<(String, i64)> = vars
            .iter()
            .map(|v| {
                let name = named
                    .iter()
                    .find(|(_, t)| t.data_ptr() == v.data_ptr())
                    .map(|(n, _)| n.clone())
                    .unwrap_or_default();
                (name, v.numel() as i64)
            })
            .collect();
        let total: i64 = layout.iter().map(|(_, n)| n).sum();
        let opts = (Kind::Float, vs.device());
        let params =
            tch::no_grad(|| Tensor::cat(&vars.iter().map(|v| v.view([-1])).collect::<Vec<_>>(), 0));
        let grads = Tensor::zeros([total], opts);
        // Gradients must exist before they can be re-pointed: one zero backward creates them.
        let touch: Tensor = vars
            .iter()
            .map(|v| v.sum(Kind::Float))
            .fold(Tensor::zeros([], opts), |a, b| a + b);
        (touch * 0.0).backward();
        let mut off = 0;
        for v in &vars {
            let n = v.numel() as i64;
            let shape = v.size();
            let (mut p, mut g) = (v.shallow_clone(), v.grad());
            tch::no_grad(|| {
                p.set_data(&params.narrow(0, off, n).view(shape.as_slice()));
                g.set_data(&grads.narrow(0, off, n).view(shape.as_slice()));
            });
            off += n;
        }
        Self {
            vars,
            layout,
            m: Tensor::zeros([total], opts),
            v: Tensor::zeros([total], opts),
            params,
            grads,
            step: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps,
        }
    }

    pub fn set_lr(&mut self, lr: f64) {
        self.lr = lr;
    }

    pub fn zero_grad(&mut self) {
        let _ = self.grads.zero_();
    }

    /// Scales the gradient to a total 2-norm of at most `max`; returns the norm before clipping.
    pub fn clip_grad_norm(&mut self, max: f64) -> Result<f64> {
        let norm = tch::no_grad(|| f64::try_from(self.grads.norm()))?;
        let coef = max / (norm + 1e-6);
        if coef < 1.0 {
            let _ = self.grads.g_mul_scalar_(coef);
        }
        Ok(norm)
    }

    /// One Adam step (PyTorch's formulation, no weight decay).
    pub fn step(&mut self) {
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2 = 1.0 - self.beta2.powi(t);
        tch::no_grad(|| {
            let _ = self.m.lerp_(&self.grads, 1.0 - self.beta1);
            let _ = self.v.lerp_(&self.grads.square(), 1.0 - self.beta2);
            // p -= lr / bc1 * m / (sqrt(v / bc2) + eps), with the scalar folded into the
            // denominator so that no extra tensor is allocated.
            let mut denom = self.v.sqrt();
            let _ = denom.g_div_scalar_(bc2.sqrt());
            let _ = denom.g_add_scalar_(self.eps);
            let _ = denom.g_mul_scalar_(-bc1 / self.lr);
            let _ = self.params.addcdiv_(&self.m, &denom);
        });
    }

    /// The buffer views must survive: this checks a variable still aliases it.
    pub fn is_flat(&self) -> bool {
        self.vars
            .first()
            .is_none_or(|v| v.data_ptr() == self.params.data_ptr())
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let step = Tensor::from_slice(&[self.step as i64]);
        Tensor::write_safetensors(&[("m", &self.m), ("v", &self.v), ("step", &step)], path)
            .map_err(|e| AgentError::ckpt(path, format!("cannot write optimizer state: {e}")))?;
        let layout_path = path.with_extension("layout.json");
        let layout =
            serde_json::to_string(&self.layout).map_err(|e| AgentError::json(&layout_path, e))?;
        std::fs::write(&layout_path, layout).map_err(|e| AgentError::io(&layout_path, e))
    }

    /// Restores `m`, `v` and the step count saved by [`FlatAdam::save`] for the same network.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let lp = path.with_extension("layout.json");
        let text = std::fs::read_to_string(&lp).map_err(|e| AgentError::io(&lp, e))?;
        let layout: Vec<(String, i64)> = serde_json::from_str(&text)
            .map_err(|e| AgentError::ckpt(&lp, format!("bad optimizer layout: {e}")))?;
        if layout != self.layout {
            return Err(AgentError::ckpt(
                &lp,
                "optimizer state belongs to another network layout",
            ));
        }
        let stored: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(path)
            .map_err(|e| AgentError::ckpt(path, format!("unreadable optimizer state: {e}")))?
            .into_iter()
            .collect();
        let get = |k: &str, numel: i64| match stored.get(k) {
            Some(t) if t.numel() as i64 == numel => Ok(t.shallow_clone()),
            Some(t) => Err(AgentError::ckpt(
                path,
                format!("`{k}` has {} elements, expected {numel}", t.numel()),
            )),
            None => Err(AgentError::ckpt(path, format!("`{k}` is missing"))),
        };
        let total = self.params.numel() as i64;
        let (m, v) = (get("m", total)?, get("v", total)?);
        let step = i64::try_from(get("step", 1)?)
            .map_err(|e| AgentError::ckpt(path, format!("bad step: {e}")))?;
        if step < 0 || !f64::try_from(m.isfinite().all()).is_ok_and(|x| x == 1.0) {
            return Err(AgentError::ckpt(path, "optimizer state is not finite"));
        }
        tch::no_grad(|| {
            self.m.copy_(&m.to_kind(Kind::Float));
            self.v.copy_(&v.to_kind(Kind::Float));
        });
        self.step = step as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::{Module, OptimizerConfig};
    use tch::Device;

    fn net(vs: &nn::VarStore) -> nn::Sequential {
        let p = vs.root();
        nn::seq()
            .add(nn::linear(&p / "a", 3, 5, Default::default()))
            .add_fn(|x| x.tanh())
            .add(nn::linear(&p / "b", 5, 2, Default::default()))
    }

    #[test]
    fn matches_libtorch_adam_step_for_step() {
        tch::manual_seed(1);
        let (vs_a, vs_b) = (
            nn::VarStore::new(Device::Cpu),
            nn::VarStore::new(Device::Cpu),
        );
        let (na, nb) = (net(&vs_a), net(&vs_b));
        tch::no_grad(|| {
            for (name, t) in vs_b.variables() {
                let mut t = t;
                t.copy_(&vs_a.variables()[&name]);
            }
        });
        let mut reference = nn::Adam::default().eps(1e-5).build(&vs_a, 1e-2).unwrap();
        let mut flat = FlatAdam::new(&vs_b, 1e-2, 1e-5);
        let x = Tensor::randn([7, 3], (Kind::Float, Device::Cpu));
        for _ in 0..6 {
            reference.zero_grad();
            na.forward(&x).square().sum(Kind::Float).backward();
            reference.clip_grad_norm(0.5);
            reference.step();
            flat.zero_grad();
            nb.forward(&x).square().sum(Kind::Float).backward();
            flat.clip_grad_norm(0.5).unwrap();
            flat.step();
        }
        assert!(flat.is_flat(), "a variable left the flat buffer");
        let mut moved = 0.0;
        for (name, a) in vs_a.variables() {
            let b = &vs_b.variables()[&name];
            let d = f64::try_from((&a - b).abs().max()).unwrap();
            assert!(d < 1e-6, "{name} differs by {d}");
            moved += f64::try_from(a.abs().sum(Kind::Float)).unwrap();
        }
        assert!(moved > 0.0);
    }

    #[test]
    fn state_round_trips_and_rejects_other_layouts() {
        let vs = nn::VarStore::new(Device::Cpu);
        let n = net(&vs);
        let mut opt = FlatAdam::new(&vs, 1e-3, 1e-8);
        let x = Tensor::randn([4, 3], (Kind::Float, Device::Cpu));
        for _ in 0..3 {
            opt.zero_grad();
            n.forward(&x).sum(Kind::Float).backward();
            opt.step();
        }
        let dir = std::env::temp_dir().join(format!("auv-optim-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(OPTIMIZER_FILE);
        opt.save(&path).unwrap();
        let vs2 = nn::VarStore::new(Device::Cpu);
        let _n2 = net(&vs2);
        let mut opt2 = FlatAdam::new(&vs2, 1e-3, 1e-8);
        opt2.load(&path).unwrap();
        assert_eq!(opt2.step, 3);
        let same = |a: &Tensor, b: &Tensor| f64::try_from((a - b).abs().max()).unwrap() == 0.0;
        assert!(same(&opt.m, &opt2.m) && same(&opt.v, &opt2.v));
        assert!(f64::try_from(opt2.v.sum(Kind::Float)).unwrap() > 0.0);
        // Another network: refused with a clear error.
        let vs3 = nn::VarStore::new(Device::Cpu);
        let _ = nn::linear(vs3.root() / "a", 3, 4, Default::default());
        let mut opt3 = FlatAdam::new(&vs3, 1e-3, 1e-8);
        let e = opt3.load(&path).unwrap_err().to_string();
        assert!(e.contains("another network"), "{e}");
        // Truncated file: an error, not a panic.
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        assert!(opt2.load(&path).is_err());
        let _ = std::fs::remove_dir_all(dir);
    }
}
