//! A minimal ONNX protobuf writer and reader: enough to build convolutional networks (model
//! import, test networks) and to read a model's graph input/output names without a runtime.
//!
//! Field numbers are those of onnx.proto (ModelProto, GraphProto, NodeProto, AttributeProto,
//! TensorProto, ValueInfoProto, TypeProto); only the fields used here are written or read.

use std::path::Path;

/// ONNX TensorProto data types used here.
pub const FLOAT: i32 = 1;
/// int64.
pub const INT64: i32 = 7;

/// An attribute value.
#[derive(Debug, Clone, PartialEq)]
pub enum AttrValue {
    /// A single int.
    Int(i64),
    /// A list of ints.
    Ints(Vec<i64>),
    /// A single float.
    Float(f32),
    /// A string.
    String(String),
}

/// A graph node.
#[derive(Debug, Clone, PartialEq)]
pub struct Node {
    /// Operator (e.g. "Conv").
    pub op_type: String,
    /// Node name.
    pub name: String,
    /// Input value names.
    pub inputs: Vec<String>,
    /// Output value names.
    pub outputs: Vec<String>,
    /// Attributes.
    pub attributes: Vec<(String, AttrValue)>,
}

/// A dimension of a graph input or output.
#[derive(Debug, Clone, PartialEq)]
pub enum Dim {
    /// Fixed size.
    Fixed(i64),
    /// Symbolic (dynamic) size.
    Named(String),
}

/// A float32 initializer (a weight tensor).
#[derive(Debug, Clone, PartialEq)]
pub struct Initializer {
    /// Value name.
    pub name: String,
    /// Shape.
    pub dims: Vec<i64>,
    /// Row-major data.
    pub data: Vec<f32>,
}

/// A graph under construction.
#[derive(Debug, Clone, Default)]
pub struct Graph {
    /// Graph name.
    pub name: String,
    /// Nodes in topological order.
    pub nodes: Vec<Node>,
    /// Weights.
    pub initializers: Vec<Initializer>,
    /// Float32 graph inputs.
    pub inputs: Vec<(String, Vec<Dim>)>,
    /// Float32 graph outputs.
    pub outputs: Vec<(String, Vec<Dim>)>,
}

impl Graph {
    /// Adds a node; returns its first output name.
    pub fn node(
        &mut self,
        op: &str,
        inputs: &[&str],
        output: &str,
        attributes: Vec<(&str, AttrValue)>,
    ) -> String {
        self.nodes.push(Node {
            op_type: op.to_string(),
            name: format!("{op}_{}", self.nodes.len()),
            inputs: inputs.iter().map(|s| s.to_string()).collect(),
            outputs: vec![output.to_string()],
            attributes: attributes
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect(),
        });
        output.to_string()
    }

    /// Serialises as a ModelProto (IR version 8) with the default-domain opset `opset`.
    pub fn to_model_bytes(&self, opset: i64, producer: &str, metadata: &[(&str, &str)]) -> Vec<u8> {
        let mut g = Vec::new();
        for n in &self.nodes {
            put_bytes(&mut g, 1, &encode_node(n));
        }
        put_str(&mut g, 2, &self.name);
        for t in &self.initializers {
            put_bytes(&mut g, 5, &encode_tensor(t));
        }
        for (name, dims) in &self.inputs {
            put_bytes(&mut g, 11, &encode_value_info(name, dims));
        }
        for (name, dims) in &self.outputs {
            put_bytes(&mut g, 12, &encode_value_info(name, dims));
        }
        let mut m = Vec::new();
        put_varint_field(&mut m, 1, 8); // ir_version
        put_str(&mut m, 2, producer);
        put_bytes(&mut m, 7, &g);
        let mut op = Vec::new();
        put_str(&mut op, 1, "");
        put_varint_field(&mut op, 2, opset as u64);
        put_bytes(&mut m, 8, &op);
        for (k, v) in metadata {
            let mut e = Vec::new();
            put_str(&mut e, 1, k);
            put_str(&mut e, 2, v);
            put_bytes(&mut m, 14, &e);
        }
        m
    }
}

