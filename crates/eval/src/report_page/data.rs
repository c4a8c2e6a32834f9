//! The page's data: the points' subsets, each segment's display frame and camera path, the
//! timeline's rows and the references aligned onto the segments; as the JSON the page reads.

use super::*;

/// splitmix64: the deterministic hash behind the display subset.
pub(super) fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

pub(super) fn r3(x: f64) -> f64 {
    if x.is_finite() {
        let r = (x * 1000.0).round() / 1000.0;
        if r == 0.0 {
            0.0
        } else {
            r
        }
    } else {
        0.0
    }
}

/// One camera of a segment's path, in display coordinates.
pub(super) struct PathCamera {
    pub(super) center: Vector3<f64>,
    /// Image corners at the frustum's depth (top-left, top-right, bottom-right, bottom-left).
    pub(super) corners: [Vector3<f64>; 4],
    pub(super) frame: Option<u64>,
    pub(super) name: String,
}

pub(super) struct SegmentData {
    pub(super) label: String,
    pub(super) color: &'static str,
    pub(super) num_points: usize,
    pub(super) cameras: Vec<PathCamera>,
}

/// Points in display coordinates, as the script reads them.
#[derive(Default)]
pub(super) struct PointsBlock {
    pub(super) xyz: Vec<f64>,
    pub(super) rgb: Vec<u32>,
    pub(super) seg: Vec<usize>,
    pub(super) track: Vec<usize>,
    pub(super) err: Vec<f64>,
    pub(super) ids: Vec<u64>,
}

impl PointsBlock {
    pub(super) fn of(
        segments: &[Segment],
        display: &[DisplayFrame],
        which: &[(usize, u64)],
    ) -> PointsBlock {
        let mut b = PointsBlock {
            xyz: Vec::with_capacity(which.len() * 3),
            ..Default::default()
        };
        for &(k, id) in which {
            let p = &segments[k].model.points3d()[&id];
            let v = display[k].apply(&p.xyz);
            b.xyz.extend([r3(v.x), r3(v.y), r3(v.z)]);
            let [r, g, bl] = p.color;
            b.rgb
                .push((u32::from(r) << 16) | (u32::from(g) << 8) | u32::from(bl));
            b.seg.push(k);
            b.track.push(p.track.len());
            b.err.push(r3(p.error));
            b.ids.push(id);
        }
        b
    }

    pub(super) fn len(&self) -> usize {
        self.ids.len()
    }

    pub(super) fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "xyz": self.xyz,
            "rgb": self.rgb,
            "seg": self.seg,
            "track": self.track,
            "err": self.err,
            "id": self.ids,
        })
    }
}

/// One of our segments aligned onto a reference.
pub(super) struct RefSegment {
    /// Our segment (index) and the reference segment's label.
    pub(super) segment: usize,
    pub(super) reference_segment: String,
    /// Decoded frame index (else position) of each shared frame, in frame order.
    pub(super) frames_x: Vec<f64>,
    pub(super) errors: TrajectoryErrors,
    /// Our camera centres under the alignment (reference frame) and the reference's.
    pub(super) ours_aligned: Vec<Vector3<f64>>,
    pub(super) reference_centres: Vec<Vector3<f64>>,
}

/// A reference as the page draws it.
pub(super) struct RefData {
    pub(super) label: String,
    pub(super) color: &'static str,
    pub(super) figure_color: figures::Color,
    /// Per aligned segment: the reference's centres in that segment's display frame.
    pub(super) paths: Vec<(usize, Vec<Vector3<f64>>)>,
    pub(super) segments: Vec<RefSegment>,
    pub(super) segment_labels: Vec<String>,
}

/// Reference colours on the page (dark background) and in the figures (white background).
pub(super) const REF_COLORS: [(&str, figures::Color); 3] = [
    ("#f4f4f4", figures::PALETTE[0]),
    ("#ff4fd8", [200, 30, 170]),
    ("#7dffb0", [20, 150, 80]),
];

/// Everything the script draws.
pub(super) struct PageData {
    pub(super) total_points: usize,
    pub(super) shown_points: usize,
    pub(super) points: PointsBlock,
    /// Embedded beyond the display budget, parsed on demand.
    pub(super) more: PointsBlock,
    pub(super) segments: Vec<SegmentData>,
    pub(super) frames: Vec<FrameRow>,
    pub(super) frame_segment: Vec<i64>,
    /// (decoded frame index, base64 JPEG), by frame index.
    pub(super) thumbs: Vec<(u64, String)>,
    pub(super) references: Vec<RefData>,
}

