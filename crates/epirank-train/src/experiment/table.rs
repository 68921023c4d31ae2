//! The Table 1 runner: rows × settings × seeds into one folder (resumable
//! row by row), `summary.json` and the `table1.md` markdown table (mean ±
//! std over seeds).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use epirank_model::precision::Precision;
use serde_json::{json, Value};
use tch::Device;

use super::{run_row, Groups, Method, Preset, PresetName, SettingData};
use crate::output::{write_atomic, write_json};

/// The two settings of Table 1: full images, or backgrounds masked out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Setting {
    Full,
    Masked,
}

impl std::fmt::Display for Setting {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Setting::Full => "full",
            Setting::Masked => "masked",
        })
    }
}

/// What `table1` runs.
#[derive(Debug, Clone)]
pub struct Table1Config {
    /// Dataset folder from `epirank dataset co3d-retrieve` (train.jsonl, test.jsonl).
    pub data: PathBuf,
    /// Output folder (resumable row by row).
    pub out: PathBuf,
    /// How many seeds: `first_seed..first_seed + seeds`.
    pub seeds: u64,
    /// The first seed (0 unless a later seed's groups are run on their own,
    /// e.g. to add a row to groups whose earlier seeds' checkpoints are gone).
    pub first_seed: u64,
    pub preset: PresetName,
    pub settings: Vec<Setting>,
    /// Rows to run (empty: all).
    pub methods: Vec<Method>,
    /// Frozen-feature caches (shared between runs; names carry the manifest hash).
    pub cache_dir: PathBuf,
    pub device: Device,
    /// Override of the preset's frozen-RRT epochs (its schedule stretched).
    pub rrt_epochs: Option<usize>,
    /// Precision of the RRT's training GEMMs (default: the preset's, fp32).
    pub precision: Option<Precision>,
    /// Network input size: 224 px (7×7 tokens, the paper's Table 1) or
    /// 448 px (14×14 tokens with 196×196 guides, its appendix).
    pub image_size: u32,
    /// Override of the preset's `train_backbone`.
    pub train_backbone: Option<bool>,
    /// Override of the backbone stage's instances per batch (its memory
    /// grows with the batch and with the square of the input size).
    pub backbone_batch: Option<usize>,
    /// Override of the preset's λ sweep, taken as given (not rescaled to
    /// the token grid).
    pub lambdas: Option<Vec<f64>>,
    /// Override of the preset's validation gallery.
    pub val_gallery: Option<crate::split::ValGallery>,
    /// Override of the preset's validation carve (instances or
    /// near-duplicate families).
    pub val_unit: Option<crate::split::ValUnit>,
}

