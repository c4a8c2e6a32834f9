//! The fuzz targets of `fuzz/` on stable Rust: a deterministic, seeded mutation fuzzer runs each
//! target's body (`endosfm_colmap::fuzzing`, the same code the cargo-fuzz targets call) over seeds
//! this test builds with the crate's own writers, for a bounded budget.
//!
//! Budget per target: an iteration count (per-target default below, or `ENDOSFM_FUZZ_ITERS`) and
//! a wall-clock cap (`ENDOSFM_FUZZ_SECONDS`, default 20 s), whichever comes first. The PRNG seed
//! is `ENDOSFM_FUZZ_SEED` (default fixed), mixed with the target's name; a run is a pure function
//! of (seed, iterations), so any failure reproduces from the values it prints.
//!
//! No coverage feedback (that is what libFuzzer adds on nightly): mutants a reader accepts join
//! the corpus, which is a cheap stand-in for "reached deeper code".
//!
//! A panic fails the test and prints the target, seed, iteration, panic location and a hex dump;
//! the input is written under `CARGO_TARGET_TMPDIR/fuzz_stable/`. Replay one with
//! `ENDOSFM_FUZZ_REPRO=<target>:<file> cargo test -p endosfm-colmap --test fuzz_stable repro -- --nocapture`
//! (or `cargo +nightly fuzz run <target> <file>` in `fuzz/`).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::{Cell, RefCell};
use std::io::Write;
use std::panic::{self, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::Once;
use std::time::{Duration, Instant};

use endosfm_colmap::fuzzing;
use endosfm_colmap::ply::{ply_bytes, PlyEncoding, PlyPrecision, PlyWriteOptions, PointCloud};
use endosfm_colmap::{BinaryModelBytes, Image, Point2D, Reconstruction, TrackElement};
use endosfm_geometry::{Camera, CameraModelId, Rigid3};
use nalgebra::{UnitQuaternion, Vector3};

type Target = fn(&[u8]) -> bool;

const TARGETS: &[(&str, Target)] = &[
    ("model_binary", fuzzing::model_binary),
    ("ply", fuzzing::ply),
    ("db_blobs", fuzzing::db_blobs),
];

const DEFAULT_SEED: u64 = 0x0e0d_05f3_2026_0021;
const DEFAULT_SECONDS: f64 = 20.0;
/// Largest mutant (bytes); the seeds are a few hundred bytes.
const MAX_LEN: usize = 16 * 1024;
/// Most corpus entries (seeds plus accepted mutants).
const MAX_CORPUS: usize = 512;
/// Distinct crash sites reported per target before it stops.
const MAX_CRASHES: usize = 5;
/// One allocation above this while a target runs is a bug (libFuzzer's `-malloc_limit_mb`):
/// inputs are at most 16 KiB, and the readers bound every count by the bytes that follow it.
const MALLOC_LIMIT: usize = 256 << 20;
/// One input taking longer than this is reported (libFuzzer's `-timeout`, checked afterwards).
const SLOW_INPUT: Duration = Duration::from_secs(2);

// ---------------------------------------------------------------------------------------------
// A global allocator that turns an oversized allocation during a target call into a report and
// an abort (an allocation failure aborts without unwinding, so `catch_unwind` never sees it, and
// with overcommit a huge reservation may not fail at all).

/// The input being run on this thread: (target, seed, iteration, pointer, length).
type Current = Option<(&'static str, u64, u64, *const u8, usize)>;

thread_local! {
    static CURRENT: Cell<Current> = const { Cell::new(None) };
}

struct LimitAlloc;

#[global_allocator]
static ALLOC: LimitAlloc = LimitAlloc;

fn check_size(size: usize) {
    if size > MALLOC_LIMIT {
        if let Ok(Some(current)) = CURRENT.try_with(|c| c.get()) {
            oversized(size, current);
        }
    }
}

#[cold]
fn oversized(
    size: usize,
    (name, seed, iter, ptr, len): (&'static str, u64, u64, *const u8, usize),
) -> ! {
    // Clear first: reporting allocates (small), and must not recurse into this.
    CURRENT.with(|c| c.set(None));
    // SAFETY: the pointer and length are the input slice the driver holds across the call.
    let input = unsafe { std::slice::from_raw_parts(ptr, len) };
    let file = save_input(name, seed, iter, input);
    // Straight to the process's stderr: the test harness's capture is lost on abort.
    let _ = writeln!(
        std::io::stderr(),
        "target {name}: allocation of {size} bytes (limit {MALLOC_LIMIT}) at iteration {iter} \
         (ENDOSFM_FUZZ_SEED={seed:#x}, reproduce with ENDOSFM_FUZZ_ITERS={})\n\
         input ({len} bytes) saved to {file}\n{}",
        iter + 1,
        hex_dump(input, 512)
    );
    std::process::abort()
}

// SAFETY: forwards to the system allocator; the checks only read a thread-local.
unsafe impl GlobalAlloc for LimitAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        check_size(layout.size());
        System.alloc(layout)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        check_size(layout.size());
        System.alloc_zeroed(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        check_size(new_size);
        System.realloc(ptr, layout, new_size)
    }
}

// ---------------------------------------------------------------------------------------------
// PRNG: splitmix64 (Steele, Lea, Flood 2014), dependency-free and fully deterministic.

struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform-enough in 0..n (n > 0; the modulo bias is irrelevant here).
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
    fn chance(&mut self, one_in: usize) -> bool {
        self.below(one_in) == 0
    }
}

fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

// ---------------------------------------------------------------------------------------------
// Mutations.

/// Interesting little-endian values: zero, ones, sign boundaries, u16/u32/u64 length fields that
/// overflow or exhaust memory when trusted, and IEEE specials.
fn interesting(rng: &mut SplitMix64) -> Vec<u8> {
    const U8: &[u8] = &[0, 1, 2, 0x7f, 0x80, 0xfe, 0xff];
    const U16: &[u16] = &[0, 1, 0x7fff, 0x8000, 0xfffe, 0xffff, 0x100];
    const U32: &[u32] = &[
        0,
        1,
        2,
        3,
        0xff,
        0xffff,
        0x1_0000,
        0x7fff_ffff,
        0x8000_0000,
        u32::MAX - 1,
        u32::MAX,
    ];
    const U64: &[u64] = &[
        0,
        1,
        2,
        0xffff_ffff,
        0x1_0000_0000,
        0x7fff_ffff_ffff_ffff,
        0x8000_0000_0000_0000,
        u64::MAX / 8,
        u64::MAX / 24,
        u64::MAX - 1,
        u64::MAX,
    ];
    const F64: &[f64] = &[
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
        -0.0,
        f64::MAX,
        f64::MIN_POSITIVE,
        1e-320,
        -1.0,
    ];
    const F32: &[f32] = &[f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.0, f32::MAX];
    match rng.below(6) {
        0 => vec![U8[rng.below(U8.len())]],
        1 => U16[rng.below(U16.len())].to_le_bytes().to_vec(),
        2 => U32[rng.below(U32.len())].to_le_bytes().to_vec(),
        3 => U64[rng.below(U64.len())].to_le_bytes().to_vec(),
        4 => F64[rng.below(F64.len())].to_le_bytes().to_vec(),
        _ => F32[rng.below(F32.len())].to_le_bytes().to_vec(),
    }
}

/// Tokens for the PLY header and ASCII payload.
const PLY_DICT: &[&[u8]] = &[
    b"ply\n",
    b"format ascii 1.0\n",
    b"format binary_little_endian 1.0\n",
    b"format binary_big_endian 1.0\n",
    b"element vertex ",
    b"element face ",
    b"property float x\n",
    b"property double y\n",
    b"property uchar red\n",
    b"property list uchar int vertex_indices\n",
    b"property list uint uint a\n",
    b"comment ",
    b"obj_info ",
    b"end_header\n",
    b"end_header\r\n",
    b"\n",
    b"\r\n",
    b" ",
    b"0",
    b"-1",
    b"255",
    b"256",
    b"4294967295",
    b"4294967296",
    b"18446744073709551615",
    b"18446744073709551616",
    b"99999999999999999999",
    b"nan",
    b"inf",
    b"-inf",
    b"1e308",
    b"1e400",
    b"0x10",
];

fn overwrite_at(buf: &mut Vec<u8>, pos: usize, bytes: &[u8]) {
    for (k, &b) in bytes.iter().enumerate() {
        match buf.get_mut(pos + k) {
            Some(slot) => *slot = b,
            None => buf.push(b),
        }
    }
}

/// A position biased toward the start (headers and length fields live there).
fn position(rng: &mut SplitMix64, len: usize) -> usize {
    if len == 0 {
        0
    } else if rng.chance(4) {
        rng.below(len.min(64))
    } else {
        rng.below(len)
    }
}

fn mutate_once(buf: &mut Vec<u8>, corpus: &[Vec<u8>], dict: &[&[u8]], rng: &mut SplitMix64) {
    let len = buf.len();
    match rng.below(if dict.is_empty() { 12 } else { 14 }) {
        // Bit flip.
        0 if len > 0 => {
            let p = position(rng, len);
            buf[p] ^= 1 << rng.below(8);
        }
        // Random byte.
        1 if len > 0 => {
            let p = position(rng, len);
            buf[p] = rng.next() as u8;
        }
        // Interesting value over existing bytes.
        2 | 3 => {
            let v = interesting(rng);
            let p = position(rng, len);
            overwrite_at(buf, p, &v);
        }
        // Interesting value inserted.
        4 => {
            let v = interesting(rng);
            let p = rng.below(len + 1);
            buf.splice(p..p, v);
        }
        // Arithmetic on a u8/u16/u32/u64 field.
        5 if len > 0 => {
            let w = [1usize, 2, 4, 8][rng.below(4)].min(len);
            let p = rng.below(len - w + 1);
            let mut v = [0u8; 8];
            v[..w].copy_from_slice(&buf[p..p + w]);
            let delta = rng.below(33) as u64;
            let x = u64::from_le_bytes(v);
            let x = if rng.chance(2) {
                x.wrapping_add(delta)
            } else {
                x.wrapping_sub(delta)
            };
            buf[p..p + w].copy_from_slice(&x.to_le_bytes()[..w]);
        }
        // Random bytes inserted.
        6 => {
            let p = rng.below(len + 1);
            let n = 1 + rng.below(16);
            let fill: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
            buf.splice(p..p, fill);
        }
        // Range deleted.
        7 if len > 0 => {
            let p = rng.below(len);
            let n = 1 + rng.below((len - p).min(64));
            buf.drain(p..p + n);
        }
        // Range duplicated elsewhere.
        8 if len > 0 => {
            let p = rng.below(len);
            let n = 1 + rng.below((len - p).min(64));
            let chunk = buf[p..p + n].to_vec();
            let q = rng.below(len + 1);
            buf.splice(q..q, chunk);
        }
        // Truncation.
        9 if len > 0 => {
            let keep = rng.below(len);
            buf.truncate(keep);
        }
        // Splice: our prefix, another entry's suffix (or a chunk of it inserted).
        10 | 11 => {
            let other = &corpus[rng.below(corpus.len())];
            if other.is_empty() {
                return;
            }
            let q = rng.below(other.len());
            if rng.chance(2) {
                buf.truncate(rng.below(len + 1));
                buf.extend_from_slice(&other[q..]);
            } else {
                let n = 1 + rng.below((other.len() - q).min(128));
                let p = rng.below(len + 1);
                buf.splice(p..p, other[q..q + n].iter().copied());
            }
        }
        // Dictionary token, inserted or over existing bytes.
        12 | 13 => {
            let t = dict[rng.below(dict.len())];
            let p = rng.below(len + 1);
            if rng.chance(2) {
                buf.splice(p..p, t.iter().copied());
            } else {
                overwrite_at(buf, p, t);
            }
        }
        // An arm whose precondition failed (empty input): grow it.
        _ => buf.push(rng.next() as u8),
    }
}

fn mutant(corpus: &[Vec<u8>], dict: &[&[u8]], rng: &mut SplitMix64) -> Vec<u8> {
    let mut buf = corpus[rng.below(corpus.len())].clone();
    // 1, 2, 4 or 8 stacked mutations, the small counts more often.
    let n = 1usize << rng.below(4).min(rng.below(4));
    for _ in 0..n {
        mutate_once(&mut buf, corpus, dict, rng);
    }
    buf.truncate(MAX_LEN);
    buf
}

// ---------------------------------------------------------------------------------------------
// Seeds, all built here with the crate's writers.

fn small_model() -> Reconstruction {
    let mut r = Reconstruction::new();
    r.add_camera(
        1,
        Camera::new(
            CameraModelId::SimpleRadial,
            640,
            480,
            vec![500.0, 320.0, 240.0, 0.01],
        )
        .unwrap(),
    );
    r.add_camera(
        2,
        Camera::new(
            CameraModelId::Pinhole,
            320,
            240,
            vec![300.0, 310.0, 160.0, 120.0],
        )
        .unwrap(),
    );
    for id in 1..=3u32 {
        let pts: Vec<Point2D> = (0..4)
            .map(|k| Point2D::new(10.0 * k as f64 + id as f64, 20.0 + k as f64))
            .collect();
        r.add_image(Image::new(
            id,
            1 + id % 2,
            format!("frame_{id:04}.png"),
            pts,
        ))
        .unwrap();
        let q = UnitQuaternion::from_euler_angles(0.01 * id as f64, 0.02, -0.03);
        r.register_image(id, Rigid3::new(q, Vector3::new(id as f64, 0.0, 0.5)))
            .unwrap();
    }
    for k in 0..3u32 {
        let track = (1..=3u32)
            .map(|image_id| TrackElement {
                image_id,
                point2d_idx: k,
            })
            .collect();
        r.add_point3d(
            Vector3::new(k as f64, -1.0, 4.0 + k as f64),
            [10 * k as u8, 200, 30],
            track,
        )
        .unwrap();
    }
    r
}

fn model_seeds() -> Vec<Vec<u8>> {
    let mut seeds = Vec::new();
    for rec in [small_model(), Reconstruction::new()] {
        let files = rec.to_binary_files();
        let get = |n: &str| files.iter().find(|(f, _)| *f == n).unwrap().1.as_slice();
        for with_rigs in [true, false] {
            let bytes = BinaryModelBytes {
                cameras: get("cameras.bin"),
                images: get("images.bin"),
                points3d: get("points3D.bin"),
                rigs: with_rigs.then(|| get("rigs.bin")),
                frames: with_rigs.then(|| get("frames.bin")),
            };
            seeds.push(fuzzing::model_binary_input(&bytes).unwrap());
        }
    }
    seeds
}

fn ply_seeds() -> Vec<Vec<u8>> {
    let n = 6;
    let cloud = PointCloud {
        xyz: (0..n)
            .map(|i| [i as f64 * 0.5, -1.25, 1e3 + i as f64])
            .collect(),
        normals: Some((0..n).map(|i| [0.0, 1.0, i as f32]).collect()),
        colors: Some((0..n).map(|i| [i as u8, 128, 255]).collect()),
    };
    let bare = PointCloud {
        normals: None,
        colors: None,
        ..cloud.clone()
    };
    let mut seeds = Vec::new();
    for (c, encoding, precision) in [
        (&cloud, PlyEncoding::BinaryLittleEndian, PlyPrecision::Float),
        (&cloud, PlyEncoding::Ascii, PlyPrecision::Double),
        (&bare, PlyEncoding::BinaryBigEndian, PlyPrecision::Double),
        (&bare, PlyEncoding::Ascii, PlyPrecision::Float),
    ] {
        seeds.push(
            ply_bytes(
                c,
                PlyWriteOptions {
                    encoding,
                    precision,
                },
            )
            .unwrap(),
        );
    }
    seeds
}

/// Database row sets. One blob fills every blob column, and no blob is at once a valid
/// `camera1` and, less its first byte, a valid `camera2`; so every row set ends in an error
/// (`db_blobs` never accepts), but each typed reader still runs on its own row first.
fn db_seeds() -> Vec<Vec<u8>> {
    // 72 bytes = 9 keypoints x 2 f32, 9 SIFT descriptors x 8 u8, 9 matches x 2 u32 (small
    // indices), the 8 f64 of an OPENCV camera (first 64 bytes) and F, E, H.
    let blob: Vec<u8> = (0..18u32).flat_map(|k| (k % 9).to_le_bytes()).collect();
    let opencv = CameraModelId::OpenCv.id() as i64;
    let mut seeds = vec![
        fuzzing::db_blobs_input([opencv, 9, 2, 0, 8, 9, 2, 2], &blob).unwrap(),
        fuzzing::db_blobs_input([opencv, 9, 2, -1, 8, 9, 2, 3], &blob).unwrap(),
        fuzzing::db_blobs_input([0, 0, 2, 0, 0, 0, 2, 1], &[]).unwrap(),
    ];
    // A SIMPLE_PINHOLE camera blob (u32 id, i32 model, u64 w, u64 h, u8 prior, u64 n, f64[n]),
    // as the two-view rows' camera1 would hold it.
    let mut cam = Vec::new();
    cam.extend_from_slice(&1u32.to_le_bytes());
    cam.extend_from_slice(&0i32.to_le_bytes());
    cam.extend_from_slice(&640u64.to_le_bytes());
    cam.extend_from_slice(&480u64.to_le_bytes());
    cam.push(0);
    cam.extend_from_slice(&3u64.to_le_bytes());
    for p in [500.0f64, 320.0, 240.0] {
        cam.extend_from_slice(&p.to_le_bytes());
    }
    seeds.push(fuzzing::db_blobs_input([0, 1, 57, 0, 57, 1, 57, 2], &cam).unwrap());
    seeds
}

fn seeds(target: &str) -> (Vec<Vec<u8>>, &'static [&'static [u8]]) {
    match target {
        "model_binary" => (model_seeds(), &[]),
        "ply" => (ply_seeds(), PLY_DICT),
        "db_blobs" => (db_seeds(), &[]),
        _ => panic!("unknown target {target}"),
    }
}

