//! `endosfm model import`: PyTorch checkpoints to ONNX, without PyTorch.
//!
//! A `.pth` written by `torch.save` is either a zip archive (PyTorch >= 1.6: `*/data.pkl` plus
//! one raw little-endian file per storage under `*/data/`) or the legacy stream (pickled magic
//! number, protocol, system info, the object, the storage keys, then each storage as an int64
//! element count and its bytes). The pickle is interpreted by a small stack machine that knows
//! only what state dicts need (`collections.OrderedDict`, `torch._utils._rebuild_tensor_v2`,
//! `_rebuild_parameter`, typed storages as persistent ids); everything else stays opaque.
//!
//! SuperPoint checkpoints come in two layouts: Magic Leap's `superpoint_v1.pth` (`conv1a` …
//! `convDb`, weight + bias) and pytorch-superpoint's `SuperPointNet_gauss2` (used by the
//! E-SuperPoint authors; `inc.conv.conv.{0,1,3,4}`, `down{1,2,3}.mpconv.1.conv.{0,1,3,4}`,
//! `convPa`/`bnPa` …, each convolution followed by batch norm, which is folded into it).

use std::collections::HashMap;
use std::path::Path;

use crate::extract::{superpoint_graph, ConvParams, SUPERPOINT_LAYERS};

/// Errors of reading a checkpoint or converting it.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// The file could not be read.
    #[error("{path}: {cause}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        cause: std::io::Error,
    },
    /// The file is not a readable PyTorch checkpoint.
    #[error("{path}: not a readable PyTorch checkpoint: {what} (byte {offset})")]
    Format {
        /// The file.
        path: String,
        /// What was wrong.
        what: String,
        /// Byte offset (in the pickle or the file).
        offset: usize,
    },
    /// The checkpoint lacks a tensor the architecture needs, or has one of the wrong shape.
    #[error("{path}: {detail}")]
    Tensors {
        /// The file.
        path: String,
        /// Which tensor and what is wrong.
        detail: String,
    },
}

/// A tensor from a checkpoint, converted to contiguous f32.
#[derive(Debug, Clone, PartialEq)]
pub struct TorchTensor {
    /// Shape.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq)]
enum Val {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Val>),
    List(Vec<Val>),
    Dict(Vec<(Val, Val)>),
    Global(String, String),
    Storage {
        dtype: String,
        key: String,
    },
    Tensor {
        dtype: String,
        key: String,
        offset: usize,
        size: Vec<usize>,
        stride: Vec<usize>,
    },
    Object(Box<Val>, Box<Val>),
    Mark,
}

struct Unpickler<'a> {
    b: &'a [u8],
    pos: usize,
    stack: Vec<Val>,
    memo: HashMap<u64, Val>,
}

type PResult<T> = Result<T, (String, usize)>;

impl<'a> Unpickler<'a> {
    fn new(b: &'a [u8]) -> Self {
        Unpickler {
            b,
            pos: 0,
            stack: Vec::new(),
            memo: HashMap::new(),
        }
    }

