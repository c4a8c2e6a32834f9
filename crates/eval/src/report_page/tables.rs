//! The HTML tables and figures: stage times, run and segment tables from summary.json, the
//! reference tables and per-frame error figures.

use super::*;

pub(super) fn figure_html(id: &str, fig: &figures::Canvas) -> String {
    format!(
        "<figure><img id=\"{id}\" alt=\"figure\" width=\"{}\" height=\"{}\" src=\"data:image/png;base64,{}\"></figure>\n",
        fig.image.width(),
        fig.image.height(),
        base64(&fig.png())
    )
}

/// Seconds per stage from summary.json (as `reconstruct` writes it), as a bar chart.
pub(super) fn stage_figure(s: &serde_json::Value) -> Option<figures::Canvas> {
    let stages = s.get("stages")?.as_object()?;
    let (names, secs): (Vec<String>, Vec<f64>) = stages
        .iter()
        .filter_map(|(k, v)| Some((k.strip_suffix("_s")?.to_string(), v.as_f64()?)))
        .unzip();
    if names.is_empty() {
        return None;
    }
    Some(figures::bar_chart(
        "seconds per stage",
        "s",
        &names,
        &[("endosfm".into(), figures::PALETTE[2], secs)],
        640,
        320,
    ))
}

/// Per reference and aligned segment: the alignment and the errors.
pub(super) fn reference_tables(refs: &[RefData]) -> String {
    let mut h = String::from(
        "<table id=\"reference-table\"><thead><tr><th>reference</th><th>segment</th><th>reference segment</th><th>shared frames</th><th>alignment inliers</th><th>scale</th><th>ATE RMSE</th><th>ATE / path</th><th>RTE</th><th>ROT (deg)</th><th>rotation error median (deg)</th></tr></thead><tbody>\n",
    );
    for r in refs {
        if r.segments.is_empty() {
            let _ = writeln!(
                h,
                "<tr><td>{}</td><td colspan=\"10\">no segment shares two frames with it</td></tr>",
                escape(&r.label)
            );
        }
        for s in &r.segments {
            let e = &s.errors;
            let _ = writeln!(
                h,
                "<tr><td><span class=\"sw\" style=\"background:{}\"></span>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.4}</td><td>{:.4}</td><td>{:.2} %</td><td>{:.4}</td><td>{:.3}</td><td>{}</td></tr>",
                r.color,
                escape(&r.label),
                escape(&r.segment_labels[s.segment]),
                escape(&s.reference_segment),
                e.frames,
                e.alignment_inliers,
                e.alignment_scale,
                e.ate_rmse,
                100.0 * e.ate_fraction_of_path,
                e.rte_mean,
                e.rot_mean_deg,
                endosfm_geometry::stats::median(&e.rotation_errors_deg)
                    .map_or("–".into(), |m| format!("{m:.3}")),
            );
        }
    }
    h.push_str("</tbody></table>\n");
    h
}

/// The figures of one reference: trajectories, errors per frame, rotation-error CDF.
pub(super) fn reference_figures(r: &RefData) -> Vec<figures::Canvas> {
    if r.segments.is_empty() {
        return Vec::new();
    }
    let color = |s: &RefSegment| figures::PALETTE[1 + s.segment % (figures::PALETTE.len() - 1)];
    let name = |s: &RefSegment| format!("segment {}", r.segment_labels[s.segment]);
    let mut traj = Vec::new();
    for s in &r.segments {
        traj.push(Trajectory3 {
            label: if traj.is_empty() {
                r.label.clone()
            } else {
                String::new()
            },
            color: r.figure_color,
            points: s.reference_centres.clone(),
        });
    }
    for s in &r.segments {
        traj.push(Trajectory3 {
            label: name(s),
            color: color(s),
            points: s.ours_aligned.clone(),
        });
    }
    let per_frame = |what: &dyn Fn(&TrajectoryErrors) -> &Vec<f64>| -> Vec<Series> {
        r.segments
            .iter()
            .map(|s| Series {
                label: name(s),
                color: color(s),
                style: Style::LineDots,
                points: s
                    .frames_x
                    .iter()
                    .copied()
                    .zip(what(&s.errors).iter().copied())
                    .collect(),
            })
            .collect()
    };
    let cdfs: Vec<Series> = r
        .segments
        .iter()
        .map(|s| Series {
            label: name(s),
            color: color(s),
            style: Style::Line,
            points: figures::cdf(&s.errors.rotation_errors_deg),
        })
        .collect();
    vec![
        figures::trajectory_views(
            &format!(
                "camera centres against {} (Sim3-aligned per segment)",
                r.label
            ),
            &traj,
            1100,
            440,
        ),
        figures::plot(
            &format!("position error per frame against {}", r.label),
            "frame",
            &format!("position error ({} units)", r.label),
            &per_frame(&|e| &e.position_errors),
            640,
            340,
        ),
        figures::plot(
            &format!("rotation error per frame against {}", r.label),
            "frame",
            "rotation error (deg)",
            &per_frame(&|e| &e.rotation_errors_deg),
            640,
            340,
        ),
        figures::plot(
            &format!("rotation error CDF against {}", r.label),
            "rotation error (deg)",
            "fraction of frames",
            &cdfs,
            640,
            340,
        ),
    ]
}

