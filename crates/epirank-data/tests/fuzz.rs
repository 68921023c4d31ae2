//! Hostile input (issue #15): the manifest JSONL reader, PLY (ASCII and
//! binary), SOP list files, gzip-compressed CO3Dv2 annotations and images
//! get arbitrary bytes and structure-aware mutations of valid files. Each
//! must return an error that names the file — never panic — and no header
//! may size an allocation: a PLY claiming 10¹² vertices, a gzip bomb and an
//! image header claiming 10⁵ × 10⁵ pixels are refused with bounded memory.
//!
//! In CI each target runs a few hundred cases (seconds); the long run is
//! `cargo test --release -p epirank-data --test fuzz -- --ignored`
//! (`EPIRANK_FUZZ_CASES`, default 20,000 per target).

#[path = "../../fuzz_support.rs"]
mod fuzz_support;

use std::io::Write;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

use epirank_data::co3d::{read_jgz_limited, FrameAnnotation, SequenceAnnotation};
use epirank_data::manifest::Manifest;
use epirank_data::ply::read_ply_points;
use epirank_data::sop::parse_sop_list;
use proptest::prelude::*;

const MANIFEST: &str = r#"{"path":"ball/ball_031/images/frame000001.jpg","instance":"ball/ball_031","category":"ball","split":"test","mask":"ball/ball_031/masks/frame000001.png","camera":{"height":224,"k":[[211.1,0.0,96.6],[0.0,213.6,125.0],[0.0,0.0,1.0]],"r":[[1.0,0.0,0.0],[0.0,1.0,0.0],[0.0,0.0,1.0]],"t":[0.58,0.66,1.77],"width":224}}
{"path":"ball/ball_031/images/frame000006.jpg","instance":"ball/ball_031","category":"ball","split":"test"}
"#;

const SOP: &str = "image_id class_id super_class_id path\n1 1 1 bicycle_final/111085122871_0.JPG\n2 1 1 bicycle_final/111085122871_1.JPG\n3 2 1 bicycle_final/111265328556_0.JPG\n";

const PLY_ASCII: &str = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 0.5 2\n-1 3 4\n";

fn ply_binary() -> Vec<u8> {
    epirank_data::ply::encode_ply(&[[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]], &[[1, 2, 3], [4, 5, 6]])
}

fn frame_annotations() -> Vec<u8> {
    synth_file("frame_annotations.jgz")
}

fn sequence_annotations() -> Vec<u8> {
    synth_file("sequence_annotations.jgz")
}

/// `name` of the synthetic generator's one category.
fn synth_file(name: &str) -> Vec<u8> {
    // A valid file is whatever the synthetic generator writes.
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("co3d");
    let params = epirank_data::synth::SynthParams {
        categories: 1,
        instances_per_category: 1,
        frames: 2,
        width: 32,
        height: 32,
        ..Default::default()
    };
    epirank_data::synth::generate(&params, &root, &epirank_data::synth::NoProgress).unwrap();
    let cat = std::fs::read_dir(&root)
        .unwrap()
        .filter_map(|e| e.ok())
        .find(|e| e.path().join(name).is_file())
        .unwrap()
        .path();
    std::fs::read(cat.join(name)).unwrap()
}

/// One edit of a valid file.
#[derive(Debug, Clone)]
enum Edit {
    Flip(usize, u8),
    Delete(usize, usize),
    Insert(usize, Vec<u8>),
    Truncate(usize),
    /// Replace a run of digits with a huge number.
    Huge(usize),
}

fn edits() -> impl Strategy<Value = Vec<Edit>> {
    let edit = prop_oneof![
        (any::<usize>(), any::<u8>()).prop_map(|(i, b)| Edit::Flip(i, b)),
        (any::<usize>(), 1usize..16).prop_map(|(i, n)| Edit::Delete(i, n)),
        (any::<usize>(), prop::collection::vec(any::<u8>(), 1..8))
            .prop_map(|(i, v)| Edit::Insert(i, v)),
        any::<usize>().prop_map(Edit::Truncate),
        any::<usize>().prop_map(Edit::Huge),
        (
            any::<usize>(),
            prop::sample::select(vec![b'{', b'}', b'"', b'\n', b' ', b'-', b'.', b'e', 0u8])
        )
            .prop_map(|(i, b)| Edit::Flip(i, b)),
    ];
    prop::collection::vec(edit, 1..6)
}

