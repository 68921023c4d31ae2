//! Optimisers whose state can be saved and restored exactly (run hygiene:
//! a resumed run continues bit for bit), with PyTorch's update rules:
//! `Adam` (L2 weight decay added to the gradient, bias-corrected moments)
//! and `SGD` (momentum, optional Nesterov, L2 weight decay), plus the
//! learning-rate schedule of the presets (linear warm-up, step decay).

use std::collections::BTreeMap;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Kind, Tensor};

/// Which update rule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum Rule {
    Adam { beta1: f64, beta2: f64, eps: f64 },
    Sgd { momentum: f64, nesterov: bool },
}

impl Rule {
    pub const ADAM: Rule = Rule::Adam {
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
    };
    pub const SGD_NESTEROV: Rule = Rule::Sgd {
        momentum: 0.9,
        nesterov: true,
    };
}

/// Optimiser and schedule of one training stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OptimSpec {
    pub rule: Rule,
    /// Peak learning rate.
    pub lr: f64,
    pub weight_decay: f64,
    /// Linear warm-up over this many steps (0: none).
    pub warmup_steps: usize,
    /// Multiply the rate by `gamma` every `decay_every` epochs (0: never).
    pub decay_every: usize,
    pub gamma: f64,
    /// Decay continuously (`gamma^(epoch / decay_every)`, "exponentially
    /// by 10 over 40 epochs") instead of in steps.
    pub smooth_decay: bool,
    /// Clip the global gradient norm to this value.
    pub clip_norm: Option<f64>,
}

impl OptimSpec {
    /// The rate at `epoch` and global step `step` (both from 0).
    pub fn lr_at(&self, epoch: usize, step: usize) -> f64 {
        let decay = match epoch.checked_div(self.decay_every) {
            None => 1.0,
            Some(_) if self.smooth_decay => self.gamma.powf(epoch as f64 / self.decay_every as f64),
            Some(k) => self.gamma.powi(k as i32),
        };
        let warm = if self.warmup_steps > 0 {
            ((step + 1) as f64 / self.warmup_steps as f64).min(1.0)
        } else {
            1.0
        };
        self.lr * decay * warm
    }

    /// The schedule of a run stretched from `from` to `to` epochs: a decay
    /// that spanned the run (`decay_every == from`) spans the new one; a
    /// fixed step decay stays as it was.
    pub fn stretched(&self, from: usize, to: usize) -> Self {
        let mut s = self.clone();
        if s.decay_every > 0 && s.decay_every == from {
            s.decay_every = to;
        }
        s
    }
}

/// Batch-norm statistics live in the var store but are buffers, not
/// parameters: they never take gradients.
pub fn is_buffer(name: &str) -> bool {
    ["running_mean", "running_var", "num_batches_tracked"]
        .iter()
        .any(|b| name.ends_with(b))
}

/// An optimiser over the trainable variables of a [`VarStore`].
pub struct Optimizer {
    spec: OptimSpec,
    /// Trainable variables, sorted by name.
    params: Vec<(String, Tensor)>,
    /// Per-parameter state: Adam `[m, v]`, SGD `[momentum buffer]`
    /// (allocated on the first step that has a gradient).
    state: Vec<Vec<Tensor>>,
    /// Steps taken.
    pub steps: i64,
}

impl Optimizer {
    /// Makes exactly the variables whose names start with one of
    /// `trainable` require gradients (all others are frozen) and optimises
    /// them. Fails when no variable matches.
    pub fn new(vs: &VarStore, trainable: &[String], spec: OptimSpec) -> Result<Self> {
        let vars: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
        let mut params = Vec::new();
        for (name, t) in vars {
            let on = trainable.iter().any(|p| name.starts_with(p.as_str())) && !is_buffer(&name);
            let _ = t.set_requires_grad(on);
            if on {
                params.push((name, t));
            }
        }
        if params.is_empty() {
            bail!("no variable matches the trainable prefixes {trainable:?}");
        }
        let state = (0..params.len()).map(|_| Vec::new()).collect();
        Ok(Self {
            spec,
            params,
            state,
            steps: 0,
        })
    }