// ---------------------------------------------------------------------------------------------
// The driver.

fn env_parse<T: std::str::FromStr>(name: &str) -> Option<T> {
    let v = std::env::var(name).ok()?;
    let v = v.trim();
    let parsed = if let Some(hex) = v.strip_prefix("0x") {
        u64::from_str_radix(hex, 16)
            .ok()
            .and_then(|x| x.to_string().parse().ok())
    } else {
        v.parse().ok()
    };
    Some(parsed.unwrap_or_else(|| panic!("{name}={v:?} does not parse")))
}

thread_local! {
    static LAST_PANIC: RefCell<Option<String>> = const { RefCell::new(None) };
    static SEEN_SITES: RefCell<Vec<String>> = const { RefCell::new(Vec::new()) };
}

/// Records each panic's location and message for this thread, then prints it as usual.
fn install_panic_hook() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let previous = panic::take_hook();
        panic::set_hook(Box::new(move |info| {
            let msg = if let Some(s) = info.payload().downcast_ref::<&str>() {
                (*s).to_string()
            } else if let Some(s) = info.payload().downcast_ref::<String>() {
                s.clone()
            } else {
                "(non-string payload)".to_string()
            };
            let loc = info
                .location()
                .map(|l| format!("{}:{}:{}", l.file(), l.line(), l.column()))
                .unwrap_or_default();
            // The usual report (with a backtrace under RUST_BACKTRACE, which is slow) once per
            // site and thread; repeats at a known site are only recorded.
            let repeat = SEEN_SITES.with(|s| {
                let mut s = s.borrow_mut();
                let seen = s.contains(&loc);
                if !seen {
                    s.push(loc.clone());
                }
                seen
            });
            LAST_PANIC.with(|p| *p.borrow_mut() = Some(format!("{loc}: {msg}")));
            if !repeat {
                previous(info);
            }
        }));
    });
}

