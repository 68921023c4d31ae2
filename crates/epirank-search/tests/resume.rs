//! A killed `index` run resumes to exactly the index an uninterrupted run
//! makes: same records, same descriptors, whatever the killed run left
//! half-written after its last committed segment.

use std::path::Path;

use epirank_search::{build_index, Index, IndexConfig, Source};
use rand::{Rng, SeedableRng};

fn noise_images(dir: &Path, n: usize) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    for i in 0..n {
        let sub = dir.join(format!("inst{}", i % 3));
        std::fs::create_dir_all(&sub).unwrap();
        let img = image::RgbImage::from_fn(40, 30, |_, _| image::Rgb(rng.gen::<[u8; 3]>()));
        img.save(sub.join(format!("im{i:02}.png"))).unwrap();
    }
}

fn cfg(src: &Path, out: &Path) -> IndexConfig {
    let mut c = IndexConfig::new(
        Source::Images(src.to_path_buf()),
        "pretrained".into(),
        out.to_path_buf(),
        tch::Device::Cpu,
    );
    c.chunk = 3;
    c.batch = 2;
    c
}

#[test]
fn killed_index_resumes_to_the_same_index() {
    let d = tempfile::tempdir().unwrap();
    let src = d.path().join("imgs");
    noise_images(&src, 8);
    let (a, b) = (d.path().join("a"), d.path().join("b"));
    let full = build_index(&cfg(&src, &a)).unwrap();
    assert_eq!((full.added, full.total), (8, 8));

    let mut stop = cfg(&src, &b);
    stop.stop_after_segments = Some(1);
    let r = build_index(&stop).unwrap();
    assert!(r.stopped);
    assert_eq!(r.total, 3);
    // What a kill during the next segment's write leaves: files that
    // index.json does not list.
    std::fs::write(b.join("seg-000001.safetensors"), b"half").unwrap();
    std::fs::write(b.join("seg-000001.jsonl"), b"{\"pa").unwrap();
    assert_eq!(Index::open(&b).unwrap().len(), 3);
    let r = build_index(&cfg(&src, &b)).unwrap();
    assert_eq!((r.added, r.already, r.total), (5, 3, 8));

    let (ia, ib) = (Index::open(&a).unwrap(), Index::open(&b).unwrap());
    assert_eq!(ia.records, ib.records);
    assert_eq!(ia.global(), ib.global());
    assert_eq!(ia.info, ib.info);
    assert!(
        ia.local.is_none(),
        "the pretrained backbone has no local head"
    );
    // Records in path order, instance = parent folder.
    assert_eq!(ia.records[0].path, "inst0/im00.png");
    assert_eq!(ia.records[0].instance, "inst0");
}
