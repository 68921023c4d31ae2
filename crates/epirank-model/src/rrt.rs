//! The Reranking Transformer (RRT, Tan et al., ICCV 2021; paper Sec. 3.1),
//! `MatchERT` of the official RRT code, exposing the last layer's **raw**
//! cross-attention logits that the Epipolar Loss (Sec. 3.3) trains.
//!
//! Tokens: `[CLS, q₁…q_{s²}, SEP, r₁…r_{s²}]` (query image = image 1 = "src",
//! reference image = image 2 = "tgt"). Each local token gets a segment
//! embedding (CLS = 0, SEP = 1, query = 2, reference = 3) and DETR's 2-D
//! sine position encoding (64 features per axis, normalised, scale 2.0,
//! temperature 10⁴), added once at the input. Six post-norm encoder layers
//! (d = 128, 4 heads, FF 1024, ReLU, dropout 0), then `Linear(128 → 1)` on
//! the CLS output gives the match logit.
//!
//! Parameter names follow the official RRT state_dict under `matcher.`:
//! `seg_encoder.weight`, `encoder.layers.{i}.self_attn.{in_proj_weight,
//! in_proj_bias, out_proj.weight, out_proj.bias}`, `….linear1/2.*`,
//! `….norm1/2.*`, `classifier.*`.
//!
//! Raw cross-attention logits of the last layer, from its input
//! `y_{L−1}`: `A12 = Q₁ K₂ᵀ / √d_h` (image-1 tokens attending to image-2
//! tokens) and `A21 = Q₂ K₁ᵀ / √d_h`, per head, before the softmax. The
//! default reduction over heads is the mean ([`HeadReduction::Mean`]).
//!
//! Run it: `epirank model rrt-forward --weights W.safetensors --input X.safetensors --out Y.safetensors`.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// Hyper-parameters of the RRT (paper Sec. 3.1; RRT's `MatchERT`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RrtConfig {
    /// Token width `d`.
    pub d_model: i64,
    /// Attention heads.
    pub heads: i64,
    /// Encoder layers.
    pub layers: usize,
    /// Feed-forward width.
    pub ff: i64,
}

impl Default for RrtConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl RrtConfig {
    /// The paper's configuration: d = 128, 4 heads, 6 layers, FF 1024.
    pub const fn paper() -> Self {
        Self {
            d_model: 128,
            heads: 4,
            layers: 6,
            ff: 1024,
        }
    }
}

/// Segment ids of the token table (RRT's `seg_encoder`).
const SEG_CLS: i64 = 0;
const SEG_SEP: i64 = 1;
const SEG_QUERY: i64 = 2;
const SEG_REFERENCE: i64 = 3;
const N_SEGMENTS: i64 = 4;
/// DETR sine position encoding: temperature and scale (RRT uses scale 2.0).
const POS_TEMPERATURE: f64 = 10_000.0;
const POS_SCALE: f64 = 2.0;
const POS_EPS: f64 = 1e-6;
/// Layer-norm epsilon (PyTorch's default, as in DETR).
const LN_EPS: f64 = 1e-5;

/// How the per-head raw attention logits are reduced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HeadReduction {
    /// Mean over heads: `[B, s², s²]` (what the Epipolar Loss consumes).
    #[default]
    Mean,
    /// Keep every head: `[B, heads, s², s²]`.
    PerHead,
}

/// Output of [`Rrt::forward`].
#[derive(Debug)]
pub struct RrtOutput {
    /// Match logits `[B]`.
    pub logits: Tensor,
    /// Raw last-layer logits image 1 → image 2, `[B, s², s²]` (or per head).
    pub a12: Option<Tensor>,
    /// Raw last-layer logits image 2 → image 1.
    pub a21: Option<Tensor>,
}

/// Xavier-uniform initialisation of a `[fan_out, fan_in]` weight (DETR's
/// `_reset_parameters` applies it to every parameter with ≥ 2 dims).
fn xavier(fan_out: i64, fan_in: i64) -> nn::Init {
    let b = (6.0 / (fan_in + fan_out) as f64).sqrt();
    nn::Init::Uniform { lo: -b, up: b }
}