    fn take(&mut self, n: usize) -> PResult<&'a [u8]> {
        if self.pos + n > self.b.len() {
            return Err((format!("truncated pickle: need {n} bytes"), self.pos));
        }
        let s = &self.b[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn u32le(&mut self) -> PResult<u32> {
        let s = self.take(4)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }

    fn line(&mut self) -> PResult<String> {
        let start = self.pos;
        while self.pos < self.b.len() && self.b[self.pos] != b'\n' {
            self.pos += 1;
        }
        if self.pos >= self.b.len() {
            return Err(("truncated pickle: unterminated GLOBAL".into(), start));
        }
        let s = String::from_utf8_lossy(&self.b[start..self.pos]).into_owned();
        self.pos += 1;
        Ok(s)
    }

    fn pop(&mut self) -> PResult<Val> {
        self.stack
            .pop()
            .ok_or_else(|| ("pickle stack underflow".to_string(), self.pos))
    }

    fn pop_mark(&mut self) -> PResult<Vec<Val>> {
        let i = self
            .stack
            .iter()
            .rposition(|v| *v == Val::Mark)
            .ok_or_else(|| ("MARK missing".to_string(), self.pos))?;
        let items = self.stack.split_off(i + 1);
        self.stack.pop();
        Ok(items)
    }

    fn top_mut(&mut self) -> PResult<&mut Val> {
        let pos = self.pos;
        self.stack
            .last_mut()
            .ok_or_else(|| ("pickle stack underflow".to_string(), pos))
    }

    fn str_val(&mut self, n: usize) -> PResult<Val> {
        let s = self.take(n)?;
        Ok(Val::Str(String::from_utf8_lossy(s).into_owned()))
    }

    fn persistent(&self, pid: Val) -> PResult<Val> {
        // ('storage', storage_type, key, location, numel[, view_metadata])
        if let Val::Tuple(t) = &pid {
            if let (Some(Val::Str(tag)), Some(Val::Global(_, ty)), Some(key)) =
                (t.first(), t.get(1), t.get(2))
            {
                if tag == "storage" {
                    let key = match key {
                        Val::Str(s) => s.clone(),
                        Val::Int(i) => i.to_string(),
                        _ => return Err(("storage key is not a string".into(), self.pos)),
                    };
                    return Ok(Val::Storage {
                        dtype: ty.clone(),
                        key,
                    });
                }
            }
        }
        Err((format!("unsupported persistent id {pid:?}"), self.pos))
    }

    fn reduce(&self, f: Val, args: Val) -> PResult<Val> {
        let ints = |v: &Val| -> Option<Vec<usize>> {
            match v {
                Val::Tuple(t) | Val::List(t) => t
                    .iter()
                    .map(|x| {
                        if let Val::Int(i) = x {
                            usize::try_from(*i).ok()
                        } else {
                            None
                        }
                    })
                    .collect(),
                _ => None,
            }
        };
        if let Val::Global(m, n) = &f {
            match (m.as_str(), n.as_str()) {
                ("collections", "OrderedDict") => return Ok(Val::Dict(Vec::new())),
                ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
                    if let Val::Tuple(a) = &args {
                        if let (
                            Some(Val::Storage { dtype, key }),
                            Some(Val::Int(off)),
                            Some(size),
                            Some(stride),
                        ) = (
                            a.first(),
                            a.get(1),
                            a.get(2).and_then(ints),
                            a.get(3).and_then(ints),
                        ) {
                            return Ok(Val::Tensor {
                                dtype: dtype.clone(),
                                key: key.clone(),
                                offset: *off as usize,
                                size,
                                stride,
                            });
                        }
                    }
                    return Err(("malformed _rebuild_tensor_v2 arguments".into(), self.pos));
                }
                ("torch._utils", "_rebuild_parameter")
                | ("torch._utils", "_rebuild_parameter_with_state") => {
                    if let Val::Tuple(a) = &args {
                        if let Some(t @ Val::Tensor { .. }) = a.first() {
                            return Ok(t.clone());
                        }
                    }
                }
                _ => {}
            }
        }
        Ok(Val::Object(Box::new(f), Box::new(args)))
    }

    /// Runs the pickle to its STOP opcode and returns the object it leaves.
    fn run(&mut self) -> PResult<Val> {
        loop {
            let op = self.take(1)?[0];
            match op {
                b'.' => return self.pop(),
                // PROTO (1-byte version), FRAME (8-byte length): framing only.
                0x80 => {
                    self.take(1)?;
                }
                0x95 => {
                    self.take(8)?;
                }
                b'q' | b'r' | 0x94 | b'h' | b'j' => self.memo_op(op)?,
                b't' | 0x85..=0x87 | b'l' | b'd' | b's' | b'u' | b'a' | b'e' | 0x90 => {
                    self.collection_op(op)?
                }
                b'c' | 0x93 | b'R' | 0x81 | b'b' | b'Q' => self.object_op(op)?,
                _ => {
                    let v = self.literal(op)?;
                    self.stack.push(v);
                }
            }
        }
    }