pub(super) fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

pub(super) fn fmt_num(v: Option<&serde_json::Value>, decimals: usize) -> String {
    match v.and_then(serde_json::Value::as_f64) {
        Some(x) => format!("{x:.decimals$}"),
        None => "–".to_string(),
    }
}

/// The stage and mapper tables from summary.json (as `reconstruct` and `map` write it).
pub(super) fn summary_tables(s: &serde_json::Value, decoded: Option<usize>) -> String {
    let mut h = String::new();
    let counts = FrameCounts::of(s);
    stage_table(&mut h, s, decoded, &counts);
    run_table(&mut h, s, decoded, &counts);
    segment_table(&mut h, s);
    h
}

/// The frame counts of summary.json.
pub(super) struct FrameCounts {
    /// Database images.
    pub(super) kept: Option<u64>,
    /// Registered by the mapper.
    pub(super) mapped: Option<u64>,
    /// Localised afterwards.
    pub(super) localised: Option<u64>,
    /// Mapped and localised.
    pub(super) registered: Option<u64>,
}

impl FrameCounts {
    pub(super) fn of(s: &serde_json::Value) -> Self {
        // After `localise` (reconstruct's last stage) the models hold the mapper's images and the
        // localised ones; the mapper's own counts are those of the images it was given.
        let localise = s.get("localise");
        let count = |v: Option<&serde_json::Value>, k: &str| {
            v.and_then(|v| v.get(k)).and_then(serde_json::Value::as_u64)
        };
        let localised = count(localise, "num_localised")
            .map(|n| n + count(localise, "num_localised_earlier").unwrap_or(0));
        let kept = count(localise, "num_images").or(count(Some(s), "num_images"));
        let mapped = count(Some(s), "num_registered_images");
        let registered = match (mapped, localised) {
            (Some(m), Some(l)) => Some(m + l),
            (m, _) => m,
        };
        FrameCounts {
            kept,
            mapped,
            localised,
            registered,
        }
    }
}

/// The stage table: time, share and throughput per stage.
pub(super) fn stage_table(
    h: &mut String,
    s: &serde_json::Value,
    decoded: Option<usize>,
    counts: &FrameCounts,
) {
    let (kept, mapped, localised) = (counts.kept, counts.mapped, counts.localised);
    let stages = s.get("stages").and_then(serde_json::Value::as_object);
    h.push_str("<table id=\"stage-table\"><thead><tr><th>stage</th><th>time (s)</th><th>share</th><th>throughput</th></tr></thead><tbody>\n");
    match stages {
        Some(st) => {
            let total: f64 = st.values().filter_map(serde_json::Value::as_f64).sum();
            for (stage, what, count) in [
                ("extract", "decoded frames", decoded.map(|d| d as u64)),
                ("match", "kept frames", kept),
                ("refine", "kept frames", kept),
                ("map", "mapped frames", mapped),
                ("localise", "localised frames", localised),
            ] {
                let Some(t) = st.get(&format!("{stage}_s")).and_then(|v| v.as_f64()) else {
                    continue;
                };
                let thr = match count {
                    Some(n) if t > 0.0 => format!("{:.1} {what}/s", n as f64 / t),
                    _ => "–".into(),
                };
                let _ = writeln!(
                    h,
                    "<tr><td>{stage}</td><td>{t:.2}</td><td>{:.0} %</td><td>{thr}</td></tr>",
                    if total > 0.0 { 100.0 * t / total } else { 0.0 }
                );
            }
            let _ = writeln!(
                h,
                "<tr class=\"total\"><td>total</td><td>{total:.2}</td><td></td><td></td></tr>"
            );
        }
        None => h.push_str(
            "<tr><td colspan=\"4\">no stage times (summary.json of a `map` run, not of `reconstruct`)</td></tr>\n",
        ),
    }
    h.push_str("</tbody></table>\n");
}

