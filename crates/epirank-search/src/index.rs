//! Index folders: what a collection looks like to search.
//!
//! ```text
//! INDEX/index.json             {"format": "epirank-index/1", "model": "<--model>", "model_hash": …,
//!                               "image_size": 224, "grid": 7, "dim": 128, "local": true,
//!                               "root": "/abs/dataset/root", "segments": [{"name": "seg-000000", "n": 256}, …]}
//! INDEX/seg-000000.jsonl       the segment's images: manifest records, paths relative to "root"
//! INDEX/seg-000000.safetensors "global" [n, dim] f32 (L2-normalised), "local" [n, s², 128] f32
//! ```
//!
//! The local tokens are the model's local head on the backbone map (what the
//! RRT reads), so an index belongs to one model: a model with trained heads
//! (a checkpoint of `train global|rerank`, or a shipped reranker) stores
//! both; `pretrained` stores its pooled map only and cannot rerank.
//!
//! Building is append-only and resumable: images go in chunks, each chunk
//! becomes a segment, and a segment counts once `index.json` lists it (the
//! commit point, written atomically after the segment's files). Re-running
//! on the same folder or manifest adds only the images the index lacks; a
//! run that was killed resumes after its last committed segment. An index
//! made with another model, image size or dataset root is refused, saying
//! which. Files that are not images (by extension) are skipped and counted;
//! images that cannot be decoded are skipped, counted and named.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use epirank_data::folder::IMAGE_EXTENSIONS;
use epirank_data::manifest::{to_jsonl, Manifest, ManifestRecord};
use epirank_data::pipeline::{LoadJob, Loader, OnError};
use epirank_train::cache::batch_tensor;
use epirank_train::extract::Extractor;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

/// Format tag of `index.json`.
pub const INDEX_FORMAT: &str = "epirank-index/1";
/// Name of the commit file of an index folder.
pub const INDEX_FILE: &str = "index.json";
/// Split name of the records of an indexed image folder.
pub const FOLDER_SPLIT: &str = "index";
/// Category of the records of an indexed image folder.
pub const FOLDER_CATEGORY: &str = "images";

/// `index.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IndexInfo {
    pub format: String,
    /// The `--model` the index was made with (for messages).
    pub model: String,
    /// What identifies the model: SHA-256 of a checkpoint or shipped
    /// reranker, or the pretrained backbone's name.
    pub model_hash: String,
    /// Network input size in pixels.
    pub image_size: u32,
    /// Side `s` of the local token grid.
    pub grid: u32,
    /// Global descriptor dimension.
    pub dim: usize,
    /// Whether the local tokens are stored (a model with trained heads).
    pub local: bool,
    /// Absolute dataset root the records' paths are relative to.
    pub root: PathBuf,
    /// Committed segments, in order.
    pub segments: Vec<Segment>,
}

/// One committed segment of an index.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    /// File stem: `<name>.jsonl`, `<name>.safetensors`.
    pub name: String,
    /// Images in it.
    pub n: usize,
}

/// Where the images of an index come from.
#[derive(Debug, Clone)]
pub enum Source {
    /// Every image under a folder (recursively); the folder is the root and
    /// an image's instance is its parent folder (`.` at the top).
    Images(PathBuf),
    /// The records of a manifest (labels and cameras kept).
    Manifest(PathBuf),
}

/// What `epirank index` builds.
#[derive(Debug, Clone)]
pub struct IndexConfig {
    pub source: Source,
    /// `pretrained`, a checkpoint or a shipped reranker.
    pub model: String,
    /// The index folder (created, or appended to).
    pub out: PathBuf,
    /// Network input size (224 → 7×7 tokens).
    pub size: u32,
    /// Images per batch.
    pub batch: usize,
    /// Images per segment (the unit of resumption).
    pub chunk: usize,
    /// Stop after this many new segments, as a kill would (tests).
    pub stop_after_segments: Option<usize>,
    pub device: Device,
}

impl IndexConfig {
    /// The defaults of `epirank index`.
    pub fn new(source: Source, model: String, out: PathBuf, device: Device) -> Self {
        Self {
            source,
            model,
            out,
            size: 224,
            batch: 32,
            chunk: 256,
            stop_after_segments: None,
            device,
        }
    }
}

