//! Arbitrary bytes as a binary COLMAP model: the input is split into cameras/images/points3D/
//! rigs/frames by five little-endian u16 lengths at its start. The reader must return Ok or Err,
//! never panic, and whatever it accepts must be internally consistent.
#![no_main]

use endosfm_colmap::{BinaryModelBytes, Reconstruction};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if data.len() < 10 {
        return;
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
    if let Ok(rec) = Reconstruction::from_binary_bytes("fuzz", &bytes) {
        rec.validate().expect("accepted models are consistent");
        let _ = rec.to_binary_files();
    }
});