    fn unsupported(&self, op: u8) -> (String, usize) {
        (
            format!("unsupported pickle opcode 0x{op:02x}"),
            self.pos - 1,
        )
    }

    /// The opcodes that push one new value read from the pickle: empty containers, MARK,
    /// None, booleans, integers, floats, strings and bytes.
    fn literal(&mut self, op: u8) -> PResult<Val> {
        Ok(match op {
            b'}' => Val::Dict(Vec::new()),
            b']' | 0x8f => Val::List(Vec::new()),
            b')' => Val::Tuple(Vec::new()),
            b'(' => Val::Mark,
            b'N' => Val::None,
            0x88 => Val::Bool(true),
            0x89 => Val::Bool(false),
            b'J' => Val::Int(self.u32le()? as i32 as i64),
            b'K' => Val::Int(self.take(1)?[0] as i64),
            b'M' => {
                let s = self.take(2)?;
                Val::Int(u16::from_le_bytes([s[0], s[1]]) as i64)
            }
            0x8a => {
                // LONG1: little-endian two's complement of n bytes.
                let n = self.take(1)?[0] as usize;
                let s = self.take(n)?;
                let mut v: i128 = 0;
                for (i, b) in s.iter().enumerate().take(16) {
                    v |= (*b as i128) << (8 * i);
                }
                if n > 0 && n < 16 && s[n - 1] & 0x80 != 0 {
                    v -= 1i128 << (8 * n);
                }
                Val::Int(v as i64)
            }
            b'G' => {
                let s = self.take(8)?;
                let mut a = [0u8; 8];
                a.copy_from_slice(s);
                Val::Float(f64::from_be_bytes(a))
            }
            b'X' | b'T' => {
                let n = self.u32le()? as usize;
                self.str_val(n)?
            }
            0x8c | b'U' => {
                let n = self.take(1)?[0] as usize;
                self.str_val(n)?
            }
            0x8d => {
                let s = self.take(8)?;
                let n = u64::from_le_bytes(s.try_into().unwrap()) as usize;
                self.str_val(n)?
            }
            b'B' => {
                let n = self.u32le()? as usize;
                Val::Bytes(self.take(n)?.to_vec())
            }
            b'C' => {
                let n = self.take(1)?[0] as usize;
                Val::Bytes(self.take(n)?.to_vec())
            }
            _ => return Err(self.unsupported(op)),
        })
    }

    /// PUT (BINPUT, LONG_BINPUT, MEMOIZE) and GET (BINGET, LONG_BINGET).
    fn memo_op(&mut self, op: u8) -> PResult<()> {
        let key = match op {
            b'q' | b'h' => self.take(1)?[0] as u64,
            b'r' | b'j' => self.u32le()? as u64,
            0x94 => self.memo.len() as u64,
            _ => return Err(self.unsupported(op)),
        };
        if matches!(op, b'h' | b'j') {
            let v = self
                .memo
                .get(&key)
                .cloned()
                .ok_or_else(|| (format!("memo key {key} missing"), self.pos))?;
            self.stack.push(v);
        } else {
            let v = self.top_mut()?.clone();
            self.memo.insert(key, v);
        }
        Ok(())
    }

    /// Tuples, lists and dicts built from the stack, and items appended to them.
    fn collection_op(&mut self, op: u8) -> PResult<()> {
        match op {
            b't' => {
                let items = self.pop_mark()?;
                self.stack.push(Val::Tuple(items));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if self.stack.len() < n {
                    return Err(("pickle stack underflow".into(), self.pos));
                }
                let items = self.stack.split_off(self.stack.len() - n);
                self.stack.push(Val::Tuple(items));
            }
            b'l' => {
                let items = self.pop_mark()?;
                self.stack.push(Val::List(items));
            }
            b'd' => {
                let items = self.pop_mark()?;
                self.stack.push(Val::Dict(key_value_pairs(&items)));
            }
            b's' => {
                let v = self.pop()?;
                let k = self.pop()?;
                if let Val::Dict(d) = self.top_mut()? {
                    d.push((k, v));
                }
            }
            b'u' => {
                let items = self.pop_mark()?;
                let pos = self.pos;
                match self.top_mut()? {
                    Val::Dict(d) => d.extend(key_value_pairs(&items)),
                    Val::Object(..) => {}
                    _ => return Err(("SETITEMS on a non-dict".into(), pos)),
                }
            }
            b'a' => {
                let v = self.pop()?;
                if let Val::List(l) = self.top_mut()? {
                    l.push(v);
                }
            }
            // APPENDS; ADDITEMS (0x90) on a set, which is read as a list.
            b'e' | 0x90 => {
                let items = self.pop_mark()?;
                if let Val::List(l) = self.top_mut()? {
                    l.extend(items);
                }
            }
            _ => return Err(self.unsupported(op)),
        }
        Ok(())
    }

