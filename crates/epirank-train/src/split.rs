//! The validation split: instances carved from the *training* split, so
//! that epochs, fusion weights and presets are chosen without looking at
//! the test split (DEVELOPERS.md: never choose anything on a test split).
//!
//! Per category, a seeded shuffle of its instances gives the first
//! `round(fraction · n)` (at least one, when the category has at least
//! [`MIN_INSTANCES_FOR_VAL`]) to validation. When no category is that
//! large (tiny datasets), the same rule applies to all instances at once.
//! Every view of an instance goes to the same side, so no validation query
//! has a training view of its instance. A validation instance keeps only
//! its standard views, not the extra ones `dataset co3d-retrieve
//! --train-views` adds (`ManifestRecord::extra_view`), so that its queries
//! and gallery look like the test split's; those extras are used nowhere.

use std::collections::BTreeMap;

use epirank_data::manifest::Manifest;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// A category with fewer training instances gives none to validation.
pub const MIN_INSTANCES_FOR_VAL: usize = 3;

/// How the validation split is carved.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ValSplit {
    /// Fraction of each category's training instances.
    pub fraction: f64,
    /// Seed of the split (fixed per dataset, not per run, so every row and
    /// seed is selected on the same validation images).
    pub seed: u64,
}

impl Default for ValSplit {
    fn default() -> Self {
        Self {
            fraction: 0.1,
            seed: 0,
        }
    }
}

/// Record indices `(fit, val)` of a training manifest (both in manifest
/// order; a validation instance's extra views in neither).
pub fn carve(m: &Manifest, split: ValSplit) -> (Vec<usize>, Vec<usize>) {
    let mut by_cat: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
    for r in &m.records {
        let v = by_cat.entry(r.category.as_str()).or_default();
        if !v.contains(&r.instance.as_str()) {
            v.push(r.instance.as_str());
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(split.seed);
    let mut val = std::collections::BTreeSet::new();
    let mut take = |mut inst: Vec<&str>, val: &mut std::collections::BTreeSet<String>| {
        inst.sort_unstable();
        inst.shuffle(&mut rng);
        let n = inst.len();
        let k = if n < MIN_INSTANCES_FOR_VAL || split.fraction <= 0.0 {
            0
        } else {
            ((split.fraction * n as f64).round() as usize).clamp(1, n - 2)
        };
        val.extend(inst.into_iter().take(k).map(str::to_string));
    };
    let all: Vec<&str> = by_cat.values().flatten().copied().collect();
    for inst in by_cat.into_values() {
        take(inst, &mut val);
    }
    if val.is_empty() {
        take(all, &mut val);
    }
    let (fit, val): (Vec<usize>, Vec<usize>) =
        (0..m.len()).partition(|&i| !val.contains(&m.records[i].instance));
    let val = val
        .into_iter()
        .filter(|&i| !m.records[i].extra_view)
        .collect();
    (fit, val)
}

/// The manifest of records `ix` of `m` (same root; the hash names the parent
/// and the part, so caches and run configs tell them apart).
pub fn sub_manifest(m: &Manifest, ix: &[usize], part: &str) -> Manifest {
    Manifest {
        source: m.source.clone(),
        root: m.root.clone(),
        records: ix.iter().map(|&i| m.records[i].clone()).collect(),
        hash: format!("{}:{part}", m.hash),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use epirank_data::manifest::ManifestRecord;

    fn manifest(cats: usize, inst: usize, views: usize) -> Manifest {
        manifest_with_extras(cats, inst, views, 0)
    }

    /// `views` standard views per instance, then `extras` extra ones.
    fn manifest_with_extras(cats: usize, inst: usize, views: usize, extras: usize) -> Manifest {
        let mut records = Vec::new();
        for c in 0..cats {
            for i in 0..inst {
                for v in 0..views + extras {
                    records.push(ManifestRecord {
                        path: format!("c{c}/i{i}/{v}.jpg"),
                        instance: format!("c{c}-i{i}"),
                        category: format!("c{c}"),
                        split: "train".into(),
                        mask: None,
                        camera: None,
                        extra_view: v >= views,
                    });
                }
            }
        }
        Manifest {
            source: "m.jsonl".into(),
            root: ".".into(),
            records,
            hash: "h".into(),
        }
    }

    #[test]
    fn instances_stay_whole_and_each_category_gives_its_share() {
        let m = manifest(4, 20, 5);
        let (fit, val) = carve(&m, ValSplit::default());
        assert_eq!(fit.len() + val.len(), m.len());
        let inst = |ix: &[usize]| -> std::collections::BTreeSet<String> {
            ix.iter().map(|&i| m.records[i].instance.clone()).collect()
        };
        let (fi, vi) = (inst(&fit), inst(&val));
        assert!(fi.is_disjoint(&vi), "an instance on both sides");
        assert_eq!(vi.len(), 8, "2 of 20 per category: {vi:?}");
        for c in 0..4 {
            let p = format!("c{c}-");
            assert_eq!(vi.iter().filter(|s| s.starts_with(&p)).count(), 2);
        }
        // Seeded: the same split again, another with another seed.
        assert_eq!(carve(&m, ValSplit::default()).1, val);
        let other = carve(
            &m,
            ValSplit {
                seed: 1,
                ..ValSplit::default()
            },
        );
        assert_ne!(other.1, val);
    }

    #[test]
    fn validation_keeps_only_the_standard_views() {
        let m = manifest_with_extras(4, 20, 5, 5);
        let (fit, val) = carve(&m, ValSplit::default());
        // The same instances as without extras.
        let plain = carve(&manifest(4, 20, 5), ValSplit::default()).1;
        let inst = |m: &Manifest, ix: &[usize]| -> std::collections::BTreeSet<String> {
            ix.iter().map(|&i| m.records[i].instance.clone()).collect()
        };
        assert_eq!(inst(&m, &val), inst(&manifest(4, 20, 5), &plain));
        assert!(val.iter().all(|&i| !m.records[i].extra_view));
        assert_eq!(
            val.len(),
            8 * 5,
            "five standard views per validation instance"
        );
        // Training instances keep all ten; the validation extras go nowhere.
        assert_eq!(fit.len(), 72 * 10);
        assert_eq!(
            fit.iter().filter(|&&i| m.records[i].extra_view).count(),
            72 * 5
        );
    }

    #[test]
    fn tiny_datasets_carve_across_categories_or_not_at_all() {
        let m = manifest(1, 3, 2);
        assert_eq!(carve(&m, ValSplit::default()).1.len(), 2, "one instance");
        // No category has 3 instances: one instance of all four.
        let m = manifest(2, 2, 3);
        let (fit, val) = carve(&m, ValSplit::default());
        assert_eq!((fit.len(), val.len()), (9, 3));
        // Two instances in all: nothing to spare.
        let m = manifest(1, 2, 3);
        let (fit, val) = carve(&m, ValSplit::default());
        assert!(val.is_empty());
        assert_eq!(fit.len(), 6);
    }
}
