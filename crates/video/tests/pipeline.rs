//! One ingestion pass end to end, as the crate docs show it: decode, mask from the first frames,
//! selection with frames.csv, specularity weights and --save-masks output.

mod common;

use common::*;
use endosfm_video::*;
use image::GrayImage;

#[test]
fn one_pass_writes_frames_csv_and_masks() {
    let Some(t) = tools("one_pass_writes_frames_csv_and_masks") else {
        return;
    };
    let d = tempfile::tempdir().unwrap();
    let (w, h, cx, cy, r) = (240u32, 180u32, 120.0, 90.0, 84.0);
    let frames: Vec<GrayImage> = (0..40)
        .map(|i| {
            // Shifts by multiples of 4 keep the 4-px texture cells aligned with the 2x downscale,
            // so all sharp frames are equally sharp after resizing.
            let mut f = textured(w, h, 4 * i, 0, 11);
            // Tissue at most 161 (below the 0.7 threshold); only the highlight is specular.
            for p in f.pixels_mut() {
                p[0] = (p[0] as u32 * 3 / 4) as u8;
            }
            if (20..26).contains(&i) {
                f = box_blur(&f, 4);
            }
            // A saturated highlight that moves.
            let (hx, hy) = (100 + 2 * i as u32, 80u32);
            for y in hy..hy + 6 {
                for x in hx..hx + 6 {
                    f.put_pixel(x, y, image::Luma([255]));
                }
            }
            apply_scope_circle(&mut f, cx, cy, r);
            f
        })
        .collect();
    let path = d.path().join("clip.mp4");
    encode_gray(&t, &frames, "25", H264, &path);

    let decode = DecodeOptions {
        max_side: Some(120),
        ..Default::default()
    };
    let mut src = FrameSource::open(&path, &decode).unwrap();
    assert_eq!((src.geometry().width, src.geometry().height), (120, 90));
    let camera = VideoCamera::resolve(&CameraSpec::Guess, src.geometry()).unwrap();
    assert_eq!((camera.camera.width, camera.camera.height), (120, 90));
    assert_eq!(
        camera.camera.params,
        vec![1.2 * 240.0 / 2.0, 60.0, 45.0, 0.0]
    );
    let (mask, first) = EndoscopeMask::detect_from_first(
        &mut src,
        10,
        &MaskOptions {
            margin_px: 0,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(first.len(), 10);
    let truth = {
        let mut t = GrayImage::from_pixel(120, 90, image::Luma([255]));
        apply_scope_circle(&mut t, cx / 2.0, cy / 2.0, r / 2.0);
        t
    };
    assert!(mask_iou(&mask.mask, &truth) > 0.97);
    let out = d.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    let mut selector = FrameSelector::new(SelectionOptions::default()).with_mask(mask.mask.clone());
    let mut log = FramesCsvWriter::create(&out.join("frames.csv")).unwrap();
    let masks = MaskWriter::new(&out.join("masks")).unwrap();
    masks.write_endoscope(&mask).unwrap();
    let mut kept = Vec::new();
    let frames = first
        .into_iter()
        .map(Ok)
        .chain(&mut src)
        .map(|f| f.unwrap());
    for (frame, decision) in selector.decide_all(frames) {
        log.write(&decision).unwrap();
        if !decision.kept() {
            continue;
        }
        let weights = specularity_weight(&frame.gray);
        // The highlight (at half size 3x3 px at (50 + i, 40), 5x5 after dilation) gets
        // (sum of the 5 central taps of the 9-tap sigma-4 Gaussian)^2 = 0.40 at its centre;
        // tissue far from it gets none.
        let i = frame.index as u32;
        let centre = weights.get_pixel(51 + i, 41)[0];
        assert!((centre - 0.40).abs() < 0.03, "frame {i}: {centre}");
        assert_eq!(weights.get_pixel(60, 75)[0], 0.0, "frame {i}");
        masks
            .write_frame(
                &frame.image_name(),
                &mask,
                &specular_pixels(&frame.gray),
                &weights,
            )
            .unwrap();
        kept.push(frame.index);
    }
    log.finish().unwrap();
    assert!(!src.report().truncated);
    let expected: Vec<u64> = (0..40).filter(|i| !(20..26).contains(i)).collect();
    let csv = std::fs::read_to_string(out.join("frames.csv")).unwrap();
    assert_eq!(kept, expected, "{csv}");
    assert_eq!(csv.lines().count(), 41);
    assert!(out.join("masks/endoscope_mask.png").is_file());
    for i in &kept {
        let name = format!("frame_{i:06}.png.png");
        assert!(out.join("masks/specular").join(&name).is_file());
        let colmap = image::open(out.join("masks/colmap").join(&name))
            .unwrap()
            .to_luma8();
        assert_eq!(
            colmap.get_pixel(51 + *i as u32, 41)[0],
            0,
            "highlight excluded"
        );
        assert_eq!(colmap.get_pixel(0, 0)[0], 0, "border excluded");
        assert_eq!(colmap.get_pixel(60, 75)[0], 255, "tissue kept");
    }
}