fn hex_dump(data: &[u8], max: usize) -> String {
    let mut out = String::new();
    for (row, chunk) in data[..data.len().min(max)].chunks(16).enumerate() {
        let hex: Vec<String> = chunk.iter().map(|b| format!("{b:02x}")).collect();
        let ascii: String = chunk
            .iter()
            .map(|&b| {
                if b.is_ascii_graphic() || b == b' ' {
                    b as char
                } else {
                    '.'
                }
            })
            .collect();
        out += &format!("{:08x}  {:<47}  |{ascii}|\n", row * 16, hex.join(" "));
    }
    if data.len() > max {
        out += &format!("... ({} bytes in all)\n", data.len());
    }
    out
}

/// Writes a failing input under `CARGO_TARGET_TMPDIR/fuzz_stable/`; returns its path (or why not).
fn save_input(name: &str, seed: u64, iter: u64, input: &[u8]) -> String {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("fuzz_stable");
    let file = dir.join(format!("{name}-seed{seed:#x}-iter{iter}.bin"));
    std::fs::create_dir_all(&dir)
        .and_then(|_| std::fs::write(&file, input))
        .map(|_| file.display().to_string())
        .unwrap_or_else(|e| format!("(not saved: {e})"))
}

struct Outcome {
    iterations: u64,
    elapsed: Duration,
    accepted: u64,
    corpus: usize,
    crashes: Vec<String>,
}