/// A segment's display frame: display = rotation * (x - center) / scale + offset.
pub(super) struct DisplayFrame {
    pub(super) center: Vector3<f64>,
    pub(super) scale: f64,
    pub(super) rotation: Matrix3<f64>,
    pub(super) offset: Vector3<f64>,
}

impl DisplayFrame {
    pub(super) fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * (x - self.center) / self.scale + self.offset
    }

    /// Centred on the points' median, unit radius at their 90th percentile distance, the camera
    /// path's main direction along +x and the cameras' mean up (-y in COLMAP's camera frame)
    /// along +y.
    pub(super) fn of(
        model: &Reconstruction,
        path: &[(Vector3<f64>, Matrix3<f64>)],
    ) -> DisplayFrame {
        let mut pts: Vec<Vector3<f64>> = model.points3d().values().map(|p| p.xyz).collect();
        pts.extend(path.iter().map(|(c, _)| *c));
        if pts.is_empty() {
            return DisplayFrame {
                center: Vector3::zeros(),
                scale: 1.0,
                rotation: Matrix3::identity(),
                offset: Vector3::zeros(),
            };
        }
        let median = |k: usize| {
            let mut v: Vec<f64> = pts.iter().map(|p| p[k]).collect();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let center = Vector3::new(median(0), median(1), median(2));
        let mut d: Vec<f64> = pts.iter().map(|p| (p - center).norm()).collect();
        d.sort_by(f64::total_cmp);
        let scale = d[(d.len() * 9 / 10).min(d.len() - 1)];
        let scale = if scale.is_finite() && scale > 0.0 {
            scale
        } else {
            1.0
        };
        // Main direction of the camera path (first to last camera; the points' when too short).
        let mut along = match (path.first(), path.last()) {
            (Some(a), Some(b)) if (b.0 - a.0).norm() > 1e-9 * scale => b.0 - a.0,
            _ => Vector3::x(),
        };
        along.normalize_mut();
        // World up: minus the mean of the cameras' y axes in world coordinates (rows of R).
        let mut up = path
            .iter()
            .fold(Vector3::zeros(), |acc, (_, r)| acc - r.row(1).transpose());
        up -= along * along.dot(&up);
        if up.norm() < 1e-9 {
            up = if along.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::y()
            };
            up -= along * along.dot(&up);
        }
        up.normalize_mut();
        let side = along.cross(&up);
        let rotation = Matrix3::from_rows(&[along.transpose(), up.transpose(), side.transpose()]);
        DisplayFrame {
            center,
            scale,
            rotation,
            offset: Vector3::zeros(),
        }
    }
}

impl PageData {
    pub(super) fn collect(
        segments: &[Segment],
        frames: Option<&[FrameRow]>,
        frame_of_name: &HashMap<String, u64>,
        options: &PageOptions,
    ) -> PageData {
        let frame_of = |name: &str| {
            frame_of_name
                .get(name)
                .copied()
                .or_else(|| index_in_name(name))
        };
        let (total_points, all, more) = point_subsets(segments, options);
        let mut data = PageData {
            total_points,
            shown_points: all.len(),
            points: PointsBlock::default(),
            more: PointsBlock::default(),
            segments: Vec::new(),
            frames: frames.map(<[FrameRow]>::to_vec).unwrap_or_default(),
            frame_segment: Vec::new(),
            thumbs: thumbnails(&options.thumbnails),
            references: Vec::new(),
        };
        let mut registered: BTreeMap<u64, usize> = BTreeMap::new();
        let mut display = Vec::new();
        let mut x_next = 0.0;
        for (k, s) in segments.iter().enumerate() {
            let (segment, frame) = segment_display(k, s, &frame_of, &mut x_next, &mut registered);
            data.segments.push(segment);
            display.push(frame);
        }
        data.points = PointsBlock::of(segments, &display, &all);
        data.more = PointsBlock::of(segments, &display, &more);
        data.frame_segment = frame_segments(&data.frames, &registered, segments.len());
        for (r, reference) in options.references.iter().enumerate() {
            data.references.push(reference_data(
                r, reference, segments, &display, &frame_of, options,
            ));
        }
        data
    }

    pub(super) fn more_points_json(&self) -> serde_json::Value {
        self.more.to_json()
    }