fn apply(valid: &[u8], edits: &[Edit]) -> Vec<u8> {
    let mut b = valid.to_vec();
    for e in edits {
        let at = |i: usize, len: usize| if len == 0 { 0 } else { i % (len + 1) };
        match e {
            Edit::Flip(i, v) if !b.is_empty() => {
                let n = b.len();
                b[i % n] = *v;
            }
            Edit::Flip(..) => {}
            Edit::Delete(i, n) => {
                let s = at(*i, b.len()).min(b.len());
                let e = (s + n).min(b.len());
                b.drain(s..e);
            }
            Edit::Insert(i, v) => {
                let s = at(*i, b.len());
                b.splice(s..s, v.iter().copied());
            }
            Edit::Truncate(i) => {
                let s = at(*i, b.len());
                b.truncate(s);
            }
            Edit::Huge(i) => {
                let digits: Vec<usize> = (0..b.len()).filter(|&j| b[j].is_ascii_digit()).collect();
                if let Some(&j) = digits.get(i % digits.len().max(1)) {
                    let mut e = j;
                    while e < b.len() && b[e].is_ascii_digit() {
                        e += 1;
                    }
                    b.splice(j..e, b"999999999999999999".iter().copied());
                }
            }
        }
    }
    b
}

/// Writes `bytes` to `name` in a fresh folder and runs `read` on it: it
/// must not panic, and an error must name the file.
fn survives<T, E: std::fmt::Display>(
    name: &str,
    bytes: &[u8],
    read: impl FnOnce(&Path) -> Result<T, E>,
) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join(name);
    std::fs::write(&p, bytes).unwrap();
    match catch_unwind(AssertUnwindSafe(|| read(&p))) {
        Err(_) => panic!(
            "{name} panicked on {} bytes: {:?}",
            bytes.len(),
            String::from_utf8_lossy(bytes)
        ),
        Ok(Err(e)) => assert!(
            e.to_string().contains(name),
            "{name}: the error does not name the file: {e}"
        ),
        Ok(Ok(_)) => {}
    }
}

fn manifest(p: &Path) -> Result<Manifest, epirank_data::manifest::ManifestError> {
    Manifest::read(p, Some(Path::new("/data")))
}

fn sop(p: &Path) -> epirank_data::error::Result<usize> {
    parse_sop_list(p, "train").map(|r| r.len())
}

fn jgz(p: &Path) -> epirank_data::error::Result<usize> {
    read_jgz_limited::<Vec<FrameAnnotation>>(p, 1 << 24).map(|v| v.len())
}

fn sequence_jgz(p: &Path) -> epirank_data::error::Result<usize> {
    read_jgz_limited::<Vec<SequenceAnnotation>>(p, 1 << 24).map(|v| v.len())
}

fn image(p: &Path) -> Result<u32, epirank_data::pipeline::PipelineError> {
    epirank_data::pipeline::decode_rgb(p).map(|(img, _)| img.width())
}

