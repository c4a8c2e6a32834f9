use super::*;

fn cloud() -> PointCloud {
    PointCloud {
        xyz: vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 2.0, 0.0],
            [0.25, 0.5, -3.0],
        ],
        normals: Some(vec![
            [0.0, 0.0, 1.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.6, 0.8, 0.0],
        ]),
        colors: Some(vec![[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]]),
    }
}

#[test]
fn round_trips_in_every_encoding_and_precision() {
    let p = Path::new("c.ply");
    for encoding in [
        PlyEncoding::BinaryLittleEndian,
        PlyEncoding::Ascii,
        PlyEncoding::BinaryBigEndian,
    ] {
        for precision in [PlyPrecision::Float, PlyPrecision::Double] {
            let bytes = ply_bytes(
                &cloud(),
                PlyWriteOptions {
                    encoding,
                    precision,
                },
            )
            .unwrap();
            let (back, info) = parse_ply(p, &bytes).unwrap();
            assert_eq!(back, cloud(), "{encoding:?} {precision:?}");
            assert_eq!(info.encoding, encoding);
            assert_eq!(info.elements[0].count, 4);
        }
    }
    let mut c = cloud();
    c.normals = None;
    c.colors = None;
    c.xyz[3][0] = 0.1; // not representable in f32: double keeps it, float rounds it
    let bytes = ply_bytes(
        &c,
        PlyWriteOptions {
            encoding: PlyEncoding::Ascii,
            precision: PlyPrecision::Double,
        },
    )
    .unwrap();
    assert_eq!(parse_ply(p, &bytes).unwrap().0, c);
    let bytes = ply_bytes(&c, PlyWriteOptions::default()).unwrap();
    assert_eq!(parse_ply(p, &bytes).unwrap().0.xyz[3][0], 0.1f32 as f64);
}

