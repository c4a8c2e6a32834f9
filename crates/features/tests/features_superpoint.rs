//! SuperPoint through ONNX Runtime against an independent reference forward pass: a
//! SuperPoint-shaped network with random weights (seeded, generated here; never real weights) is
//! written as ONNX by `superpoint_graph`, run by ONNX Runtime, and compared with a plain Rust
//! convolution / ReLU / max-pool implementation (f64 accumulation) to 1e-4.

mod common;

use endosfm_features::{
    superpoint_graph, superpoint_postprocess, ConvParams, SuperPointConfig, SuperPointExtractor,
    SUPERPOINT_LAYERS,
};
use endosfm_features::{Extractor, GrayFrame, Interpolation, MaskOptions, SessionOptions};
use rand::{Rng, SeedableRng};

fn random_layers(seed: u64) -> Vec<ConvParams> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    SUPERPOINT_LAYERS
        .iter()
        .map(|&(_, o, i, k)| {
            // He-uniform keeps activations O(1) through the ReLU stack.
            let a = (6.0 / (i * k * k) as f32).sqrt();
            ConvParams {
                weight: (0..o * i * k * k)
                    .map(|_| rng.random_range(-a..a))
                    .collect(),
                bias: (0..o).map(|_| rng.random_range(-0.1..0.1)).collect(),
            }
        })
        .collect()
}

/// (channels, h, w) map.
struct Map {
    c: usize,
    h: usize,
    w: usize,
    v: Vec<f32>,
}

fn conv(x: &Map, p: &ConvParams, out_c: usize, k: usize, relu: bool) -> Map {
    let pad = (k / 2) as isize;
    let mut v = vec![0f32; out_c * x.h * x.w];
    for o in 0..out_c {
        for y in 0..x.h {
            for xx in 0..x.w {
                let mut acc = p.bias[o] as f64;
                for i in 0..x.c {
                    for ky in 0..k {
                        let sy = y as isize + ky as isize - pad;
                        if sy < 0 || sy >= x.h as isize {
                            continue;
                        }
                        for kx in 0..k {
                            let sx = xx as isize + kx as isize - pad;
                            if sx < 0 || sx >= x.w as isize {
                                continue;
                            }
                            let wgt = p.weight[((o * x.c + i) * k + ky) * k + kx] as f64;
                            acc += wgt * x.v[(i * x.h + sy as usize) * x.w + sx as usize] as f64;
                        }
                    }
                }
                let r = acc as f32;
                v[(o * x.h + y) * x.w + xx] = if relu { r.max(0.0) } else { r };
            }
        }
    }
    Map {
        c: out_c,
        h: x.h,
        w: x.w,
        v,
    }
}

fn pool(x: &Map) -> Map {
    let (h, w) = (x.h / 2, x.w / 2);
    let mut v = vec![0f32; x.c * h * w];
    for c in 0..x.c {
        for y in 0..h {
            for xx in 0..w {
                let at = |dy: usize, dx: usize| x.v[(c * x.h + 2 * y + dy) * x.w + 2 * xx + dx];
                v[(c * h + y) * w + xx] = at(0, 0).max(at(0, 1)).max(at(1, 0)).max(at(1, 1));
            }
        }
    }
    Map { c: x.c, h, w, v }
}

/// The reference forward pass: (semi, desc).
fn reference(layers: &[ConvParams], img: &[f32], w: usize, h: usize) -> (Map, Map) {
    let l = |n: &str| {
        let i = SUPERPOINT_LAYERS.iter().position(|s| s.0 == n).unwrap();
        (&layers[i], SUPERPOINT_LAYERS[i].1, SUPERPOINT_LAYERS[i].3)
    };
    let c = |x: &Map, n: &str, relu: bool| {
        let (p, o, k) = l(n);
        conv(x, p, o, k, relu)
    };
    let mut x = Map {
        c: 1,
        h,
        w,
        v: img.to_vec(),
    };
    x = c(&x, "conv1a", true);
    x = pool(&c(&x, "conv1b", true));
    x = c(&x, "conv2a", true);
    x = pool(&c(&x, "conv2b", true));
    x = c(&x, "conv3a", true);
    x = pool(&c(&x, "conv3b", true));
    x = c(&x, "conv4a", true);
    x = c(&x, "conv4b", true);
    let semi = c(&c(&x, "convPa", true), "convPb", false);
    let desc = c(&c(&x, "convDa", true), "convDb", false);
    (semi, desc)
}

fn test_frame(w: usize, h: usize) -> Vec<u8> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    (0..w * h).map(|_| rng.random_range(0..=255u8)).collect()
}

