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
//!
//! With [`ValUnit::Family`] the shuffle deals whole near-duplicate
//! families ([`Families`]: an instance `epirank synth` derived from another
//! by one changed decal or colour, with its source), so that validation
//! holds both members of a pair as often as the test split does, rather
//! than only where a random carve happens to take both.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use epirank_data::manifest::Manifest;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// A category with fewer training instances gives none to validation.
pub const MIN_INSTANCES_FOR_VAL: usize = 3;

/// What the validation queries are ranked against.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum ValGallery {
    /// The validation images and every fit image (the training images the
    /// models learn from, as distractors of the same categories): the
    /// default, what every recorded run was selected on.
    #[default]
    WithFit,
    /// The validation images only: a gallery made like the test split's,
    /// of unseen instances and nothing the models trained on.
    ValOnly,
}

impl ValGallery {
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// The name a command line and a run's config use.
    pub fn name(self) -> &'static str {
        match self {
            Self::WithFit => "with-fit",
            Self::ValOnly => "val-only",
        }
    }

    /// The gallery's record indices from [`carve`]'s `(fit, val)`: the
    /// validation images first (they are the queries), then — with
    /// [`Self::WithFit`] — the fit images.
    pub fn records(self, fit: &[usize], val: &[usize]) -> Vec<usize> {
        match self {
            Self::WithFit => val.iter().chain(fit).copied().collect(),
            Self::ValOnly => val.to_vec(),
        }
    }
}

/// How the validation split is carved.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ValSplit {
    /// Fraction of each category's training instances.
    pub fraction: f64,
    /// Seed of the split (fixed per dataset, not per run, so every row and
    /// seed is selected on the same validation images).
    pub seed: u64,
    /// The validation gallery. Recorded only where it is not the default,
    /// so that folders made before it existed compare equal.
    #[serde(default, skip_serializing_if = "ValGallery::is_default")]
    pub gallery: ValGallery,
    /// What the shuffle deals out: instances, or near-duplicate families.
    /// Recorded only where it is not the default.
    #[serde(default, skip_serializing_if = "ValUnit::is_default")]
    pub unit: ValUnit,
}

/// What a validation carve deals out whole.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum ValUnit {
    /// Instances (the default, what every recorded run was selected on).
    #[default]
    Instance,
    /// Near-duplicate families, from the `synth.json` of the generation
    /// the training split was rendered in ([`Families::of_synth`]).
    Family,
}

impl ValUnit {
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// The name a command line and a run's config use.
    pub fn name(self) -> &'static str {
        match self {
            Self::Instance => "instance",
            Self::Family => "family",
        }
    }
}

/// Near-duplicate families of instances (manifest names,
/// `category/sequence`): each near-duplicate with its source, chained, the
/// family named by its least member. An instance in no pair is a family of
/// its own, so the empty value ([`Families::default`]) carves instances.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Families {
    /// Instance → its family's name (only instances in some pair).
    name: BTreeMap<String, String>,
}

impl Families {
    /// The families of `(copy, source)` pairs.
    pub fn from_pairs(pairs: impl IntoIterator<Item = (String, String)>) -> Self {
        // Union-find with the least name as each set's representative.
        let mut parent: BTreeMap<String, String> = BTreeMap::new();
        fn find(parent: &BTreeMap<String, String>, x: &str) -> String {
            let mut x = x.to_string();
            while let Some(p) = parent.get(&x).filter(|p| **p != x) {
                x = p.clone();
            }
            x
        }
        for (a, b) in pairs {
            for x in [&a, &b] {
                parent.entry(x.clone()).or_insert_with(|| x.clone());
            }
            let (ra, rb) = (find(&parent, &a), find(&parent, &b));
            let (lo, hi) = if ra <= rb { (ra, rb) } else { (rb, ra) };
            parent.insert(hi, lo);
        }
        let name = parent
            .keys()
            .map(|x| (x.clone(), find(&parent, x)))
            .collect();
        Self { name }
    }

    /// The near-duplicate families an `epirank synth` generation lists in
    /// `root/synth.json` (a training manifest's root).
    pub fn of_synth(root: &Path) -> anyhow::Result<Self> {
        let m = epirank_data::synth::read_manifest(root).map_err(|e| {
            anyhow::anyhow!(
                "near-duplicate families need the `epirank synth` generation the training split was made from: {e} (carve by instance for other datasets)"
            )
        })?;
        Ok(Self::from_pairs(m.near_duplicates.into_iter().map(
            |[c, copy, source]| (format!("{c}/{copy}"), format!("{c}/{source}")),
        )))
    }

    /// The families `unit` carves with, for a training manifest rooted at
    /// `root`: none for [`ValUnit::Instance`].
    pub fn for_unit(unit: ValUnit, root: &Path) -> anyhow::Result<Self> {
        match unit {
            ValUnit::Instance => Ok(Self::default()),
            ValUnit::Family => Self::of_synth(root),
        }
    }

    /// The family of `instance` (its own name when it is in no pair).
    pub fn family<'a>(&'a self, instance: &'a str) -> &'a str {
        self.name.get(instance).map_or(instance, String::as_str)
    }