struct Budget {
    iters: u64,
    seconds: f64,
    seed: u64,
}

impl Budget {
    /// `default_iters`, unless the environment says otherwise.
    fn from_env(default_iters: u64) -> Self {
        Budget {
            iters: env_parse("ENDOSFM_FUZZ_ITERS").unwrap_or(default_iters),
            seconds: env_parse("ENDOSFM_FUZZ_SECONDS").unwrap_or(DEFAULT_SECONDS),
            seed: env_parse("ENDOSFM_FUZZ_SEED").unwrap_or(DEFAULT_SEED),
        }
    }
}

fn fuzz(
    name: &'static str,
    target: Target,
    mut corpus: Vec<Vec<u8>>,
    dict: &[&[u8]],
    budget: &Budget,
) -> Outcome {
    install_panic_hook();
    let Budget {
        iters,
        seconds,
        seed: base_seed,
    } = *budget;
    let mut rng = SplitMix64(base_seed ^ fnv1a(name));
    let n_seeds = corpus.len();
    let cap = Duration::from_secs_f64(seconds);
    let start = Instant::now();
    let mut crashes: Vec<String> = Vec::new();
    let mut sites: Vec<String> = Vec::new();
    let mut accepted = 0;
    let mut done = 0;
    while done < iters && start.elapsed() < cap {
        let i = done;
        done += 1;
        let input = mutant(&corpus, dict, &mut rng);
        let t0 = Instant::now();
        CURRENT.with(|c| c.set(Some((name, base_seed, i, input.as_ptr(), input.len()))));
        let result = panic::catch_unwind(AssertUnwindSafe(|| target(&input)));
        CURRENT.with(|c| c.set(None));
        let took = t0.elapsed();
        if took > SLOW_INPUT && !sites.iter().any(|s| s == "slow") {
            sites.push("slow".into());
            let saved = save_input(name, base_seed, i, &input);
            crashes.push(format!(
                "target {name}: iteration {i} took {took:?} (limit {SLOW_INPUT:?}; \
                 ENDOSFM_FUZZ_SEED={base_seed:#x}, reproduce with ENDOSFM_FUZZ_ITERS={})\n\
                 input ({} bytes) saved to {saved}\n{}",
                i + 1,
                input.len(),
                hex_dump(&input, 512)
            ));
        }
        match result {
            Ok(true) => {
                accepted += 1;
                if !corpus.contains(&input) {
                    if corpus.len() < MAX_CORPUS {
                        corpus.push(input);
                    } else {
                        // Keep the seeds; replace an earlier mutant.
                        let k = n_seeds + rng.below(MAX_CORPUS - n_seeds);
                        corpus[k] = input;
                    }
                }
            }
            Ok(false) => {}
            Err(_) => {
                let site = LAST_PANIC
                    .with(|p| p.borrow_mut().take())
                    .unwrap_or_else(|| "(unknown)".into());
                let key = site.split(": ").next().unwrap_or("").to_string();
                if sites.contains(&key) {
                    continue;
                }
                sites.push(key);
                let saved = save_input(name, base_seed, i, &input);
                crashes.push(format!(
                    "target {name}: panic at iteration {i} (ENDOSFM_FUZZ_SEED={base_seed:#x}, \
                     reproduce with ENDOSFM_FUZZ_ITERS={}): {site}\n\
                     input ({} bytes) saved to {saved}\n\
                     replay: ENDOSFM_FUZZ_REPRO={name}:{saved} cargo test -p endosfm-colmap \
                     --test fuzz_stable repro -- --nocapture\n{}",
                    i + 1,
                    input.len(),
                    hex_dump(&input, 512)
                ));
                if crashes.len() >= MAX_CRASHES {
                    break;
                }
            }
        }
    }
    let elapsed = start.elapsed();
    if done < iters && crashes.len() < MAX_CRASHES {
        eprintln!(
            "{name}: wall-clock cap of {seconds} s reached after {done} of {iters} iterations"
        );
    }
    Outcome {
        iterations: done,
        elapsed,
        accepted,
        corpus: corpus.len(),
        crashes,
    }
}

