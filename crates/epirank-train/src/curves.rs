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

/// A drawing area over an RGB bitmap, as [`render_png`] hands it out.
pub type Canvas<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// A `w`×`h` PNG: a white canvas with DejaVu Sans registered as
/// "sans-serif", drawn by `draw`, then encoded.
pub fn render_png(w: u32, h: u32, draw: impl FnOnce(&Canvas) -> Result<()>) -> Result<Vec<u8>> {
    fonts();
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("drawing: {e}"))?;
        draw(&root)?;
        root.present().map_err(|e| anyhow!("drawing: {e}"))?;
    }
    let img = image::RgbImage::from_raw(w, h, rgb).ok_or_else(|| anyhow!("image buffer"))?;
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    Ok(png)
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
    let (loss, val) = series(log);
    let epochs = log.len().max(1) as f64;
    render_png(1000, 400, |root| {
        let root = root
            .titled(title, ("sans-serif", 18))
            .map_err(|e| anyhow!("drawing: {e}"))?;
        let (left, right) = root.split_horizontally(root.dim_in_pixel().0 / 2);
        draw_panel(&left, "loss (log scale)", &loss, epochs, true, None)?;
        draw_panel(&right, "validation (%)", &val, epochs, false, selected)
    })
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

/// One point of a data-scaling curve: a finished `train rerank` run.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ScalingPoint {
    pub run: std::path::PathBuf,
    /// Instances of its training manifest (validation carve-out included).
    pub instances: usize,
    /// `plain`, or `aug N` for a run on N cached augmented views.
    pub recipe: String,
    /// Validation R@1 at the selected epochs: global, pure RRT, fused.
    pub val: [f64; 3],
    /// Test R@1: global, pure RRT, fused.
    pub test: [f64; 3],
}

/// The JSON file `path` (read by the data crate's reader, whose errors
/// name the file); `hint` (what `path` should belong to) goes on top.
fn read_json(path: &std::path::Path, hint: &str) -> Result<Value> {
    use anyhow::Context;
    epirank_data::co3d::read_json(path)
        .with_context(|| format!("reading {} ({hint})", path.display()))
}

/// The number at `v`, or an error naming `run` and `what` it should be.
fn json_num(v: &Value, run: &std::path::Path, what: &str) -> Result<f64> {
    use anyhow::Context;
    v.as_f64()
        .with_context(|| format!("{}: no number at {what}", run.display()))
}

/// Reads the scaling point of `run`: a finished `train rerank` run folder,
/// or a seed folder of `experiment table1` (`…/full/seed-0`, holding the
/// `rrt-frozen` row with its run and the `rrt-fused` row), whose test
/// numbers are those rows' `metrics.json`.
pub fn scaling_point(run: &std::path::Path) -> Result<ScalingPoint> {
    let rrt_run = run.join("rrt-frozen").join("run");
    if !rrt_run.join("config.json").is_file() {
        return read_scaling_run(run, None);
    }
    let metrics = |row: &str| {
        let hint = format!(
            "is {} a finished `experiment table1` seed folder with the {row} row?",
            run.display()
        );
        read_json(&run.join(row).join("metrics.json"), &hint)
    };
    let (pure, fused) = (metrics("rrt-frozen")?, metrics("rrt-fused")?);
    let test = [
        json_num(
            &pure["global"]["R@1"],
            run,
            "rrt-frozen/metrics.json global.R@1",
        )?,
        json_num(&pure["R@1"], run, "rrt-frozen/metrics.json R@1")?,
        json_num(&fused["R@1"], run, "rrt-fused/metrics.json R@1")?,
    ];
    // rrt-fused is selected from the rrt-frozen run (its fused best), so
    // that run's state names the fused row's epoch too.
    let mut p = read_scaling_run(&rrt_run, Some(test))?;
    p.run = run.to_path_buf();
    Ok(p)
}

