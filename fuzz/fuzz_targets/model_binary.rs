//! Arbitrary bytes as a binary COLMAP model: the input is split into cameras/images/points3D/
//! rigs/frames by five little-endian u16 lengths at its start. The reader must return Ok or Err,
//! never panic, and whatever it accepts must be internally consistent.
//! The body is `endosfm_colmap::fuzzing::model_binary`, which the stable harness runs too.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = endosfm_colmap::fuzzing::model_binary(data);
});
