//! A tiny scene for fast tests (dev profile): 96x80 pinhole, short folded tube, a few frames.

#![allow(dead_code)]

pub fn tiny_toml(model: &str) -> String {
    let camera = match model {
        "PINHOLE" => "model = \"PINHOLE\"\nwidth = 96\nheight = 80\nparams = [50.0, 50.0, 48.0, 40.0]\nmask_radius_px = 56.0",
        _ => "model = \"OPENCV_FISHEYE\"\nwidth = 96\nheight = 80\nparams = [46.0, 46.0, 48.3, 39.7, -0.1878, -0.0101, 0.0323, -0.0077]\nmask_radius_px = 58.0",
    };
    format!(
        r#"
name = "tiny"
seed = 5
[geometry]
radius_mm = 18.0
segments_around = 120
step_mm = 0.5
[geometry.centerline]
length_mm = 140.0
bend_deg_per_100mm = 30.0
[geometry.folds]
height_frac = [0.2, 0.3]
[geometry.taeniae]
[camera]
{camera}
fps = 10
[sensor]
blur_subframes = 1
[trajectory]
duration_s = 0.6
start_mm = 20.0
speed = [[0.0, 20.0], [0.6, 20.0]]
offset_frac = 0.3
drift_time_s = 0.5
roll_deg = [[0.0, 0.0], [0.6, 20.0]]
excursions = [{{ t_s = 0.0, duration_s = 0.6, angle_deg = 25.0, direction_deg = 60.0 }}]
[ground_truth]
point_spacing_mm = 2.5
"#
    )
}

pub fn tiny(model: &str) -> endosfm_scenes::SceneSpec {
    endosfm_scenes::SceneSpec::from_toml_str(&tiny_toml(model), "tiny.toml").unwrap()
}
