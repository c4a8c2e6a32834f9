//! The bodies of the fuzz targets, shared by the cargo-fuzz targets in `fuzz/fuzz_targets/`
//! (libFuzzer, nightly) and the seeded stable harness `tests/fuzz_stable.rs` (plain
//! `cargo test`), so that both exercise exactly the same code.
//!
//! Each target takes arbitrary bytes and must never panic: malformed input is an `Err` from the
//! reader, which the target ignores. A panic (including an arithmetic overflow under
//! debug assertions, or a failed consistency check on an accepted input) is a bug in a reader.
//! Each returns whether the reader accepted the input, which the stable harness uses to keep
//! accepted mutants as further seeds (libFuzzer ignores it).
//!
//! The `*_input` functions build a target's input from well-formed parts (the inverse of the
//! target's own splitting), for seed corpora.

use std::path::Path;

use crate::model::BinaryModelBytes;
use crate::reconstruction::Reconstruction;

/// `fuzz_targets/model_binary.rs`: the input is split into cameras/images/points3D/rigs/frames
/// by five little-endian u16 lengths at its start (each clamped to what is left; an empty rigs
/// or frames part means the file is absent), then parsed by
/// [`Reconstruction::from_binary_bytes`]. Whatever is accepted must pass
/// [`Reconstruction::validate`] (panics otherwise) and be writable again.
pub fn model_binary(data: &[u8]) -> bool {
    if data.len() < 10 {
        return false;
    }
    let mut lens = [0usize; 5];
    for (k, l) in lens.iter_mut().enumerate() {
        *l = u16::from_le_bytes([data[2 * k], data[2 * k + 1]]) as usize;
    }
    let mut rest = &data[10..];
    let mut take = |n: usize| {
        let n = n.min(rest.len());
        let (a, b) = rest.split_at(n);
        rest = b;
        a
    };
    let cameras = take(lens[0]);
    let images = take(lens[1]);
    let points3d = take(lens[2]);
    let rigs = take(lens[3]);
    let frames = take(lens[4]);
    let bytes = BinaryModelBytes {
        cameras,
        images,
        points3d,
        rigs: (!rigs.is_empty()).then_some(rigs),
        frames: (!frames.is_empty()).then_some(frames),
    };
    match Reconstruction::from_binary_bytes("fuzz", &bytes) {
        Ok(rec) => {
            rec.validate().expect("accepted models are consistent");
            let _ = rec.to_binary_files();
            true
        }
        Err(_) => false,
    }
}

/// The [`model_binary`] input for a binary model's files: five u16 lengths, then the parts.
/// Returns `None` when a part is longer than `u16::MAX` bytes (the target cannot express it).
pub fn model_binary_input(bytes: &BinaryModelBytes<'_>) -> Option<Vec<u8>> {
    let parts = [
        bytes.cameras,
        bytes.images,
        bytes.points3d,
        bytes.rigs.unwrap_or(&[]),
        bytes.frames.unwrap_or(&[]),
    ];
    let mut out = Vec::with_capacity(10 + parts.iter().map(|p| p.len()).sum::<usize>());
    for p in &parts {
        out.extend_from_slice(&u16::try_from(p.len()).ok()?.to_le_bytes());
    }
    for p in &parts {
        out.extend_from_slice(p);
    }
    Some(out)
}

/// `fuzz_targets/ply.rs`: arbitrary bytes through [`crate::ply::parse_ply`] and, when accepted,
/// [`crate::ply::cloud_stats`].
pub fn ply(data: &[u8]) -> bool {
    match crate::ply::parse_ply(Path::new("fuzz.ply"), data) {
        Ok((cloud, _)) => {
            let _ = crate::ply::cloud_stats(&cloud);
            true
        }
        Err(_) => false,
    }
}

/// `fuzz_targets/db_blobs.rs`: rows/cols/type/config values and one blob taken from the input
/// are stored raw in an in-memory COLMAP database, then read back through every typed reader
/// (the layout, as [`db_blobs_input`] builds it: eight bytes of small signed values, each
/// `byte - 8`, then the blob).
pub fn db_blobs(data: &[u8]) -> bool {
    crate::database::fuzz_read_raw_rows(data).is_ok()
}

/// The [`db_blobs`] input for the given small values (camera model, keypoint/descriptor rows,
/// keypoint cols, descriptor type, descriptor cols, match rows, match cols, two-view config;
/// each must lie in -8..=247) followed by `blob`. Returns `None` for a value out of range.
pub fn db_blobs_input(values: [i64; 8], blob: &[u8]) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(8 + blob.len());
    for v in values {
        out.push(u8::try_from(v + 8).ok()?);
    }
    out.extend_from_slice(blob);
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn model_binary_input_is_what_the_target_splits() {
        let mut rec = Reconstruction::new();
        rec.add_camera(
            1,
            endosfm_geometry::Camera::new(
                endosfm_geometry::CameraModelId::SimplePinhole,
                64,
                48,
                vec![50.0, 32.0, 24.0],
            )
            .unwrap(),
        );
        let files = rec.to_binary_files();
        let get = |n: &str| files.iter().find(|(f, _)| *f == n).unwrap().1.as_slice();
        let bytes = BinaryModelBytes {
            cameras: get("cameras.bin"),
            images: get("images.bin"),
            points3d: get("points3D.bin"),
            rigs: Some(get("rigs.bin")),
            frames: Some(get("frames.bin")),
        };
        let input = model_binary_input(&bytes).unwrap();
        assert!(model_binary(&input));
        assert!(!model_binary(&input[..input.len() - 1]));
        assert!(!model_binary(&[]));
    }

    #[test]
    fn db_blobs_input_rejects_values_out_of_range() {
        assert_eq!(
            db_blobs_input([0, 1, 2, 3, 4, 5, 6, -8], &[0xAB]).unwrap(),
            [8, 9, 10, 11, 12, 13, 14, 0, 0xAB]
        );
        assert!(db_blobs_input([-9, 0, 0, 0, 0, 0, 0, 0], &[]).is_none());
        assert!(db_blobs_input([248, 0, 0, 0, 0, 0, 0, 0], &[]).is_none());
    }
}