    /// Globals, calls (REDUCE, NEWOBJ), BUILD and persistent ids: where tensors come from.
    fn object_op(&mut self, op: u8) -> PResult<()> {
        match op {
            b'c' => {
                let m = self.line()?;
                let n = self.line()?;
                self.stack.push(Val::Global(m, n));
            }
            0x93 => {
                let n = self.pop()?;
                let m = self.pop()?;
                match (m, n) {
                    (Val::Str(m), Val::Str(n)) => self.stack.push(Val::Global(m, n)),
                    _ => return Err(("STACK_GLOBAL needs two strings".into(), self.pos)),
                }
            }
            b'R' | 0x81 => {
                let args = self.pop()?;
                let f = self.pop()?;
                let v = self.reduce(f, args)?;
                self.stack.push(v);
            }
            b'b' => {
                // BUILD: object state (e.g. an OrderedDict's _metadata) is not needed.
                self.pop()?;
            }
            b'Q' => {
                let pid = self.pop()?;
                let v = self.persistent(pid)?;
                self.stack.push(v);
            }
            _ => return Err(self.unsupported(op)),
        }
        Ok(())
    }
}

/// Consecutive (key, value) items as pairs; an odd last item is dropped.
fn key_value_pairs(items: &[Val]) -> Vec<(Val, Val)> {
    items
        .chunks_exact(2)
        .map(|kv| (kv[0].clone(), kv[1].clone()))
        .collect()
}

/// Entries of a zip archive that are stored uncompressed (as torch.save writes them): name →
/// (data offset, length) in `b`. The zip crate reads the central directory (ZIP64 included).
fn zip_entries(b: &[u8]) -> Result<HashMap<String, (usize, usize)>, (String, usize)> {
    let mut archive = zip::ZipArchive::new(std::io::Cursor::new(b)).map_err(|e| {
        (
            format!("zip end-of-central-directory record or central directory unreadable ({e})"),
            b.len(),
        )
    })?;
    let mut out = HashMap::new();
    for i in 0..archive.len() {
        let entry = archive
            .by_index_raw(i)
            .map_err(|e| (format!("zip entry {}: {e}", i + 1), b.len()))?;
        let at = entry.central_header_start() as usize;
        let name = entry
            .name()
            .map_err(|e| (format!("zip entry {}: bad name: {e}", i + 1), at))?
            .into_owned();
        let method = entry.compression();
        if method != zip::CompressionMethod::Stored {
            return Err((format!("zip entry '{name}' is compressed ({method}); torch.save stores entries uncompressed"), at));
        }
        // by_index_raw has read the local header, so the data offset is known.
        let start = entry
            .data_start()
            .ok_or_else(|| (format!("zip entry '{name}': local header unreadable"), at))?
            as usize;
        let len = entry.compressed_size() as usize;
        if start.checked_add(len).is_none_or(|end| end > b.len()) {
            return Err((
                format!("zip entry '{name}' runs past the end of the file"),
                start,
            ));
        }
        out.insert(name, (start, len));
    }
    Ok(out)
}