/// The scaling point of the `train rerank` folder `run`; `test` (global,
/// RRT, fused R@1) replaces its own `metrics.json`.
fn read_scaling_run(run: &std::path::Path, test: Option<[f64; 3]>) -> Result<ScalingPoint> {
    use anyhow::Context;
    let rd = crate::run::RunDir::open_existing(run)?;
    let hint = format!("is {} a finished `train rerank` run?", run.display());
    let config = rd.config().with_context(|| hint.clone())?;
    let test = match test {
        Some(t) => t,
        None => {
            let m = read_json(&run.join("metrics.json"), &hint)?;
            [
                json_num(&m["global"]["R@1"], run, "metrics.json global.R@1")?,
                json_num(&m["R@1"], run, "metrics.json R@1")?,
                json_num(&m["fused"]["R@1"], run, "metrics.json fused.R@1")?,
            ]
        }
    };
    let manifest = config["data"]["train_manifest"]
        .as_str()
        .with_context(|| format!("{}: config.json has no data.train_manifest", run.display()))?;
    let m = epirank_data::manifest::Manifest::read(std::path::Path::new(manifest), None)?;
    let instances = m
        .records
        .iter()
        .map(|r| r.instance.as_str())
        .collect::<std::collections::BTreeSet<_>>()
        .len();
    let aug = config["config"]["aug_views"].as_u64().unwrap_or(0);
    let log = rd.log()?;
    let best = rd.best()?.with_context(|| {
        format!(
            "{}: state.json has no selected epoch; {hint}",
            run.display()
        )
    })?;
    let fused = rd.alt_best(crate::rerank::FUSED)?.with_context(|| {
        format!(
            "{}: state.json has no fused selection; {hint}",
            run.display()
        )
    })?;
    let at = |epoch: usize, key: &str| -> Result<f64> {
        let rec = log
            .get(epoch)
            .with_context(|| format!("{}: log.jsonl has no epoch {epoch}", run.display()))?;
        json_num(&rec[key], run, key)
    };
    Ok(ScalingPoint {
        run: run.to_path_buf(),
        instances,
        recipe: if aug > 0 {
            format!("aug {aug}")
        } else {
            "plain".into()
        },
        val: [
            at(best.epoch, "val_global_R@1")?,
            at(best.epoch, "val_R@1")?,
            at(fused.epoch, "val_fused_R@1")?,
        ],
        test,
    })
}

/// The data-scaling curves (issue #10): R@1 of the global ranking, the pure
/// RRT and the fused score against training instances (log scale), on
/// validation (left) and test (right); one line per recipe, dashed for
/// augmented ones.
pub fn scaling_png(points: &[ScalingPoint], title: &str) -> Result<Vec<u8>> {
    render_png(1000, 420, |root| {
        let root = root
            .titled(title, ("sans-serif", 18))
            .map_err(|e| anyhow!("drawing: {e}"))?;
        let (left, right) = root.split_horizontally(root.dim_in_pixel().0 / 2);
        scaling_panel(&left, "validation R@1 (%)", points, |p| p.val)?;
        scaling_panel(&right, "test R@1 (%)", points, |p| p.test)
    })
}