#[test]
fn header_is_colmaps() {
    let bytes = ply_bytes(&cloud(), PlyWriteOptions::default()).unwrap();
    let text = String::from_utf8_lossy(&bytes[..find_header_end(&bytes).unwrap()]).to_string();
    assert_eq!(
        text,
        "ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    );
    // 4 vertices x (6 floats + 3 bytes).
    assert_eq!(bytes.len() - text.len(), 4 * 27);
}

#[test]
fn lying_headers_are_errors_with_offsets() {
    let p = Path::new("lies.ply");
    let bytes = ply_bytes(&cloud(), PlyWriteOptions::default()).unwrap();
    let h = find_header_end(&bytes).unwrap();
    // Claims 5 vertices: caught before reading (only 108 bytes for 5 x 27).
    let more = String::from_utf8_lossy(&bytes).replacen("element vertex 4", "element vertex 5", 1);
    let mut b = more.as_bytes()[..h].to_vec();
    b.extend_from_slice(&bytes[h..]);
    let e = parse_ply(p, &b).unwrap_err().to_string();
    assert!(
        e.contains("lies.ply")
            && e.contains(&format!("byte offset {h}"))
            && e.contains("5 'vertex'"),
        "{e}"
    );
    // Claims 3: one vertex left over at offset h + 81.
    let fewer = String::from_utf8_lossy(&bytes).replacen("element vertex 4", "element vertex 3", 1);
    let mut b = fewer.as_bytes()[..h].to_vec();
    b.extend_from_slice(&bytes[h..]);
    let e = parse_ply(p, &b).unwrap_err().to_string();
    assert!(
        e.contains(&format!("byte offset {}", h + 81)) && e.contains("27 bytes after"),
        "{e}"
    );
    // Truncated inside a vertex: names that vertex and its start.
    let e = parse_ply(p, &bytes[..h + 60]).unwrap_err().to_string();
    assert!(e.contains("element 'vertex'"), "{e}");
    let ascii = ply_bytes(
        &cloud(),
        PlyWriteOptions {
            encoding: PlyEncoding::Ascii,
            precision: PlyPrecision::Float,
        },
    )
    .unwrap();
    let s = String::from_utf8(ascii)
        .unwrap()
        .replacen("element vertex 4", "element vertex 6", 1);
    let e = parse_ply(p, s.as_bytes()).unwrap_err().to_string();
    assert!(
        e.contains("vertex' 5 of 6") && e.contains("file ends after 4"),
        "{e}"
    );
    assert!(parse_ply(
        p,
        b"ply\nformat ascii 1.0\nelement face 1\nproperty int a\nend_header\n1\n"
    )
    .unwrap_err()
    .to_string()
    .contains("no 'vertex'"));
    assert!(parse_ply(p, b"hello").is_err());
}

#[test]
fn stats_are_exact() {
    let s = cloud_stats(&cloud());
    assert_eq!(s.bbox_min, [0.0, 0.0, -3.0]);
    assert_eq!(s.bbox_max, [1.0, 2.0, 0.0]);
    assert_eq!(s.extent, [1.0, 2.0, 3.0]);
    assert_eq!(s.centroid, [1.25 / 4.0, 2.5 / 4.0, -0.75]);
    let c = s.colors.unwrap();
    assert_eq!(c.min, [0, 0, 0]);
    assert_eq!(c.max, [255, 255, 255]);
    assert!((c.mean[0] - 265.0 / 4.0).abs() < 1e-12);
    // Nearest neighbours: 1 (0->1), 1 (1->0), 2 (2->0), |(0.25,0.5,-3)| = sqrt(9.3125).
    let sp = s.spacing.unwrap();
    assert_eq!(sp.samples, 4);
    assert_eq!(sp.min, 1.0);
    assert!((sp.max - 9.3125f64.sqrt()).abs() < 1e-12);
    assert_eq!(sp.median, 1.5);
}

#[test]
fn grid_spacing_matches_brute_force() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let xyz: Vec<[f64; 3]> = (0..3000)
        .map(|_| {
            [
                rng.random::<f64>() * 10.0,
                rng.random::<f64>(),
                rng.random::<f64>() * 0.1,
            ]
        })
        .collect();
    let brute: Vec<f64> = (0..xyz.len())
        .map(|i| {
            (0..xyz.len())
                .filter(|&j| j != i)
                .map(|j| {
                    (0..3)
                        .map(|k| (xyz[i][k] - xyz[j][k]).powi(2))
                        .sum::<f64>()
                        .sqrt()
                })
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    let s = cloud_stats(&PointCloud {
        xyz,
        normals: None,
        colors: None,
    })
    .spacing
    .unwrap();
    let mean = brute.iter().sum::<f64>() / brute.len() as f64;
    assert!((s.mean - mean).abs() < 1e-12, "{} vs {mean}", s.mean);
    assert_eq!(s.max, brute.iter().copied().fold(0.0, f64::max));
}

#[test]
fn preview_draws_points_in_their_colours() {
    let img = render_preview(&cloud(), 64);
    assert_eq!(img.dimensions(), (3 * 64 + 32, 64 + 16));
    let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
    // Each point is a 2x2 dot in each of the three views unless hidden behind another.
    assert!(count([10, 20, 30]) >= 4);
    assert!(count([0, 0, 255]) >= 4);
}

#[test]
fn header_and_ascii_errors_are_one_line_with_line_and_column() {
    let p = Path::new("bad.ply");
    let err = |text: &str| {
        let e = parse_ply(p, text.as_bytes()).unwrap_err().to_string();
        assert!(
            !e.contains('\n') && !e.contains("ParseError") && !e.contains("LineCol"),
            "{e}"
        );
        e
    };
    let head = "ply\nformat ascii 1.0\nelement vertex 2\n";
    let xyz = "property float x\nproperty float y\nproperty float z\n";
    let e = err(&format!("{head}property flaot x\nend_header\n"));
    assert!(
        e.starts_with(
            "bad.ply: header line 4, column 10, byte offset 47: expected a property type"
        ) && e.ends_with("got 'flaot'"),
        "{e}"
    );
    let e = err("ply\nformat ascii\nelement vertex 1\nend_header\n");
    assert!(
        e.contains("header line 2, column 13")
            && e.contains("expected a version such as 1.0, the line ends"),
        "{e}"
    );
    let e = err("ply\nformat ascii 1.0\nelement vertex -1\nend_header\n");
    assert!(
        e.contains("header line 3, column 16, byte offset 36: expected the element count"),
        "{e}"
    );
    let e = err("ply\nformat ascii 1.0\nproperty float x\nend_header\n");
    assert!(
        e.contains("header line 3, column 1, byte offset 21: a property before any 'element'"),
        "{e}"
    );
    let e = err("ply\nformat ascii 1.0\nelement vertex 1\nvertex 1\nend_header\n");
    assert!(
        e.contains("header line 4, column 1, byte offset 38: expected format, comment"),
        "{e}"
    );
    let e = err("ply\nelement vertex 1\nproperty float x\nend_header\n");
    assert!(
        e.contains("header line 4, column 1, byte offset 38: no 'format' line"),
        "{e}"
    );
    // CRLF headers and trailing spaces are fine.
    let ok = format!("{head}{xyz}end_header\n1 2 3\n4 5 6\n").replace('\n', "\r\n");
    assert_eq!(parse_ply(p, ok.as_bytes()).unwrap().0.len(), 2);
    // ASCII payload: the file's line and the value's column.
    let e = err(&format!("{head}{xyz}end_header\n1 2 3\n4 abc 6\n"));
    assert!(
        e.contains("element 'vertex' 2 of 2")
            && e.ends_with(
                "line 9, column 3: expected a number for property 'y' (float), got 'abc'"
            ),
        "{e}"
    );
    let e = err(&format!("{head}{xyz}end_header\n1 2 3\n4 5\n"));
    assert!(
        e.ends_with("line 9, column 4: expected a number for property 'z' (float), the line ends"),
        "{e}"
    );
    let rgb = "property uchar red\nproperty uchar green\nproperty uchar blue\n";
    let e = err(&format!(
        "{head}{xyz}{rgb}end_header\n1 2 3 0 0 0\n1 2 3 255 256 0\n"
    ));
    assert!(
        e.ends_with("line 12, column 11: expected an integer 0..255 for property 'green' (uchar), got '256'"),
        "{e}"
    );
    let e = err("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n1 2 3\n3 0 1\n");
    assert!(
        e.contains("element 'face' 1 of 1")
            && e.ends_with("line 11, column 6: expected a 32-bit integer for item 3 of 3 of list property 'vertex_indices' (int), the line ends"),
        "{e}"
    );
}
