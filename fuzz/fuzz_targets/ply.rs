//! Arbitrary bytes as a PLY file: parse_ply must return Ok or Err, never panic.
//! The body is `endosfm_colmap::fuzzing::ply`, which the stable harness runs too.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = endosfm_colmap::fuzzing::ply(data);
});