    pub(super) fn to_json(&self, run: &Path) -> serde_json::Value {
        use serde_json::json;
        let segments: Vec<serde_json::Value> = self
            .segments
            .iter()
            .map(|s| {
                let flat = |v: &Vector3<f64>| [r3(v.x), r3(v.y), r3(v.z)];
                let centers: Vec<f64> = s.cameras.iter().flat_map(|c| flat(&c.center)).collect();
                let corners: Vec<f64> = s
                    .cameras
                    .iter()
                    .flat_map(|c| c.corners.iter().flat_map(flat).collect::<Vec<_>>())
                    .collect();
                let frames: Vec<i64> = s
                    .cameras
                    .iter()
                    .map(|c| c.frame.map_or(-1, |f| f as i64))
                    .collect();
                let names: Vec<&str> = s.cameras.iter().map(|c| c.name.as_str()).collect();
                json!({
                    "label": s.label,
                    "color": s.color,
                    "num_points": s.num_points,
                    "centers": centers,
                    "corners": corners,
                    "frames": frames,
                    "names": names,
                })
            })
            .collect();
        let reasons: Vec<&str> = {
            let mut r: Vec<&str> = self.frames.iter().map(|f| f.reason.as_str()).collect();
            r.sort_unstable();
            r.dedup();
            r
        };
        let reason_code: HashMap<&str, usize> =
            reasons.iter().enumerate().map(|(i, r)| (*r, i)).collect();
        let statuses: Vec<&str> = {
            let mut r: Vec<&str> = self
                .frames
                .iter()
                .filter_map(|f| f.status.as_deref())
                .collect();
            r.sort_unstable();
            r.dedup();
            r
        };
        let status_code: HashMap<&str, usize> =
            statuses.iter().enumerate().map(|(i, r)| (*r, i)).collect();
        let rd = |x: f64| r3(x);
        json!({
            "run": run.display().to_string(),
            "total_points": self.total_points,
            "shown_points": self.shown_points,
            "more_points": self.more.len(),
            "points": self.points.to_json(),
            "segments": segments,
            "thumbs": {
                "frame": self.thumbs.iter().map(|t| t.0).collect::<Vec<_>>(),
                "jpeg": self.thumbs.iter().map(|t| t.1.as_str()).collect::<Vec<_>>(),
            },
            "references": self.references.iter().map(|r| json!({
                "label": r.label,
                "color": r.color,
                "paths": r.paths.iter().map(|(k, p)| json!({
                    "segment": k,
                    "xyz": p.iter().flat_map(|v| [r3(v.x), r3(v.y), r3(v.z)]).collect::<Vec<_>>(),
                })).collect::<Vec<_>>(),
            })).collect::<Vec<_>>(),
            "timeline": {
                "reasons": reasons,
                "index": self.frames.iter().map(|f| f.index).collect::<Vec<_>>(),
                "t": self.frames.iter().map(|f| rd(f.timestamp_s)).collect::<Vec<_>>(),
                "reason": self.frames.iter().map(|f| reason_code[f.reason.as_str()]).collect::<Vec<_>>(),
                "segment": self.frame_segment,
                "sharpness": self.frames.iter().map(|f| rd(f.sharpness)).collect::<Vec<_>>(),
                "threshold": self.frames.iter().map(|f| rd(f.sharpness_threshold)).collect::<Vec<_>>(),
                "mean": self.frames.iter().map(|f| rd(f.mean)).collect::<Vec<_>>(),
                "saturated": self.frames.iter().map(|f| rd(f.saturated_fraction)).collect::<Vec<_>>(),
                "motion": self.frames.iter().map(|f| f.motion.map(rd)).collect::<Vec<_>>(),
                "statuses": statuses,
                "status": self.frames.iter().map(|f| f.status.as_deref().map_or(-1, |s| status_code[s] as i64)).collect::<Vec<_>>(),
                "inliers": self.frames.iter().map(|f| f.inliers.map(rd)).collect::<Vec<_>>(),
                "reproj": self.frames.iter().map(|f| f.reproj_error_px.map(rd)).collect::<Vec<_>>(),
            },
        })
    }
}

/// A point of the page: (segment, point id).
type PointId = (usize, u64);

