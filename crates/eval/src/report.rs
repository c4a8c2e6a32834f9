//! Human-readable tables for comparisons and ground-truth evaluations (JSON comes from serde).

use std::fmt::Write;

use crate::compare::Comparison;
use crate::ground_truth::{GroundTruthReport, ROTATION_PERCENTILES};

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".to_string(), |x| format!("{x:.digits$}"))
}

/// A text report of `endosfm compare`.
pub fn comparison_table(c: &Comparison, name_a: &str, name_b: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "images registered: {name_a} {}, {name_b} {}, both {}",
        c.images_registered_a, c.images_registered_b, c.images_registered_both
    );
    let _ = writeln!(
        s,
        "\n{:<6} {:<8} {:>8} {:>9} {:>10} {:>9} {:>10}  first .. last",
        "side", "model", "images", "points", "obs", "track", "reproj px"
    );
    for (side, models) in [(name_a, &c.a_models), (name_b, &c.b_models)] {
        for m in models {
            let _ = writeln!(
                s,
                "{:<6} {:<8} {:>8} {:>9} {:>10} {:>9.2} {:>10.3}  {} .. {}",
                truncate(side, 6),
                m.label,
                m.registered_images,
                m.points3d,
                m.observations,
                m.mean_track_length,
                m.mean_reprojection_error_px,
                m.first_image.as_deref().unwrap_or("-"),
                m.last_image.as_deref().unwrap_or("-"),
            );
        }
    }
    let _ = writeln!(
        s,
        "\n{name_a} segment aligned to {name_b} segment (Sim3; distances in {name_b}'s units, clouds in units of its trajectory length)"
    );
    let _ = writeln!(
        s,
        "{:<5} {:<5} {:>7} {:>11} {:>9} {:>10} {:>10} {:>10} {:>11} {:>9} {:>9}",
        "A",
        "B",
        "shared",
        "ATE rmse",
        "ATE %path",
        "rot p50 °",
        "RPE rot °",
        "RPE dir °",
        "scale",
        "A→B",
        "B→A"
    );
    for seg in &c.segments {
        let t = seg.trajectory.as_ref();
        let _ = writeln!(
            s,
            "{:<5} {:<5} {:>7} {:>11} {:>9} {:>10} {:>10} {:>10} {:>11} {:>9} {:>9}",
            seg.a,
            seg.b,
            seg.shared_images,
            opt(t.map(|t| t.ate_rmse), 5),
            opt(t.map(|t| 100.0 * t.ate_fraction_of_path), 3),
            opt(
                t.and_then(|t| endosfm_geometry::stats::median(&t.rotation_errors_deg)),
                3
            ),
            opt(t.map(|t| t.rot_mean_deg), 3),
            opt(seg.relative_translation_angle_deg_median, 2),
            opt(t.map(|t| t.alignment_scale), 5),
            opt(seg.cloud_a_to_b_median, 4),
            opt(seg.cloud_b_to_a_median, 4),
        );
    }
    s
}

/// A text report of `endosfm eval gt`.
pub fn ground_truth_table(r: &GroundTruthReport) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "registered {}/{} frames ({:.1}%), largest segment {} ({:.1}%), {} segment(s)",
        r.registered_frames,
        r.ground_truth_frames,
        100.0 * r.registered_fraction,
        r.largest_segment_frames,
        100.0 * r.largest_segment_fraction,
        r.segments.len()
    );
    let pct: Vec<String> = ROTATION_PERCENTILES
        .iter()
        .map(|q| format!("p{q:.0}"))
        .collect();
    let _ = writeln!(
        s,
        "\n{:<7} {:>7} {:>10} {:>10} {:>9} {:>10} {:>9}  rot err ° {}  first .. last",
        "segment",
        "frames",
        "path",
        "ATE rmse",
        "ATE %",
        "RTE",
        "ROT °",
        pct.join("/")
    );
    for seg in &r.segments {
        let t = seg.trajectory.as_ref();
        let p: Vec<String> = seg
            .rotation_error_percentiles_deg
            .iter()
            .map(|v| format!("{v:.3}"))
            .collect();
        let _ = writeln!(
            s,
            "{:<7} {:>7} {:>10} {:>10} {:>9} {:>10} {:>9}  {}  {} .. {}",
            seg.label,
            seg.frames,
            opt(t.map(|t| t.reference_path_length), 4),
            opt(t.map(|t| t.ate_rmse), 5),
            opt(t.map(|t| 100.0 * t.ate_fraction_of_path), 3),
            opt(t.map(|t| t.rte_mean), 5),
            opt(t.map(|t| t.rot_mean_deg), 3),
            if p.is_empty() {
                "-".to_string()
            } else {
                p.join("/")
            },
            seg.first_image.as_deref().unwrap_or("-"),
            seg.last_image.as_deref().unwrap_or("-"),
        );
    }
    if r.segments.iter().any(|seg| seg.surface.is_some()) {
        let _ = writeln!(
            s,
            "\nsurface error: each point's distance to the true wall along its first observation's ray, at that frame's time\n{:<7} {:>8} {:>11} {:>10} {:>10} {:>14}",
            "segment", "points", "unmeasured", "median", "p90", "median % depth"
        );
        for seg in &r.segments {
            if let Some(e) = &seg.surface {
                let _ = writeln!(
                    s,
                    "{:<7} {:>8} {:>11} {:>10.4} {:>10.4} {:>14.3}",
                    seg.label,
                    e.points,
                    e.unmeasured,
                    e.median,
                    e.p90,
                    100.0 * e.median_relative
                );
            }
        }
    }
    s
}

fn truncate(s: &str, n: usize) -> String {
    s.chars().take(n).collect()
}
