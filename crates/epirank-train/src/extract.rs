//! Extraction: global descriptors (and optionally local tokens) of every
//! image of a manifest, into a descriptor store (DESIGN.md), batched, with
//! progress, resumable. The stores are the frozen-feature caches of the
//! training stages ([`crate::cache`]) and what `epirank eval` ranks.
//!
//! Model specs: `pretrained` is the frozen ImageNet baseline of Table 1 on
//! the shipped EfficientNet-Lite0 (the backbone map is the local tokens,
//! its average-pooled, L2-normalised map the global descriptor);
//! `resnet50:WEIGHTS` is the same with the paper's ResNet-50 from a
//! user-supplied torchvision checkpoint; `backbone:CKPT` is the same with
//! the backbone of a trained checkpoint (one finetuned by `train global
//! --finetune-backbone`; the store is named by the backbone's fingerprint,
//! so the frozen-feature caches of an RRT on that backbone cannot be mixed
//! up with the ImageNet ones); a checkpoint path (or a shipped reranker,
//! [`crate::shipped`]) uses a trained model's heads (`remap`,
//! `remap_local`).
//!
//! Finished chunks are kept in `<out>.partial/` and a re-run with the same
//! manifest and model continues after the last one. A store made from
//! another manifest or model is refused; the same one is reported as done.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use epirank_data::manifest::Manifest;
use epirank_data::pipeline::{LoadJob, Loader, Normalization, OnError};
use epirank_model::backbone::BackboneKind;
use epirank_model::model::{pretrained_embedding, ModelConfig, RetrievalModel};
use epirank_retrieval::store::{self, StoreMeta, STORE_FORMAT, STORE_VERSION};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tch::{Device, Kind, Tensor};

use crate::augment::backbone_fingerprint;
use crate::cache::{load_job, normalization};
use crate::output::{emit, write_atomic};

/// Images per resumable chunk (the default of [`ExtractConfig::chunk`]).
pub const CHUNK: usize = 256;
/// Environment variable that, set to `1`, makes extraction use the plain
/// eval forward instead of the fused backbone.
pub const PLAIN_ENV: &str = "EPIRANK_EXTRACT_PLAIN";
/// Batches decoded ahead of the network.
const QUEUE: usize = 2;

/// What to extract, from which model, where.
#[derive(Debug, Clone)]
pub struct ExtractConfig {
    /// Manifest (JSONL) of the images.
    pub manifest: PathBuf,
    /// `pretrained`, `resnet50:WEIGHTS`, or a checkpoint path (module docs).
    pub model: String,
    /// Output store (safetensors; its sidecar is `<out>.json`).
    pub out: PathBuf,
    /// Network input size (224 → 7×7 tokens, 448 → 14×14).
    pub size: u32,
    /// Black out backgrounds with the manifest's masks (Table 1, "masked").
    pub masked: bool,
    /// Also store the local tokens `[N, s², C]`.
    pub local: bool,
    /// Images per batch.
    pub batch: usize,
    /// Skip unreadable images instead of stopping (they are counted; the
    /// store then refuses to be written).
    pub skip_bad: bool,
    /// Images per resumable chunk.
    pub chunk: usize,
    /// Stop after this many new chunks, as an interruption would (tests).
    pub stop_after_chunks: Option<usize>,
    pub device: Device,
}

impl ExtractConfig {
    /// The defaults of `epirank extract` for `manifest` → `out`.
    pub fn new(manifest: PathBuf, out: PathBuf, device: Device) -> Self {
        Self {
            manifest,
            model: "pretrained".into(),
            out,
            size: 224,
            masked: false,
            local: false,
            batch: 32,
            skip_bad: false,
            chunk: CHUNK,
            stop_after_chunks: None,
            device,
        }
    }
}

/// The pretrained Lite0 weights converted by `scripts/setup.sh`.
pub fn lite0_weights() -> Result<PathBuf> {
    let dir = match std::env::var_os("EPIRANK_CACHE") {
        Some(d) => PathBuf::from(d),
        None => {
            PathBuf::from(std::env::var_os("HOME").context("HOME is not set; set EPIRANK_CACHE")?)
                .join(".cache/epirank")
        }
    };
    let p = dir.join("efficientnet_lite0.safetensors");
    if !p.is_file() {
        bail!("{} not found: run `bash scripts/setup.sh`, which converts the pretrained EfficientNet-Lite0 weights once", p.display());
    }
    Ok(p)
}

