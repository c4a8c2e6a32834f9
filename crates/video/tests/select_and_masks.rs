//! Frame selection and endoscope masks on H.264 videos drawn and encoded by the test.

mod common;

use common::*;
use endosfm_video::{
    mask_iou, DecodeOptions, DropReason, EndoscopeMask, FrameSelector, FrameSource,
    FramesCsvWriter, MaskOptions, SelectionOptions,
};
use image::GrayImage;

fn circle_truth(w: u32, h: u32, cx: f64, cy: f64, r: f64) -> GrayImage {
    let mut t = GrayImage::from_pixel(w, h, image::Luma([255]));
    apply_scope_circle(&mut t, cx, cy, r);
    t
}

#[test]
fn blurred_stretch_is_dropped_and_logged() {
    let Some(t) = tools("blurred_stretch_is_dropped_and_logged") else {
        return;
    };
    let d = tempfile::tempdir().unwrap();
    let (w, h, cx, cy, r) = (160u32, 120u32, 80.0, 60.0, 56.0);
    let blurred = 25..35u64;
    let frames: Vec<GrayImage> = (0..60)
        .map(|i| {
            let mut f = textured(w, h, 2 * i, i, 3);
            if blurred.contains(&(i as u64)) {
                f = box_blur(&f, 4);
            }
            apply_scope_circle(&mut f, cx, cy, r);
            f
        })
        .collect();
    let path = d.path().join("scope.mp4");
    encode_gray(&t, &frames, "25", H264, &path);

    let mut src = FrameSource::open_video(&t, &path, &DecodeOptions::default()).unwrap();
    let decoded: Vec<_> = (&mut src).map(|f| f.unwrap()).collect();
    assert_eq!(decoded.len(), 60);
    let mask =
        EndoscopeMask::detect(decoded.iter().map(|f| &f.gray), &MaskOptions::default()).unwrap();
    let mut sel = FrameSelector::new(SelectionOptions::default()).with_mask(mask.mask.clone());
    let csv = d.path().join("frames.csv");
    let mut log = FramesCsvWriter::create(&csv).unwrap();
    for (f, dec) in &sel.decide_all(decoded.clone()) {
        log.write(dec).unwrap();
        if blurred.contains(&f.index) {
            assert_eq!(
                dec.dropped,
                Some(DropReason::Blurred),
                "frame {}: {dec:?}",
                f.index
            );
        } else {
            assert!(dec.kept(), "frame {}: {dec:?}", f.index);
        }
    }
    log.finish().unwrap();
    let text = std::fs::read_to_string(&csv).unwrap();
    let rows: Vec<Vec<&str>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 60);
    for row in &rows {
        let i: u64 = row[0].parse().unwrap();
        let expect = if blurred.contains(&i) {
            "blurred"
        } else {
            "kept"
        };
        assert_eq!(row[3], expect, "{row:?}");
        assert!((row[1].parse::<f64>().unwrap() - i as f64 / 25.0).abs() < 1e-6);
    }

    // A frozen stretch (the same picture repeated) is dropped for too little motion.
    let mut still: Vec<GrayImage> = frames[..10].to_vec();
    still.extend(std::iter::repeat_n(frames[9].clone(), 8));
    let path = d.path().join("still.mp4");
    encode_gray(&t, &still, "25", H264, &path);
    let mut sel = FrameSelector::new(SelectionOptions::default()).with_mask(mask.mask.clone());
    let decoded = FrameSource::open_video(&t, &path, &DecodeOptions::default())
        .unwrap()
        .map(|f| f.unwrap());
    let reasons: Vec<Option<DropReason>> = sel
        .decide_all(decoded)
        .into_iter()
        .map(|(_, d)| d.dropped)
        .collect();
    assert!(reasons[..10].iter().all(Option::is_none), "{reasons:?}");
    assert!(
        reasons[10..]
            .iter()
            .all(|r| *r == Some(DropReason::TooLittleMotion)),
        "{reasons:?}"
    );
}