fn linear(vs: nn::Path, i: i64, o: i64) -> nn::Linear {
    let bound = 1.0 / (i as f64).sqrt(); // PyTorch's default bias init
    nn::linear(
        vs,
        i,
        o,
        nn::LinearConfig {
            ws_init: xavier(o, i),
            bs_init: Some(nn::Init::Uniform {
                lo: -bound,
                up: bound,
            }),
            bias: true,
        },
    )
}

/// `x Wᵀ + b` with the GEMM in `kind`: the identity cast in fp32; in bf16
/// the input, weight and bias are cast for the call (autograd carries the
/// gradient back to the fp32 master weights through the casts) and the
/// result stays bf16 — PyTorch CPU autocast's rule for `linear`.
fn linear_in(x: &Tensor, w: &Tensor, b: Option<&Tensor>, kind: Kind) -> Tensor {
    if kind == Kind::Float {
        return x.linear(w, b);
    }
    x.to_kind(kind)
        .linear(&w.to_kind(kind), b.map(|b| b.to_kind(kind)).as_ref())
}

fn nn_linear_in(x: &Tensor, l: &nn::Linear, kind: Kind) -> Tensor {
    linear_in(x, &l.ws, l.bs.as_ref(), kind)
}

/// Softmax attention `softmax(q kᵀ / √d_h) v` through libtorch's fused
/// kernel (no mask, no `[B, H, L, L]` scores materialised); `dropout` on
/// the attention weights (training only).
fn fused_attention(q: &Tensor, k: &Tensor, v: &Tensor, dropout: f64) -> Tensor {
    Tensor::scaled_dot_product_attention(q, k, v, None::<Tensor>, dropout, false, None, false)
}

/// Inverted dropout with probability `p` (the identity at 0).
fn train_dropout(x: Tensor, p: f64) -> Tensor {
    if p > 0.0 {
        x.dropout(p, true)
    } else {
        x
    }
}

/// `nn.MultiheadAttention` with packed input projections.
#[derive(Debug)]
struct SelfAttention {
    in_proj_weight: Tensor,
    in_proj_bias: Tensor,
    out_proj: nn::Linear,
    heads: i64,
}

impl SelfAttention {
    fn new(vs: nn::Path, d: i64, heads: i64) -> Self {
        Self {
            in_proj_weight: vs.var("in_proj_weight", &[3 * d, d], xavier(3 * d, d)),
            in_proj_bias: vs.var("in_proj_bias", &[3 * d], nn::Init::Const(0.0)),
            out_proj: nn::linear(
                &vs / "out_proj",
                d,
                d,
                nn::LinearConfig {
                    ws_init: xavier(d, d),
                    bs_init: Some(nn::Init::Const(0.0)),
                    bias: true,
                },
            ),
            heads,
        }
    }