#[test]
fn onnx_runtime_matches_reference_forward_pass() {
    if !common::runtime_available("superpoint reference") {
        return;
    }
    let layers = random_layers(42);
    let bytes =
        superpoint_graph(&layers, "endosfm test", &[("endosfm.arch", "superpoint")]).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sp.onnx");
    std::fs::write(&path, &bytes).unwrap();
    // 44x36 is not a multiple of 8: the extractor pads to 48x40.
    let (w, h) = (44usize, 36usize);
    let pixels = test_frame(w, h);
    let frame = GrayFrame::new(w, h, &pixels).unwrap();
    let mut ex = SuperPointExtractor::open(
        &path,
        SuperPointConfig::default(),
        &SessionOptions {
            intra_threads: 2,
            ort_lib: None,
            ..Default::default()
        },
    )
    .unwrap();
    let (pw, ph, semi, desc) = ex.run_raw(&frame).unwrap();
    assert_eq!((pw, ph), (48, 40));
    // The same padded input, built independently: edge replication.
    let img: Vec<f32> = (0..ph)
        .flat_map(|y| (0..pw).map(move |x| (y.min(h - 1), x.min(w - 1))))
        .map(|(y, x)| pixels[y * w + x] as f32 / 255.0)
        .collect();
    let (rs, rd) = reference(&layers, &img, pw, ph);
    assert_eq!((rs.c, rs.h, rs.w), (65, 5, 6));
    assert_eq!((rd.c, rd.h, rd.w), (256, 5, 6));
    let maxdiff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    };
    let scale = |a: &[f32]| a.iter().map(|x| x.abs()).fold(0f32, f32::max);
    let (ds, dd) = (maxdiff(&semi, &rs.v), maxdiff(&desc, &rd.v));
    eprintln!(
        "semi max {} diff {ds:e}; desc max {} diff {dd:e}",
        scale(&rs.v),
        scale(&rd.v)
    );
    assert!(
        scale(&rs.v) > 0.1 && scale(&rd.v) > 0.1,
        "degenerate random network"
    );
    assert!(
        ds < 1e-4 && dd < 1e-4,
        "ONNX Runtime differs from the reference: semi {ds}, desc {dd}"
    );

    // The extractor's features are the post-processing of those outputs.
    let cfg = SuperPointConfig {
        threshold: 0.0,
        border: 2,
        ..Default::default()
    };
    let mut ex2 =
        SuperPointExtractor::open(&path, cfg.clone(), &SessionOptions::default()).unwrap();
    let f = ex2.extract(&frame, &MaskOptions::default()).unwrap();
    let mut rdv = rd.v.clone();
    let expect = superpoint_postprocess(
        pw,
        ph,
        &rs.v,
        &mut rdv,
        256,
        &frame,
        &MaskOptions::default(),
        &cfg,
    );
    assert!(!f.is_empty());
    assert_eq!(f.len(), expect.len());
    assert_eq!(f.descriptor_dim, 256);
    for (a, b) in f.keypoints.iter().zip(&expect.keypoints) {
        assert_eq!((a.x, a.y), (b.x, b.y));
        assert!((a.score - b.score).abs() < 1e-5);
    }
    assert!(maxdiff(&f.descriptors, &expect.descriptors) < 1e-4);
    // Border and frame limits hold.
    assert!(f
        .keypoints
        .iter()
        .all(|k| k.x >= 2.0 && k.y >= 2.0 && k.x < (w - 2) as f32 && k.y < (h - 2) as f32));
}

#[test]
fn defaults_bilinear_option_and_masks() {
    if !common::runtime_available("superpoint options") {
        return;
    }
    let bytes = superpoint_graph(&random_layers(3), "endosfm test", &[]).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sp.onnx");
    std::fs::write(&path, &bytes).unwrap();
    assert_eq!(
        endosfm_features::resolve_model(path.to_str().unwrap(), None)
            .unwrap()
            .architecture,
        endosfm_features::Architecture::SuperPoint
    );
    let d = SuperPointConfig::default();
    assert_eq!(
        (d.threshold, d.nms_radius, d.max_keypoints, d.border),
        (0.015, 1, 10_000, 4)
    );
    let (w, h) = (64usize, 48usize);
    let pixels = test_frame(w, h);
    let frame = GrayFrame::new(w, h, &pixels).unwrap();
    let low = SuperPointConfig {
        threshold: 0.0,
        ..Default::default()
    };
    let mut bic =
        SuperPointExtractor::open(&path, low.clone(), &SessionOptions::default()).unwrap();
    let mut bil = SuperPointExtractor::open(
        &path,
        SuperPointConfig {
            interpolation: Interpolation::Bilinear,
            ..low
        },
        &SessionOptions::default(),
    )
    .unwrap();
    let a = bic.extract(&frame, &MaskOptions::default()).unwrap();
    let b = bil.extract(&frame, &MaskOptions::default()).unwrap();
    assert_eq!(a.keypoints, b.keypoints);
    assert_ne!(a.descriptors, b.descriptors);
    // Specular pixels (> 0.7) dropped when asked; the count is reported otherwise.
    let spec = bic
        .extract(
            &frame,
            &MaskOptions {
                valid: None,
                max_gray: Some(0.7),
            },
        )
        .unwrap();
    assert!(a.specular_keypoints > 0);
    assert_eq!(spec.len(), a.len() - a.specular_keypoints);
    assert!(spec
        .keypoints
        .iter()
        .all(|k| pixels[k.y as usize * w + k.x as usize] as f32 / 255.0 <= 0.7));
}
