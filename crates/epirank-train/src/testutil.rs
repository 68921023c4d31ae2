//! Test fixtures shared by the stages' unit tests: a toy feature cache with
//! cameras on an orbit, variable snapshots, and a fit in a temporary run.

use epirank_geometry::Camera;
use epirank_model::model::{ModelConfig, RetrievalModel};
use nalgebra::Point3;
use tch::{Device, Kind, Tensor};

use crate::cache::FeatureCache;
use crate::optim::OptimSpec;
use crate::run::Task;

/// A camera on a circle around the origin looking at it, 224² input.
pub fn orbit(az: f64) -> Camera {
    let eye = Point3::new(4.0 * az.cos(), 4.0 * az.sin(), 1.0);
    let k = Camera::intrinsics(250.0, 250.0, 111.5, 111.5);
    Camera::looking_at(k, &eye, &Point3::origin(), 0.0, 224, 224).unwrap()
}

/// 6 instances × 3 views of random 320-channel 7×7 maps; views of an
/// instance share a base map plus noise, so they are learnable.
pub fn toy_cache() -> FeatureCache {
    tch::manual_seed(1);
    let base = Tensor::randn([6, 1, 320, 7, 7], (Kind::Float, Device::Cpu));
    let maps = (base.expand([6, 3, 320, 7, 7], false)
        + Tensor::randn([6, 3, 320, 7, 7], (Kind::Float, Device::Cpu)) * 0.5)
        .reshape([18, 320, 7, 7]);
    let labels = (0..18).map(|i| i / 3).collect();
    let cameras = (0..18)
        .map(|i| Some(orbit((i % 3) as f64 * 1.2566)))
        .collect();
    FeatureCache {
        maps,
        labels,
        cameras,
        s: 7,
    }
}

pub fn snapshot(m: &RetrievalModel, prefix: &str) -> Vec<(String, Tensor)> {
    let mut v: Vec<_> =
        m.vs.variables()
            .into_iter()
            .filter(|(k, _)| k.starts_with(prefix))
            .map(|(k, t)| (k, t.detach().copy()))
            .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

pub fn changed(before: &[(String, Tensor)], m: &RetrievalModel) -> bool {
    let now = m.vs.variables();
    before
        .iter()
        .any(|(k, t)| (t - &now[k]).abs().max().double_value(&[]) > 0.0)
}

pub fn adam(lr: f64) -> OptimSpec {
    OptimSpec {
        rule: crate::optim::Rule::ADAM,
        lr,
        weight_decay: 0.0,
        warmup_steps: 0,
        decay_every: 0,
        gamma: 1.0,
        smooth_decay: false,
        clip_norm: None,
    }
}

pub fn fit_in_tmp<T: Task>(
    m: &mut RetrievalModel,
    task: &mut T,
    epochs: usize,
    lr: f64,
    trainable: Vec<String>,
) -> Vec<serde_json::Value> {
    let dir = tempfile::tempdir().unwrap();
    let run = crate::run::RunDir::open(dir.path(), &serde_json::json!({})).unwrap();
    let spec = crate::run::FitSpec {
        epochs,
        seed: 0,
        optim: adam(lr),
        trainable,
        stop_after: None,
    };
    crate::run::fit(&run, m, task, &spec, "test").unwrap();
    run.log().unwrap()
}

pub fn small_rrt() -> RetrievalModel {
    RetrievalModel::new(
        ModelConfig {
            rrt: epirank_model::rrt::RrtConfig {
                layers: 2,
                ff: 128,
                ..Default::default()
            },
            ..ModelConfig::default()
        },
        Device::Cpu,
    )
}