/// What one `epirank index` run did.
#[derive(Debug, Clone, Default)]
pub struct IndexReport {
    /// Images added by this run.
    pub added: usize,
    /// Images of the source the index already held.
    pub already: usize,
    /// Files under the folder that are not images (by extension).
    pub not_images: usize,
    /// Images that could not be decoded: `path: reason`.
    pub unreadable: Vec<String>,
    /// Images in the index now.
    pub total: usize,
    /// Seconds spent embedding.
    pub secs: f64,
    /// Whether the run stopped early (`stop_after_segments`).
    pub stopped: bool,
}

fn is_image(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
}

/// Records of every image under `root` (recursively, in path order) and
/// the number of other files; `skip` (the index itself, when inside) is
/// not entered.
fn scan_images(root: &Path, skip: Option<&Path>) -> Result<(Vec<ManifestRecord>, usize)> {
    let mut out = Vec::new();
    let mut others = 0;
    let mut stack = vec![PathBuf::new()];
    while let Some(rel) = stack.pop() {
        let dir = root.join(&rel);
        let mut entries: Vec<_> = std::fs::read_dir(&dir)
            .with_context(|| format!("reading the folder {}", dir.display()))?
            .collect::<std::io::Result<_>>()
            .with_context(|| format!("reading the folder {}", dir.display()))?;
        entries.sort_by_key(|e| e.file_name());
        // Sub-folders in reverse so that the stack visits them in order.
        let mut subdirs = Vec::new();
        for e in entries {
            let name = e.file_name();
            let Some(name) = name.to_str() else {
                others += 1; // a name that is not UTF-8 cannot go in a manifest
                continue;
            };
            let path = e.path();
            let rel_child = rel.join(name);
            if path.is_dir() {
                if skip.is_some_and(|s| path.canonicalize().is_ok_and(|p| p == s)) {
                    continue;
                }
                subdirs.push(rel_child);
            } else if is_image(&path) {
                let instance = if rel.as_os_str().is_empty() {
                    ".".to_string()
                } else {
                    slash(&rel)
                };
                out.push(ManifestRecord {
                    path: slash(&rel_child),
                    instance,
                    category: FOLDER_CATEGORY.into(),
                    split: FOLDER_SPLIT.into(),
                    mask: None,
                    camera: None,
                    extra_view: false,
                });
            } else {
                others += 1;
            }
        }
        stack.extend(subdirs.into_iter().rev());
    }
    out.sort_by(|a, b| a.path.cmp(&b.path));
    Ok((out, others))
}

/// A relative path with `/` separators.
fn slash(p: &Path) -> String {
    p.components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect::<Vec<_>>()
        .join("/")
}

/// Reads `index.json` of the index folder `dir`.
pub fn read_info(dir: &Path) -> Result<IndexInfo> {
    let p = dir.join(INDEX_FILE);
    let text = std::fs::read_to_string(&p).with_context(|| {
        format!(
            "reading {} ({} is not an epirank index: make one with `epirank index`)",
            p.display(),
            dir.display()
        )
    })?;
    let info: IndexInfo = serde_json::from_str(&text)
        .with_context(|| format!("{}: not an epirank index file", p.display()))?;
    if info.format != INDEX_FORMAT {
        bail!(
            "{}: format {:?}, expected {INDEX_FORMAT:?}",
            p.display(),
            info.format
        );
    }
    // What the file claims sizes nothing before it is checked here.
    if !(1..=MAX_GRID).contains(&info.grid) || !(1..=MAX_DIM).contains(&info.dim) {
        bail!(
            "{}: grid {} and dim {} must be within 1..={MAX_GRID} and 1..={MAX_DIM}; the index is damaged: rebuild it",
            p.display(),
            info.grid,
            info.dim
        );
    }
    for s in &info.segments {
        if !epirank_fs::is_plain_name(&s.name) {
            bail!(
                "{}: segment name {:?} is not a file stem inside the index folder; the index is damaged: rebuild it",
                p.display(),
                s.name
            );
        }
    }
    Ok(info)
}

/// Largest token grid side an index may claim (448 px gives 14).
pub const MAX_GRID: u32 = 64;
/// Largest global descriptor dimension an index may claim.
pub const MAX_DIM: usize = 1 << 16;

fn write_info(dir: &Path, info: &IndexInfo) -> Result<()> {
    let text = serde_json::to_string_pretty(info)? + "\n";
    epirank_fs::write_atomic(&dir.join(INDEX_FILE), text.as_bytes())?;
    Ok(())
}

fn segment_manifest(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.jsonl"))
}

fn segment_store(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.safetensors"))
}