fn put_varint(buf: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        buf.push((v as u8) | 0x80);
        v >>= 7;
    }
    buf.push(v as u8);
}

fn put_key(buf: &mut Vec<u8>, field: u32, wire: u32) {
    put_varint(buf, ((field << 3) | wire) as u64);
}

fn put_varint_field(buf: &mut Vec<u8>, field: u32, v: u64) {
    put_key(buf, field, 0);
    put_varint(buf, v);
}

fn put_bytes(buf: &mut Vec<u8>, field: u32, b: &[u8]) {
    put_key(buf, field, 2);
    put_varint(buf, b.len() as u64);
    buf.extend_from_slice(b);
}

fn put_str(buf: &mut Vec<u8>, field: u32, s: &str) {
    put_bytes(buf, field, s.as_bytes());
}

fn encode_node(n: &Node) -> Vec<u8> {
    let mut b = Vec::new();
    for i in &n.inputs {
        put_str(&mut b, 1, i);
    }
    for o in &n.outputs {
        put_str(&mut b, 2, o);
    }
    put_str(&mut b, 3, &n.name);
    put_str(&mut b, 4, &n.op_type);
    for (name, v) in &n.attributes {
        let mut a = Vec::new();
        put_str(&mut a, 1, name);
        match v {
            AttrValue::Float(f) => {
                put_key(&mut a, 2, 5);
                a.extend_from_slice(&f.to_le_bytes());
                put_varint_field(&mut a, 20, 1);
            }
            AttrValue::Int(i) => {
                put_varint_field(&mut a, 3, *i as u64);
                put_varint_field(&mut a, 20, 2);
            }
            AttrValue::String(s) => {
                put_str(&mut a, 4, s);
                put_varint_field(&mut a, 20, 3);
            }
            AttrValue::Ints(v) => {
                for i in v {
                    put_varint_field(&mut a, 8, *i as u64);
                }
                put_varint_field(&mut a, 20, 7);
            }
        }
        put_bytes(&mut b, 5, &a);
    }
    b
}

fn encode_tensor(t: &Initializer) -> Vec<u8> {
    let mut b = Vec::new();
    for d in &t.dims {
        put_varint_field(&mut b, 1, *d as u64);
    }
    put_varint_field(&mut b, 2, FLOAT as u64);
    put_str(&mut b, 8, &t.name);
    let mut raw = Vec::with_capacity(t.data.len() * 4);
    for v in &t.data {
        raw.extend_from_slice(&v.to_le_bytes());
    }
    put_bytes(&mut b, 9, &raw);
    b
}

fn encode_value_info(name: &str, dims: &[Dim]) -> Vec<u8> {
    let mut shape = Vec::new();
    for d in dims {
        let mut db = Vec::new();
        match d {
            Dim::Fixed(v) => put_varint_field(&mut db, 1, *v as u64),
            Dim::Named(s) => put_str(&mut db, 2, s),
        }
        put_bytes(&mut shape, 1, &db);
    }
    let mut tensor = Vec::new();
    put_varint_field(&mut tensor, 1, FLOAT as u64);
    put_bytes(&mut tensor, 2, &shape);
    let mut ty = Vec::new();
    put_bytes(&mut ty, 1, &tensor);
    let mut b = Vec::new();
    put_str(&mut b, 1, name);
    put_bytes(&mut b, 2, &ty);
    b
}

/// Errors from reading an ONNX file.
#[derive(Debug, thiserror::Error)]
pub enum OnnxError {
    /// The file could not be read.
    #[error("cannot read '{path}': {cause}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        cause: std::io::Error,
    },
    /// The bytes are not a valid protobuf of the expected message.
    #[error("'{path}' is not a valid ONNX model: {what} at byte {offset}")]
    Malformed {
        /// The file.
        path: String,
        /// What was wrong (names the field).
        what: String,
        /// Byte offset in the file.
        offset: usize,
    },
}