    /// Names of the optimised variables.
    #[cfg(test)]
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.params.iter().map(|(n, _)| n.as_str())
    }

    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.detach_().zero_();
            }
        }
    }

    /// Clips the global gradient norm if the spec says so; returns the norm
    /// before clipping.
    pub fn clip(&mut self) -> f64 {
        let grads: Vec<Tensor> = self
            .params
            .iter()
            .map(|(_, p)| p.grad())
            .filter(|g| g.defined())
            .collect();
        if grads.is_empty() {
            return 0.0;
        }
        // As torch.nn.utils.clip_grad_norm_: the norm of the per-tensor
        // norms (one reduction per parameter, no squared copies).
        let total = tch::no_grad(|| {
            let norms: Vec<Tensor> = grads.iter().map(|g| g.norm()).collect();
            Tensor::stack(&norms, 0)
                .to_kind(Kind::Double)
                .norm()
                .double_value(&[])
        });
        if let Some(max) = self.spec.clip_norm {
            if total > max {
                let k = max / (total + 1e-6);
                tch::no_grad(|| {
                    for mut g in grads {
                        let _ = g.g_mul_scalar_(k);
                    }
                });
            }
        }
        total
    }

    /// One update at rate `lr`.
    pub fn step(&mut self, lr: f64) {
        self.steps += 1;
        let t = self.steps;
        let wd = self.spec.weight_decay;
        let rule = self.spec.rule;
        tch::no_grad(|| {
            for ((_, p), st) in self.params.iter_mut().zip(self.state.iter_mut()) {
                let g0 = p.grad();
                if !g0.defined() {
                    continue;
                }
                let g = if wd != 0.0 { &g0 + &*p * wd } else { g0 };
                match rule {
                    Rule::Adam { beta1, beta2, eps } => {
                        if st.is_empty() {
                            st.push(p.zeros_like());
                            st.push(p.zeros_like());
                        }
                        // PyTorch's single-tensor Adam, in place where tch
                        // allows (3 temporaries per parameter instead of 8).
                        let _ = st[0].lerp_(&g, 1.0 - beta1);
                        let _ = st[1]
                            .g_mul_scalar_(beta2)
                            .addcmul_(&(&g * (1.0 - beta2)), &g);
                        let c1 = 1.0 - beta1.powi(t as i32);
                        let c2 = 1.0 - beta2.powi(t as i32);
                        let mut denom = st[1].sqrt();
                        let _ = denom.g_div_scalar_(c2.sqrt()).g_add_scalar_(eps);
                        let _ = p.addcdiv_(&(&st[0] * (-lr / c1)), &denom);
                    }
                    Rule::Sgd { momentum, nesterov } => {
                        let d = if momentum != 0.0 {
                            if st.is_empty() {
                                st.push(g.detach().copy());
                            } else {
                                let _ = st[0].g_mul_scalar_(momentum).g_add_(&g);
                            }
                            if nesterov {
                                &g + &st[0] * momentum
                            } else {
                                st[0].shallow_clone()
                            }
                        } else {
                            g
                        };
                        let _ = p.g_sub_(&(d * lr));
                    }
                }
            }
        });
    }

    /// The state as named tensors (`optim.steps`, `optim.<k>.<param>`).
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut v = vec![("optim.steps".to_string(), Tensor::from_slice(&[self.steps]))];
        for ((name, _), st) in self.params.iter().zip(&self.state) {
            for (k, t) in st.iter().enumerate() {
                v.push((format!("optim.{k}.{name}"), t.to_device(tch::Device::Cpu)));
            }
        }
        v
    }

    /// A checkpoint: the optimised variables as `model.<name>` and the state.
    pub fn checkpoint_tensors(&self) -> Vec<(String, Tensor)> {
        let mut v: Vec<(String, Tensor)> = self
            .params
            .iter()
            .map(|(n, p)| (format!("model.{n}"), p.detach().to_device(tch::Device::Cpu)))
            .collect();
        v.extend(self.state_tensors());
        v
    }

    /// Restores [`Optimizer::checkpoint_tensors`] into the variables and the
    /// state, strictly (every optimised variable, nothing else).
    pub fn load_checkpoint(&mut self, t: &BTreeMap<String, Tensor>) -> Result<()> {
        let mut state = BTreeMap::new();
        let mut vars = BTreeMap::new();
        for (k, v) in t {
            if let Some(n) = k.strip_prefix("model.") {
                vars.insert(n.to_string(), v);
            } else {
                state.insert(k.clone(), v.shallow_clone());
            }
        }
        if vars.len() != self.params.len() {
            bail!(
                "checkpoint holds {} variables, {} are trained",
                vars.len(),
                self.params.len()
            );
        }
        tch::no_grad(|| -> Result<()> {
            for (name, p) in &mut self.params {
                let src = vars
                    .get(name)
                    .with_context(|| format!("checkpoint lacks {name}"))?;
                if src.size() != p.size() {
                    bail!(
                        "checkpoint's {name} is {:?}, the variable {:?}",
                        src.size(),
                        p.size()
                    );
                }
                p.copy_(&src.to_kind(p.kind()));
            }
            Ok(())
        })?;
        self.load_state(&state)
    }

    /// Restores [`Optimizer::state_tensors`] (strict: every buffer must fit).
    pub fn load_state(&mut self, t: &BTreeMap<String, Tensor>) -> Result<()> {
        self.steps = t
            .get("optim.steps")
            .context("optimiser state without optim.steps")?
            .int64_value(&[0]);
        let per = match self.spec.rule {
            Rule::Adam { .. } => 2,
            Rule::Sgd { momentum, .. } => usize::from(momentum != 0.0),
        };
        let mut used = 1;
        for ((name, p), st) in self.params.iter().zip(self.state.iter_mut()) {
            st.clear();
            for k in 0..per {
                match t.get(&format!("optim.{k}.{name}")) {
                    Some(b) if b.size() == p.size() => {
                        st.push(b.to_device(p.device()).to_kind(p.kind()));
                        used += 1;
                    }
                    Some(b) => bail!(
                        "optimiser buffer {k} of {name} is {:?}, the variable is {:?}",
                        b.size(),
                        p.size()
                    ),
                    None if k == 0 => break, // never stepped with a gradient
                    None => bail!("optimiser buffer {k} of {name} is missing"),
                }
            }
        }
        if used != t.len() {
            bail!(
                "optimiser state has {} tensors, {used} belong to this optimiser",
                t.len()
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::{self, Module};
    use tch::Device;

    fn spec(rule: Rule, wd: f64) -> OptimSpec {
        OptimSpec {
            rule,
            lr: 0.1,
            weight_decay: wd,
            warmup_steps: 0,
            decay_every: 0,
            gamma: 1.0,
            smooth_decay: false,
            clip_norm: None,
        }
    }

    /// Reference updates written out by hand for one scalar, f(w) = w²
    /// (g = 2w), against PyTorch's documented rules.
    #[test]
    fn updates_match_pytorch_rules() {
        for (rule, wd, expect) in [
            // Adam, 2 steps from w = 1: bias correction makes each step ≈ lr.
            (Rule::ADAM, 0.0, {
                let (b1, b2, eps, lr) = (0.9f64, 0.999f64, 1e-8, 0.1);
                let (mut w, mut m, mut v) = (1.0f64, 0.0, 0.0);
                for t in 1..=2 {
                    let g = 2.0 * w;
                    m = b1 * m + (1.0 - b1) * g;
                    v = b2 * v + (1.0 - b2) * g * g;
                    let den = (v / (1.0 - b2.powi(t))).sqrt() + eps;
                    w -= lr / (1.0 - b1.powi(t)) * m / den;
                }
                w
            }),
            // SGD Nesterov with weight decay.
            (Rule::SGD_NESTEROV, 0.01, {
                let (mu, lr, wd) = (0.9f64, 0.1, 0.01);
                let (mut w, mut buf) = (1.0f64, None::<f64>);
                for _ in 0..2 {
                    let g = 2.0 * w + wd * w;
                    let b = match buf {
                        None => g,
                        Some(b) => mu * b + g,
                    };
                    buf = Some(b);
                    w -= lr * (g + mu * b);
                }
                w
            }),
        ] {
            let vs = VarStore::new(Device::Cpu);
            let w = vs.root().var("w", &[1], nn::Init::Const(1.0));
            let mut opt = Optimizer::new(&vs, &["w".into()], spec(rule, wd)).unwrap();
            for _ in 0..2 {
                opt.zero_grad();
                (&w * &w).sum(Kind::Float).backward();
                opt.step(0.1);
            }
            let got = w.double_value(&[0]);
            assert!((got - expect).abs() < 1e-6, "{rule:?}: {got} vs {expect}");
        }
    }

    #[test]
    fn state_round_trip_continues_identically() {
        let _g = crate::TORCH_RNG.lock();
        let run = |split: Option<usize>| {
            tch::manual_seed(0);
            let vs = VarStore::new(Device::Cpu);
            let lin = nn::linear(vs.root() / "lin", 4, 2, Default::default());
            let x = Tensor::randn([8, 4], (Kind::Float, Device::Cpu));
            let mut opt = Optimizer::new(&vs, &["lin.".into()], spec(Rule::ADAM, 1e-3)).unwrap();
            for i in 0..6 {
                if split == Some(i) {
                    // Save, rebuild the optimiser from the saved state.
                    let st: BTreeMap<String, Tensor> = opt.state_tensors().into_iter().collect();
                    opt = Optimizer::new(&vs, &["lin.".into()], spec(Rule::ADAM, 1e-3)).unwrap();
                    opt.load_state(&st).unwrap();
                }
                opt.zero_grad();
                lin.forward(&x)
                    .pow_tensor_scalar(2)
                    .sum(Kind::Float)
                    .backward();
                opt.step(0.05);
            }
            lin.ws.copy()
        };
        let (a, b) = (run(None), run(Some(3)));
        assert_eq!((a - b).abs().max().double_value(&[]), 0.0);
    }

    #[test]
    fn schedule_warms_up_then_decays() {
        let s = OptimSpec {
            warmup_steps: 4,
            decay_every: 2,
            gamma: 0.1,
            ..spec(Rule::ADAM, 0.0)
        };
        assert!((s.lr_at(0, 0) - 0.025).abs() < 1e-12);
        assert!((s.lr_at(1, 10) - 0.1).abs() < 1e-12);
        assert!((s.lr_at(2, 10) - 0.01).abs() < 1e-12);
        assert!((s.lr_at(5, 10) - 0.001).abs() < 1e-12);
        let smooth = OptimSpec {
            smooth_decay: true,
            ..s
        };
        assert!((smooth.lr_at(1, 10) - 0.1 * 0.1f64.sqrt()).abs() < 1e-12);
        // A decay over the whole run stretches with it; a step decay does not.
        let whole = OptimSpec {
            decay_every: 5,
            ..smooth.clone()
        };
        assert_eq!(whole.stretched(5, 30).decay_every, 30);
        let long = whole.stretched(5, 30);
        assert!((long.lr_at(15, 100) - whole.lr * 0.1f64.sqrt()).abs() < 1e-12);
        assert_eq!(s.stretched(7, 30).decay_every, 2);
    }

    #[test]
    fn frozen_variables_are_not_optimised_and_bad_state_is_refused() {
        let vs = VarStore::new(Device::Cpu);
        let a = (vs.root() / "a").var("w", &[2], nn::Init::Const(1.0));
        let b = (vs.root() / "b").var("w", &[2], nn::Init::Const(1.0));
        let mut opt = Optimizer::new(&vs, &["a.".into()], spec(Rule::ADAM, 0.0)).unwrap();
        assert_eq!(opt.names().collect::<Vec<_>>(), ["a.w"]);
        assert!(!b.requires_grad());
        opt.zero_grad();
        (&a * &a).sum(Kind::Float).backward();
        opt.step(0.1);
        assert!(a.double_value(&[0]) < 1.0);
        let mut st: BTreeMap<String, Tensor> = opt.state_tensors().into_iter().collect();
        st.insert(
            "optim.0.a.w".into(),
            Tensor::zeros([3], (Kind::Float, Device::Cpu)),
        );
        let err = opt.load_state(&st).unwrap_err().to_string();
        assert!(err.contains("a.w"), "{err}");
        assert!(Optimizer::new(&vs, &["zzz".into()], spec(Rule::ADAM, 0.0)).is_err());
        // Batch-norm statistics are never optimised.
        let vs = VarStore::new(Device::Cpu);
        let _bn = nn::batch_norm2d(vs.root() / "bn", 4, Default::default());
        let opt = Optimizer::new(&vs, &["bn.".into()], spec(Rule::ADAM, 0.0)).unwrap();
        assert_eq!(opt.names().collect::<Vec<_>>(), ["bn.bias", "bn.weight"]);
    }
}