fn elem_size(dtype: &str) -> Option<usize> {
    Some(match dtype {
        "FloatStorage" => 4,
        "DoubleStorage" => 8,
        "HalfStorage" | "BFloat16Storage" => 2,
        "LongStorage" => 8,
        "IntStorage" => 4,
        "ByteStorage" | "CharStorage" | "BoolStorage" => 1,
        _ => return None,
    })
}

fn decode_elem(dtype: &str, s: &[u8]) -> f32 {
    match dtype {
        "FloatStorage" => f32::from_le_bytes([s[0], s[1], s[2], s[3]]),
        "DoubleStorage" => f64::from_le_bytes(s.try_into().unwrap()) as f32,
        "HalfStorage" => half::f16::from_le_bytes([s[0], s[1]]).to_f32(),
        "BFloat16Storage" => half::bf16::from_le_bytes([s[0], s[1]]).to_f32(),
        "LongStorage" => i64::from_le_bytes(s.try_into().unwrap()) as f32,
        "IntStorage" => i32::from_le_bytes([s[0], s[1], s[2], s[3]]) as f32,
        "CharStorage" => s[0] as i8 as f32,
        _ => s[0] as f32,
    }
}

/// Reads every tensor of a checkpoint's state dict, by name. The state dict is the top-level
/// dict, or its `model_state_dict` / `state_dict` / `model` entry when present. A `module.`
/// prefix (DataParallel) is removed.
pub fn read_state_dict(path: &Path) -> Result<Vec<(String, TorchTensor)>, ImportError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|cause| ImportError::Io {
        path: p.clone(),
        cause,
    })?;
    let fmt = |(what, offset): (String, usize)| ImportError::Format {
        path: p.clone(),
        what,
        offset,
    };
    let is_zip = bytes.starts_with(b"PK\x03\x04");
    let (root, storages): (Val, HashMap<String, (usize, usize)>) = if is_zip {
        let entries = zip_entries(&bytes).map_err(fmt)?;
        let (pkl_name, &(s, n)) = entries
            .iter()
            .find(|(k, _)| k.ends_with("/data.pkl") || k.as_str() == "data.pkl")
            .ok_or_else(|| fmt(("no data.pkl in the archive".into(), 0)))?;
        let prefix = pkl_name.trim_end_matches("data.pkl").to_string();
        let root = Unpickler::new(&bytes[s..s + n])
            .run()
            .map_err(|(w, o)| fmt((w, s + o)))?;
        let st = entries
            .iter()
            .filter_map(|(k, v)| {
                k.strip_prefix(&format!("{prefix}data/"))
                    .map(|key| (key.to_string(), *v))
            })
            .collect();
        (root, st)
    } else {
        // Legacy stream: magic, protocol, sys info, object, storage keys, storages.
        let mut pos = 0;
        let mut next = |what: &str| -> Result<Val, ImportError> {
            let mut u = Unpickler::new(&bytes[pos..]);
            let v = u
                .run()
                .map_err(|(w, o)| fmt((format!("{what}: {w}"), pos + o)))?;
            pos += u.pos;
            Ok(v)
        };
        let magic = next("magic number")?;
        if magic != Val::Int(0x1950a86a20f9469cfc6c_i128 as i64) && !matches!(magic, Val::Int(_)) {
            return Err(fmt(("not a torch.save file (bad magic number)".into(), 0)));
        }
        next("protocol version")?;
        next("system info")?;
        let root = next("object")?;
        let keys = next("storage keys")?;
        let mut st = HashMap::new();
        let keys = match keys {
            Val::List(k) => k,
            _ => return Err(fmt(("storage key list missing".into(), pos))),
        };
        // Storage element sizes come from the tensors that reference them.
        let mut sizes = HashMap::new();
        collect_storage_types(&root, &mut sizes);
        for k in keys {
            let key = match k {
                Val::Str(s) => s,
                other => return Err(fmt((format!("bad storage key {other:?}"), pos))),
            };
            let n = bytes
                .get(pos..pos + 8)
                .map(|s| u64::from_le_bytes(s.try_into().unwrap()) as usize)
                .ok_or_else(|| fmt((format!("storage '{key}' header truncated"), pos)))?;
            let es = sizes
                .get(&key)
                .and_then(|d: &String| elem_size(d))
                .unwrap_or(4);
            let len = n * es;
            if pos + 8 + len > bytes.len() {
                return Err(fmt((
                    format!("storage '{key}' ({n} elements) runs past the end of the file"),
                    pos,
                )));
            }
            st.insert(key, (pos + 8, len));
            pos += 8 + len;
        }
        (root, st)
    };
    let dict = pick_state_dict(root).ok_or_else(|| ImportError::Tensors {
        path: p.clone(),
        detail: "no state dict (a dict of tensors) found in the checkpoint".into(),
    })?;
    let mut out = Vec::new();
    for (k, v) in dict {
        let (
            Val::Str(name),
            Val::Tensor {
                dtype,
                key,
                offset,
                size,
                stride,
            },
        ) = (k, v)
        else {
            continue;
        };
        let es = elem_size(&dtype).ok_or_else(|| ImportError::Tensors {
            path: p.clone(),
            detail: format!("tensor '{name}' has unsupported storage type {dtype}"),
        })?;
        let &(start, len) = storages.get(&key).ok_or_else(|| ImportError::Tensors {
            path: p.clone(),
            detail: format!("tensor '{name}': storage '{key}' missing from the file"),
        })?;
        let numel: usize = size.iter().product();
        let mut data = Vec::with_capacity(numel);
        let mut idx = vec![0usize; size.len()];
        for _ in 0..numel {
            let lin = offset + idx.iter().zip(&stride).map(|(i, s)| i * s).sum::<usize>();
            let b = lin * es;
            if b + es > len {
                return Err(ImportError::Tensors {
                    path: p.clone(),
                    detail: format!("tensor '{name}' reads past the end of its storage '{key}'"),
                });
            }
            data.push(decode_elem(&dtype, &bytes[start + b..start + b + es]));
            for d in (0..size.len()).rev() {
                idx[d] += 1;
                if idx[d] < size[d] {
                    break;
                }
                idx[d] = 0;
            }
        }
        let name = name.strip_prefix("module.").unwrap_or(&name).to_string();
        out.push((name, TorchTensor { shape: size, data }));
    }
    Ok(out)
}