    /// x: [B, L, d] → (out [B, L, d], raw logits [B, H, L, L] when
    /// `scores`; otherwise libtorch's fused attention, which never
    /// materialises them).
    /// `dropout`: the probability of dropping an attention weight (training
    /// only; 0 at inference).
    fn forward(
        &self,
        x: &Tensor,
        scores: bool,
        kind: Kind,
        dropout: f64,
    ) -> (Tensor, Option<Tensor>) {
        let (b, l, d) = x.size3().expect("tokens are [B, L, d]");
        let dh = d / self.heads;
        let qkv = linear_in(x, &self.in_proj_weight, Some(&self.in_proj_bias), kind);
        let split = |t: Tensor| t.view([b, l, self.heads, dh]).permute([0, 2, 1, 3]);
        let mut parts = qkv.chunk(3, -1).into_iter();
        let q = split(parts.next().expect("q"));
        let k = split(parts.next().expect("k"));
        let v = split(parts.next().expect("v"));
        // libtorch's fused attention where nobody reads the logits — in
        // fp32 only: on the CPU its bf16 backward is 2.5× slower than the
        // explicit product's (measured on the training step, 32 pairs).
        let (out, raw) = if scores || kind != Kind::Float {
            // q scaled before the product (as nn.MultiheadAttention does:
            // [B, H, L, d_h] values instead of [B, H, L, L]).
            let logits = (q * (1.0 / (dh as f64).sqrt())).matmul(&k.transpose(-2, -1));
            if scores {
                // The raw logits (what the Epipolar Loss reads) and their
                // softmax in fp32 whatever the GEMMs' kind.
                let raw = logits.to_kind(Kind::Float);
                let p = train_dropout(raw.softmax(-1, Kind::Float), dropout).to_kind(kind);
                (p.matmul(&v), Some(raw))
            } else {
                // Nobody reads these logits: libtorch's softmax takes the
                // bf16 product and accumulates in fp32 itself, without the
                // fp32 copies in and out.
                (
                    train_dropout(logits.softmax(-1, kind), dropout).matmul(&v),
                    None,
                )
            }
        } else {
            (fused_attention(&q, &k, &v, dropout), None)
        };
        let out = out.permute([0, 2, 1, 3]).contiguous().view([b, l, d]);
        (
            nn_linear_in(&out, &self.out_proj, kind).to_kind(Kind::Float),
            raw,
        )
    }
}

/// DETR's post-norm `TransformerEncoderLayer` (ReLU; dropout 0 unless
/// trained with [`Rrt::forward_train`]'s).
#[derive(Debug)]
struct EncoderLayer {
    self_attn: SelfAttention,
    linear1: nn::Linear,
    linear2: nn::Linear,
    norm1: nn::LayerNorm,
    norm2: nn::LayerNorm,
}

impl EncoderLayer {
    fn new(vs: nn::Path, cfg: &RrtConfig) -> Self {
        let ln = nn::LayerNormConfig {
            eps: LN_EPS,
            ..Default::default()
        };
        Self {
            self_attn: SelfAttention::new(&vs / "self_attn", cfg.d_model, cfg.heads),
            linear1: linear(&vs / "linear1", cfg.d_model, cfg.ff),
            linear2: linear(&vs / "linear2", cfg.ff, cfg.d_model),
            norm1: nn::layer_norm(&vs / "norm1", vec![cfg.d_model], ln),
            norm2: nn::layer_norm(&vs / "norm2", vec![cfg.d_model], ln),
        }
    }

    /// x: [B, L, d] → (y [B, L, d], raw attention logits [B, H, L, L] when
    /// `scores`).
    /// `kind`: the GEMMs' kind; the residual stream and the layer norms
    /// stay fp32.
    /// `dropout`: DETR's four places (attention weights, attention output,
    /// the feed-forward's hidden layer and its output); 0 at inference.
    fn forward(
        &self,
        x: &Tensor,
        scores: bool,
        kind: Kind,
        dropout: f64,
    ) -> (Tensor, Option<Tensor>) {
        let (a, scores) = self.self_attn.forward(x, scores, kind, dropout);
        let x = self.norm1.forward(&(x + train_dropout(a, dropout)));
        let h = train_dropout(nn_linear_in(&x, &self.linear1, kind).relu(), dropout);
        let f = nn_linear_in(&h, &self.linear2, kind).to_kind(Kind::Float);
        (self.norm2.forward(&(x + train_dropout(f, dropout))), scores)
    }
}

/// DETR's sine position encoding of an `h × w` grid: `[d, h·w]`
/// (`d/2` features for y, then `d/2` for x, each interleaved sin/cos).
pub fn sine_position_encoding(d: i64, h: i64, w: i64, device: tch::Device) -> Tensor {
    let npf = d / 2;
    let opts = (Kind::Float, device);
    let y = Tensor::arange_start(1, h + 1, opts)
        .view([h, 1])
        .expand([h, w], false);
    let x = Tensor::arange_start(1, w + 1, opts)
        .view([1, w])
        .expand([h, w], false);
    let y = &y / (h as f64 + POS_EPS) * POS_SCALE;
    let x = &x / (w as f64 + POS_EPS) * POS_SCALE;
    let i = Tensor::arange(npf, opts);
    let dim_t = Tensor::from(POS_TEMPERATURE)
        .to_device(device)
        .pow(&((i.floor_divide_scalar(2)) * 2.0 / npf as f64));
    let enc = |p: &Tensor| {
        let p = p.unsqueeze(-1) / &dim_t; // [h, w, npf]
        let sin = p.slice(2, 0, npf, 2).sin();
        let cos = p.slice(2, 1, npf, 2).cos();
        Tensor::stack(&[sin, cos], 3).flatten(2, 3) // [h, w, npf]
    };
    Tensor::cat(&[enc(&y), enc(&x)], 2)
        .permute([2, 0, 1])
        .reshape([d, h * w])
}