/// A graph's input and output names (initializers excluded from the inputs).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GraphIo {
    /// Graph input names that are not initializers.
    pub inputs: Vec<String>,
    /// Graph output names.
    pub outputs: Vec<String>,
    /// ModelProto.metadata_props.
    pub metadata: Vec<(String, String)>,
    /// The default-domain opset version, if declared.
    pub opset: Option<i64>,
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    end: usize,
    base: usize,
}

enum Field<'a> {
    Varint(u64),
    Bytes(&'a [u8], usize),
    Other,
}

impl<'a> Reader<'a> {
    fn varint(&mut self, what: &str) -> Result<u64, (String, usize)> {
        let mut v = 0u64;
        let mut shift = 0;
        loop {
            if self.pos >= self.end {
                return Err((format!("truncated varint in {what}"), self.base + self.pos));
            }
            let b = self.buf[self.pos];
            self.pos += 1;
            if shift >= 64 {
                return Err((format!("varint too long in {what}"), self.base + self.pos));
            }
            v |= ((b & 0x7f) as u64) << shift;
            shift += 7;
            if b < 0x80 {
                return Ok(v);
            }
        }
    }

    fn next(&mut self, what: &str) -> Result<Option<(u32, Field<'a>)>, (String, usize)> {
        if self.pos >= self.end {
            return Ok(None);
        }
        let key = self.varint(what)?;
        let (field, wire) = ((key >> 3) as u32, (key & 7) as u32);
        let f = match wire {
            0 => Field::Varint(self.varint(what)?),
            1 | 5 => {
                let n = if wire == 1 { 8 } else { 4 };
                if self.pos + n > self.end {
                    return Err((
                        format!("truncated fixed field {field} in {what}"),
                        self.base + self.pos,
                    ));
                }
                self.pos += n;
                Field::Other
            }
            2 => {
                let len = self.varint(what)? as usize;
                if len > self.end - self.pos {
                    return Err((
                        format!(
                            "field {field} of {what} claims {len} bytes, only {} remain",
                            self.end - self.pos
                        ),
                        self.base + self.pos,
                    ));
                }
                let start = self.pos;
                self.pos += len;
                Field::Bytes(&self.buf[start..start + len], self.base + start)
            }
            _ => {
                return Err((
                    format!("unsupported wire type {wire} for field {field} in {what}"),
                    self.base + self.pos,
                ))
            }
        };
        Ok(Some((field, f)))
    }
}

fn reader(buf: &[u8], base: usize) -> Reader<'_> {
    Reader {
        buf,
        pos: 0,
        end: buf.len(),
        base,
    }
}

fn string_field(bytes: &[u8], off: usize, what: &str) -> Result<String, (String, usize)> {
    String::from_utf8(bytes.to_vec()).map_err(|_| (format!("{what} is not UTF-8"), off))
}

fn value_info_name(bytes: &[u8], base: usize) -> Result<String, (String, usize)> {
    let mut r = reader(bytes, base);
    let mut name = String::new();
    while let Some((f, v)) = r.next("ValueInfoProto")? {
        if let (1, Field::Bytes(b, off)) = (f, v) {
            name = string_field(b, off, "ValueInfoProto.name")?;
        }
    }
    Ok(name)
}