fn run(name: &'static str, default_iters: u64) {
    let target = TARGETS.iter().find(|(n, _)| *n == name).unwrap().1;
    let (corpus, dict) = seeds(name);
    // The model and PLY seeds are valid files (the database row sets never are: `db_seeds`).
    let seeds_accepted = corpus.iter().filter(|s| target(s)).count();
    assert!(
        name == "db_blobs" || seeds_accepted == corpus.len(),
        "{name}: only {seeds_accepted} of {} seed inputs are accepted by their own reader",
        corpus.len()
    );
    let o = fuzz(name, target, corpus, dict, &Budget::from_env(default_iters));
    let secs = o.elapsed.as_secs_f64();
    eprintln!(
        "{name}: {} iterations in {secs:.2} s ({:.0}/s), {} accepted, corpus {}",
        o.iterations,
        o.iterations as f64 / secs.max(1e-9),
        o.accepted,
        o.corpus
    );
    assert!(
        o.crashes.is_empty(),
        "{} crash site(s) found:\n\n{}",
        o.crashes.len(),
        o.crashes.join("\n")
    );
}

#[test]
fn fuzz_model_binary() {
    run("model_binary", 1_000_000);
}

#[test]
fn fuzz_ply() {
    run("ply", 500_000);
}

#[test]
fn fuzz_db_blobs() {
    run("db_blobs", 5_000);
}