/// Frequencies of the Epipolar Positional Encoding: integer harmonics of
/// `2θ`, so the encoding is π-periodic like the plane angle itself.
pub fn epipolar_encoding(angles: &Tensor, d: i64) -> Tensor {
    let half = d / 2;
    let device = angles.device();
    let m = Tensor::arange_start(1, half + 1, (Kind::Float, device));
    let phase = angles.to_kind(Kind::Float).unsqueeze(-1) * 2.0 * m; // [B, N, half]
    Tensor::cat(&[phase.sin(), phase.cos()], -1) // [B, N, d]
}

/// The Reranking Transformer (module docs).
#[derive(Debug)]
pub struct Rrt {
    seg_encoder: Tensor,
    layers: Vec<EncoderLayer>,
    classifier: nn::Linear,
    cfg: RrtConfig,
    /// Kind of [`Rrt::forward`]'s GEMMs ([`Rrt::set_precision`]).
    precision: crate::precision::Precision,
}

impl Rrt {
    /// Builds the RRT under `vs` (pass `root / "matcher"` for RRT's names).
    pub fn new(vs: nn::Path, cfg: RrtConfig) -> Self {
        let enc = &vs / "encoder" / "layers";
        Self {
            seg_encoder: (&vs / "seg_encoder").var(
                "weight",
                &[N_SEGMENTS, cfg.d_model],
                xavier(N_SEGMENTS, cfg.d_model),
            ),
            layers: (0..cfg.layers)
                .map(|i| EncoderLayer::new(&enc / i as i64, &cfg))
                .collect(),
            classifier: linear(&vs / "classifier", cfg.d_model, 1),
            cfg,
            precision: crate::precision::Precision::Fp32,
        }
    }

    /// The configuration.
    pub fn config(&self) -> RrtConfig {
        self.cfg
    }

    /// The precision of [`Rrt::forward`]'s matrix products (training; the
    /// inference path has its own, [`Rrt::scorer`]). In bf16 every GEMM and
    /// the attention take bf16 inputs (weights cast per call from their
    /// fp32 masters, which the optimiser updates), while the residual
    /// stream, the layer norms, the softmax of the returned raw logits, the
    /// raw logits themselves and the classifier stay fp32 — PyTorch CPU
    /// autocast's split. Default fp32.
    pub fn set_precision(&mut self, precision: crate::precision::Precision) {
        self.precision = precision;
    }

    /// Scores pairs.
    ///
    /// `src_local`, `tgt_local`: `[B, d, s, s]` (query and reference local
    /// tokens); `epe`: optional epipolar-plane angles `([B, s²], [B, s²])`
    /// radians, encoded and added to the local tokens (Sec. 3.4);
    /// `attention`: whether and how to return the raw last-layer logits.
    /// → logits `[B]`, `a12`/`a21` `[B, s², s²]` (or `[B, H, s², s²]`).
    pub fn forward(
        &self,
        src_local: &Tensor,
        tgt_local: &Tensor,
        epe: Option<(&Tensor, &Tensor)>,
        attention: Option<HeadReduction>,
    ) -> RrtOutput {
        self.forward_train(src_local, tgt_local, epe, attention, 0.0)
    }