/// Parses a ModelProto's graph inputs/outputs, metadata and opset from bytes.
pub fn parse_graph_io(bytes: &[u8]) -> Result<GraphIo, (String, usize)> {
    let mut io = GraphIo::default();
    let mut r = reader(bytes, 0);
    let mut graph = None;
    while let Some((f, v)) = r.next("ModelProto")? {
        match (f, v) {
            (7, Field::Bytes(b, off)) => graph = Some((b, off)),
            (8, Field::Bytes(b, off)) => {
                let mut o = reader(b, off);
                let (mut domain, mut version) = (String::new(), None);
                while let Some((f, v)) = o.next("OperatorSetIdProto")? {
                    match (f, v) {
                        (1, Field::Bytes(b, off)) => {
                            domain = string_field(b, off, "opset_import.domain")?
                        }
                        (2, Field::Varint(x)) => version = Some(x as i64),
                        _ => {}
                    }
                }
                if domain.is_empty() || domain == "ai.onnx" {
                    io.opset = version;
                }
            }
            (14, Field::Bytes(b, off)) => {
                let mut e = reader(b, off);
                let (mut k, mut val) = (String::new(), String::new());
                while let Some((f, v)) = e.next("metadata_props")? {
                    match (f, v) {
                        (1, Field::Bytes(b, off)) => k = string_field(b, off, "metadata key")?,
                        (2, Field::Bytes(b, off)) => val = string_field(b, off, "metadata value")?,
                        _ => {}
                    }
                }
                io.metadata.push((k, val));
            }
            _ => {}
        }
    }
    let (g, goff) =
        graph.ok_or_else(|| ("no ModelProto.graph (field 7)".to_string(), bytes.len()))?;
    let mut r = reader(g, goff);
    let mut inits = Vec::new();
    let mut inputs = Vec::new();
    while let Some((f, v)) = r.next("GraphProto")? {
        match (f, v) {
            (5, Field::Bytes(b, off)) => {
                let mut t = reader(b, off);
                while let Some((f, v)) = t.next("TensorProto")? {
                    if let (8, Field::Bytes(b, off)) = (f, v) {
                        inits.push(string_field(b, off, "TensorProto.name")?);
                    }
                }
            }
            (11, Field::Bytes(b, off)) => inputs.push(value_info_name(b, off)?),
            (12, Field::Bytes(b, off)) => io.outputs.push(value_info_name(b, off)?),
            _ => {}
        }
    }
    io.inputs = inputs.into_iter().filter(|i| !inits.contains(i)).collect();
    if io.outputs.is_empty() {
        return Err(("GraphProto has no outputs (field 12)".to_string(), goff));
    }
    Ok(io)
}

/// Reads a model file's graph inputs/outputs (see [`parse_graph_io`]).
pub fn read_graph_io(path: &Path) -> Result<GraphIo, OnnxError> {
    let bytes = std::fs::read(path).map_err(|cause| OnnxError::Io {
        path: path.display().to_string(),
        cause,
    })?;
    parse_graph_io(&bytes).map_err(|(what, offset)| OnnxError::Malformed {
        path: path.display().to_string(),
        what,
        offset,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Graph {
        let mut g = Graph {
            name: "t".into(),
            ..Default::default()
        };
        g.inputs
            .push(("x".into(), vec![Dim::Fixed(1), Dim::Named("n".into())]));
        g.initializers.push(Initializer {
            name: "w".into(),
            dims: vec![1],
            data: vec![2.0],
        });
        g.node("Mul", &["x", "w"], "y", vec![]);
        g.outputs
            .push(("y".into(), vec![Dim::Fixed(1), Dim::Named("n".into())]));
        g
    }

    #[test]
    fn round_trip_io() {
        let bytes = tiny().to_model_bytes(17, "test", &[("endosfm.arch", "x")]);
        let io = parse_graph_io(&bytes).unwrap();
        assert_eq!(io.inputs, vec!["x".to_string()]);
        assert_eq!(io.outputs, vec!["y".to_string()]);
        assert_eq!(io.opset, Some(17));
        assert_eq!(
            io.metadata,
            vec![("endosfm.arch".to_string(), "x".to_string())]
        );
    }

    #[test]
    fn truncated_file_names_offset() {
        let bytes = tiny().to_model_bytes(17, "test", &[]);
        let cut = &bytes[..bytes.len() - 20];
        let (what, off) = parse_graph_io(cut).unwrap_err();
        assert!(
            what.contains("claims") || what.contains("truncated"),
            "{what}"
        );
        assert!(off <= cut.len());
        let (what, _) = parse_graph_io(b"not a model at all").unwrap_err();
        assert!(!what.is_empty());
    }
}