#[test]
fn scope_circle_mask_matches_the_drawn_circle() {
    let Some(t) = tools("scope_circle_mask_matches_the_drawn_circle") else {
        return;
    };
    let d = tempfile::tempdir().unwrap();
    // A full circle inside the frame, and a wide one clipped at the top and bottom.
    for (k, (w, h, cx, cy, r)) in [
        (200u32, 150u32, 101.5, 74.0, 68.0),
        (240, 160, 118.7, 80.2, 100.0),
    ]
    .into_iter()
    .enumerate()
    {
        let frames: Vec<GrayImage> = (0..20)
            .map(|i| {
                let mut f = textured(w, h, 3 * i, -i, 5 + k as u64);
                apply_scope_circle(&mut f, cx, cy, r);
                f
            })
            .collect();
        let path = d.path().join(format!("scope{k}.mp4"));
        encode_gray(&t, &frames, "25", H264, &path);
        let truth = circle_truth(w, h, cx, cy, r);
        let opts = MaskOptions {
            margin_px: 0,
            ..Default::default()
        };
        let m =
            EndoscopeMask::detect_in_source(&path, &DecodeOptions::default(), &opts, 10).unwrap();
        assert_eq!(m.frames_used, 10);
        let iou = mask_iou(&m.mask, &truth);
        assert!(iou > 0.98, "circle {k}: IoU {iou}");
        let c = m.circle.expect("fitted circle");
        assert!(
            (c.cx - cx).abs() < 1.0 && (c.cy - cy).abs() < 1.0 && (c.r - r).abs() < 1.0,
            "{c:?}"
        );
        assert_eq!(m.overlay_pixels, 0);

        // Resized frames get the resized circle.
        let half = DecodeOptions {
            max_side: Some(w / 2),
            ..Default::default()
        };
        let m2 = EndoscopeMask::detect_in_source(&path, &half, &opts, 10).unwrap();
        let truth2 = circle_truth(w / 2, h / 2, cx / 2.0, cy / 2.0, r / 2.0);
        let iou2 = mask_iou(&m2.mask, &truth2);
        assert!(iou2 > 0.97, "circle {k} at half size: IoU {iou2}");
    }
}

#[test]
fn burnt_in_overlay_is_masked_out() {
    let Some(t) = tools("burnt_in_overlay_is_masked_out") else {
        return;
    };
    let d = tempfile::tempdir().unwrap();
    let (w, h, cx, cy, r) = (200u32, 150u32, 100.0, 75.0, 70.0);
    // A white label with dark "text" inside the image circle, identical in every frame.
    let block = |x: u32, y: u32| (70..110).contains(&x) && (100..112).contains(&y);
    let text = |x: u32, y: u32| {
        (73..107).contains(&x) && (103..109).contains(&y) && (x / 2 + y / 3).is_multiple_of(2)
    };
    let frames: Vec<GrayImage> = (0..24)
        .map(|i| {
            let mut f = textured(w, h, 4 * i, 2 * i, 9);
            for (x, y, p) in f.enumerate_pixels_mut() {
                if block(x, y) {
                    p[0] = if text(x, y) { 30 } else { 235 };
                }
            }
            apply_scope_circle(&mut f, cx, cy, r);
            f
        })
        .collect();
    let path = d.path().join("overlay.mp4");
    encode_gray(&t, &frames, "25", H264, &path);
    let m = EndoscopeMask::detect_in_source(
        &path,
        &DecodeOptions::default(),
        &MaskOptions {
            margin_px: 0,
            ..Default::default()
        },
        24,
    )
    .unwrap();
    assert!(m.overlay_pixels > 0);
    let mut covered = 0;
    let mut total = 0;
    for (x, y, _) in frames[0].enumerate_pixels() {
        if block(x, y) {
            total += 1;
            covered += (m.mask.get_pixel(x, y)[0] == 0) as usize;
        }
    }
    assert_eq!(covered, total, "every overlay pixel is masked");
    // The rest of the circle stays valid: the overlay region is small.
    let truth = circle_truth(w, h, cx, cy, r);
    let iou = mask_iou(&m.mask, &truth);
    assert!(iou > 0.9 && iou < 0.99, "IoU {iou}");
}
