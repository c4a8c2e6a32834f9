//! BAL files: round trip, identical costs, typed parse errors.

use std::path::Path;

use endosfm_geometry::CameraModelId;
use endosfm_sfm::bundle_adjustment::bal::{
    format_bal, parse_bal, read_bal, to_bal_form, write_bal, BalError,
};
use endosfm_sfm::bundle_adjustment::synthetic::{generate, SyntheticSpec};
use endosfm_sfm::bundle_adjustment::LossFunction;

#[test]
fn round_trip_preserves_the_cost() {
    let spec = SyntheticSpec {
        num_images: 8,
        num_points: 100,
        model: CameraModelId::Radial,
        shared_camera: false,
        ..Default::default()
    };
    let mut p = generate(&spec).initial;
    let (before, n) = p.cost(LossFunction::Trivial);
    to_bal_form(&mut p).unwrap();
    let (shifted, _) = p.cost(LossFunction::Trivial);
    assert!((shifted - before).abs() < 1e-9 * before);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("p.bal");
    write_bal(&path, &p).unwrap();
    let q = read_bal(&path).unwrap();
    assert_eq!(q.observations.len(), n);
    assert_eq!(q.images.len(), 8);
    let (after, _) = q.cost(LossFunction::Trivial);
    assert!(
        (after - before).abs() < 1e-9 * before,
        "{after} vs {before}"
    );
    for (a, b) in p.points.iter().zip(&q.points) {
        assert_eq!(a, b, "points round-trip exactly");
    }
    // Writing the re-read problem gives the same file up to rotation round-off.
    let again = parse_bal(&format_bal(&q).unwrap(), Path::new("again.bal")).unwrap();
    assert_eq!(again.points, q.points);
    assert_eq!(again.cameras, q.cameras);
}

#[test]
fn bal_projection_convention() {
    // One camera at the origin with identity BAL rotation looks down −z: a point at z = −2
    // projects to p = −(x, y)/z = (0.5, 0.25) · f = (50, 25) with k = 0.
    let text = "1 1 1\n0 0 50 25\n0 0 0\n0 0 0\n100 0 0\n1 0.5 -2\n";
    let p = parse_bal(text, Path::new("t.bal")).unwrap();
    let (cost, n) = p.cost(LossFunction::Trivial);
    assert_eq!(n, 1);
    assert!(cost < 1e-20, "cost {cost}");
}

#[test]
fn parse_errors_name_the_token() {
    let e = parse_bal("1 1 1\n0 3 1 1\n", Path::new("x.bal")).unwrap_err();
    match e {
        BalError::Parse {
            token,
            offset,
            ref message,
            ..
        } => {
            assert_eq!(token, 4);
            assert_eq!(offset, 8);
            assert!(message.contains("point index 3 out of range"), "{message}");
        }
        other => panic!("{other:?}"),
    }
    let e = parse_bal("1 1 1\n0 0 1 nan\n", Path::new("x.bal")).unwrap_err();
    assert!(e.to_string().contains("x.bal: token 6"), "{e}");
    let e = parse_bal("1 1", Path::new("x.bal")).unwrap_err();
    assert!(e.to_string().contains("unexpected end of file"), "{e}");
    assert!(matches!(
        read_bal(Path::new("/nonexistent/x.bal")),
        Err(BalError::Io { .. })
    ));
}