/// Builds or extends the index `cfg.out` (module docs).
pub fn build_index(cfg: &IndexConfig) -> Result<IndexReport> {
    if cfg.batch == 0 || cfg.chunk == 0 {
        bail!("--batch and --chunk must be positive");
    }
    let ex = Extractor::new(&cfg.model, cfg.size, cfg.device)?;
    let out_canon = cfg.out.canonicalize().ok();
    let (root, records, not_images) = match &cfg.source {
        Source::Images(dir) => {
            if !dir.is_dir() {
                bail!("{}: not a folder", dir.display());
            }
            let (r, others) = scan_images(dir, out_canon.as_deref())?;
            (dir.clone(), r, others)
        }
        Source::Manifest(m) => {
            let m = Manifest::read(m, None)?;
            (m.root.clone(), m.records, 0)
        }
    };
    let root = root
        .canonicalize()
        .with_context(|| format!("the dataset root {}", root.display()))?;
    if records.is_empty() {
        bail!(
            "{}: no images ({} found) — an index needs at least one image",
            root.display(),
            IMAGE_EXTENSIONS.join(", ")
        );
    }
    let fresh = IndexInfo {
        format: INDEX_FORMAT.into(),
        model: cfg.model.clone(),
        model_hash: ex.model_hash.clone(),
        image_size: cfg.size,
        grid: ex.model.config.grid() as u32,
        dim: if ex.pretrained {
            ex.model.config.backbone.out_channels() as usize
        } else {
            epirank_model::model::EMBED_DIM as usize
        },
        local: !ex.pretrained,
        root: root.clone(),
        segments: Vec::new(),
    };
    let created = !cfg.out.join(INDEX_FILE).is_file();
    let mut info = if created {
        if cfg.out.exists()
            && std::fs::read_dir(&cfg.out)
                .with_context(|| format!("reading {}", cfg.out.display()))?
                .next()
                .is_some()
        {
            bail!(
                "{} exists and is not an epirank index (no {INDEX_FILE}): choose another --out",
                cfg.out.display()
            );
        }
        std::fs::create_dir_all(&cfg.out)
            .with_context(|| format!("creating {}", cfg.out.display()))?;
        write_info(&cfg.out, &fresh)?;
        fresh
    } else {
        let have = read_info(&cfg.out)?;
        check_compatible(&cfg.out, &have, &fresh)?;
        have
    };
    let mut held: HashSet<String> = HashSet::new();
    for s in &info.segments {
        let m = read_segment_records(&cfg.out, &info, s)?;
        held.extend(m.into_iter().map(|r| r.path));
    }
    let mut report = IndexReport {
        not_images,
        ..Default::default()
    };
    let mut seen = HashSet::new();
    let mut todo = Vec::new();
    for r in records {
        if held.contains(&r.path) {
            report.already += 1;
        } else if seen.insert(r.path.clone()) {
            todo.push(r);
        }
    }
    let bar = ProgressBar::new(todo.len() as u64).with_style(
        ProgressStyle::with_template("index [{bar:30}] {pos}/{len} images {per_sec} eta {eta}")
            .expect("valid template"),
    );
    let t0 = Instant::now();
    let norm = ex.normalization();
    for (k, chunk) in todo.chunks(cfg.chunk).enumerate() {
        if cfg.stop_after_segments == Some(k) {
            bar.abandon();
            report.stopped = true;
            break;
        }
        let jobs: Vec<LoadJob> = chunk
            .iter()
            .map(|r| LoadJob {
                image: root.join(&r.path),
                mask: None,
                has_camera: r.camera.is_some(),
                augment_seed: None,
            })
            .collect();
        let (mut globals, mut locals, mut kept) = (Vec::new(), Vec::new(), Vec::new());
        for batch in Loader::start(jobs, cfg.size, norm, cfg.batch, 2, OnError::Skip) {
            let batch = batch?;
            for (i, e) in &batch.skipped {
                report.unreadable.push(format!("{}: {e}", chunk[*i].path));
            }
            if batch.samples.is_empty() {
                continue;
            }
            let x = batch_tensor(&batch.samples, cfg.size, cfg.device);
            let (g, l) = ex.embed(&x);
            globals.push(g.to_device(Device::Cpu).to_kind(Kind::Float));
            if info.local {
                locals.push(l.to_device(Device::Cpu).to_kind(Kind::Float));
            }
            kept.extend(batch.indices.iter().map(|&i| chunk[i].clone()));
            bar.inc(batch.samples.len() as u64 + batch.skipped.len() as u64);
        }
        if kept.is_empty() {
            continue;
        }
        let name = format!("seg-{:06}", info.segments.len());
        let mut named = vec![("global".to_string(), Tensor::cat(&globals, 0))];
        if info.local {
            named.push(("local".to_string(), Tensor::cat(&locals, 0)));
        }
        epirank_model::weights::write_named_atomic(&named, &segment_store(&cfg.out, &name))?;
        epirank_fs::write_atomic(
            &segment_manifest(&cfg.out, &name),
            to_jsonl(&kept).as_bytes(),
        )?;
        report.added += kept.len();
        info.segments.push(Segment {
            name,
            n: kept.len(),
        });
        write_info(&cfg.out, &info)?;
    }
    bar.finish_and_clear();
    report.secs = t0.elapsed().as_secs_f64();
    report.total = info.segments.iter().map(|s| s.n).sum();
    if report.total == 0 && created {
        // Nothing readable: leave no empty index behind.
        std::fs::remove_dir_all(&cfg.out).ok();
        bail!(
            "none of the {} images could be read, e.g. {}; no index written",
            report.unreadable.len(),
            report.unreadable.first().map_or("?", |s| s.as_str())
        );
    }
    Ok(report)
}

