//! Losses: hand-computed cases, validity masking, and gradients reaching
//! the RRT's parameters from both the match and the epipolar terms.

use epirank_model::loss::*;
use epirank_model::rrt::{HeadReduction, Rrt, RrtConfig};
use tch::{nn, Device, Kind, Tensor};

fn t(v: &[f32], shape: &[i64]) -> Tensor {
    Tensor::from_slice(v).view(shape)
}

fn close(a: &Tensor, b: f64) {
    let x = a.double_value(&[]);
    assert!((x - b).abs() < 1e-5, "{x} vs {b}");
}

const LN2: f64 = std::f64::consts::LN_2;

#[test]
fn epipolar_losses_hand_computed() {
    let l3 = 3f32.ln();
    // One pair, s² = 2. A12 = [[0, ln3], [−ln3, 0]], G12 = [[1, 1], [0, 1]];
    // A21 = 0, G21 = 0.
    let a12 = t(&[0.0, l3, -l3, 0.0], &[1, 2, 2]);
    let g12 = t(&[1.0, 1.0, 0.0, 1.0], &[1, 2, 2]);
    let a21 = Tensor::zeros([1, 2, 2], (Kind::Float, Device::Cpu));
    let g21 = Tensor::zeros([1, 2, 2], (Kind::Float, Device::Cpu));
    let valid = Tensor::from_slice(&[1.0f32]);
    // L_EPI: G=1 → softplus(−a), G=0 → softplus(a):
    // ln2 + ln(4/3) + ln(4/3) + ln2 for A12, 4·ln2 for A21.
    let l43 = (4.0f64 / 3.0).ln();
    close(
        &epipolar_loss(&a12, &a21, &g12, &g21, &valid),
        6.0 * LN2 + 2.0 * l43,
    );
    // L_MaxEPI: L_zero12 = softplus(−ln3) = ln(4/3); L_max12 = softplus(−ln3)
    // (row 0's max is ln3) + softplus(0) (row 1); L_zero21 = 4·ln2; row sets of G21 empty.
    close(
        &max_epipolar_loss(&a12, &a21, &g12, &g21, &valid),
        l43 + l43 + LN2 + 4.0 * LN2,
    );
    // An invalid second pair changes nothing.
    let a12b = Tensor::cat(
        &[
            a12.shallow_clone(),
            Tensor::ones([1, 2, 2], (Kind::Float, Device::Cpu)) * 9.0,
        ],
        0,
    );
    let cat = |x: &Tensor| Tensor::cat(&[x.shallow_clone(), x.shallow_clone()], 0);
    let valid2 = Tensor::from_slice(&[1.0f32, 0.0]);
    close(
        &epipolar_loss(&a12b, &cat(&a21), &cat(&g12), &cat(&g21), &valid2),
        6.0 * LN2 + 2.0 * l43,
    );
    // No valid pair: zero.
    close(
        &epipolar_loss(&a12, &a21, &g12, &g21, &Tensor::from_slice(&[0.0f32])),
        0.0,
    );
}

#[test]
fn max_epipolar_gradient_goes_to_the_row_maximum_only() {
    let a = t(&[0.5, 2.0, -1.0, 0.3], &[1, 2, 2]).set_requires_grad(true);
    let g = t(&[1.0, 1.0, 0.0, 0.0], &[1, 2, 2]);
    let (zero, max) = max_epipolar_terms(&a, &g);
    max.sum(Kind::Float).backward();
    let grad = a.grad();
    // Row 0: only its max (2.0, at j = 1) gets the L_max gradient; row 1 has no epipolar cell.
    assert_eq!(grad.double_value(&[0, 0, 0]), 0.0);
    assert!(grad.double_value(&[0, 0, 1]) < 0.0);
    assert_eq!(grad.double_value(&[0, 1, 0]), 0.0);
    // L_zero pushes only the G = 0 entries down.
    let a2 = a.detach().set_requires_grad(true);
    let (zero2, _) = max_epipolar_terms(&a2, &g);
    zero2.sum(Kind::Float).backward();
    let g2 = a2.grad();
    assert_eq!(g2.double_value(&[0, 0, 0]), 0.0);
    assert!(g2.double_value(&[0, 1, 0]) > 0.0 && g2.double_value(&[0, 1, 1]) > 0.0);
    assert!(zero.double_value(&[0]) > 0.0);
}