/// Runs `methods` × `settings` × seeds into `out` (per setting, each row
/// over every seed, cheap rows first); writes `summary.json`
/// and `table1.md`; returns the table.
pub fn table1(a: &Table1Config) -> Result<String> {
    let t0 = Instant::now();
    if a.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    let Some(end) = a.first_seed.checked_add(a.seeds) else {
        bail!(
            "--first-seed {} with --seeds {} runs past the largest seed",
            a.first_seed,
            a.seeds
        );
    };
    let seeds: Vec<u64> = (a.first_seed..end).collect();
    let methods: Vec<Method> = if a.methods.is_empty() {
        Method::defaults()
    } else {
        Method::RUN_ORDER
            .into_iter()
            .filter(|m| a.methods.contains(m))
            .collect()
    };
    let mut preset = a.preset.preset();
    preset.override_rrt(a.rrt_epochs, a.precision);
    if let Some(b) = a.train_backbone {
        preset.train_backbone = b;
    }
    if let Some(p) = a.backbone_batch {
        if p < 2 {
            bail!(
                "--backbone-batch {p}: the contrastive loss needs at least 2 instances per batch"
            );
        }
        if !preset.train_backbone {
            bail!("--backbone-batch sets the backbone stage, which this preset runs without (add --train-backbone true)");
        }
        preset.global_backbone.instances_per_batch = p;
    }
    if let Some(g) = a.val_gallery {
        preset.val.gallery = g;
    }
    if let Some(u) = a.val_unit {
        preset.val.unit = u;
    }
    let grid = epirank_model::model::ModelConfig {
        image_size: a.image_size,
        ..Default::default()
    }
    .grid();
    match &a.lambdas {
        Some(l) => {
            if l.is_empty() || l.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
                bail!("--lambdas takes one or more positive numbers, got {l:?}");
            }
            preset.lambdas = l.clone();
            if let [one] = l.as_slice() {
                preset.rrt.lambda = *one;
                preset.finetune.lambda = *one;
            }
        }
        None => {
            let f = preset.scale_lambdas_to_grid(grid);
            if f != 1.0 {
                let sweep: Vec<String> = preset.lambdas.iter().map(|l| format!("{l:e}")).collect();
                crate::output::emit(&format!(
                    "λ sweep {}: the preset's values ×{f} for {grid}×{grid} tokens (the epipolar sums run over {}× the 7×7 cells)\n",
                    sweep.join(", "),
                    (1.0 / f).round()
                ));
            }
        }
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let recorded = preset_record(&preset)?;
    check_preset(&a.out.join("preset.json"), &recorded)?;
    write_json(&a.out.join("preset.json"), &recorded)?;
    let mut rows = Vec::new();
    let mut settings = Vec::new();
    for st in &a.settings {
        let masked = *st == Setting::Masked;
        let sd = SettingData::load(
            &a.data,
            &a.cache_dir,
            masked,
            preset.val,
            a.image_size,
            a.device,
        )?;
        settings.push(sd.setting);
        let mut groups = Groups::default();
        // Rows outer, seeds inner: see `Method::RUN_ORDER`.
        for &m in &methods {
            for &seed in &seeds {
                let group = a.out.join(sd.setting).join(format!("seed-{seed}"));
                rows.push(run_row(&mut groups, &sd, &preset, m, seed, &group)?);
            }
        }
    }
    let summary = json!({
        "rows": rows,
        "preset": preset.name,
        "data": a.data,
        "seeds": a.seeds,
        "seed_list": seeds,
        "invocation_s": t0.elapsed().as_secs_f64(),
    });
    write_json(&a.out.join("summary.json"), &summary)?;
    let t = table1_markdown(&rows, &settings, &seeds);
    write_atomic(&a.out.join("table1.md"), t.as_bytes())?;
    Ok(t)
}

/// What `preset.json` records of a preset: everything, but the backbone
/// stage only where it is on (so folders made before it existed compare
/// equal).
fn preset_record(preset: &Preset) -> Result<Value> {
    let mut v = serde_json::to_value(preset)?;
    if !preset.train_backbone {
        let o = v.as_object_mut().expect("a preset is an object");
        o.remove("train_backbone");
        o.remove("global_backbone");
    }
    Ok(v)
}

/// Refuses an output folder whose rows were made with another preset (or
/// other `--rrt-epochs`, `--precision`, `--train-backbone`, `--backbone-batch`, `--val-gallery`, `--val-unit`): finished rows
/// are read back, so they would mix into one table.
fn check_preset(path: &Path, recorded: &Value) -> Result<()> {
    if !path.is_file() {
        return Ok(());
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let old: Value = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: malformed JSON; delete it if no rows are done",
            path.display()
        )
    })?;
    if &old != recorded {
        bail!(
            "{}: this folder's rows were made with another preset (it differs in: {}); finished rows are read back, so they would mix into one table — use another --out, or the options it was made with",
            path.display(),
            crate::run::diff_keys(&old, recorded).join(", ")
        );
    }
    Ok(())
}

fn mean_std(v: &[f64]) -> (f64, Option<f64>) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let sd =
        (v.len() > 1).then(|| (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt());
    (m, sd)
}