fn collect_storage_types(v: &Val, out: &mut HashMap<String, String>) {
    match v {
        Val::Tensor { dtype, key, .. } => {
            out.insert(key.clone(), dtype.clone());
        }
        Val::Dict(d) => d.iter().for_each(|(k, v)| {
            collect_storage_types(k, out);
            collect_storage_types(v, out)
        }),
        Val::List(l) | Val::Tuple(l) => l.iter().for_each(|x| collect_storage_types(x, out)),
        Val::Object(a, b) => {
            collect_storage_types(a, out);
            collect_storage_types(b, out)
        }
        _ => {}
    }
}

fn pick_state_dict(root: Val) -> Option<Vec<(Val, Val)>> {
    let Val::Dict(d) = root else { return None };
    for key in ["model_state_dict", "state_dict", "model"] {
        if let Some((_, Val::Dict(inner))) = d.iter().find(|(k, _)| *k == Val::Str(key.into())) {
            return Some(inner.clone());
        }
    }
    d.iter()
        .any(|(_, v)| matches!(v, Val::Tensor { .. }))
        .then_some(d)
}

/// Which SuperPoint checkpoint layout the tensors follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SuperPointLayout {
    /// Magic Leap's `superpoint_v1.pth`.
    MagicLeap,
    /// pytorch-superpoint's `SuperPointNet_gauss2` (batch norm after every convolution).
    Gauss2,
}

/// The checkpoint tensor names of each of [`SUPERPOINT_LAYERS`] (conv prefix, batch-norm prefix).
fn gauss2_names(layer: &str) -> (String, String) {
    let block = |b: &str, i: usize| (format!("{b}.conv.{i}"), format!("{b}.conv.{}", i + 1));
    match layer {
        "conv1a" => block("inc.conv", 0),
        "conv1b" => block("inc.conv", 3),
        "conv2a" => block("down1.mpconv.1", 0),
        "conv2b" => block("down1.mpconv.1", 3),
        "conv3a" => block("down2.mpconv.1", 0),
        "conv3b" => block("down2.mpconv.1", 3),
        "conv4a" => block("down3.mpconv.1", 0),
        "conv4b" => block("down3.mpconv.1", 3),
        other => (other.to_string(), format!("bn{}", &other[4..])),
    }
}

