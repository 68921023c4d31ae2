//! ResNet-50 (He et al., CVPR 2016), the backbone of the paper (Sec. 3.1,
//! following RRT): the layer4 map [B, 2048, H/32, W/32] gives the local tokens.
//!
//! torchvision's structure and parameter names exactly (`conv1.weight`, `bn1.*`,
//! `layer1.0.conv1.weight`, `layer1.0.downsample.0.weight`,
//! `layer1.0.downsample.1.*`, …, `fc.weight`), so a torchvision `state_dict`
//! converted to safetensors loads with [`crate::weights::load_strict`].
//! Bottleneck "v1.5": the stride sits on the 3×3 conv2, not on conv1.
//! BatchNorm eps 1e-5, momentum 0.1 (PyTorch defaults).
//!
//! Run it: `cargo test -p epirank-model --test backbone_parity resnet50`
//! (compares with `scripts/parity/backbones.py`).

use tch::nn::{self, Module, ModuleT};
use tch::Tensor;

/// BatchNorm epsilon of torchvision's ResNet (PyTorch's default).
pub const BN_EPS_RESNET: f64 = 1e-5;
/// BatchNorm momentum of torchvision's ResNet (PyTorch convention: weight of the new batch).
pub const BN_MOMENTUM_RESNET: f64 = 0.1;
/// Channels of the layer4 map.
pub const RESNET50_CHANNELS: i64 = 2048;
/// Output stride of the layer4 map.
pub const RESNET50_STRIDE: i64 = 32;
/// ImageNet classes of the `fc` head.
pub const IMAGENET_CLASSES: i64 = 1000;
/// Bottleneck blocks per stage (layer1..layer4) of ResNet-50.
const RESNET50_BLOCKS: [i64; 4] = [3, 4, 6, 3];
/// Bottleneck width of layer1; doubles per stage.
const BASE_WIDTH: i64 = 64;
/// Output channels of a bottleneck are `EXPANSION` × its width.
const EXPANSION: i64 = 4;

fn conv(p: nn::Path, cin: i64, cout: i64, k: i64, stride: i64, padding: i64) -> nn::Conv2D {
    let cfg = nn::ConvConfig {
        stride,
        padding,
        bias: false,
        ..Default::default()
    };
    nn::conv2d(p, cin, cout, k, cfg)
}

fn bn(p: nn::Path, c: i64) -> nn::BatchNorm {
    let cfg = nn::BatchNormConfig {
        eps: BN_EPS_RESNET,
        momentum: BN_MOMENTUM_RESNET,
        ws_init: nn::Init::Const(1.0),
        ..Default::default()
    };
    nn::batch_norm2d(p, c, cfg)
}

#[derive(Debug)]
struct Bottleneck {
    conv1: nn::Conv2D,
    bn1: nn::BatchNorm,
    conv2: nn::Conv2D,
    bn2: nn::BatchNorm,
    conv3: nn::Conv2D,
    bn3: nn::BatchNorm,
    downsample: Option<(nn::Conv2D, nn::BatchNorm)>,
}

impl Bottleneck {
    fn new(p: nn::Path, cin: i64, width: i64, stride: i64) -> Self {
        let cout = width * EXPANSION;
        let downsample = (stride != 1 || cin != cout).then(|| {
            let d = &p / "downsample";
            (conv(&d / 0, cin, cout, 1, stride, 0), bn(&d / 1, cout))
        });
        Bottleneck {
            conv1: conv(&p / "conv1", cin, width, 1, 1, 0),
            bn1: bn(&p / "bn1", width),
            conv2: conv(&p / "conv2", width, width, 3, stride, 1),
            bn2: bn(&p / "bn2", width),
            conv3: conv(&p / "conv3", width, cout, 1, 1, 0),
            bn3: bn(&p / "bn3", cout),
            downsample,
        }
    }

    /// x: [B, Cin, H, W] → [B, 4·width, H/stride, W/stride]; `bn_train` as in [`ResNet50::forward_t`].
    fn forward(&self, x: &Tensor, bn_train: bool) -> Tensor {
        let y = self.bn1.forward_t(&self.conv1.forward(x), bn_train).relu();
        let y = self.bn2.forward_t(&self.conv2.forward(&y), bn_train).relu();
        let y = self.bn3.forward_t(&self.conv3.forward(&y), bn_train);
        let identity = match &self.downsample {
            Some((c, b)) => b.forward_t(&c.forward(x), bn_train),
            None => x.shallow_clone(),
        };
        (y + identity).relu()
    }
}

/// ResNet-50 with torchvision parameter names, rooted at the given path.
#[derive(Debug)]
pub struct ResNet50 {
    conv1: nn::Conv2D,
    bn1: nn::BatchNorm,
    layers: Vec<Vec<Bottleneck>>,
    fc: nn::Linear,
    /// When true, BatchNorm uses (and does not update) its running statistics
    /// even when `train` is true — RRT's `set_bn_eval`, for fine-tuning with
    /// small batches. Dropout-free, so `train` then only matters for autograd.
    pub bn_eval: bool,
}

impl ResNet50 {
    /// Registers all variables under `p` (`p / "conv1" / "weight"`, …). Weights
    /// are initialised randomly; load a checkpoint with [`crate::weights::load_strict`].
    pub fn new(p: nn::Path) -> Self {
        let conv1 = conv(&p / "conv1", 3, BASE_WIDTH, 7, 2, 3);
        let bn1 = bn(&p / "bn1", BASE_WIDTH);
        let mut cin = BASE_WIDTH;
        let mut layers = Vec::with_capacity(RESNET50_BLOCKS.len());
        for (i, &blocks) in RESNET50_BLOCKS.iter().enumerate() {
            let lp = &p / format!("layer{}", i + 1);
            let width = BASE_WIDTH << i;
            let first_stride = if i == 0 { 1 } else { 2 };
            let mut layer = Vec::with_capacity(blocks as usize);
            for b in 0..blocks {
                let stride = if b == 0 { first_stride } else { 1 };
                layer.push(Bottleneck::new(&lp / b, cin, width, stride));
                cin = width * EXPANSION;
            }
            layers.push(layer);
        }
        let fc = nn::linear(
            &p / "fc",
            RESNET50_CHANNELS,
            IMAGENET_CLASSES,
            Default::default(),
        );
        ResNet50 {
            conv1,
            bn1,
            layers,
            fc,
            bn_eval: false,
        }
    }

    /// x: [B, 3, H, W] ImageNet-normalised → layer4 map [B, 2048, ⌈H/32⌉, ⌈W/32⌉].
    /// `train` selects batch statistics for BatchNorm unless [`ResNet50::bn_eval`].
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let bn_train = train && !self.bn_eval;
        let mut y = self.bn1.forward_t(&self.conv1.forward(x), bn_train).relu();
        y = y.max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        for layer in &self.layers {
            for block in layer {
                y = block.forward(&y, bn_train);
            }
        }
        y
    }

    /// map: layer4 [B, 2048, h, w] → ImageNet logits [B, 1000] (global average pool + `fc`).
    pub fn logits(&self, map: &Tensor) -> Tensor {
        self.fc
            .forward(&map.adaptive_avg_pool2d([1, 1]).flatten(1, -1))
    }

    /// x: [B, 3, H, W] → ImageNet logits [B, 1000]; for checks of pretrained weights.
    pub fn classify(&self, x: &Tensor, train: bool) -> Tensor {
        self.logits(&self.forward_t(x, train))
    }
}