    /// [`Rrt::forward`] with dropout of probability `dropout` in every
    /// encoder layer (a training step's regulariser; the returned raw
    /// logits are those before the attention dropout).
    pub fn forward_train(
        &self,
        src_local: &Tensor,
        tgt_local: &Tensor,
        epe: Option<(&Tensor, &Tensor)>,
        attention: Option<HeadReduction>,
        dropout: f64,
    ) -> RrtOutput {
        let (b, d, h, w) = src_local.size4().expect("src_local is [B, d, s, s]");
        let n = h * w;
        let device = src_local.device();
        let pos = sine_position_encoding(d, h, w, device).transpose(0, 1); // [n, d]
        let seg = |id: i64| self.seg_encoder.get(id).view([1, 1, d]);
        let tokens = |t: &Tensor, id: i64, angles: Option<&Tensor>| {
            let mut x = t.flatten(2, 3).transpose(1, 2) + &pos + seg(id); // [B, n, d]
            if let Some(a) = angles {
                x += epipolar_encoding(a, d);
            }
            x
        };
        let src = tokens(src_local, SEG_QUERY, epe.map(|e| e.0));
        let tgt = tokens(tgt_local, SEG_REFERENCE, epe.map(|e| e.1));
        let cls = seg(SEG_CLS).expand([b, 1, d], false);
        let sep = seg(SEG_SEP).expand([b, 1, d], false);
        let mut x = Tensor::cat(&[cls, src, sep, tgt], 1);
        let mut last_scores = None;
        for (i, layer) in self.layers.iter().enumerate() {
            // Only the last layer's raw logits are ever returned.
            let want = attention.is_some() && i + 1 == self.layers.len();
            let (y, scores) = layer.forward(&x, want, self.precision.kind(), dropout);
            if want {
                last_scores = scores;
            }
            x = y;
        }
        let logits = self.classifier.forward(&x.select(1, 0)).view([b]);
        let (a12, a21) = match (attention, last_scores) {
            (Some(red), Some(s)) => {
                let q1 = 1;
                let q2 = n + 2;
                let a12 = s.narrow(2, q1, n).narrow(3, q2, n);
                let a21 = s.narrow(2, q2, n).narrow(3, q1, n);
                match red {
                    HeadReduction::Mean => (
                        Some(a12.mean_dim(1, false, Kind::Float)),
                        Some(a21.mean_dim(1, false, Kind::Float)),
                    ),
                    HeadReduction::PerHead => (Some(a12), Some(a21)),
                }
            }
            _ => (None, None),
        };
        RrtOutput { logits, a12, a21 }
    }
}

/// One encoder layer's weights, detached and in the scorer's precision.
#[derive(Debug)]
struct ScorerLayer {
    in_w: Tensor,
    in_b: Tensor,
    out_w: Tensor,
    out_b: Tensor,
    l1_w: Tensor,
    l1_b: Tensor,
    l2_w: Tensor,
    l2_b: Tensor,
    n1_w: Tensor,
    n1_b: Tensor,
    n2_w: Tensor,
    n2_b: Tensor,
}

/// The RRT's inference path for reranking (issue #13): the match logits
/// only, no attention maps, no autograd.
///
/// The same function as [`Rrt::forward`] (a test holds the two to 1e-4 in
/// fp32), computed with fused kernels: the token biases (position + segment
/// encodings) and the CLS / SEP rows precomputed for one grid size,
/// libtorch's fused `scaled_dot_product_attention` (no `[B, H, L, L]`
/// score tensor is materialised), in-place ReLU. In
/// [`Precision::Bf16`] the GEMM weights are converted once, here; every
/// GEMM and the attention take bf16 inputs (the hardware's bf16 units),
/// while the residual stream, the layer norms and the classifier stay fp32
/// — PyTorch autocast's split, without its per-call weight casts (an
/// all-bf16 stream, measured on the benchmark, is 15 % faster but moves the
/// logits 30 % more). Build it after training: it holds a snapshot of the
/// weights (a bf16 copy; in fp32 the live tensors themselves).
#[derive(Debug)]
pub struct RrtScorer {
    layers: Vec<ScorerLayer>,
    classifier_w: Tensor,
    classifier_b: Tensor,
    /// `[1, s², d]`: position + query / reference segment embedding.
    bias_src: Tensor,
    bias_tgt: Tensor,
    /// `[1, 1, d]`.
    cls: Tensor,
    sep: Tensor,
    heads: i64,
    s: i64,
    precision: crate::precision::Precision,
}

