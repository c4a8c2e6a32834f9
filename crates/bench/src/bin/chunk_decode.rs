//! A chunk's decode: seeking to its start frame against decoding from frame 0 (issue #22).
//!
//! `cargo run --release -p endosfm-bench --bin chunk_decode -- VIDEO START END [STEP] [MAX_SIDE]`
//!
//! Decodes frames `START..END` (gray, every `STEP`-th of the whole video, resized to `MAX_SIDE`)
//! twice, as `extract --start-frame START --end-frame END` does: from frame 0
//! (`DecodeOptions::seek = false`), then seeking. Prints the wall time of each, the frames
//! delivered, where the decoder sought to, and whether the two gave the same frames (index,
//! time stamp bits and pixels, compared through a 64-bit FNV-1a digest of all of them).

use std::path::Path;
use std::time::Instant;

use endosfm_video::{DecodeOptions, FrameSource};

fn fnv(h: &mut u64, bytes: &[u8]) {
    for &b in bytes {
        *h ^= b as u64;
        *h = h.wrapping_mul(0x100_0000_01b3);
    }
}

/// (wall seconds, frames, digest, frame sought to).
fn run(path: &Path, opts: &DecodeOptions) -> anyhow::Result<(f64, u64, u64, Option<u64>)> {
    let t0 = Instant::now();
    let mut src = FrameSource::open(path, opts)?;
    let (mut n, mut h) = (0u64, 0xcbf2_9ce4_8422_2325u64);
    for f in &mut src {
        let f = f?;
        fnv(&mut h, &f.index.to_le_bytes());
        fnv(&mut h, &f.timestamp_s.to_bits().to_le_bytes());
        fnv(&mut h, f.gray.as_raw());
        n += 1;
    }
    let report = src.report();
    if report.truncated {
        anyhow::bail!("{}: {:?}", path.display(), report.warnings);
    }
    Ok((t0.elapsed().as_secs_f64(), n, h, report.sought_to))
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 {
        anyhow::bail!("usage: chunk_decode VIDEO START END [STEP] [MAX_SIDE]");
    }
    let num = |i: usize, what: &str| -> anyhow::Result<Option<u64>> {
        args.get(i)
            .map(|s| s.parse::<u64>())
            .transpose()
            .map_err(|e| anyhow::anyhow!("{what} '{}': {e}", args[i]))
    };
    let path = Path::new(&args[0]);
    let opts = DecodeOptions {
        start_frame: num(1, "START")?,
        end_frame: num(2, "END")?,
        step: num(3, "STEP")?.unwrap_or(1).try_into()?,
        max_side: num(4, "MAX_SIDE")?.map(|m| m as u32),
        ..Default::default()
    };
    let from0 = run(
        path,
        &DecodeOptions {
            seek: false,
            ..opts.clone()
        },
    )?;
    let seek = run(path, &opts)?;
    println!("path                 wall_s  frames  digest            sought_to");
    for (name, r) in [("decode from 0", from0), ("seek", seek)] {
        println!(
            "{name:<20} {:>6.2}  {:>6}  {:016x}  {:?}",
            r.0, r.1, r.2, r.3
        );
    }
    let same = from0.1 == seek.1 && from0.2 == seek.2;
    println!("identical frames: {same}");
    if !same {
        std::process::exit(1);
    }
    Ok(())
}