/// Refuses to extend `have` (at `dir`) with images embedded as `want`.
fn check_compatible(dir: &Path, have: &IndexInfo, want: &IndexInfo) -> Result<()> {
    if have.model_hash != want.model_hash {
        bail!(
            "{} was made with the model {} ({}), not {} ({}): add to it with --model {}, or make another index",
            dir.display(),
            have.model,
            short(&have.model_hash),
            want.model,
            short(&want.model_hash),
            have.model
        );
    }
    if have.image_size != want.image_size {
        bail!(
            "{} holds {} px embeddings, not {} px: pass --size {}",
            dir.display(),
            have.image_size,
            want.image_size,
            have.image_size
        );
    }
    if have.root != want.root {
        bail!(
            "{} holds images under {}; these are under {}: make another index",
            dir.display(),
            have.root.display(),
            want.root.display()
        );
    }
    Ok(())
}

fn short(h: &str) -> &str {
    &h[..h.len().min(16)]
}

fn read_segment_records(dir: &Path, info: &IndexInfo, s: &Segment) -> Result<Vec<ManifestRecord>> {
    let p = segment_manifest(dir, &s.name);
    let m = Manifest::read(&p, Some(&info.root))
        .with_context(|| format!("reading the segment manifest of {}", dir.display()))?;
    if m.len() != s.n {
        bail!(
            "{}: {} records, but {INDEX_FILE} says {}; the index is damaged: rebuild it",
            p.display(),
            m.len(),
            s.n
        );
    }
    Ok(m.records)
}

/// A loaded index.
pub struct Index {
    pub dir: PathBuf,
    pub info: IndexInfo,
    /// Every image, in index order.
    pub records: Vec<ManifestRecord>,
    /// `[n, dim]` row-major, L2-normalised; read through [`Index::global`]
    /// (private: the packed copy for exact search is made from it once).
    global: Vec<f32>,
    /// `[n, s², 128]` f32 on the CPU, where the model has a local head.
    pub local: Option<Tensor>,
    by_path: HashMap<String, usize>,
    /// The HNSW graph of the global descriptors, once [`Index::build_ann`]
    /// made it: search then takes its candidates from the graph.
    pub(crate) ann: Option<crate::ann::Ann>,
    /// `global` validated and packed for exact search, on the first exact
    /// search (so `global` must not change after it).
    exact: std::sync::OnceLock<epirank_retrieval::PackedGallery>,
}

impl Index {
    /// The global descriptors, `[n, dim]` row-major, L2-normalised.
    pub fn global(&self) -> &[f32] {
        &self.global
    }

    /// The global descriptors packed for exact search (validated and packed
    /// on the first call).
    pub fn packed(&self) -> Result<&epirank_retrieval::PackedGallery> {
        if let Some(p) = self.exact.get() {
            return Ok(p);
        }
        let p = epirank_retrieval::PackedGallery::new(&self.global, self.info.dim)
            .with_context(|| format!("{}: global descriptors", self.dir.display()))?;
        Ok(self.exact.get_or_init(|| p))
    }

