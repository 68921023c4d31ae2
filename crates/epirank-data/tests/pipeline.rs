//! The image pipeline: geometry of the pixel operations agrees with the
//! transforms handed to `epirank-geometry`, masking, EXIF, loading errors.

use std::path::Path;

use epirank_data::pipeline::*;
use image::{GrayImage, Luma, Rgb, RgbImage};
use nalgebra::Point2;
use rand::SeedableRng;

/// A blob centroid must land within this of where the transform maps it;
/// a half-pixel convention error would move it by ≥ 0.1 px at these scales
/// (measured agreement: ~0.01 px).
const CENTROID_TOL: f64 = 0.05;

/// An image with one Gaussian blob at (x, y).
fn blob(w: u32, h: u32, x: f64, y: f64) -> RgbImage {
    RgbImage::from_fn(w, h, |i, j| {
        let d2 = (i as f64 - x).powi(2) + (j as f64 - y).powi(2);
        let v = (255.0 * (-d2 / (2.0 * 4.0 * 4.0)).exp()).round() as u8;
        Rgb([v, v, v])
    })
}

fn centroid(img: &RgbImage) -> Point2<f64> {
    let (mut sx, mut sy, mut s) = (0.0, 0.0, 0.0);
    for (x, y, p) in img.enumerate_pixels() {
        let v = p.0[0] as f64;
        sx += v * x as f64;
        sy += v * y as f64;
        s += v;
    }
    Point2::new(sx / s, sy / s)
}

#[test]
fn pixels_move_where_the_transform_says() {
    let (w, h) = (300, 220);
    let (bx, by) = (170.3, 101.7);
    let img = blob(w, h, bx, by);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut checked = 0;
    let mut worst = 0.0f64;
    for _ in 0..40 {
        let plan = train_plan(&mut rng, w, h, 112);
        let t = plan.transform().unwrap();
        let expect = t.apply(&Point2::new(bx, by));
        // Only where the blob is well inside the crop.
        if !(12.0..100.0).contains(&expect.x) || !(12.0..100.0).contains(&expect.y) {
            continue;
        }
        let out = plan.apply(&img).unwrap();
        assert_eq!(out.dimensions(), (112, 112));
        let got = centroid(&out);
        worst = worst.max((got - expect).norm());
        assert!(
            (got - expect).norm() < CENTROID_TOL,
            "{plan:?}: blob at {got} but the transform says {expect}"
        );
        checked += 1;
    }
    eprintln!("worst centroid error {worst:.4} px over {checked} plans");
    assert!(checked > 10, "only {checked} plans checked");
    // Test-time plan of a non-square image: shorter side to 224, centre crop.
    let plan = test_plan(w, h, 224);
    assert_eq!(plan.ops[0], Op::Resize { w: 305, h: 224 });
    let out = plan.apply(&img).unwrap();
    assert_eq!(out.dimensions(), (224, 224));
    let expect = plan.transform().unwrap().apply(&Point2::new(bx, by));
    assert!((centroid(&out) - expect).norm() < CENTROID_TOL);
}

#[test]
fn masking_and_normalisation() {
    let mut img = RgbImage::from_pixel(4, 2, Rgb([255, 0, 0]));
    let mask = GrayImage::from_fn(4, 2, |x, _| Luma([if x < 2 { 255 } else { 0 }]));
    mask_background(&mut img, &mask, Path::new("m.png"), IMAGENET.mean_colour()).unwrap();
    let chw = to_chw_normalised(&img, &IMAGENET);
    assert_eq!(chw.len(), 3 * 8);
    // Kept pixel: red → (1 − 0.485)/0.229 in channel 0.
    assert!((chw[0] - (1.0 - 0.485) / 0.229).abs() < 1e-6);
    // Masked pixels are the mean colour: ≈ 0 after normalisation (8-bit rounding).
    for c in 0..3 {
        assert!(
            chw[c * 8 + 3].abs() < 0.01,
            "channel {c}: {}",
            chw[c * 8 + 3]
        );
    }
    let small = GrayImage::new(3, 2);
    let e = mask_background(&mut img, &small, Path::new("m.png"), [0, 0, 0])
        .unwrap_err()
        .to_string();
    assert!(e.contains("m.png: mask is 3×2 but the image is 4×2"), "{e}");
}