fn fmt_cell(rows: &[&Value], key: &str, digits: usize) -> String {
    let v: Vec<f64> = rows.iter().filter_map(|r| r[key].as_f64()).collect();
    if v.is_empty() {
        return "–".into();
    }
    match mean_std(&v) {
        (m, Some(s)) => format!("{m:.digits$} ± {s:.digits$}"),
        (m, None) => format!("{m:.digits$}"),
    }
}

/// `table1.md`: one line per method, R@1/R@10/R@50/mAP per setting (mean ±
/// std over `seeds`, which the note under it names unless they are 0..N),
/// attention on epipolar cells vs chance, wall time.
pub fn table1_markdown(rows: &[Value], settings: &[&str], seeds: &[u64]) -> String {
    let mut s = String::new();
    s += "| Method |";
    for st in settings {
        s += &format!(" {st}: R@1 | R@10 | R@50 | mAP |");
    }
    for st in settings {
        s += &format!(" {st}: on epipolar cells (chance) |");
    }
    s += " wall s |\n|---|";
    for _ in settings {
        s += "---|---|---|---|---|";
    }
    s += "---|\n";
    // The Table 1 rows in the paper's order, then any other rows (e.g. the
    // demo's shipped reranker) under their own `label`, in order.
    let mut groups: Vec<(String, Vec<&Value>)> = Method::ALL
        .iter()
        .map(|m| {
            let mine = rows.iter().filter(|r| r["method"] == m.name()).collect();
            (m.label().to_string(), mine)
        })
        .collect();
    for r in rows {
        let name = r["method"].as_str().unwrap_or("?");
        if Method::ALL.iter().any(|m| m.name() == name) {
            continue;
        }
        let label = r["label"].as_str().unwrap_or(name).to_string();
        match groups.iter_mut().find(|g| g.0 == label) {
            Some(g) => g.1.push(r),
            None => groups.push((label, vec![r])),
        }
    }
    for (label, mine) in groups {
        if mine.is_empty() {
            continue;
        }
        s += &format!("| {label} |");
        let of = |st: &str| -> Vec<&Value> {
            mine.iter()
                .copied()
                .filter(|r| r["setting"] == st)
                .collect()
        };
        for st in settings {
            for k in ["R@1", "R@10", "R@50", "mAP"] {
                s += &format!(" {} |", fmt_cell(&of(st), k, 2));
            }
        }
        for st in settings {
            let r = of(st);
            let a = fmt_cell(&r, "epipolar_agreement", 1);
            let c = fmt_cell(&r, "chance_agreement", 1);
            s += &if a == "–" {
                " – |".to_string()
            } else {
                format!(" {a} ({c}) |")
            };
        }
        let wall: f64 = mine.iter().filter_map(|r| r["wall_s"].as_f64()).sum();
        s += &format!(" {wall:.0} |\n");
    }
    let from_zero = seeds.iter().copied().eq(0..seeds.len() as u64);
    let list = seeds
        .iter()
        .map(|s| s.to_string())
        .collect::<Vec<_>>()
        .join(", ");
    s += &match (seeds.len(), from_zero) {
        (1, true) => "\nOne seed (no spread)".to_string(),
        (1, false) => format!("\nOne seed (seed {list}; no spread)"),
        (n, true) => format!("\nMean ± sample std over {n} seeds"),
        (n, false) => format!("\nMean ± sample std over {n} seeds ({list})"),
    };
    let over = if seeds.len() == 1 { "" } else { " and seeds" };
    s += &format!(
        "; metrics and attention shares in percent; wall s is the row's training and evaluation time summed over settings{over}.\n"
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_folder_made_with_another_preset_is_refused_naming_the_difference() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("preset.json");
        let mut p = PresetName::Cpu.preset();
        p.train_backbone = false;
        let off = preset_record(&p).unwrap();
        assert!(off.get("train_backbone").is_none() && off.get("global_backbone").is_none());
        check_preset(&path, &off).unwrap();
        write_json(&path, &off).unwrap();
        check_preset(&path, &off).unwrap();
        p.train_backbone = true;
        let on = preset_record(&p).unwrap();
        assert_eq!(on["train_backbone"], true);
        let err = check_preset(&path, &on).unwrap_err().to_string();
        assert!(
            err.contains("train_backbone") && err.contains("--out"),
            "{err}"
        );
        let mut q = PresetName::Cpu.preset();
        q.train_backbone = false;
        q.override_rrt(Some(7), None);
        let err = check_preset(&path, &preset_record(&q).unwrap())
            .unwrap_err()
            .to_string();
        assert!(err.contains("rrt"), "{err}");
    }

    /// `--backbone-batch` is refused below two instances and on a preset
    /// run without the backbone stage, before any folder is made; where
    /// it applies it is part of the recorded preset, so a folder made with
    /// the preset's batch refuses it.
    #[test]
    fn the_backbone_batch_is_checked_and_recorded() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = |batch: Option<usize>, train_backbone: Option<bool>| Table1Config {
            data: dir.path().join("no-such-data"),
            out: dir.path().join("out"),
            seeds: 1,
            first_seed: 0,
            preset: PresetName::Cpu,
            settings: vec![Setting::Full],
            methods: vec![],
            cache_dir: dir.path().join("cache"),
            device: Device::Cpu,
            rrt_epochs: None,
            precision: None,
            image_size: 224,
            train_backbone,
            backbone_batch: batch,
            lambdas: None,
            val_gallery: None,
            val_unit: None,
        };
        let err = table1(&cfg(Some(1), None)).unwrap_err().to_string();
        assert!(err.contains("at least 2"), "{err}");
        let err = table1(&cfg(Some(16), Some(false))).unwrap_err().to_string();
        assert!(err.contains("--train-backbone true"), "{err}");
        assert!(!dir.path().join("out").exists());

        let path = dir.path().join("preset.json");
        let p = PresetName::Cpu.preset();
        assert!(p.train_backbone && p.global_backbone.instances_per_batch != 16);
        write_json(&path, &preset_record(&p).unwrap()).unwrap();
        let mut q = p.clone();
        q.global_backbone.instances_per_batch = 16;
        let err = check_preset(&path, &preset_record(&q).unwrap())
            .unwrap_err()
            .to_string();
        assert!(err.contains("global_backbone"), "{err}");
    }

    #[test]
    fn table_has_mean_and_std_per_setting() {
        let r = |m: &str, st: &str, seed: u64, r1: f64| {
            json!({"method": m, "setting": st, "seed": seed, "R@1": r1, "R@10": 90.0, "R@50": 99.0,
                   "mAP": 50.0, "epipolar_agreement": null, "chance_agreement": null, "wall_s": 1.0})
        };
        let rows = vec![
            r("global-trained", "full", 0, 80.0),
            r("global-trained", "full", 1, 82.0),
            r("global-trained", "masked", 0, 70.0),
            r("global-trained", "masked", 1, 70.0),
        ];
        let t = table1_markdown(&rows, &["full", "masked"], &[0, 1]);
        assert!(t.contains("over 2 seeds;"), "{t}");
        let later = table1_markdown(&rows, &["full", "masked"], &[1, 2]);
        assert!(later.contains("over 2 seeds (1, 2);"), "{later}");
        let line = t.lines().find(|l| l.contains("trained, global")).unwrap();
        assert!(line.contains("81.00 ± 1.41"), "{line}");
        assert!(line.contains("70.00 ± 0.00"), "{line}");
        assert!(!t.contains("RRT"), "rows without results are left out");
        // Rows of other methods come last under their own label.
        let mut more = rows.clone();
        let mut x = r("rrt-fused-shipped", "full", 0, 90.0);
        x["label"] = json!("Shipped reranker");
        more.insert(0, x);
        let t = table1_markdown(&more, &["full", "masked"], &[0]);
        assert!(t.contains("One seed (no spread);"), "{t}");
        let last = t.lines().rfind(|l| l.starts_with("| ")).unwrap();
        assert!(last.starts_with("| Shipped reranker | 90.00"), "{t}");
    }
}