/// The run table: frame counts, pairs, the mapper's statistics.
pub(super) fn run_table(
    h: &mut String,
    s: &serde_json::Value,
    decoded: Option<usize>,
    counts: &FrameCounts,
) {
    let (kept, mapped, localised, registered) = (
        counts.kept,
        counts.mapped,
        counts.localised,
        counts.registered,
    );
    // Totals.
    h.push_str("<table id=\"run-table\"><tbody>\n");
    let mut row = |k: &str, v: String| {
        let _ = writeln!(h, "<tr><th>{}</th><td>{}</td></tr>", escape(k), escape(&v));
    };
    if let Some(d) = decoded {
        row("decoded frames (frames.csv)", d.to_string());
    }
    if let Some(k) = kept {
        row("kept frames (database images)", k.to_string());
    }
    if let Some(r) = registered {
        let pct = kept
            .filter(|&k| k > 0)
            .map(|k| format!(" ({:.1} % of kept)", 100.0 * r as f64 / k as f64))
            .unwrap_or_default();
        row("registered frames", format!("{r}{pct}"));
    }
    if let (Some(m), Some(l)) = (mapped, localised) {
        row(
            "of them mapped / localised",
            format!("{m} / {l} (localised frames are posed against the model, their observations added to its tracks)"),
        );
    }
    if let Some(p) = s
        .get("num_verified_pairs")
        .and_then(serde_json::Value::as_u64)
    {
        row("verified pairs", p.to_string());
    }
    if let Some(r) = s.get("empty_reason").and_then(serde_json::Value::as_str) {
        row("no model because", r.to_string());
    }
    if let Some(st) = s.get("stats").and_then(serde_json::Value::as_object) {
        let n = |k: &str| st.get(k).and_then(serde_json::Value::as_u64).unwrap_or(0);
        row(
            "bundle adjustments",
            format!(
                "{} local ({} iterations), {} global ({} iterations)",
                n("num_local_ba"),
                n("num_local_ba_iterations"),
                n("num_global_ba"),
                n("num_global_ba_iterations")
            ),
        );
        row(
            "registration failures / dropped / merged segments",
            format!(
                "{} / {} / {}",
                n("num_registration_failures"),
                n("num_dropped_segments"),
                n("num_merged_segments")
            ),
        );
        let t = |k: &str| fmt_num(st.get(k), 2);
        row(
            "mapper time (s)",
            format!(
                "total {}: load {}, init {}, register {}, triangulate {}, local BA {}, global BA {}, filter {}, merge {}",
                t("time_total_s"),
                t("time_load_s"),
                t("time_init_s"),
                t("time_register_s"),
                t("time_triangulate_s"),
                t("time_local_ba_s"),
                t("time_global_ba_s"),
                t("time_filter_s"),
                t("time_merge_s")
            ),
        );
    }
    h.push_str("</tbody></table>\n");
}

/// The segment table, as the mapper left them (localised frames are counted in the run table).
pub(super) fn segment_table(h: &mut String, s: &serde_json::Value) {
    // Segments, as the mapper left them (localised frames are counted above).
    h.push_str("<table id=\"segment-table\"><thead><tr><th>segment</th><th>mapped frames</th><th>first .. last</th><th>points</th><th>observations</th><th>mean track length</th><th>mean reprojection error (px)</th></tr></thead><tbody>\n");
    let segs = s
        .get("segments")
        .and_then(serde_json::Value::as_array)
        .cloned()
        .unwrap_or_default();
    if segs.is_empty() {
        h.push_str("<tr><td colspan=\"7\">no segment</td></tr>\n");
    }
    for (k, g) in segs.iter().enumerate() {
        let get = |key: &str| g.get(key);
        let idx = get("index").and_then(|v| v.as_u64()).unwrap_or(k as u64) as usize;
        let _ = writeln!(
            h,
            "<tr><td><span class=\"sw\" style=\"background:{}\"></span>{idx}</td><td>{}</td><td>{} .. {}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            PALETTE[idx % PALETTE.len()],
            fmt_num(get("num_images"), 0),
            escape(get("first_image").and_then(|v| v.as_str()).unwrap_or("")),
            escape(get("last_image").and_then(|v| v.as_str()).unwrap_or("")),
            fmt_num(get("num_points"), 0),
            fmt_num(get("num_observations"), 0),
            fmt_num(get("mean_track_length"), 2),
            fmt_num(get("mean_reprojection_error"), 3),
        );
    }
    h.push_str("</tbody></table>\n");
}