impl Rrt {
    /// The inference scorer of this RRT for `s × s` token grids.
    pub fn scorer(&self, s: i64, precision: crate::precision::Precision) -> RrtScorer {
        tch::no_grad(|| {
            // GEMM weights in the scorer's kind; layer norms, token biases
            // and the classifier stay fp32 like the residual stream.
            let kind = precision.kind();
            let c = |t: &Tensor| t.detach().to_kind(kind);
            let d = self.cfg.d_model;
            let device = self.seg_encoder.device();
            let pos = sine_position_encoding(d, s, s, device).transpose(0, 1); // [n, d]
            let seg = |id: i64| self.seg_encoder.get(id).view([1, 1, d]);
            let ln = |n: &nn::LayerNorm| {
                (
                    n.ws.as_ref().expect("layer norm has a weight").detach(),
                    n.bs.as_ref().expect("layer norm has a bias").detach(),
                )
            };
            let lin = |l: &nn::Linear| (c(&l.ws), c(l.bs.as_ref().expect("linear has a bias")));
            let layers = self
                .layers
                .iter()
                .map(|l| {
                    let (out_w, out_b) = lin(&l.self_attn.out_proj);
                    let (l1_w, l1_b) = lin(&l.linear1);
                    let (l2_w, l2_b) = lin(&l.linear2);
                    let (n1_w, n1_b) = ln(&l.norm1);
                    let (n2_w, n2_b) = ln(&l.norm2);
                    ScorerLayer {
                        in_w: c(&l.self_attn.in_proj_weight),
                        in_b: c(&l.self_attn.in_proj_bias),
                        out_w,
                        out_b,
                        l1_w,
                        l1_b,
                        l2_w,
                        l2_b,
                        n1_w,
                        n1_b,
                        n2_w,
                        n2_b,
                    }
                })
                .collect();
            RrtScorer {
                layers,
                classifier_w: self.classifier.ws.detach(),
                classifier_b: self
                    .classifier
                    .bs
                    .as_ref()
                    .expect("classifier has a bias")
                    .detach(),
                bias_src: &pos + seg(SEG_QUERY),
                bias_tgt: &pos + seg(SEG_REFERENCE),
                cls: seg(SEG_CLS).detach(),
                sep: seg(SEG_SEP).detach(),
                heads: self.cfg.heads,
                s,
                precision,
            }
        })
    }
}

impl RrtScorer {
    /// The precision it computes in.
    pub fn precision(&self) -> crate::precision::Precision {
        self.precision
    }

    /// Match logits `[B]` (fp32) of query tokens `src` and reference
    /// tokens `tgt`, both `[B, d, s, s]` in any float kind (converted here);
    /// `epe`: the epipolar-plane angles as in [`Rrt::forward`].
    pub fn score(&self, src: &Tensor, tgt: &Tensor, epe: Option<(&Tensor, &Tensor)>) -> Tensor {
        tch::no_grad(|| self.score_inner(src, tgt, epe))
    }

    /// [`RrtScorer::score`] on token sequences: `src`, `tgt` `[B, s², d]`
    /// (row-major cells, the layout of an index's local tokens).
    pub fn score_tokens(
        &self,
        src: &Tensor,
        tgt: &Tensor,
        epe: Option<(&Tensor, &Tensor)>,
    ) -> Tensor {
        tch::no_grad(|| self.score_seq(src, tgt, epe))
    }

    fn score_inner(&self, src: &Tensor, tgt: &Tensor, epe: Option<(&Tensor, &Tensor)>) -> Tensor {
        let (_, _, h, w) = src.size4().expect("src is [B, d, s, s]");
        assert_eq!(
            (h, w),
            (self.s, self.s),
            "the scorer was built for {0}×{0} grids",
            self.s
        );
        let seq = |t: &Tensor| t.flatten(2, 3).transpose(1, 2);
        self.score_seq(&seq(src), &seq(tgt), epe)
    }

