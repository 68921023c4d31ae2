//! CNN backbones (paper Sec. 3.1): an image [B, 3, H, W] → a local feature
//! map [B, C, H/32, W/32] whose cells become the Reranking Transformer's local
//! tokens (s = 7 at 224 px).
//!
//! - [`ResNet50`] (`resnet.rs`): the paper's backbone, torchvision names, C = 2048.
//! - [`Lite0`] (`lite0.rs`): EfficientNet-Lite0, the shipped CPU default, C = 320
//!   or 1280 depending on [`Lite0Tap`].
//! - [`Backbone`]: one enum over both, built from a [`BackboneKind`].
//!
//! Load pretrained checkpoints with [`crate::weights::load_strict`], which
//! names every missing, unexpected or mis-shaped tensor.
//!
//! Input normalisation differs: ResNet-50 expects ImageNet mean/std
//! ([`IMAGENET_MEAN`], [`IMAGENET_STD`]); the Lite0 weights expect TF-Lite's
//! (x·255 − 127)/128 ([`LITE0_MEAN`], [`LITE0_STD`]). Use
//! [`BackboneKind::mean_std`] and [`normalize`] rather than hard-coding either.
//!
//! Run them: `cargo test -p epirank-model --test backbone_parity --test backbone_imagenet`.

pub mod lite0;
pub mod resnet;

pub use lite0::{Lite0, Lite0Maps, Lite0Tap, LITE0_MEAN, LITE0_STD};
pub use resnet::ResNet50;

use tch::{nn, Tensor};

/// ImageNet RGB mean for inputs in [0, 1] (torchvision's ResNet weights).
pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
/// ImageNet RGB std for inputs in [0, 1].
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];
/// Output stride of every backbone here: H/32 × W/32 feature maps.
pub const BACKBONE_STRIDE: i64 = 32;

/// Which backbone to build; serialisable into a run's config.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum BackboneKind {
    /// ResNet-50, layer4 map, 2048 channels (paper Sec. 3.1).
    ResNet50,
    /// EfficientNet-Lite0 with the given tap (320 or 1280 channels).
    Lite0 {
        /// Which map is the local feature map.
        tap: Lite0Tap,
    },
}

impl BackboneKind {
    /// Channels C of [`Backbone::features`].
    pub fn out_channels(self) -> i64 {
        match self {
            BackboneKind::ResNet50 => resnet::RESNET50_CHANNELS,
            BackboneKind::Lite0 { tap } => tap.channels(),
        }
    }

    /// (mean, std) per RGB channel that the pretrained weights expect, for inputs in [0, 1].
    pub fn mean_std(self) -> ([f64; 3], [f64; 3]) {
        match self {
            BackboneKind::ResNet50 => (IMAGENET_MEAN, IMAGENET_STD),
            BackboneKind::Lite0 { .. } => (LITE0_MEAN, LITE0_STD),
        }
    }

    /// Name prefix of the ImageNet classifier in the checkpoint (`fc.` / `_fc.`),
    /// for [`LoadOptions::skip_prefix`](crate::weights::LoadOptions::skip_prefix)
    /// when only features are needed.
    pub fn classifier_prefix(self) -> &'static str {
        match self {
            BackboneKind::ResNet50 => "fc.",
            BackboneKind::Lite0 { .. } => "_fc.",
        }
    }
}

/// A built backbone: one of the models above behind a common interface
/// (boxed: the models hold many layer handles).
#[derive(Debug)]
pub enum Backbone {
    /// See [`ResNet50`].
    ResNet50(Box<ResNet50>),
    /// See [`Lite0`].
    Lite0(Box<Lite0>),
}

impl Backbone {
    /// Registers the backbone's variables under `p` with the checkpoint's own names
    /// (pass `vs.root()` to load a backbone-only file).
    pub fn new(p: nn::Path, kind: BackboneKind) -> Self {
        match kind {
            BackboneKind::ResNet50 => Backbone::ResNet50(Box::new(ResNet50::new(p))),
            BackboneKind::Lite0 { tap } => Backbone::Lite0(Box::new(Lite0::new(p, tap))),
        }
    }

    /// What was built.
    pub fn kind(&self) -> BackboneKind {
        match self {
            Backbone::ResNet50(_) => BackboneKind::ResNet50,
            Backbone::Lite0(m) => BackboneKind::Lite0 { tap: m.tap },
        }
    }

    /// x: [B, 3, H, W] normalised with [`BackboneKind::mean_std`] → local map
    /// [B, C, ⌈H/32⌉, ⌈W/32⌉], C = [`Backbone::out_channels`].
    pub fn features(&self, x: &Tensor, train: bool) -> Tensor {
        match self {
            Backbone::ResNet50(m) => m.forward_t(x, train),
            Backbone::Lite0(m) => m.forward_t(x, train),
        }
    }

    /// The fused inference path of these weights where there is one
    /// (Lite0: [`lite0::Lite0Fused`]); `None` for ResNet-50.
    pub fn fused(&self) -> Option<lite0::Lite0Fused> {
        match self {
            Backbone::ResNet50(_) => None,
            Backbone::Lite0(m) => Some(m.fused()),
        }
    }

    /// x: [B, 3, H, W] → ImageNet logits [B, 1000], for checking pretrained weights.
    pub fn classify(&self, x: &Tensor, train: bool) -> Tensor {
        match self {
            Backbone::ResNet50(m) => m.classify(x, train),
            Backbone::Lite0(m) => m.classify(x, train),
        }
    }

    /// Channels C of the local map.
    pub fn out_channels(&self) -> i64 {
        self.kind().out_channels()
    }

    /// Output stride (32): the map is ⌈H/32⌉ × ⌈W/32⌉.
    pub fn stride(&self) -> i64 {
        BACKBONE_STRIDE
    }

    /// Keeps BatchNorm on running statistics even in training (RRT's `set_bn_eval`) when `on`.
    pub fn set_bn_eval(&mut self, on: bool) {
        match self {
            Backbone::ResNet50(m) => m.bn_eval = on,
            Backbone::Lite0(m) => m.bn_eval = on,
        }
    }
}

/// x: [B, 3, H, W] RGB in [0, 1] → (x − mean) / std per channel, same shape.
pub fn normalize(x: &Tensor, mean: [f64; 3], std: [f64; 3]) -> Tensor {
    let opts = (x.kind(), x.device());
    let m = Tensor::from_slice(&mean)
        .to_kind(opts.0)
        .to_device(opts.1)
        .view([1, 3, 1, 1]);
    let s = Tensor::from_slice(&std)
        .to_kind(opts.0)
        .to_device(opts.1)
        .view([1, 3, 1, 1]);
    (x - m) / s
}