    /// Loads the index folder `dir`, checking every segment against
    /// `index.json`.
    pub fn open(dir: &Path) -> Result<Self> {
        let info = read_info(dir)?;
        let (mut records, mut global, mut locals) = (Vec::new(), Vec::new(), Vec::new());
        let cells = (info.grid * info.grid) as i64;
        for s in &info.segments {
            let recs = read_segment_records(dir, &info, s)?;
            let p = segment_store(dir, &s.name);
            let t = epirank_model::weights::read_tensors(&p)
                .with_context(|| format!("reading the index segment {}", p.display()))?;
            let g = t
                .get("global")
                .with_context(|| format!("{}: no tensor \"global\"", p.display()))?;
            if g.size() != [s.n as i64, info.dim as i64] || g.kind() != Kind::Float {
                bail!(
                    "{}: \"global\" is {:?} {:?}, expected [{}, {}] f32; the index is damaged: rebuild it",
                    p.display(),
                    g.size(),
                    g.kind(),
                    s.n,
                    info.dim
                );
            }
            global.extend(Vec::<f32>::try_from(g.contiguous().flatten(0, -1))?);
            if info.local {
                let l = t
                    .get("local")
                    .with_context(|| format!("{}: no tensor \"local\"", p.display()))?;
                let want = [s.n as i64, cells, epirank_model::model::EMBED_DIM];
                if l.size() != want || l.kind() != Kind::Float {
                    bail!(
                        "{}: \"local\" is {:?} {:?}, expected {want:?} f32; the index is damaged: rebuild it",
                        p.display(),
                        l.size(),
                        l.kind()
                    );
                }
                locals.push(l.shallow_clone());
            }
            records.extend(recs);
        }
        let local = (info.local && !locals.is_empty()).then(|| Tensor::cat(&locals, 0));
        let mut ix = Self::from_parts(info, records, global, local)
            .with_context(|| format!("{}: the index is damaged: rebuild it", dir.display()))?;
        ix.dir = dir.to_path_buf();
        Ok(ix)
    }

    /// An in-memory index of given parts (benchmarks and tests): `global`
    /// `[n, info.dim]`, `local` `[n, s², 128]` where `info.local`.
    pub fn from_parts(
        info: IndexInfo,
        records: Vec<ManifestRecord>,
        global: Vec<f32>,
        local: Option<Tensor>,
    ) -> Result<Self> {
        if global.len() != records.len() * info.dim {
            bail!(
                "{} global values for {} records of dimension {}",
                global.len(),
                records.len(),
                info.dim
            );
        }
        if info.local != local.is_some() {
            bail!("local tokens must be given exactly when info.local is set");
        }
        let by_path = records
            .iter()
            .enumerate()
            .map(|(i, r)| (r.path.clone(), i))
            .collect();
        Ok(Self {
            dir: PathBuf::from("(in memory)"),
            info,
            records,
            global,
            local,
            by_path,
            ann: None,
            exact: std::sync::OnceLock::new(),
        })
    }

    /// Builds the HNSW graph of the global descriptors (seconds per 100k
    /// images); [`crate::search`] then searches it instead of scanning.
    pub fn build_ann(&mut self, p: &crate::ann::AnnParams) {
        self.ann = Some(crate::ann::Ann::build(&self.global, self.info.dim, p));
    }

    /// Images in the index.
    pub fn len(&self) -> usize {
        self.records.len()
    }

    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// The index position of the image at `path` (any path naming the
    /// same file as one under the index's root), if the index holds it.
    pub fn position_of_file(&self, path: &Path) -> Option<usize> {
        let canon = path.canonicalize().ok()?;
        let rel = canon.strip_prefix(&self.info.root).ok()?;
        self.by_path.get(&slash(rel)).copied()
    }

    /// The index position of the record path `path` (as in the manifest).
    pub fn position_of_record(&self, path: &str) -> Option<usize> {
        self.by_path.get(path).copied()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scan_finds_images_recursively_and_counts_the_rest() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path();
        for p in ["b/x.jpg", "a/y.PNG", "a/z.txt", "top.jpeg", "a/deep/w.png"] {
            let f = root.join(p);
            std::fs::create_dir_all(f.parent().unwrap()).unwrap();
            std::fs::write(&f, b"").unwrap();
        }
        let (r, others) = scan_images(root, None).unwrap();
        let paths: Vec<&str> = r.iter().map(|r| r.path.as_str()).collect();
        assert_eq!(paths, ["a/deep/w.png", "a/y.PNG", "b/x.jpg", "top.jpeg"]);
        let inst: Vec<&str> = r.iter().map(|r| r.instance.as_str()).collect();
        assert_eq!(inst, ["a/deep", "a", "b", "."]);
        assert_eq!(others, 1);
        // The index folder itself is not scanned.
        let skip = root.join("a").canonicalize().unwrap();
        let (r, _) = scan_images(root, Some(&skip)).unwrap();
        assert_eq!(r.len(), 2);
    }
}
