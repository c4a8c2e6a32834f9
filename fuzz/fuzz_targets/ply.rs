//! Arbitrary bytes as a PLY file: parse_ply must return Ok or Err, never panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok((cloud, _)) = endosfm_colmap::ply::parse_ply(std::path::Path::new("fuzz.ply"), data) {
        let _ = endosfm_colmap::ply::cloud_stats(&cloud);
    }
});