/// Replays one saved input: `ENDOSFM_FUZZ_REPRO=<target>:<file>` (no-op without it). Runs the
/// target outside `catch_unwind`, so `RUST_BACKTRACE=1` shows where it panics.
#[test]
fn repro() {
    let Ok(spec) = std::env::var("ENDOSFM_FUZZ_REPRO") else {
        return;
    };
    let (name, file) = spec
        .split_once(':')
        .expect("ENDOSFM_FUZZ_REPRO=<target>:<file>");
    let target = TARGETS
        .iter()
        .find(|(n, _)| *n == name)
        .unwrap_or_else(|| panic!("unknown target {name}"))
        .1;
    // Tests run in crates/colmap; a relative path may also be meant from the workspace root.
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(file);
    let data = std::fs::read(file)
        .or_else(|_| std::fs::read(&root))
        .unwrap_or_else(|e| panic!("{file}: {e}"));
    eprintln!(
        "{name} on {file} ({} bytes):\n{}",
        data.len(),
        hex_dump(&data, 4096)
    );
    let accepted = target(&data);
    eprintln!("{name}: returned without panicking (accepted: {accepted})");
}

/// The mutator itself is deterministic: the same seed gives the same mutants.
#[test]
fn mutants_are_a_function_of_the_seed() {
    let corpus = ply_seeds();
    let take = |seed| {
        let mut rng = SplitMix64(seed);
        (0..200)
            .map(|_| mutant(&corpus, PLY_DICT, &mut rng))
            .collect::<Vec<_>>()
    };
    assert_eq!(take(7), take(7));
    assert_ne!(take(7), take(8));
}