/// Converts a SuperPoint state dict to the 12 convolutions of [`SUPERPOINT_LAYERS`], folding
/// batch norm (eval mode, eps 1e-5) where the layout has it.
pub fn superpoint_convs(
    tensors: &[(String, TorchTensor)],
    path: &str,
) -> Result<(SuperPointLayout, Vec<ConvParams>), ImportError> {
    let map: HashMap<&str, &TorchTensor> = tensors.iter().map(|(k, v)| (k.as_str(), v)).collect();
    let layout = if map.contains_key("conv1a.weight") {
        SuperPointLayout::MagicLeap
    } else if map.contains_key("inc.conv.conv.0.weight") {
        SuperPointLayout::Gauss2
    } else {
        return Err(ImportError::Tensors {
            path: path.into(),
            detail: format!(
                "neither Magic Leap SuperPoint (conv1a.weight) nor pytorch-superpoint SuperPointNet_gauss2 (inc.conv.conv.0.weight) tensors; found: {}",
                tensors.iter().take(8).map(|(k, _)| k.as_str()).collect::<Vec<_>>().join(", ")
            ),
        });
    };
    let get = |name: &str, shape: &[usize]| -> Result<&TorchTensor, ImportError> {
        let t = map.get(name).ok_or_else(|| ImportError::Tensors {
            path: path.into(),
            detail: format!("missing tensor '{name}'"),
        })?;
        if t.shape != shape {
            return Err(ImportError::Tensors {
                path: path.into(),
                detail: format!(
                    "tensor '{name}' has shape {:?}, expected {shape:?}",
                    t.shape
                ),
            });
        }
        Ok(t)
    };
    let mut used = std::collections::HashSet::new();
    let mut out = Vec::new();
    for &(layer, o, i, k) in SUPERPOINT_LAYERS.iter() {
        let (conv, bn) = match layout {
            SuperPointLayout::MagicLeap => (layer.to_string(), String::new()),
            SuperPointLayout::Gauss2 => gauss2_names(layer),
        };
        let w = get(&format!("{conv}.weight"), &[o, i, k, k])?;
        let b = get(&format!("{conv}.bias"), &[o])?;
        used.insert(format!("{conv}.weight"));
        used.insert(format!("{conv}.bias"));
        let mut weight = w.data.clone();
        let mut bias = b.data.clone();
        if layout == SuperPointLayout::Gauss2 {
            let g = get(&format!("{bn}.weight"), &[o])?;
            let beta = get(&format!("{bn}.bias"), &[o])?;
            let mean = get(&format!("{bn}.running_mean"), &[o])?;
            let var = get(&format!("{bn}.running_var"), &[o])?;
            for s in [
                "weight",
                "bias",
                "running_mean",
                "running_var",
                "num_batches_tracked",
            ] {
                used.insert(format!("{bn}.{s}"));
            }
            let per = i * k * k;
            for c in 0..o {
                let scale = g.data[c] / (var.data[c] + 1e-5).sqrt();
                weight[c * per..(c + 1) * per]
                    .iter_mut()
                    .for_each(|v| *v *= scale);
                bias[c] = (bias[c] - mean.data[c]) * scale + beta.data[c];
            }
        }
        out.push(ConvParams { weight, bias });
    }
    let unexpected: Vec<&str> = tensors
        .iter()
        .map(|(k, _)| k.as_str())
        .filter(|k| !used.contains(*k))
        .collect();
    if !unexpected.is_empty() {
        return Err(ImportError::Tensors {
            path: path.into(),
            detail: format!(
                "unexpected tensors for a SuperPoint checkpoint: {}",
                unexpected.join(", ")
            ),
        });
    }
    Ok((layout, out))
}

