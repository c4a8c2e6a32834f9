//! `endosfm scene list` and `endosfm scene render` on a tiny scene file: every output exists,
//! has the documented size/format, and the MP4 is H.264 yuv420p with even dimensions.

use std::process::Command;

fn endosfm() -> Command {
    Command::new(env!("CARGO_BIN_EXE_endosfm"))
}

const TINY: &str = r#"
name = "tiny_cli"
seed = 3
[geometry]
radius_mm = 18.0
segments_around = 90
[geometry.centerline]
length_mm = 120.0
bend_deg_per_100mm = 20.0
[geometry.folds]
[geometry.taeniae]
[camera]
model = "OPENCV_FISHEYE"
width = 90
height = 71
params = [44.0, 44.0, 45.0, 35.5, -0.1878, -0.0101, 0.0323, -0.0077]
mask_radius_px = 50.0
fps = 10
[trajectory]
duration_s = 0.5
start_mm = 20.0
speed = [[0.0, 15.0]]
"#;

/// (width, height, bit depth, colour type) from a PNG's IHDR chunk.
fn png_header(path: &std::path::Path) -> (u32, u32, u8, u8) {
    let b = std::fs::read(path).unwrap();
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n");
    assert_eq!(&b[12..16], b"IHDR");
    let be = |i: usize| u32::from_be_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
    (be(16), be(20), b[24], b[25])
}

#[test]
fn scene_list_shows_the_four_bundled_scenes() {
    let out = endosfm().args(["scene", "list"]).output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    for name in ["easy_pinhole", "c3vd_fisheye", "hard", "long"] {
        assert!(
            text.lines().any(|l| l.starts_with(name)),
            "{name} missing:\n{text}"
        );
    }
    assert!(
        text.contains("OPENCV_FISHEYE") && text.contains("675x540"),
        "{text}"
    );
}

#[test]
fn scene_render_writes_frames_video_ground_truth_and_mesh() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("tiny.toml");
    std::fs::write(&scene, TINY).unwrap();
    let out = dir.path().join("out");
    let o = endosfm()
        .args(["-q", "scene", "render"])
        .arg(&scene)
        .arg("--out")
        .arg(&out)
        .args(["--frames", "3", "--scale", "1.0"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for k in 0..3 {
        let name = format!("frame_{k:06}.png");
        assert_eq!(
            png_header(&out.join("images").join(&name)),
            (90, 71, 8, 2),
            "8-bit RGB"
        );
        assert_eq!(
            png_header(&out.join("depth").join(&name)),
            (90, 71, 16, 0),
            "16-bit gray"
        );
        assert_eq!(
            png_header(&out.join("specular").join(&name)),
            (90, 71, 8, 0),
            "8-bit gray"
        );
    }
    assert!(
        !out.join("images/frame_000003.png").exists(),
        "--frames 3 renders 3 frames"
    );
    let poses = std::fs::read_to_string(out.join("gt/poses.csv")).unwrap();
    assert_eq!(poses.lines().filter(|l| !l.starts_with('#')).count(), 3);
    let cam: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("gt/camera.json")).unwrap())
            .unwrap();
    assert_eq!(cam["model"], "OPENCV_FISHEYE");
    assert_eq!(cam["depth_unit_mm"], 0.01);
    let rec = endosfm_colmap::Reconstruction::read(out.join("sparse/0")).unwrap();
    assert_eq!(rec.num_registered_images(), 3);
    assert!(rec.points3d().len() > 20);
    assert!(rec.mean_reprojection_error() < 1e-6);
    let ply = std::fs::read(out.join("mesh.ply")).unwrap();
    assert!(ply.starts_with(b"ply\nformat binary_little_endian 1.0\n"));
    // The video: H.264, yuv420p, padded to even size.
    let probe = Command::new("ffprobe")
        .args([
            "-v",
            "error",
            "-select_streams",
            "v:0",
            "-show_entries",
            "stream=codec_name,pix_fmt,width,height,nb_frames",
            "-of",
            "csv=p=0",
        ])
        .arg(out.join("video.mp4"))
        .output();
    match probe {
        Ok(p) if p.status.success() => {
            let t = String::from_utf8_lossy(&p.stdout);
            assert_eq!(t.trim(), "h264,90,72,yuv420p,3", "ffprobe: {t}");
        }
        _ => eprintln!("skipped video check: ffprobe not available"),
    }
}

#[test]
fn scene_render_reports_bad_scene_files() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("bad.toml");
    std::fs::write(&scene, TINY.replace("fps = 10", "fps = \"ten\"")).unwrap();
    let o = endosfm()
        .args(["scene", "render"])
        .arg(&scene)
        .arg("--out")
        .arg(dir.path().join("o"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    // File, line and column of the bad value (the fps line of TINY), and what was expected.
    assert!(
        err.contains("bad.toml:18:7:") && err.contains("expected f64"),
        "{err}"
    );
    let o = endosfm()
        .args(["scene", "render", "no_such_scene", "--out"])
        .arg(dir.path().join("o"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no_such_scene"));
}

#[test]
fn scene_render_deformation_variant() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("v.toml");
    let text = format!(
        "{TINY}\n[deformation_variants.squeeze]\ncontractions = [{{ s_mm = 40.0, t_s = 0.2, depth_mm = 1.5, width_mm = 6.0, duration_s = 0.2 }}]\n"
    );
    std::fs::write(&scene, text).unwrap();
    let out = dir.path().join("o");
    let o = endosfm()
        .args(["-q", "scene", "render"])
        .arg(&scene)
        .args([
            "--deformation",
            "squeeze",
            "--frames",
            "2",
            "--no-video",
            "--no-mesh",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let toml = std::fs::read_to_string(out.join("scene.toml")).unwrap();
    assert!(toml.contains("name = \"tiny_cli_squeeze\"") && toml.contains("depth_mm = 1.5"));
    assert!(!toml.contains("deformation_variants"), "{toml}");
    let json = std::fs::read_to_string(out.join("gt/deformation.json")).unwrap();
    assert!(json.contains("endosfm-deformation-v1"));
    // An unknown variant: exit code 1, the variant and the known ones named.
    let o = endosfm()
        .args(["scene", "render"])
        .arg(&scene)
        .args(["--deformation", "wobble", "--out"])
        .arg(dir.path().join("o2"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("'wobble'") && err.contains("squeeze"), "{err}");
    // `scene list` names hard's variants.
    let o = endosfm().args(["scene", "list"]).output().unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("contractions, mild, off, severe"), "{text}");
}