fn scaling_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    caption: &str,
    points: &[ScalingPoint],
    y: impl Fn(&ScalingPoint) -> [f64; 3],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("drawing: {e}");
    let xs = points.iter().map(|p| p.instances as f64);
    let (x0, x1) = xs.fold((f64::INFINITY, 0.0f64), |(a, b), x| (a.min(x), b.max(x)));
    let (x0, x1) = if x0.is_finite() {
        (x0 / 1.3, x1 * 1.3)
    } else {
        (1.0, 10.0)
    };
    let ys = points.iter().flat_map(|p| y(p).to_vec());
    let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    let (lo, hi) = if lo.is_finite() {
        // Room below the lowest point for the legend.
        ((lo - 14.0).max(0.0), (hi + 4.0).min(100.0))
    } else {
        (0.0, 100.0)
    };
    // The log axis would label only powers of ten: tick every measured
    // count instead, below the frame, where no legend can cover it.
    let mut counts: Vec<f64> = points.iter().map(|p| p.instances as f64).collect();
    counts.sort_by(f64::total_cmp);
    counts.dedup();
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 15))
        .margin(10)
        .x_label_area_size(34)
        .y_label_area_size(44)
        .build_cartesian_2d((x0..x1).log_scale().with_key_points(counts), lo..hi)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("training instances (log scale)")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .light_line_style(WHITE)
        .draw()
        .map_err(err)?;
    let mut recipes: Vec<&str> = points.iter().map(|p| p.recipe.as_str()).collect();
    recipes.sort();
    recipes.dedup();
    let names = ["global", "RRT", "fused RRT"];
    let colours = [&BLACK, &RED, &BLUE];
    for recipe in recipes {
        let mut mine: Vec<&ScalingPoint> = points.iter().filter(|p| p.recipe == recipe).collect();
        mine.sort_by_key(|p| p.instances);
        for (k, (name, c)) in names.iter().zip(colours).enumerate() {
            // The global ranking does not depend on the RRT's recipe.
            if k == 0 && recipe != "plain" {
                continue;
            }
            let pts: Vec<(f64, f64)> = mine.iter().map(|p| (p.instances as f64, y(p)[k])).collect();
            let label = if recipe == "plain" {
                name.to_string()
            } else {
                format!("{name} ({recipe})")
            };
            let style = c.stroke_width(2);
            if recipe == "plain" {
                chart
                    .draw_series(LineSeries::new(pts.iter().copied(), style))
                    .map_err(err)?
                    .label(label)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], style));
            } else {
                chart
                    .draw_series(DashedLineSeries::new(pts.iter().copied(), 6, 4, style))
                    .map_err(err)?
                    .label(label)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 6, y)], style));
            }
            if recipe == "plain" {
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 4, c.filled())))
                    .map_err(err)?;
            } else {
                chart
                    .draw_series(pts.iter().map(|&p| TriangleMarker::new(p, 6, c.filled())))
                    .map_err(err)?;
            }
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(err)?;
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

    #[test]
    fn scaling_point_reads_a_run_and_draws() {
        let d = tempfile::tempdir().unwrap();
        let data = d.path().join("data");
        std::fs::create_dir_all(&data).unwrap();
        let rec = |i: usize| {
            format!("{{\"path\": \"a{i}.jpg\", \"instance\": \"i{}\", \"category\": \"c\", \"split\": \"train\"}}\n", i / 2)
        };
        let manifest = data.join("train.jsonl");
        std::fs::write(&manifest, (0..6).map(rec).collect::<String>()).unwrap();
        let run = d.path().join("run");
        std::fs::create_dir_all(&run).unwrap();
        let w = |name: &str, v: Value| std::fs::write(run.join(name), v.to_string()).unwrap();
        w(
            "config.json",
            json!({"config": {"aug_views": 4}, "data": {"train_manifest": manifest}}),
        );
        w(
            "metrics.json",
            json!({"R@1": 50.0, "global": {"R@1": 70.0}, "fused": {"R@1": 71.0}}),
        );
        w(
            "state.json",
            json!({"epochs_done": 2, "checkpoint": "ckpt/epoch-0001.safetensors", "finished": true,
                   "best": {"epoch": 1, "score": 41.0, "weights": "ckpt/best-epoch-0001.safetensors"},
                   "alt_best": {"fused": {"epoch": 0, "score": 62.0,
                                          "weights": "ckpt/best-fused-epoch-0000.safetensors"}}}),
        );
        let log: String = (0..2)
            .map(|e| {
                json!({"epoch": e, "val_R@1": 40.0 + e as f64, "val_global_R@1": 60.0,
                       "val_fused_R@1": 62.0 - e as f64})
                .to_string()
                    + "\n"
            })
            .collect();
        std::fs::write(run.join("log.jsonl"), log).unwrap();
        let p = scaling_point(&run).unwrap();
        assert_eq!((p.instances, p.recipe.as_str()), (3, "aug 4"));
        // Validation at each selection's own epoch.
        assert_eq!(p.val, [60.0, 41.0, 62.0]);
        assert_eq!(p.test, [70.0, 50.0, 71.0]);
        let mut q = p.clone();
        q.instances = 30;
        q.recipe = "plain".into();
        let png = scaling_png(&[p, q], "t").unwrap();
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert!(
            img.pixels().any(|p| p.0 == [255, 0, 0]),
            "no red RRT series"
        );
        // A folder that is not a finished run says which file is missing.
        let e = format!("{:#}", scaling_point(d.path()).unwrap_err());
        assert!(e.contains("config.json"), "{e}");

        // An `experiment table1` seed folder: the rrt-frozen row's run gives
        // the validation numbers, the rows' metrics.json the test ones.
        let seed = d.path().join("seed-0");
        let inner = seed.join("rrt-frozen").join("run");
        std::fs::create_dir_all(&inner).unwrap();
        for f in ["config.json", "state.json", "log.jsonl"] {
            std::fs::copy(run.join(f), inner.join(f)).unwrap();
        }
        let row = |name: &str, v: Value| {
            std::fs::create_dir_all(seed.join(name)).unwrap();
            std::fs::write(seed.join(name).join("metrics.json"), v.to_string()).unwrap();
        };
        row("rrt-frozen", json!({"R@1": 52.0, "global": {"R@1": 69.0}}));
        let e = format!("{:#}", scaling_point(&seed).unwrap_err());
        assert!(e.contains("rrt-fused"), "{e}");
        row("rrt-fused", json!({"R@1": 73.0, "global": {"R@1": 69.0}}));
        let s = scaling_point(&seed).unwrap();
        assert_eq!((s.instances, s.run.as_path()), (3, seed.as_path()));
        assert_eq!(s.val, [60.0, 41.0, 62.0]);
        assert_eq!(s.test, [69.0, 52.0, 73.0]);
    }
}