/// SHA-256 (hex) of a file's bytes: how stores and indexes name a model.
pub fn sha256_file(p: &Path) -> Result<String> {
    let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
    Ok(Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// A loaded model and how it embeds.
pub struct Extractor {
    pub model: RetrievalModel,
    pub pretrained: bool,
    /// Identifies the model in stores.
    pub model_hash: String,
    /// The backbone's fused inference path (Lite0: BatchNorm folded,
    /// channels-last), built from `model` once its weights are loaded.
    fused: Option<epirank_model::backbone::lite0::Lite0Fused>,
}

impl Extractor {
    /// Builds the model named by `--model` at `size` px on `device`.
    pub fn new(spec: &str, size: u32, device: Device) -> Result<Self> {
        if spec == "pretrained" {
            let w = lite0_weights()?;
            let config = ModelConfig {
                image_size: size,
                ..ModelConfig::default()
            };
            let mut model = RetrievalModel::new(config, device);
            model.load_backbone(&w)?;
            let tap = match config.backbone {
                BackboneKind::Lite0 { tap } => format!("{tap:?}").to_lowercase(),
                BackboneKind::ResNet50 => "layer4".into(),
            };
            let model_hash = format!("pretrained-lite0-{tap}-{}", &sha256_file(&w)?[..16]);
            Ok(Self::with_fused(model, true, model_hash))
        } else if let Some(w) = spec.strip_prefix("resnet50:") {
            let w = PathBuf::from(w);
            let config = ModelConfig {
                backbone: BackboneKind::ResNet50,
                image_size: size,
                ..ModelConfig::default()
            };
            let mut model = RetrievalModel::new(config, device);
            model.load_backbone(&w)?;
            let model_hash = format!("pretrained-resnet50-{}", &sha256_file(&w)?[..16]);
            Ok(Self::with_fused(model, true, model_hash))
        } else if let Some(p) = spec.strip_prefix("backbone:") {
            let mut model = RetrievalModel::load(Path::new(p), device)?;
            model.config.image_size = size;
            let model_hash = format!("backbone-{}", backbone_fingerprint(&model)?);
            Ok(Self::with_fused(model, true, model_hash))
        } else {
            let p = PathBuf::from(spec);
            let mut model = if crate::shipped::is_shipped(&p) {
                crate::shipped::load_reranker(&p, device)?.0
            } else {
                RetrievalModel::load(&p, device)?
            };
            if model.config.image_size != size {
                model.config.image_size = size; // heads are size-agnostic; s follows the input
            }
            let hash = sha256_file(&p)?;
            Ok(Self::with_fused(model, false, hash))
        }
    }

    /// The pipeline normalisation this backbone expects.
    fn with_fused(model: RetrievalModel, pretrained: bool, model_hash: String) -> Self {
        // `EPIRANK_EXTRACT_PLAIN=1` keeps the unfused eval forward (for
        // `benches/perf.sh`, which compares the two paths' speed and output).
        let plain = std::env::var_os(PLAIN_ENV).is_some_and(|v| v == "1");
        let mut ex = Self {
            model,
            pretrained,
            model_hash,
            fused: None,
        };
        ex.set_fused(!plain);
        ex
    }

    /// Turns the fused backbone path on or off (`bench extract` times
    /// both).
    pub fn set_fused(&mut self, on: bool) {
        self.fused = if on {
            self.model.backbone.fused()
        } else {
            None
        };
    }

    pub fn normalization(&self) -> Normalization {
        normalization(self.model.config.backbone)
    }

    /// Normalised images `[B, 3, S, S]` → (global `[B, D]`, local `[B, s², C]`).
    pub fn embed(&self, x: &Tensor) -> (Tensor, Tensor) {
        tch::no_grad(|| {
            let fmap = crate::cache::eval_maps(&self.model, self.fused.as_ref(), x);
            let e = if self.pretrained {
                pretrained_embedding(&fmap)
            } else {
                self.model.heads(&fmap)
            };
            let (b, c, h, w) = e.local.size4().expect("local is [B, C, s, s]");
            (
                e.global,
                e.local.permute([0, 2, 3, 1]).reshape([b, h * w, c]),
            )
        })
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct PartialMeta {
    store: StoreMeta,
    local: bool,
    masked: bool,
    chunk: usize,
}

fn chunk_path(dir: &Path, i: usize) -> PathBuf {
    dir.join(format!("chunk_{i:06}.safetensors"))
}

/// Extracts `args.manifest` into `args.out`; returns the store path (the
/// partial folder when stopped early).
pub fn extract(args: &ExtractConfig) -> Result<PathBuf> {
    let manifest = Manifest::read(&args.manifest, None)?;
    let device = args.device;
    let ex = Extractor::new(&args.model, args.size, device)?;
    let meta = store_meta(args, &ex, &manifest);
    if args.out.exists() {
        check_done(&args.out, &meta)?;
        return Ok(args.out.clone());
    }
    let partial = PathBuf::from(format!("{}.partial", args.out.display()));
    open_partial(&partial, args, &meta)?;
    if args.chunk == 0 || args.batch == 0 {
        bail!("--chunk and --batch must be positive");
    }
    let chunk = args.chunk;
    let n_chunks = manifest.len().div_ceil(chunk);
    let todo: Vec<usize> = (0..n_chunks)
        .filter(|&i| !chunk_path(&partial, i).is_file())
        .collect();
    let bar = ProgressBar::new(manifest.len() as u64).with_style(
        ProgressStyle::with_template("extract [{bar:30}] {pos}/{len} images {per_sec} eta {eta}")
            .expect("valid template"),
    );
    bar.set_position(((n_chunks - todo.len()) * chunk).min(manifest.len()) as u64);
    let t0 = Instant::now();
    let mut fresh = 0usize;
    for (k, &c) in todo.iter().enumerate() {
        if args.stop_after_chunks == Some(k) {
            bar.abandon();
            emit(&format!("stopped after {k} chunks; re-run to resume\n"));
            return Ok(partial);
        }
        let range = c * chunk..((c + 1) * chunk).min(manifest.len());
        fresh += extract_chunk(args, &ex, &manifest, range, &chunk_path(&partial, c), &bar)?;
    }
    bar.finish_and_clear();
    assemble(&partial, n_chunks, args, &meta)?;
    std::fs::remove_dir_all(&partial).ok();
    let secs = t0.elapsed().as_secs_f64();
    emit(&format!(
        "extracted {} images ({} now) into {} — {:.1} images/s on {:?}\n",
        manifest.len(),
        fresh,
        args.out.display(),
        fresh as f64 / secs.max(1e-9),
        device
    ));
    Ok(args.out.clone())
}

/// The sidecar the finished store will have.
fn store_meta(args: &ExtractConfig, ex: &Extractor, manifest: &Manifest) -> StoreMeta {
    let model_hash = if args.masked {
        format!("{}+masked", ex.model_hash)
    } else {
        ex.model_hash.clone()
    };
    let dim = if ex.pretrained {
        ex.model.config.backbone.out_channels()
    } else {
        epirank_model::model::EMBED_DIM
    } as usize;
    StoreMeta {
        format: STORE_FORMAT.into(),
        version: STORE_VERSION,
        manifest_hash: manifest.hash.clone(),
        model_hash,
        image_size: args.size,
        grid: ex.model.config.grid() as u32,
        n: manifest.len(),
        dim,
    }
}

/// An existing store: done if it is this one, refused (naming the
/// difference) if it was made from another manifest, model or setting.
fn check_done(out: &Path, meta: &StoreMeta) -> Result<()> {
    let have = store::read_meta(out)?;
    store::check_store(out, &have, &meta.manifest_hash, Some(&meta.model_hash))?;
    if &have != meta {
        bail!(
            "{} exists with other settings ({have:?}); choose another --out or delete it",
            out.display()
        );
    }
    emit(&format!(
        "{} already extracted ({} images)\n",
        out.display(),
        have.n
    ));
    Ok(())
}

/// Creates the partial folder with its `meta.json`, or checks that an
/// existing one holds an extraction with the same settings.
fn open_partial(partial: &Path, args: &ExtractConfig, meta: &StoreMeta) -> Result<()> {
    let pmeta = PartialMeta {
        store: meta.clone(),
        local: args.local,
        masked: args.masked,
        chunk: args.chunk,
    };
    let pmeta_path = partial.join("meta.json");
    if partial.exists() {
        let text = std::fs::read_to_string(&pmeta_path).with_context(|| {
            format!(
                "{} exists but has no meta.json; delete it",
                partial.display()
            )
        })?;
        let old: PartialMeta = serde_json::from_str(&text)
            .with_context(|| format!("{}: malformed", pmeta_path.display()))?;
        if old != pmeta {
            bail!("{} holds an unfinished extraction with other settings; delete it or choose another --out", partial.display());
        }
    } else {
        std::fs::create_dir_all(partial)
            .with_context(|| format!("creating {}", partial.display()))?;
        write_atomic(
            &pmeta_path,
            serde_json::to_string_pretty(&pmeta)?.as_bytes(),
        )?;
    }
    Ok(())
}

/// Embeds the records `range` into the chunk file `path`; returns how many
/// images it embedded.
fn extract_chunk(
    args: &ExtractConfig,
    ex: &Extractor,
    manifest: &Manifest,
    range: std::ops::Range<usize>,
    path: &Path,
    bar: &ProgressBar,
) -> Result<usize> {
    let jobs: Vec<LoadJob> = range
        .clone()
        .map(|i| load_job(manifest, i, args.masked, None))
        .collect::<Result<_>>()?;
    let on_error = if args.skip_bad {
        OnError::Skip
    } else {
        OnError::Fail
    };
    let (mut globals, mut locals) = (Vec::new(), Vec::new());
    let mut skipped = Vec::new();
    let mut fresh = 0;
    let norm = ex.normalization();
    for batch in Loader::start(jobs, args.size, norm, args.batch, QUEUE, on_error) {
        let batch = batch?;
        skipped.extend(
            batch
                .skipped
                .iter()
                .map(|(i, e)| format!("{}: {e}", manifest.records[range.start + i].path)),
        );
        if batch.samples.is_empty() {
            continue;
        }
        let x = crate::cache::batch_tensor(&batch.samples, args.size, args.device);
        let (g, l) = ex.embed(&x);
        globals.push(g.to_device(Device::Cpu));
        if args.local {
            locals.push(l.to_device(Device::Cpu));
        }
        bar.inc(batch.samples.len() as u64);
        fresh += batch.samples.len();
    }
    if !skipped.is_empty() {
        bar.abandon();
        bail!("{} unreadable images (skipped with --skip-bad; a store must cover every record), e.g. {}", skipped.len(), skipped[0]);
    }
    let mut named = vec![("global".to_string(), Tensor::cat(&globals, 0))];
    if args.local {
        named.push(("local".to_string(), Tensor::cat(&locals, 0)));
    }
    epirank_model::weights::write_named_atomic(&named, path)?;
    Ok(fresh)
}

/// Writes the store `args.out` from the `n_chunks` chunk files.
fn assemble(partial: &Path, n_chunks: usize, args: &ExtractConfig, meta: &StoreMeta) -> Result<()> {
    let mut g_all = Vec::with_capacity(meta.n * meta.dim);
    let mut l_all = Vec::new();
    let mut cells_c = (0usize, 0usize);
    for c in 0..n_chunks {
        let t = epirank_model::weights::read_tensors(&chunk_path(partial, c))?;
        let g = t
            .get("global")
            .context("chunk without global")?
            .to_kind(Kind::Float)
            .contiguous();
        g_all.extend(Vec::<f32>::try_from(g.flatten(0, -1))?);
        if args.local {
            let l = t
                .get("local")
                .context("chunk without local")?
                .to_kind(Kind::Float)
                .contiguous();
            let sz = l.size();
            cells_c = (sz[1] as usize, sz[2] as usize);
            l_all.extend(Vec::<f32>::try_from(l.flatten(0, -1))?);
        }
    }
    let local = args
        .local
        .then_some((l_all.as_slice(), cells_c.0, cells_c.1));
    store::write_store(&args.out, &g_all, local, meta)?;
    Ok(())
}