/// The driver reports a panicking input (once per panic site) with a saved copy, and goes on.
#[test]
fn the_driver_reports_a_panic_and_saves_its_input() {
    fn picky(data: &[u8]) -> bool {
        assert!(data.first() != Some(&0xff), "first byte 0xff");
        true
    }
    let budget = Budget {
        iters: 5_000,
        seconds: 60.0,
        seed: 1,
    };
    let o = fuzz("selftest", picky, ply_seeds(), PLY_DICT, &budget);
    assert_eq!(
        o.iterations, 5_000,
        "a known panic site does not stop the run"
    );
    assert_eq!(o.crashes.len(), 1, "{:?}", o.crashes);
    let report = &o.crashes[0];
    assert!(report.contains("first byte 0xff"), "{report}");
    assert!(report.contains("ENDOSFM_FUZZ_SEED=0x1"), "{report}");
    let saved = report
        .lines()
        .find_map(|l| l.split_once("saved to ").map(|(_, f)| f.to_string()))
        .unwrap();
    assert_eq!(std::fs::read(&saved).unwrap()[0], 0xff);
    std::fs::remove_file(saved).unwrap();
}

/// Child half of `an_oversized_allocation_aborts_with_a_report`: a target that reserves 1 GiB
/// when its input starts with 0xff.
#[test]
fn oversized_allocation_child() {
    if std::env::var_os("ENDOSFM_FUZZ_ALLOC_CHILD").is_none() {
        return;
    }
    fn greedy(data: &[u8]) -> bool {
        if data.first() == Some(&0xff) {
            let v: Vec<u8> = Vec::with_capacity(1 << 30);
            return v.capacity() > 0;
        }
        false
    }
    let budget = Budget {
        iters: 100_000,
        seconds: 60.0,
        seed: 2,
    };
    fuzz("selftest_alloc", greedy, ply_seeds(), PLY_DICT, &budget);
}

#[test]
fn an_oversized_allocation_aborts_with_a_report() {
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "oversized_allocation_child", "--nocapture"])
        .env("ENDOSFM_FUZZ_ALLOC_CHILD", "1")
        .output()
        .unwrap();
    assert!(!out.status.success(), "the child must have aborted");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("target selftest_alloc: allocation of 1073741824 bytes"),
        "{stderr}"
    );
    let saved = stderr
        .lines()
        .find_map(|l| l.split_once("saved to ").map(|(_, f)| f.to_string()))
        .unwrap();
    assert_eq!(std::fs::read(&saved).unwrap()[0], 0xff);
    std::fs::remove_file(saved).unwrap();
}