fn png(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn jpeg(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

/// Per target: arbitrary bytes, and edits of the valid file `$valid`
/// (made once per test binary).
macro_rules! fuzz_targets {
    ($($name:ident: $file:expr, $valid:expr, $read:expr;)*) => {$(
        mod $name {
            use super::*;

            fn valid() -> &'static [u8] {
                static V: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
                V.get_or_init($valid)
            }

            proptest! {
                #![proptest_config(fuzz_support::config(false, 256))]
                #[test]
                fn short(bytes in prop::collection::vec(any::<u8>(), 0..512), e in edits()) {
                    survives($file, &bytes, $read);
                    survives($file, &apply(valid(), &e), $read);
                }
            }

            proptest! {
                #![proptest_config(fuzz_support::config(true, 256))]
                #[test]
                #[ignore = "the long fuzz run: cargo test --release -p epirank-data --test fuzz -- --ignored"]
                fn long(bytes in prop::collection::vec(any::<u8>(), 0..4096), e in edits()) {
                    survives($file, &bytes, $read);
                    survives($file, &apply(valid(), &e), $read);
                }
            }
        }
    )*};
}

fuzz_targets! {
    manifest_jsonl: "train.jsonl", || MANIFEST.as_bytes().to_vec(), manifest;
    sop_list: "Ebay_train.txt", || SOP.as_bytes().to_vec(), sop;
    ply_ascii: "pointcloud.ply", || PLY_ASCII.as_bytes().to_vec(), read_ply_points;
    ply_binary_le: "pointcloud.ply", ply_binary, read_ply_points;
    frame_annotations_jgz: "frame_annotations.jgz", frame_annotations, jgz;
    sequence_annotations_jgz: "sequence_annotations.jgz", sequence_annotations, sequence_jgz;
    png_image: "frame000001.png", || png(9, 7), image;
    jpeg_image: "frame000001.jpg", || jpeg(9, 7), image;
}

#[test]
fn a_ply_header_claiming_a_trillion_vertices_is_refused_without_allocating() {
    for body in [&b"ascii 1.0"[..], &b"binary_little_endian 1.0"[..]] {
        let mut b = b"ply\nformat ".to_vec();
        b.extend_from_slice(body);
        b.extend_from_slice(b"\nelement vertex 1000000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("pointcloud.ply");
        std::fs::write(&p, &b).unwrap();
        // Were the count trusted, this would reserve 24 TB and abort.
        let e = read_ply_points(&p).unwrap_err().to_string();
        assert!(
            e.contains("pointcloud.ply") && e.contains("truncated"),
            "{e}"
        );
    }
    // A count whose byte size overflows usize.
    let b = b"ply\nformat binary_little_endian 1.0\nelement vertex 18446744073709551615\nproperty double x\nproperty double y\nproperty double z\nend_header\n";
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("pointcloud.ply");
    std::fs::write(&p, b).unwrap();
    assert!(read_ply_points(&p)
        .unwrap_err()
        .to_string()
        .contains("truncated"));
}

#[test]
fn a_gzip_bomb_is_refused_at_the_limit() {
    // 64 MiB of spaces compress to ~64 KiB; the reader stops at its limit
    // instead of inflating all of it.
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    let chunk = vec![b' '; 1 << 20];
    for _ in 0..64 {
        enc.write_all(&chunk).unwrap();
    }
    let bomb = enc.finish().unwrap();
    assert!(bomb.len() < 1 << 20);
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("frame_annotations.jgz");
    std::fs::write(&p, &bomb).unwrap();
    let e = read_jgz_limited::<Vec<FrameAnnotation>>(&p, 1 << 24)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("frame_annotations.jgz") && e.contains("limit"),
        "{e}"
    );
}

#[test]
fn an_image_header_claiming_ten_billion_pixels_is_refused() {
    // A PNG whose IHDR says 100000 × 100000 (CRC fixed up), with no data.
    let mut b = png(1, 1);
    b[16..20].copy_from_slice(&100_000u32.to_be_bytes());
    b[20..24].copy_from_slice(&100_000u32.to_be_bytes());
    let crc = crc32(&b[12..29]);
    b[29..33].copy_from_slice(&crc.to_be_bytes());
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("huge.png");
    std::fs::write(&p, &b).unwrap();
    let e = epirank_data::pipeline::decode_rgb(&p)
        .unwrap_err()
        .to_string();
    assert!(e.contains("huge.png"), "{e}");
}

/// CRC-32 (IEEE), for the PNG chunk above.
fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}