#[test]
fn gradients_reach_the_rrt_from_both_terms() {
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let rrt = Rrt::new(
        vs.root() / "matcher",
        RrtConfig {
            layers: 2,
            ff: 64,
            ..RrtConfig::paper()
        },
    );
    let x1 = Tensor::randn([2, 128, 3, 3], (Kind::Float, Device::Cpu));
    let x2 = Tensor::randn([2, 128, 3, 3], (Kind::Float, Device::Cpu));
    let g = Tensor::rand([2, 9, 9], (Kind::Float, Device::Cpu))
        .gt(0.7)
        .to_kind(Kind::Float);
    let valid = Tensor::from_slice(&[1.0f32, 1.0]);
    let vars = vs.variables();
    let grad_norm = |name: &str| {
        let gr = vars[name].grad();
        if gr.defined() {
            gr.norm().double_value(&[])
        } else {
            0.0
        }
    };
    let zero_grads = || {
        for v in vars.values() {
            let mut gr = v.grad();
            if gr.defined() {
                let _ = gr.zero_();
            }
        }
    };
    for (name, use_max) in [("L_EPI", false), ("L_MaxEPI", true)] {
        zero_grads();
        let out = rrt.forward(&x1, &x2, None, Some(HeadReduction::Mean));
        let (a12, a21) = (out.a12.unwrap(), out.a21.unwrap());
        let loss = if use_max {
            max_epipolar_loss(&a12, &a21, &g, &g, &valid)
        } else {
            epipolar_loss(&a12, &a21, &g, &g, &valid)
        };
        loss.backward();
        assert!(
            grad_norm("matcher.encoder.layers.1.self_attn.in_proj_weight") > 0.0,
            "{name}: no gradient in the last layer's Q/K"
        );
        assert!(
            grad_norm("matcher.encoder.layers.0.linear1.weight") > 0.0,
            "{name}: no gradient in the first layer"
        );
        assert!(
            grad_norm("matcher.seg_encoder.weight") > 0.0,
            "{name}: no gradient in the segment table"
        );
        assert_eq!(
            grad_norm("matcher.classifier.weight"),
            0.0,
            "{name} does not depend on the classifier"
        );
    }
    zero_grads();
    let out = rrt.forward(&x1, &x2, None, None);
    match_loss(&out.logits, &Tensor::from_slice(&[1.0f32, 0.0])).backward();
    assert!(grad_norm("matcher.classifier.weight") > 0.0);
    assert!(grad_norm("matcher.encoder.layers.0.self_attn.in_proj_weight") > 0.0);
}

#[test]
fn contrastive_loss_hand_computed() {
    // Two instances × two views, orthonormal per instance: each anchor has
    // sims (others) 1 (positive), 0, 0 → loss = log(e^{1/τ} + 2) − 1/τ.
    let d = t(&[1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0], &[4, 2]);
    let labels = Tensor::from_slice(&[0i64, 0, 1, 1]);
    let tau = CONTRASTIVE_TEMPERATURE;
    let expect = ((1.0 / tau).exp() + 2.0).ln() - 1.0 / tau;
    close(&contrastive_loss(&d, &labels, tau), expect);
    // A singleton label has no positive and is left out of the mean.
    let d3 = t(&[1.0, 0.0, 1.0, 0.0, 0.0, 1.0], &[3, 2]);
    let l3 = Tensor::from_slice(&[0i64, 0, 1]);
    let e3 = ((1.0 / tau).exp() + 1.0).ln() - 1.0 / tau;
    close(&contrastive_loss(&d3, &l3, tau), e3);
    // Swapping labels makes it much worse.
    let wrong = Tensor::from_slice(&[0i64, 1, 0, 1]);
    assert!(contrastive_loss(&d, &wrong, tau).double_value(&[]) > 10.0);
}

#[test]
fn label_smoothing_moves_the_optimum_off_infinity() {
    let labels = Tensor::from_slice(&[1.0f32, 0.0]);
    let logits = Tensor::from_slice(&[2.0f32, -1.0]);
    // ε = 0 is the plain BCE.
    let d = smoothed_match_loss(&logits, &labels, 0.0) - match_loss(&logits, &labels);
    assert!(d.abs().double_value(&[]) < 1e-7);
    // With ε the optimum of a match is log((1 − ε/2) / (ε/2)), not +∞, and
    // of a non-match its negative: the gradient vanishes there.
    let eps: f64 = 0.1;
    let z = ((1.0 - eps / 2.0) / (eps / 2.0)).ln() as f32;
    let x = Tensor::from_slice(&[z, -z]).set_requires_grad(true);
    smoothed_match_loss(&x, &labels, eps).backward();
    assert!(x.grad().abs().max().double_value(&[]) < 1e-6);
    // …and a more confident logit costs more.
    let far = Tensor::from_slice(&[z + 3.0, -z - 3.0]);
    let at = Tensor::from_slice(&[z, -z]);
    assert!(
        smoothed_match_loss(&far, &labels, eps).double_value(&[])
            > smoothed_match_loss(&at, &labels, eps).double_value(&[])
    );
}