/// Converts a SuperPoint-family checkpoint to an ONNX file for [`crate::extract::SuperPointExtractor`].
pub fn import_superpoint(checkpoint: &Path, out: &Path) -> Result<SuperPointLayout, ImportError> {
    let p = checkpoint.display().to_string();
    let tensors = read_state_dict(checkpoint)?;
    let (layout, convs) = superpoint_convs(&tensors, &p)?;
    let origin = format!(
        "endosfm model import {} ({layout:?} layout)",
        checkpoint.display()
    );
    let bytes = superpoint_graph(
        &convs,
        "endosfm model import",
        &[("endosfm.arch", "superpoint"), ("endosfm.origin", &origin)],
    )
    .map_err(|detail| ImportError::Tensors {
        path: p.clone(),
        detail,
    })?;
    std::fs::write(out, bytes).map_err(|cause| ImportError::Io {
        path: out.display().to_string(),
        cause,
    })?;
    Ok(layout)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_precision() {
        let half = |h: u16| decode_elem("HalfStorage", &h.to_le_bytes());
        assert_eq!(half(0x3c00), 1.0);
        assert_eq!(half(0xc000), -2.0);
        assert_eq!(half(0x3555), 0.33325195);
        assert_eq!(half(0x0001), 2f32.powi(-24));
        assert_eq!(half(0x7c00), f32::INFINITY);
        assert!(half(0x7e00).is_nan());
        let bf16 = |h: u16| decode_elem("BFloat16Storage", &h.to_le_bytes());
        assert_eq!(bf16(0x3f80), 1.0);
        assert_eq!(bf16(0xc040), -3.0);
    }

    #[test]
    fn pickle_state_dict_with_strided_tensor() {
        // The data.pkl torch 2.15 writes for {'model_state_dict': OrderedDict(a=arange(6).reshape(2,3).t(), b=zeros(2)), 'n_iter': 5}.
        let mut p: Vec<u8> = vec![0x80, 2, b'}', b'q', 0, b'('];
        let s = |p: &mut Vec<u8>, x: &str| {
            p.push(b'X');
            p.extend((x.len() as u32).to_le_bytes());
            p.extend(x.as_bytes());
        };
        s(&mut p, "model_state_dict");
        p.extend(b"ccollections\nOrderedDict\nq\x02)R(");
        s(&mut p, "a");
        p.extend(b"ctorch._utils\n_rebuild_tensor_v2\nq\x05((");
        s(&mut p, "storage");
        p.extend(b"ctorch\nFloatStorage\nq\x07");
        s(&mut p, "0");
        s(&mut p, "cpu");
        p.extend(b"K\x06tQK\x00K\x03K\x02\x86K\x01K\x03\x86\x89h\x02)RtR");
        s(&mut p, "b");
        p.extend(b"h\x05((");
        s(&mut p, "storage");
        p.extend(b"h\x07");
        s(&mut p, "1");
        s(&mut p, "cpu");
        p.extend(b"K\x02tQK\x00K\x02\x85K\x01\x85\x89h\x02)RtRu");
        s(&mut p, "n_iter");
        p.extend(b"K\x05u.");
        let root = Unpickler::new(&p).run().unwrap();
        let d = pick_state_dict(root).unwrap();
        assert_eq!(d.len(), 2);
        match &d[0].1 {
            Val::Tensor {
                dtype,
                key,
                offset,
                size,
                stride,
            } => {
                assert_eq!(
                    (dtype.as_str(), key.as_str(), *offset),
                    ("FloatStorage", "0", 0)
                );
                assert_eq!((size.clone(), stride.clone()), (vec![3, 2], vec![1, 3]));
            }
            other => panic!("{other:?}"),
        }
        // Truncation is an error with an offset, not a panic.
        let (what, off) = Unpickler::new(&p[..p.len() / 2]).run().unwrap_err();
        assert!(what.contains("truncated"), "{what}");
        assert!(off <= p.len() / 2);
    }
}