/// The points to embed, as (segment, point id) in that order: the display subset (the
/// `max_points` smallest hashes of (segment, point id)) and the rest of the `max_embedded_points`
/// smallest, loaded on demand; with the number of points in all.
pub(super) fn point_subsets(
    segments: &[Segment],
    options: &PageOptions,
) -> (usize, Vec<PointId>, Vec<PointId>) {
    let mut all: Vec<(u64, usize, u64)> = Vec::new();
    for (k, s) in segments.iter().enumerate() {
        for &id in s.model.points3d().keys() {
            all.push((splitmix64(((k as u64) << 48) ^ id), k, id));
        }
    }
    let total_points = all.len();
    let embedded = options.max_embedded_points.max(options.max_points);
    if all.len() > embedded {
        all.select_nth_unstable(embedded);
        all.truncate(embedded);
    }
    // The display subset: the smallest hashes; the rest of the embedded ones on demand.
    let mut more: Vec<(u64, usize, u64)> = if all.len() > options.max_points {
        all.select_nth_unstable(options.max_points);
        all.split_off(options.max_points)
    } else {
        Vec::new()
    };
    all.sort_by_key(|&(_, k, id)| (k, id));
    more.sort_by_key(|&(_, k, id)| (k, id));
    let ids = |v: &[(u64, usize, u64)]| v.iter().map(|&(_, k, id)| (k, id)).collect::<Vec<_>>();
    (total_points, ids(&all), ids(&more))
}

/// Segment `k`'s camera path and display frame, placed at `x_next` (advanced past it); its
/// registered frames go into `registered` (decoded frame index -> segment).
pub(super) fn segment_display(
    k: usize,
    s: &Segment,
    frame_of: &dyn Fn(&str) -> Option<u64>,
    x_next: &mut f64,
    registered: &mut BTreeMap<u64, usize>,
) -> (SegmentData, DisplayFrame) {
    // The camera path in frame order (by decoded frame index, else by name).
    let mut cams: Vec<(&str, Option<u64>, Vector3<f64>, Matrix3<f64>, u32)> = s
        .model
        .images()
        .values()
        .filter_map(|im| {
            let pose = im.cam_from_world.as_ref()?;
            let r = pose.rotation.to_rotation_matrix().into_inner();
            Some((
                im.name.as_str(),
                frame_of(&im.name),
                pose.center(),
                r,
                im.camera_id,
            ))
        })
        .collect();
    cams.sort_by(|a, b| (a.1, a.0).cmp(&(b.1, b.0)));
    let path: Vec<(Vector3<f64>, Matrix3<f64>)> = cams.iter().map(|c| (c.2, c.3)).collect();
    let mut frame = DisplayFrame::of(&s.model, &path);
    // Side by side along x: this segment's left edge 0.5 after the previous one's right.
    let xs = s
        .model
        .points3d()
        .values()
        .map(|p| p.xyz)
        .chain(path.iter().map(|c| c.0))
        .map(|p| (frame.rotation * (p - frame.center) / frame.scale).x);
    let (lo, hi) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
        (lo.min(x), hi.max(x))
    });
    let (lo, hi) = if lo.is_finite() {
        (lo.max(-3.0), hi.min(3.0))
    } else {
        (-1.0, 1.0)
    };
    frame.offset = Vector3::new(*x_next - lo, 0.0, 0.0);
    *x_next += hi - lo + 0.5;

    let frustum_depth = 0.06 * frame.scale;
    let cameras = cams
        .iter()
        .map(|&(name, index, c, r, camera_id)| {
            if let Some(i) = index {
                registered.insert(i, k);
            }
            let corners = frustum_corners(&s.model, camera_id);
            let world = |xy: Vector2<f64>| {
                let p_cam = Vector3::new(xy.x, xy.y, 1.0) * frustum_depth;
                frame.apply(&(r.transpose() * p_cam + c))
            };
            PathCamera {
                center: frame.apply(&c),
                corners: corners.map(world),
                frame: index,
                name: name.to_string(),
            }
        })
        .collect();
    let segment = SegmentData {
        label: s.label.clone(),
        color: PALETTE[k % PALETTE.len()],
        num_points: s.model.points3d().len(),
        cameras,
    };
    (segment, frame)
}

/// Per row of frames.csv: the segment that registered it, -1 kept but unregistered, -2 dropped.
pub(super) fn frame_segments(
    frames: &[FrameRow],
    registered: &BTreeMap<u64, usize>,
    num_segments: usize,
) -> Vec<i64> {
    let nseg = num_segments as i64;
    frames
        .iter()
        .map(|f| {
            if f.reason != "kept" {
                return -2;
            }
            if let Some(&k) = registered.get(&f.index) {
                return k as i64;
            }
            // The mapper's own record, when frames.csv has it and no model says otherwise.
            match (f.status.as_deref(), f.segment) {
                (Some("keyframe" | "localised"), Some(g)) if (0..nseg).contains(&g) => g,
                _ => -1,
            }
        })
        .collect()
}

