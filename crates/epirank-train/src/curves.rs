//! Learning curves of a run folder, drawn to `curves.png` after every
//! epoch from its `log.jsonl` (plotters, DejaVu Sans embedded, so nothing
//! depends on the machine's fonts).
//!
//! Left panel: the training loss terms (epoch means) and the held-out pair
//! loss, log scale. Right panel: the validation rankings in percent — R@1
//! of the stage's own ranking, of the global ranking it reranks and of the
//! fused score, and mAP — with the selected (best-validated) epoch marked.

use std::sync::Once;

use anyhow::{anyhow, Result};
use plotters::prelude::*;
use serde_json::Value;

/// Log fields that are not curves.
const META: [&str; 7] = [
    "epoch",
    "steps",
    "global_step",
    "lr",
    "wall_s",
    "val_score",
    "val_fused_w",
];

fn fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
            .ok();
    });
}

/// A named series `(epoch, value)` of the log.
type Series = (String, Vec<(f64, f64)>);

/// The loss and validation series of a log, each key in order of first
/// appearance.
fn series(log: &[Value]) -> (Vec<Series>, Vec<Series>) {
    let (mut loss, mut val): (Vec<Series>, Vec<Series>) = (Vec::new(), Vec::new());
    for rec in log {
        let (Some(obj), Some(epoch)) = (rec.as_object(), rec["epoch"].as_f64()) else {
            continue;
        };
        for (k, v) in obj {
            let Some(y) = v.as_f64().filter(|y| y.is_finite()) else {
                continue;
            };
            if META.contains(&k.as_str()) {
                continue;
            }
            let ranking = k.starts_with("val_") && (k.contains("R@") || k.contains("mAP"));
            let dest = if ranking { &mut val } else { &mut loss };
            let name = k
                .strip_prefix("val_")
                .map_or(k.clone(), |s| format!("val {s}"));
            match dest.iter_mut().find(|s| s.0 == name) {
                Some(s) => s.1.push((epoch + 1.0, y)),
                None => dest.push((name, vec![(epoch + 1.0, y)])),
            }
        }
    }
    (loss, val)
}

/// The learning curves of `log` (the records of a run's `log.jsonl`) as a
/// PNG; `selected`: the best-validated epoch (from 0), marked.
pub fn learning_curves_png(log: &[Value], title: &str, selected: Option<usize>) -> Result<Vec<u8>> {
    fonts();
    let (w, h) = (1000u32, 400u32);
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    let (loss, val) = series(log);
    let epochs = log.len().max(1) as f64;
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("drawing: {e}"))?;
        let root = root
            .titled(title, ("sans-serif", 18))
            .map_err(|e| anyhow!("drawing: {e}"))?;
        let (left, right) = root.split_horizontally(w / 2);
        draw_panel(&left, "loss (log scale)", &loss, epochs, true, None)?;
        draw_panel(&right, "validation (%)", &val, epochs, false, selected)?;
        root.present().map_err(|e| anyhow!("drawing: {e}"))?;
    }
    let img = image::RgbImage::from_raw(w, h, rgb).ok_or_else(|| anyhow!("image buffer"))?;
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    Ok(png)
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    caption: &str,
    series: &[Series],
    epochs: f64,
    log_y: bool,
    selected: Option<usize>,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("drawing: {e}");
    let ys = series.iter().flat_map(|s| s.1.iter().map(|p| p.1));
    let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| {
        (a.min(y), b.max(y))
    });
    let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
    let x = 1.0..epochs.max(2.0);
    let mut b = ChartBuilder::on(area);
    b.caption(caption, ("sans-serif", 15))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50);
    let colours = [&BLUE, &RED, &GREEN, &MAGENTA, &CYAN, &BLACK];
    macro_rules! lines {
        ($chart:expr) => {{
            let chart = &mut $chart;
            chart
                .configure_mesh()
                .x_desc("epoch")
                .x_label_formatter(&|x| format!("{x:.0}"))
                .light_line_style(WHITE)
                .draw()
                .map_err(err)?;
            for (i, (name, pts)) in series.iter().enumerate() {
                let c = colours[i % colours.len()];
                chart
                    .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                    .map_err(err)?
                    .label(name.as_str())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2))
                    });
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 2, c.filled())))
                    .map_err(err)?;
            }
            if let Some(e) = selected {
                let e = e as f64 + 1.0;
                let (ylo, yhi) = (chart.y_range().start, chart.y_range().end);
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(e, ylo), (e, yhi)],
                        BLACK.mix(0.4).stroke_width(1),
                    )))
                    .map_err(err)?
                    .label("selected epoch")
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 16, y)], BLACK.mix(0.4))
                    });
            }
            if !series.is_empty() {
                chart
                    .configure_series_labels()
                    .background_style(WHITE.mix(0.8))
                    .border_style(BLACK)
                    .label_font(("sans-serif", 12))
                    .draw()
                    .map_err(err)?;
            }
        }};
    }
    if log_y && lo > 0.0 {
        let mut chart = b
            .build_cartesian_2d(x, (lo * 0.8..hi * 1.25).log_scale())
            .map_err(err)?;
        lines!(chart);
    } else {
        let pad = ((hi - lo) * 0.1).max(1e-3);
        let mut chart = b
            .build_cartesian_2d(x, (lo - pad)..(hi + pad))
            .map_err(err)?;
        lines!(chart);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn curves_split_losses_from_rankings_and_draw() {
        let log: Vec<Value> = (0..4)
            .map(|e| {
                json!({"epoch": e, "steps": 3, "lr": 1e-3, "wall_s": 1.0, "match": 0.7 - 0.1 * e as f64,
                       "val_pair_loss": 0.8, "val_R@1": 30.0 + e as f64, "val_global_R@1": 60.0,
                       "val_fused_w": 0.5, "val_score": 1.0})
            })
            .collect();
        let (loss, val) = series(&log);
        let names = |s: &[Series]| s.iter().map(|x| x.0.clone()).collect::<Vec<_>>();
        assert_eq!(names(&loss), ["match", "val pair_loss"]);
        assert_eq!(names(&val), ["val R@1", "val global_R@1"]);
        assert_eq!(val[0].1[3], (4.0, 33.0));
        let png = learning_curves_png(&log, "test run", Some(2)).unwrap();
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (1000, 400));
        // Not blank: curves and text put many non-white pixels down, in
        // the colours of the series.
        let coloured = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
        assert!(coloured > 5_000, "{coloured} drawn pixels");
        assert!(img.pixels().any(|p| p.0 == [0, 0, 255]), "no blue series");
    }
}