    fn score_seq(&self, src: &Tensor, tgt: &Tensor, epe: Option<(&Tensor, &Tensor)>) -> Tensor {
        let (b, n, d) = src.size3().expect("src is [B, s², d]");
        assert_eq!(
            n,
            self.s * self.s,
            "the scorer was built for {0}×{0} grids",
            self.s
        );
        let kind = self.precision.kind();
        // The residual stream is fp32; each GEMM's input is cast to `kind`.
        let tokens = |t: &Tensor, bias: &Tensor, angles: Option<&Tensor>| {
            let mut x = t.to_kind(Kind::Float) + bias; // [B, n, d]
            if let Some(a) = angles {
                x += epipolar_encoding(a, d);
            }
            x
        };
        let xs = tokens(src, &self.bias_src, epe.map(|e| e.0));
        let xt = tokens(tgt, &self.bias_tgt, epe.map(|e| e.1));
        let mut x = Tensor::cat(
            &[
                self.cls.expand([b, 1, d], false),
                xs,
                self.sep.expand([b, 1, d], false),
                xt,
            ],
            1,
        );
        let l = x.size()[1];
        let heads = self.heads;
        let dh = d / heads;
        for ly in &self.layers {
            let qkv = x
                .to_kind(kind)
                .linear(&ly.in_w, Some(&ly.in_b))
                .view([b, l, 3, heads, dh])
                .permute([2, 0, 3, 1, 4]); // [3, B, H, L, dh]
            let a = fused_attention(&qkv.get(0), &qkv.get(1), &qkv.get(2), 0.0) // [B, H, L, dh]
                .transpose(1, 2)
                .reshape([b, l, d])
                .linear(&ly.out_w, Some(&ly.out_b));
            x = (a + &x).layer_norm([d], Some(&ly.n1_w), Some(&ly.n1_b), LN_EPS, true);
            let f = x
                .to_kind(kind)
                .linear(&ly.l1_w, Some(&ly.l1_b))
                .relu_()
                .linear(&ly.l2_w, Some(&ly.l2_b));
            x = (f + &x).layer_norm([d], Some(&ly.n2_w), Some(&ly.n2_b), LN_EPS, true);
        }
        x.select(1, 0)
            .linear(&self.classifier_w, Some(&self.classifier_b))
            .view([b])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::precision::Precision;
    use tch::Device;

    fn rrt() -> (nn::VarStore, Rrt) {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let r = Rrt::new(&vs.root() / "matcher", RrtConfig::paper());
        (vs, r)
    }

    fn pairs(b: i64) -> (Tensor, Tensor, Tensor, Tensor) {
        let o = (Kind::Float, Device::Cpu);
        (
            Tensor::randn([b, 128, 7, 7], o),
            Tensor::randn([b, 128, 7, 7], o),
            Tensor::rand([b, 49], o) * std::f64::consts::PI,
            Tensor::rand([b, 49], o) * std::f64::consts::PI,
        )
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).abs().max().double_value(&[])
    }

    #[test]
    fn fp32_scorer_is_the_forward_pass() {
        let (_vs, r) = rrt();
        let (s, t, a1, a2) = pairs(5);
        let sc = r.scorer(7, Precision::Fp32);
        let want = tch::no_grad(|| r.forward(&s, &t, None, None).logits);
        let got = sc.score(&s, &t, None);
        assert_eq!(got.size(), [5]);
        assert!(max_diff(&want, &got) < 1e-4, "{want} vs {got}");
        let want = tch::no_grad(|| r.forward(&s, &t, Some((&a1, &a2)), None).logits);
        let got = sc.score(&s, &t, Some((&a1, &a2)));
        assert!(max_diff(&want, &got) < 1e-4, "{want} vs {got}");
        // The order of the pair matters (query and reference segments).
        let swapped = sc.score(&t, &s, None);
        assert!(max_diff(&swapped, &got) > 1e-3);
    }