/// A JPEG with an EXIF APP1 segment holding only Orientation = `o`.
fn jpeg_with_orientation(img: &RgbImage, o: u16) -> Vec<u8> {
    let mut jpg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, 95)
        .encode_image(img)
        .unwrap();
    let mut tiff = b"II*\0\x08\0\0\0".to_vec(); // little-endian TIFF, IFD at 8
    tiff.extend_from_slice(&1u16.to_le_bytes()); // one entry
    tiff.extend_from_slice(&0x0112u16.to_le_bytes()); // Orientation
    tiff.extend_from_slice(&3u16.to_le_bytes()); // SHORT
    tiff.extend_from_slice(&1u32.to_le_bytes()); // count
    tiff.extend_from_slice(&(o as u32).to_le_bytes()); // value (padded)
    tiff.extend_from_slice(&0u32.to_le_bytes()); // no next IFD
    let mut app1 = b"Exif\0\0".to_vec();
    app1.extend_from_slice(&tiff);
    let mut out = jpg[..2].to_vec(); // SOI
    out.extend_from_slice(&[0xFF, 0xE1]);
    out.extend_from_slice(&((app1.len() + 2) as u16).to_be_bytes());
    out.extend_from_slice(&app1);
    out.extend_from_slice(&jpg[2..]);
    out
}

#[test]
fn exif_orientation_is_honoured() {
    let dir = tempfile::tempdir().unwrap();
    let img = RgbImage::from_fn(40, 20, |x, _| {
        if x < 10 {
            Rgb([250, 250, 250])
        } else {
            Rgb([0, 0, 0])
        }
    });
    let p = dir.path().join("rot.jpg");
    std::fs::write(&p, jpeg_with_orientation(&img, 6)).unwrap();
    assert_eq!(exif_orientation(&p), 6);
    let (up, o) = decode_rgb(&p).unwrap();
    assert_eq!(o, 6);
    assert_eq!(up.dimensions(), (20, 40), "orientation 6 rotates by 90°");
    // Rotated 90° clockwise: the bright left band is now at the top.
    assert!(up.get_pixel(10, 2).0[0] > 200 && up.get_pixel(10, 35).0[0] < 50);
    // With a camera, an EXIF rotation is refused.
    let job = LoadJob {
        image: p.clone(),
        mask: None,
        has_camera: true,
        augment_seed: None,
    };
    assert!(load_sample(&job, 16, &IMAGENET)
        .unwrap_err()
        .to_string()
        .contains("EXIF orientation 6"));
}

#[test]
fn loader_orders_batches_and_reports_bad_files() {
    let dir = tempfile::tempdir().unwrap();
    let mut jobs = Vec::new();
    for i in 0..7 {
        let p = dir.path().join(format!("{i}.png"));
        RgbImage::from_pixel(30 + i, 20, Rgb([i as u8 * 30, 0, 0]))
            .save(&p)
            .unwrap();
        jobs.push(LoadJob {
            image: p,
            mask: None,
            has_camera: false,
            augment_seed: None,
        });
    }
    std::fs::write(dir.path().join("3.png"), b"not a png").unwrap();
    // Fail: the error names the file.
    let mut it = Loader::start(jobs.clone(), 16, IMAGENET, 3, 2, OnError::Fail);
    assert_eq!(it.next().unwrap().unwrap().indices, vec![0, 1, 2]);
    let e = it.next().unwrap().unwrap_err().to_string();
    assert!(e.contains("3.png: cannot read image"), "{e}");
    assert!(it.next().is_none(), "the stream ends at the error");
    // Skip: counted, in order.
    let batches: Vec<Batch> = Loader::start(jobs, 16, IMAGENET, 3, 1, OnError::Skip)
        .map(Result::unwrap)
        .collect();
    let idx: Vec<usize> = batches.iter().flat_map(|b| b.indices.clone()).collect();
    assert_eq!(idx, vec![0, 1, 2, 4, 5, 6]);
    let skipped: Vec<usize> = batches
        .iter()
        .flat_map(|b| b.skipped.iter().map(|s| s.0))
        .collect();
    assert_eq!(skipped, vec![3]);
    assert_eq!(batches[0].samples[0].pixels.len(), 3 * 16 * 16);
    // Missing file.
    let job = LoadJob {
        image: dir.path().join("nope.jpg"),
        mask: None,
        has_camera: false,
        augment_seed: None,
    };
    assert!(load_sample(&job, 16, &IMAGENET)
        .unwrap_err()
        .to_string()
        .contains("nope.jpg"));
}