    /// The instances of `instances` that share their family with another
    /// of them: the queries with a near-duplicate in a gallery of those.
    pub fn with_relatives<'a>(
        &self,
        instances: impl IntoIterator<Item = &'a str>,
    ) -> BTreeSet<String> {
        let set: BTreeSet<&str> = instances.into_iter().collect();
        let mut size: BTreeMap<&str, usize> = BTreeMap::new();
        for &i in &set {
            *size.entry(self.family(i)).or_default() += 1;
        }
        set.into_iter()
            .filter(|&i| size[self.family(i)] > 1)
            .map(str::to_string)
            .collect()
    }
}

impl Default for ValSplit {
    fn default() -> Self {
        Self {
            fraction: 0.1,
            seed: 0,
            gallery: ValGallery::default(),
            unit: ValUnit::default(),
        }
    }
}

/// Record indices `(fit, val)` of a training manifest (both in manifest
/// order; a validation instance's extra views in neither), dealing out
/// whole `families` (pass [`Families::for_unit`]'s; with none, instances).
/// The gallery does not change the carving.
///
/// Per category the families (sorted by name) are shuffled and taken in
/// that order until they hold `round(fraction · n)` of its `n` instances,
/// skipping one that would leave fewer than two instances to train on.
/// With every family a single instance this is exactly the instance carve.
pub fn carve(m: &Manifest, split: ValSplit, families: &Families) -> (Vec<usize>, Vec<usize>) {
    // Per category: family name → its instances.
    let mut by_cat: BTreeMap<&str, BTreeMap<&str, BTreeSet<&str>>> = BTreeMap::new();
    for r in &m.records {
        let i = r.instance.as_str();
        by_cat
            .entry(r.category.as_str())
            .or_default()
            .entry(families.family(i))
            .or_default()
            .insert(i);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(split.seed);
    let mut val = BTreeSet::new();
    let mut take = |units: Vec<(&str, BTreeSet<&str>)>, val: &mut BTreeSet<String>| {
        let mut units = units;
        units.sort_unstable_by(|a, b| a.0.cmp(b.0));
        units.shuffle(&mut rng);
        let n: usize = units.iter().map(|u| u.1.len()).sum();
        let k = if n < MIN_INSTANCES_FOR_VAL || split.fraction <= 0.0 {
            0
        } else {
            ((split.fraction * n as f64).round() as usize).clamp(1, n - 2)
        };
        let mut taken = 0;
        for (_, members) in units {
            if taken >= k {
                break;
            }
            if taken + members.len() > n - 2 {
                continue;
            }
            taken += members.len();
            val.extend(members.into_iter().map(str::to_string));
        }
    };
    let all: Vec<(&str, BTreeSet<&str>)> = by_cat
        .values()
        .flat_map(|f| f.iter().map(|(k, v)| (*k, v.clone())))
        .collect();
    for fams in by_cat.into_values() {
        take(fams.into_iter().collect(), &mut val);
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

    /// No families: the instance carve.
    const NONE: Families = Families {
        name: BTreeMap::new(),
    };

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
        let (fit, val) = carve(&m, ValSplit::default(), &NONE);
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
        assert_eq!(carve(&m, ValSplit::default(), &NONE).1, val);
        let other = carve(
            &m,
            ValSplit {
                seed: 1,
                ..ValSplit::default()
            },
            &NONE,
        );
        assert_ne!(other.1, val);
    }

    #[test]
    fn validation_keeps_only_the_standard_views() {
        let m = manifest_with_extras(4, 20, 5, 5);
        let (fit, val) = carve(&m, ValSplit::default(), &NONE);
        // The same instances as without extras.
        let plain = carve(&manifest(4, 20, 5), ValSplit::default(), &NONE).1;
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
    fn the_gallery_is_recorded_only_where_it_is_not_the_default() {
        let d = serde_json::to_value(ValSplit::default()).unwrap();
        assert_eq!(d, serde_json::json!({"fraction": 0.1, "seed": 0}));
        let old: ValSplit = serde_json::from_value(d).unwrap();
        assert_eq!(old.gallery, ValGallery::WithFit);
        let own = ValSplit {
            gallery: ValGallery::ValOnly,
            ..ValSplit::default()
        };
        let v = serde_json::to_value(own).unwrap();
        assert_eq!(v["gallery"], "val-only");
        assert_eq!(v["gallery"], own.gallery.name());
        assert_eq!(serde_json::from_value::<ValSplit>(v).unwrap(), own);
        // The same carving either way; the queries first in both galleries.
        let m = manifest(4, 20, 5);
        let (fit, val) = carve(&m, own, &NONE);
        assert_eq!(
            (&fit, &val),
            (
                &carve(&m, ValSplit::default(), &NONE).0,
                &carve(&m, ValSplit::default(), &NONE).1
            )
        );
        let with = ValGallery::WithFit.records(&fit, &val);
        let only = ValGallery::ValOnly.records(&fit, &val);
        assert_eq!(with.len(), m.len());
        assert_eq!(only, val);
        assert_eq!(&with[..val.len()], &val[..]);
        assert!(
            only.iter().all(|i| !fit.contains(i)),
            "a fit image in the val-only gallery"
        );
    }

    #[test]
    fn families_chain_near_duplicates_under_their_least_member() {
        let f = Families::from_pairs([
            ("c/i8".to_string(), "c/i4".to_string()),
            ("c/i4".to_string(), "c/i0".to_string()),
            ("d/i5".to_string(), "d/i1".to_string()),
        ]);
        for i in ["c/i0", "c/i4", "c/i8"] {
            assert_eq!(f.family(i), "c/i0", "{i}");
        }
        assert_eq!(f.family("d/i5"), "d/i1");
        assert_eq!(f.family("c/i2"), "c/i2", "in no pair: its own family");
        let rel = f.with_relatives(["c/i8", "c/i0", "d/i5", "c/i2"]);
        assert_eq!(
            rel.into_iter().collect::<Vec<_>>(),
            ["c/i0", "c/i8"],
            "d/i5 has no relative among them"
        );
        assert_eq!(
            Families::default().with_relatives(["c/i0", "c/i4"]).len(),
            0
        );
    }

    #[test]
    fn a_family_carve_keeps_near_duplicates_together() {
        let m = manifest(4, 20, 5);
        // Every instance has one near-duplicate: i and i + 10.
        let pairs = (0..4).flat_map(|c| {
            (10..20).map(move |i| (format!("c{c}-i{i}"), format!("c{c}-i{}", i - 10)))
        });
        let fam = Families::from_pairs(pairs);
        let split = ValSplit {
            unit: ValUnit::Family,
            ..ValSplit::default()
        };
        let (fit, val) = carve(&m, split, &fam);
        assert_eq!(fit.len() + val.len(), m.len());
        let inst = |ix: &[usize]| -> BTreeSet<String> {
            ix.iter().map(|&i| m.records[i].instance.clone()).collect()
        };
        let (fi, vi) = (inst(&fit), inst(&val));
        assert!(fi.is_disjoint(&vi));
        // One pair (2 of 20) per category, each with its partner.
        assert_eq!(vi.len(), 8, "{vi:?}");
        assert_eq!(fam.with_relatives(vi.iter().map(String::as_str)), vi);
        for c in 0..4 {
            let p = format!("c{c}-");
            assert_eq!(vi.iter().filter(|s| s.starts_with(&p)).count(), 2);
        }
        // The instance carve of the same seed splits them: its validation
        // instances' partners are (here) all left to training.
        let (_, plain) = carve(&m, ValSplit::default(), &NONE);
        let pv = inst(&plain);
        assert!(fam.with_relatives(pv.iter().map(String::as_str)).len() < pv.len());
        // Recorded only where it is not the default.
        let v = serde_json::to_value(split).unwrap();
        assert_eq!(v["unit"], "family");
        assert_eq!(v["unit"], ValUnit::Family.name());
        assert_eq!(serde_json::from_value::<ValSplit>(v).unwrap(), split);
        assert!(serde_json::to_value(ValSplit::default())
            .unwrap()
            .get("unit")
            .is_none());
    }

    #[test]
    fn family_carving_reads_the_generation_and_says_what_is_missing() {
        let dir = tempfile::tempdir().unwrap();
        assert!(Families::for_unit(ValUnit::Instance, dir.path())
            .unwrap()
            .name
            .is_empty());
        let e = Families::for_unit(ValUnit::Family, dir.path())
            .unwrap_err()
            .to_string();
        assert!(e.contains("synth.json") && e.contains("by instance"), "{e}");
        // A generation's list, named as its CO3D-Retrieve manifests name
        // instances (`category/sequence`).
        let synth = epirank_data::synth::SynthManifest::new(&Default::default());
        std::fs::write(
            dir.path().join(epirank_data::synth::SYNTH_JSON),
            serde_json::to_vec(&synth).unwrap(),
        )
        .unwrap();
        let f = Families::for_unit(ValUnit::Family, dir.path()).unwrap();
        assert!(!synth.near_duplicates.is_empty());
        for [c, copy, source] in &synth.near_duplicates {
            let (a, b) = (format!("{c}/{copy}"), format!("{c}/{source}"));
            assert_eq!(f.family(&a), f.family(&b), "{a} {b}");
            assert_ne!(f.family(&a), f.family(&format!("{c}/elsewhere")));
        }
    }

    #[test]
    fn tiny_datasets_carve_across_categories_or_not_at_all() {
        let m = manifest(1, 3, 2);
        assert_eq!(
            carve(&m, ValSplit::default(), &NONE).1.len(),
            2,
            "one instance"
        );
        // No category has 3 instances: one instance of all four.
        let m = manifest(2, 2, 3);
        let (fit, val) = carve(&m, ValSplit::default(), &NONE);
        assert_eq!((fit.len(), val.len()), (9, 3));
        // Two instances in all: nothing to spare.
        let m = manifest(1, 2, 3);
        let (fit, val) = carve(&m, ValSplit::default(), &NONE);
        assert!(val.is_empty());
        assert_eq!(fit.len(), 6);
    }
}