    #[test]
    fn bf16_scorer_is_close_to_fp32_and_returns_fp32() {
        let (_vs, r) = rrt();
        let (s, t, _, _) = pairs(16);
        let f = r.scorer(7, Precision::Fp32).score(&s, &t, None);
        let b = r.scorer(7, Precision::Bf16).score(&s, &t, None);
        assert_eq!(b.kind(), Kind::Float);
        let err = max_diff(&f, &b);
        // bf16 keeps 8 bits of mantissa: on this random model (logits
        // spread ≈ 0.2) the logits move by a few hundredths, not more, and
        // keep their order across pairs; a wrong weight or layout in the
        // bf16 path moves them by O(1).
        let corr = f64::try_from(Tensor::stack(&[&f, &b], 0).corrcoef().get(0).get(1)).unwrap();
        assert!(err < 0.1, "err {err}");
        assert!(corr > 0.9, "correlation {corr}");
        assert!(err > 0.0);
    }

    /// Logits, raw attention logits and the gradients of a loss on both,
    /// at `precision`, of one model on one batch: what a training step
    /// reads. (The same model and inputs for both precisions: the tests run
    /// in parallel and share libtorch's generator.)
    fn step(
        vs: &nn::VarStore,
        r: &mut Rrt,
        x: &(Tensor, Tensor),
        precision: Precision,
    ) -> (Tensor, Tensor, Vec<Tensor>) {
        r.set_precision(precision);
        let mut vars = vs.variables().into_iter().collect::<Vec<_>>();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        for (_, v) in &vars {
            v.grad().defined().then(|| v.grad().zero_());
        }
        let out = r.forward(&x.0, &x.1, None, Some(HeadReduction::Mean));
        let a12 = out.a12.expect("a12");
        // The target sits far from the logits (≈ ±1 on this random model):
        // near them the classifier bias's gradient 2·Σ(l − target) would be
        // a difference of close numbers, and bf16's per-logit error of a
        // few hundredths a large share of it (seen on a CI runner: −0.50
        // vs −0.59 with a target of 1).
        let loss = (&out.logits - 4.0).square().sum(Kind::Float) + a12.sigmoid().mean(Kind::Float);
        loss.backward();
        let grads = vars.iter().map(|(_, v)| v.grad().copy()).collect();
        (out.logits.detach(), a12.detach(), grads)
    }

    #[test]
    fn bf16_training_forward_and_gradients_follow_fp32() {
        let (vs, mut r) = rrt();
        let (s, t, _, _) = pairs(6);
        let x = (s, t);
        let (lf, af, gf) = step(&vs, &mut r, &x, Precision::Fp32);
        let (lb, ab, gb) = step(&vs, &mut r, &x, Precision::Bf16);
        // The master weights and every output the losses read stay fp32.
        assert_eq!((lb.kind(), ab.kind()), (Kind::Float, Kind::Float));
        let corr = |a: &Tensor, b: &Tensor| {
            let x = Tensor::stack(&[a.flatten(0, -1), b.flatten(0, -1)], 0);
            f64::try_from(x.corrcoef().get(0).get(1)).unwrap()
        };
        assert!(max_diff(&lf, &lb) < 0.1, "logits {lf} vs {lb}");
        assert!(max_diff(&lf, &lb) > 0.0, "bf16 computed nothing in bf16");
        assert!(corr(&af, &ab) > 0.99, "raw attention {}", corr(&af, &ab));
        // Every parameter gets a gradient pointing the same way: a cast
        // that cut the graph would leave zeros (correlation NaN or 0).
        assert_eq!(gf.len(), gb.len());
        for (i, (f, b)) in gf.iter().zip(&gb).enumerate() {
            assert_eq!(b.kind(), Kind::Float);
            if f.numel() < 2 {
                let rel = max_diff(f, b) / f.abs().max().double_value(&[]).max(1e-12);
                assert!(rel < 0.1, "parameter {i}: gradient {f} vs {b}");
                continue;
            }
            let c = corr(f, b);
            assert!(c > 0.95, "parameter {i}: gradient correlation {c}");
        }
    }
}
