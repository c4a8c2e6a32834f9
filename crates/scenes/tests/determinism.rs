//! A small scene renders to the same bytes on every run and for any thread count, and its
//! realism statistics are in range.

mod common;

use endosfm_scenes::{render_scene, RenderOptions};

fn render_in(threads: usize, dir: &std::path::Path, scale: f64) -> endosfm_scenes::RenderSummary {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let opts = RenderOptions {
        out: dir.to_path_buf(),
        frames: Some(4),
        scale,
        video: false,
        mesh: true,
    };
    pool.install(|| render_scene(common::tiny("OPENCV_FISHEYE"), &opts, &|_| {}))
        .unwrap()
}

fn files(dir: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for sub in [
        "images",
        "depth",
        "specular",
        "gt",
        "sparse/0",
        "sparse/0_text",
    ] {
        let mut names: Vec<_> = std::fs::read_dir(dir.join(sub))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        names.sort();
        for p in names {
            out.push((
                p.strip_prefix(dir).unwrap().display().to_string(),
                std::fs::read(&p).unwrap(),
            ));
        }
    }
    out.push((
        "mesh.ply".into(),
        std::fs::read(dir.join("mesh.ply")).unwrap(),
    ));
    out
}

#[test]
fn same_seed_same_bytes_any_thread_count() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    render_in(1, a.path(), 1.0);
    render_in(2, b.path(), 1.0);
    let (fa, fb) = (files(a.path()), files(b.path()));
    assert_eq!(fa.len(), fb.len());
    assert!(fa.len() >= 4 * 3 + 5);
    for ((na, ba), (nb, bb)) in fa.iter().zip(&fb) {
        assert_eq!(na, nb);
        assert!(ba == bb, "{na} differs between runs");
    }
}

#[test]
fn different_seed_different_images() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let mut spec = common::tiny("PINHOLE");
    let opts = |d: &std::path::Path| RenderOptions {
        out: d.to_path_buf(),
        frames: Some(1),
        scale: 1.0,
        video: false,
        mesh: false,
    };
    render_scene(spec.clone(), &opts(a.path()), &|_| {}).unwrap();
    spec.seed += 1;
    render_scene(spec, &opts(b.path()), &|_| {}).unwrap();
    let ia = std::fs::read(a.path().join("images/frame_000000.png")).unwrap();
    let ib = std::fs::read(b.path().join("images/frame_000000.png")).unwrap();
    assert_ne!(ia, ib);
}

#[test]
fn realism_statistics_are_in_range() {
    let dir = tempfile::tempdir().unwrap();
    let s = render_in(2, dir.path(), 2.0).stats;
    assert!(
        s.saturated_fraction < 0.1,
        "saturated {}",
        s.saturated_fraction
    );
    assert!(
        s.textured_frame_fraction > 0.99,
        "textured {}",
        s.textured_frame_fraction
    );
    // Image motion measured on the rendered frames matches the ground-truth motion.
    assert!(s.gt_flow_px > 0.2, "gt flow {}", s.gt_flow_px);
    assert!(
        (s.measured_flow_px - s.gt_flow_px).abs() < 0.35 * s.gt_flow_px + 0.2,
        "flow {} vs {}",
        s.measured_flow_px,
        s.gt_flow_px
    );
    assert!(
        (s.actual_speed_mm_per_frame - s.intended_speed_mm_per_frame).abs()
            < 0.5 * s.intended_speed_mm_per_frame
    );
}