/// Reference `r` aligned onto every segment it aligns to, its paths in their display frames.
pub(super) fn reference_data(
    r: usize,
    reference: &Reference,
    segments: &[Segment],
    display: &[DisplayFrame],
    frame_of: &dyn Fn(&str) -> Option<u64>,
    options: &PageOptions,
) -> RefData {
    let (color, figure_color) = REF_COLORS[r % REF_COLORS.len()];
    let mut rd = RefData {
        label: reference.label.clone(),
        color,
        figure_color,
        paths: Vec::new(),
        segments: Vec::new(),
        segment_labels: segments.iter().map(|s| s.label.clone()).collect(),
    };
    for (k, s) in segments.iter().enumerate() {
        let Some(aligned) = align_segment(&s.model, reference, frame_of, &options.align) else {
            continue;
        };
        let inv = aligned.errors.sim3.inverse();
        let path = aligned
            .reference_centres
            .iter()
            .map(|c| display[k].apply(&inv.transform_point(c)))
            .collect();
        rd.paths.push((k, path));
        rd.segments.push(RefSegment {
            segment: k,
            ..aligned
        });
    }
    rd
}

/// The image corners of `camera_id` in normalised camera coordinates (z = 1), clamped for wide
/// fisheyes; a pinhole of the camera's focal length where the model cannot unproject a corner.
pub(super) fn frustum_corners(model: &Reconstruction, camera_id: u32) -> [Vector2<f64>; 4] {
    let Some(cam) = model.cameras.get(&camera_id) else {
        return [
            Vector2::new(-0.5, -0.4),
            Vector2::new(0.5, -0.4),
            Vector2::new(0.5, 0.4),
            Vector2::new(-0.5, 0.4),
        ];
    };
    let (w, h) = (cam.width as f64, cam.height as f64);
    let (fx, fy) = cam.focal_lengths();
    let (cx, cy) = cam.principal_point();
    [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)].map(|(u, v)| {
        let uv = Vector2::new(u, v);
        let xy = cam
            .cam_from_img(&uv)
            .filter(|xy| xy.x.is_finite() && xy.y.is_finite())
            .unwrap_or_else(|| Vector2::new((u - cx) / fx.max(1e-9), (v - cy) / fy.max(1e-9)));
        Vector2::new(xy.x.clamp(-2.0, 2.0), xy.y.clamp(-2.0, 2.0))
    })
}

/// Our segment `model` aligned onto the reference segment sharing most frames with it; `None`
/// when fewer than two frames are shared or the alignment fails.
pub(super) fn align_segment(
    model: &Reconstruction,
    reference: &Reference,
    frame_of: &dyn Fn(&str) -> Option<u64>,
    options: &AlignOptions,
) -> Option<RefSegment> {
    let ours: Vec<(&str, Rigid3)> = model
        .images()
        .values()
        .filter_map(|im| Some((im.name.as_str(), im.cam_from_world?)))
        .collect();
    let best = reference.segments.iter().max_by_key(|r| {
        let names: std::collections::HashSet<&str> = r
            .model
            .images()
            .values()
            .filter(|im| im.cam_from_world.is_some())
            .map(|im| im.name.as_str())
            .collect();
        ours.iter().filter(|(n, _)| names.contains(n)).count()
    })?;
    let poses: HashMap<&str, Rigid3> = best
        .model
        .images()
        .values()
        .filter_map(|im| Some((im.name.as_str(), im.cam_from_world?)))
        .collect();
    let mut shared: Vec<(Option<u64>, &str, PosePair)> = ours
        .iter()
        .filter_map(|&(name, estimate)| {
            let reference = *poses.get(name)?;
            Some((
                frame_of(name),
                name,
                PosePair {
                    reference,
                    estimate,
                },
            ))
        })
        .collect();
    shared.sort_by(|a, b| {
        (a.0, a.1)
            .partial_cmp(&(b.0, b.1))
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    let pairs: Vec<PosePair> = shared.iter().map(|s| s.2).collect();
    let errors = trajectory_errors(&pairs, options)?;
    Some(RefSegment {
        segment: 0,
        reference_segment: best.label.clone(),
        frames_x: shared
            .iter()
            .enumerate()
            .map(|(i, s)| s.0.map_or(i as f64, |f| f as f64))
            .collect(),
        ours_aligned: pairs
            .iter()
            .map(|p| errors.sim3.transform_point(&p.estimate.center()))
            .collect(),
        reference_centres: pairs.iter().map(|p| p.reference.center()).collect(),
        errors,
    })
}
