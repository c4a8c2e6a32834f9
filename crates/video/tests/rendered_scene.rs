//! A video rendered from a synthetic colonoscopy scene (the scenes crate): frame count and time
//! stamps, and the detected endoscope mask against the renderer's image circle.

mod common;

use common::*;
use endosfm_video::{mask_iou, DecodeOptions, EndoscopeMask, FrameSource, MaskOptions};
use image::GrayImage;

#[test]
fn rendered_scope_video_mask_matches_the_image_circle() {
    let Some(t) = tools("rendered_scope_video_mask_matches_the_image_circle") else {
        return;
    };
    // The first bundled scene with an image circle (the C3VD-like fisheye scope).
    let spec = endosfm_scenes::BUNDLED
        .iter()
        .map(|b| endosfm_scenes::SceneSpec::load(b.name).unwrap())
        .find(|s| s.camera.mask_radius_px.is_some())
        .expect("a bundled scene with an image circle");
    // A small render keeps the test fast; the circle scales with it.
    let scene = endosfm_scenes::Scene::new(spec, 0.12).unwrap();
    assert!(scene.mask_radius.is_some());
    let mut renderer = endosfm_scenes::Renderer::new(&scene);
    let frames: Vec<GrayImage> = (0..12)
        .map(|k| image::DynamicImage::ImageRgb8(renderer.render(3 * k).image).to_luma8())
        .collect();
    let (w, h) = frames[0].dimensions();
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("scene.mp4");
    let fps = scene.spec.camera.fps;
    encode_gray(&t, &frames, &format!("{fps}"), H264, &path);

    let got: Vec<_> = FrameSource::open(&path, &DecodeOptions::default())
        .unwrap()
        .map(|f| f.unwrap())
        .collect();
    assert_eq!(got.len(), 12);
    for (i, f) in got.iter().enumerate() {
        assert!(
            (f.timestamp_s - i as f64 / fps).abs() < 1e-6,
            "{i}: {}",
            f.timestamp_s
        );
    }
    let truth = GrayImage::from_fn(w, h, |x, y| {
        image::Luma([if scene.in_mask(x as f64 + 0.5, y as f64 + 0.5) {
            255
        } else {
            0
        }])
    });
    let m = EndoscopeMask::detect(
        got.iter().map(|f| &f.gray),
        &MaskOptions {
            margin_px: 0,
            ..Default::default()
        },
    )
    .unwrap();
    let iou = mask_iou(&m.mask, &truth);
    assert!(iou > 0.98, "IoU {iou} ({w}x{h}, circle {:?})", m.circle);
}
