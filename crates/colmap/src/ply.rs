//! PLY point clouds as COLMAP writes them (`binary_little_endian 1.0` or `ascii 1.0`; vertex
//! properties x, y, z as float or double, optional nx, ny, nz, uchar red, green, blue), read and
//! written through `ply-rs-bw`, plus inspection statistics and an orthographic preview image.
//!
//! The reader walks the payload one element at a time, so a header that lies about its element
//! counts (too many or too few) is reported with the element, its index and the byte offset where
//! the data ran out or was left over.

use std::collections::HashMap;
use std::io::Cursor;
use std::path::Path;

use ply_rs_bw::parser::{Parser, Reader};
use ply_rs_bw::ply::{
    Addable, DefaultElement, ElementDef, Encoding, Header, Ply, Property, PropertyDef,
    PropertyType, ScalarType,
};
use ply_rs_bw::writer::Writer;

use crate::error::{Error, Result};
use crate::reconstruction::Reconstruction;

/// A point cloud: positions, optional normals, optional colours (same length as `xyz`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PointCloud {
    /// Positions in the model's world frame (`vertex` x, y, z).
    pub xyz: Vec<[f64; 3]>,
    /// Unit normals (`nx`, `ny`, `nz`), when the file has them.
    pub normals: Option<Vec<[f32; 3]>>,
    /// Colours (`red`, `green`, `blue`, 0-255), when the file has them.
    pub colors: Option<Vec<[u8; 3]>>,
}

impl PointCloud {
    /// The 3D points of a model with their colours (ascending point id), like COLMAP's PLY export.
    pub fn from_reconstruction(rec: &Reconstruction) -> Self {
        let pts = rec.points3d();
        PointCloud {
            xyz: pts.values().map(|p| [p.xyz.x, p.xyz.y, p.xyz.z]).collect(),
            normals: None,
            colors: Some(pts.values().map(|p| p.color).collect()),
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.xyz.len()
    }
    /// True without points.
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }

    fn check(&self) -> Result<()> {
        let n = self.xyz.len();
        if self.normals.as_ref().is_some_and(|v| v.len() != n)
            || self.colors.as_ref().is_some_and(|v| v.len() != n)
        {
            return Err(Error::Invalid(format!(
                "point cloud: {n} points but normals/colours of another length"
            )));
        }
        Ok(())
    }
}

/// Payload encoding of a PLY file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyEncoding {
    /// `binary_little_endian`: COLMAP's choice.
    BinaryLittleEndian,
    /// `binary_big_endian`.
    BinaryBigEndian,
    /// `ascii`: one vertex per line.
    Ascii,
}

/// Storage type of x, y, z.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyPrecision {
    /// 32-bit float, what COLMAP writes.
    Float,
    /// 64-bit float, for coordinates far from the origin.
    Double,
}

/// How [`write_ply`] writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlyWriteOptions {
    /// Binary (little- or big-endian) or ASCII.
    pub encoding: PlyEncoding,
    /// Float or double coordinates.
    pub precision: PlyPrecision,
}

impl Default for PlyWriteOptions {
    /// COLMAP's format: binary little-endian, float coordinates.
    fn default() -> Self {
        PlyWriteOptions {
            encoding: PlyEncoding::BinaryLittleEndian,
            precision: PlyPrecision::Float,
        }
    }
}

/// One element declared in a PLY header.
#[derive(Debug, Clone, PartialEq)]
pub struct PlyElementInfo {
    /// The element's name (`vertex`, `face`, ...).
    pub name: String,
    /// Number of entries the header declares.
    pub count: usize,
    /// (property name, type as written in the header, e.g. "float" or "list uchar int").
    pub properties: Vec<(String, String)>,
}

/// What the header of a PLY file declared.
#[derive(Debug, Clone, PartialEq)]
pub struct PlyInfo {
    /// The payload encoding.
    pub encoding: PlyEncoding,
    /// Elements in file order.
    pub elements: Vec<PlyElementInfo>,
    /// `comment` lines of the header, without the keyword.
    pub comments: Vec<String>,
    /// Bytes of header, up to and including `end_header\n`.
    pub header_len: usize,
}

fn scalar_name(s: &ScalarType) -> &'static str {
    match s {
        ScalarType::Char => "char",
        ScalarType::UChar => "uchar",
        ScalarType::Short => "short",
        ScalarType::UShort => "ushort",
        ScalarType::Int => "int",
        ScalarType::UInt => "uint",
        ScalarType::Float => "float",
        ScalarType::Double => "double",
    }
}

fn scalar_size(s: &ScalarType) -> usize {
    match s {
        ScalarType::Char | ScalarType::UChar => 1,
        ScalarType::Short | ScalarType::UShort => 2,
        ScalarType::Int | ScalarType::UInt | ScalarType::Float => 4,
        ScalarType::Double => 8,
    }
}

fn type_name(t: &PropertyType) -> String {
    match t {
        PropertyType::Scalar(s) => scalar_name(s).to_string(),
        PropertyType::List(i, e) => format!("list {} {}", scalar_name(i), scalar_name(e)),
    }
}

/// Writes `cloud` to `path`.
pub fn write_ply(
    path: impl AsRef<Path>,
    cloud: &PointCloud,
    options: PlyWriteOptions,
) -> Result<()> {
    let path = path.as_ref();
    let bytes = ply_bytes(cloud, options)?;
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

/// The PLY file for `cloud`, in memory.
pub fn ply_bytes(cloud: &PointCloud, options: PlyWriteOptions) -> Result<Vec<u8>> {
    cloud.check()?;
    let mut ply = Ply::<DefaultElement>::new();
    ply.header.encoding = match options.encoding {
        PlyEncoding::BinaryLittleEndian => Encoding::BinaryLittleEndian,
        PlyEncoding::BinaryBigEndian => Encoding::BinaryBigEndian,
        PlyEncoding::Ascii => Encoding::Ascii,
    };
    let mut vertex = ElementDef::new("vertex".to_string());
    let coord = match options.precision {
        PlyPrecision::Float => ScalarType::Float,
        PlyPrecision::Double => ScalarType::Double,
    };
    for n in ["x", "y", "z"] {
        vertex.properties.add(PropertyDef::new(
            n.to_string(),
            PropertyType::Scalar(coord.clone()),
        ));
    }
    if cloud.normals.is_some() {
        for n in ["nx", "ny", "nz"] {
            vertex.properties.add(PropertyDef::new(
                n.to_string(),
                PropertyType::Scalar(ScalarType::Float),
            ));
        }
    }
    if cloud.colors.is_some() {
        for n in ["red", "green", "blue"] {
            vertex.properties.add(PropertyDef::new(
                n.to_string(),
                PropertyType::Scalar(ScalarType::UChar),
            ));
        }
    }
    ply.header.elements.add(vertex);
    let mut elements = Vec::with_capacity(cloud.len());
    for i in 0..cloud.len() {
        let mut e = DefaultElement::new();
        for (k, n) in ["x", "y", "z"].iter().enumerate() {
            let v = cloud.xyz[i][k];
            e.insert(
                n.to_string(),
                match options.precision {
                    PlyPrecision::Float => Property::Float(v as f32),
                    PlyPrecision::Double => Property::Double(v),
                },
            );
        }
        if let Some(normals) = &cloud.normals {
            for (k, n) in ["nx", "ny", "nz"].iter().enumerate() {
                e.insert(n.to_string(), Property::Float(normals[i][k]));
            }
        }
        if let Some(colors) = &cloud.colors {
            for (k, n) in ["red", "green", "blue"].iter().enumerate() {
                e.insert(n.to_string(), Property::UChar(colors[i][k]));
            }
        }
        elements.push(e);
    }
    ply.payload.insert("vertex".to_string(), elements);
    let mut out = Vec::new();
    Writer::new()
        .write_ply(&mut out, &mut ply)
        .map_err(|e| Error::Invalid(format!("writing PLY: {e}")))?;
    Ok(out)
}

/// Reads a PLY point cloud (the `vertex` element; other elements are parsed and skipped).
pub fn read_ply(path: impl AsRef<Path>) -> Result<(PointCloud, PlyInfo)> {
    let path = path.as_ref();
    let data = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_ply(path, &data)
}

fn find_header_end(data: &[u8]) -> Option<usize> {
    let needle = b"end_header";
    let mut i = 0;
    while i + needle.len() <= data.len() {
        if &data[i..i + needle.len()] == needle && (i == 0 || data[i - 1] == b'\n') {
            let mut j = i + needle.len();
            if data.get(j) == Some(&b'\r') {
                j += 1;
            }
            if data.get(j) == Some(&b'\n') {
                return Some(j + 1);
            }
        }
        i += 1;
    }
    None
}

fn number(p: &Property) -> Option<f64> {
    Some(match *p {
        Property::Char(v) => v as f64,
        Property::UChar(v) => v as f64,
        Property::Short(v) => v as f64,
        Property::UShort(v) => v as f64,
        Property::Int(v) => v as f64,
        Property::UInt(v) => v as f64,
        Property::Float(v) => v as f64,
        Property::Double(v) => v,
        _ => return None,
    })
}

/// ply-rs-bw's message without its parser internals: the first line only (the rest holds the
/// input line and the grammar's debug dump).
fn parser_message(e: &ply_rs_bw::parser::ParseError) -> String {
    let text = e.to_string();
    let first = text.lines().next().unwrap_or("").trim();
    // "Line N: " is the parser's own count; callers say where they are themselves.
    let first = match first.strip_prefix("Line ").and_then(|r| r.split_once(": ")) {
        Some((n, m)) if n.bytes().all(|b| b.is_ascii_digit()) => m,
        _ => first,
    };
    first.trim_end_matches(['.', ' ', ',']).to_string()
}

/// Whitespace-separated tokens of a line (spaces and tabs, as PLY's grammar has them) with their
/// 1-based columns.
fn tokens_with_columns(line: &str) -> Vec<(usize, &str)> {
    let mut out = Vec::new();
    let mut start = None;
    for (i, c) in line.char_indices() {
        if c == ' ' || c == '\t' {
            if let Some(s) = start.take() {
                out.push((s, &line[s..i]));
            }
        } else if start.is_none() {
            start = Some(i);
        }
    }
    if let Some(s) = start {
        out.push((s, &line[s..]));
    }
    out.into_iter()
        .map(|(b, t)| (line[..b].chars().count() + 1, t))
        .collect()
}

const SCALAR_NAMES: [&str; 16] = [
    "char", "int8", "uchar", "uint8", "short", "int16", "ushort", "uint16", "int", "int32", "uint",
    "uint32", "float", "float32", "double", "float64",
];

fn is_ident(s: &str) -> bool {
    let mut b = s.bytes();
    matches!(b.next(), Some(c) if c.is_ascii_alphabetic() || c == b'_')
        && b.all(|c| c.is_ascii_alphanumeric() || c == b'_' || c == b'-')
}

fn is_uint(s: &str) -> bool {
    !s.is_empty() && s.bytes().all(|c| c.is_ascii_digit())
}

/// Checks the header's lines against PLY's grammar (as ply-rs-bw reads it), so that a bad header
/// is reported as `header line L, column C: expected ...` instead of the parser's internals.
fn check_header(path: &Path, header: &[u8]) -> Result<()> {
    let text = match std::str::from_utf8(header) {
        Ok(t) => t,
        Err(e) => {
            let at = e.valid_up_to();
            let line = 1 + header[..at].iter().filter(|&&b| b == b'\n').count();
            let col = at
                - header[..at]
                    .iter()
                    .rposition(|&b| b == b'\n')
                    .map_or(0, |p| p + 1)
                + 1;
            return Err(Error::corrupt(
                path,
                format!("header line {line}, column {col}"),
                at as u64,
                "the header is not ASCII text",
            ));
        }
    };
    const KEYWORDS: &str = "format, comment, obj_info, element, property or end_header";
    let mut offset = 0usize;
    let mut format: Option<(&str, &str)> = None;
    let mut have_element = false;
    for (i, raw) in text.split_inclusive('\n').enumerate() {
        let line_start = offset;
        offset += raw.len();
        let line = raw.strip_suffix('\n').unwrap_or(raw);
        let line = line.strip_suffix('\r').unwrap_or(line);
        let toks = tokens_with_columns(line);
        let end_col = line.chars().count() + 1;
        let err = |col: usize, message: String| {
            let byte = line_start
                + line
                    .char_indices()
                    .nth(col - 1)
                    .map_or(line.len(), |(b, _)| b);
            Error::corrupt(
                path,
                format!("header line {}, column {col}", i + 1),
                byte as u64,
                message,
            )
        };
        // The token at `k` (or the line's end) must satisfy `ok`; `what` says what was expected.
        let want = |k: usize, what: &str, ok: &dyn Fn(&str) -> bool| -> Result<()> {
            match toks.get(k) {
                Some(&(_, t)) if ok(t) => Ok(()),
                Some(&(c, t)) => Err(err(c, format!("expected {what}, got '{t}'"))),
                None => Err(err(end_col, format!("expected {what}, the line ends"))),
            }
        };
        let no_more = |k: usize| -> Result<()> {
            match toks.get(k) {
                Some(&(c, t)) => Err(err(c, format!("unexpected '{t}' at the end of the line"))),
                None => Ok(()),
            }
        };
        if line.starts_with([' ', '\t']) {
            return Err(err(1, "a header line may not start with whitespace".into()));
        }
        let Some(&(_, keyword)) = toks.first() else {
            return Err(err(1, format!("expected {KEYWORDS}, the line is empty")));
        };
        if i == 0 {
            if keyword != "ply" {
                return Err(err(1, format!("expected 'ply', got '{keyword}'")));
            }
            no_more(1)?;
            continue;
        }
        let scalar = |t: &str| SCALAR_NAMES.contains(&t);
        let scalars = "a property type (char, uchar, short, ushort, int, uint, float, double, int8 ... float64)";
        match keyword {
            "comment" | "obj_info" => {}
            "format" => {
                want(
                    1,
                    "ascii, binary_little_endian or binary_big_endian",
                    &|t| matches!(t, "ascii" | "binary_little_endian" | "binary_big_endian"),
                )?;
                want(2, "a version such as 1.0", &|t| {
                    t.split_once('.').is_some_and(|(a, b)| {
                        is_uint(a)
                            && is_uint(b)
                            && a.parse::<u16>().is_ok()
                            && b.parse::<u8>().is_ok()
                    })
                })?;
                no_more(3)?;
                let this = (toks[1].1, toks[2].1);
                match format {
                    Some(f) if f != this => {
                        return Err(err(
                            1,
                            format!(
                                "a second format line ({} {}) contradicts the first ({} {})",
                                this.0, this.1, f.0, f.1
                            ),
                        ))
                    }
                    _ => format = Some(this),
                }
            }
            "element" => {
                want(1, "an element name", &is_ident)?;
                want(2, "the element count (a non-negative integer)", &|t| {
                    is_uint(t) && t.parse::<usize>().is_ok()
                })?;
                no_more(3)?;
                have_element = true;
            }
            "property" => {
                if !have_element {
                    return Err(err(1, "a property before any 'element' line".into()));
                }
                let name_at = if toks.get(1).map(|t| t.1) == Some("list") {
                    want(2, "the list's count type", &scalar)?;
                    want(3, "the list's item type", &scalar)?;
                    4
                } else {
                    want(1, &format!("{scalars} or 'list'"), &scalar)?;
                    2
                };
                want(name_at, "a property name", &is_ident)?;
                no_more(name_at + 1)?;
            }
            "end_header" => {
                no_more(1)?;
                if format.is_none() {
                    return Err(err(1, "no 'format' line before 'end_header'".into()));
                }
                return Ok(());
            }
            "ply" => return Err(err(1, "'ply' may only be the first line".into())),
            other => return Err(err(1, format!("expected {KEYWORDS}, got '{other}'"))),
        }
    }
    Ok(())
}

/// A number as PLY's ASCII grammar has them: `[-+]digits[.digits][e[-+]digits]`.
fn is_ply_number(t: &str) -> bool {
    let b = t.as_bytes();
    let mut i = 0;
    if matches!(b.first(), Some(b'-' | b'+')) {
        i += 1;
    }
    let digits = |i: &mut usize| {
        let s = *i;
        while *i < b.len() && b[*i].is_ascii_digit() {
            *i += 1;
        }
        *i > s
    };
    if !digits(&mut i) {
        return false;
    }
    if b.get(i) == Some(&b'.') {
        i += 1;
        if !digits(&mut i) {
            return false;
        }
    }
    if matches!(b.get(i), Some(b'e' | b'E')) {
        i += 1;
        if matches!(b.get(i), Some(b'-' | b'+')) {
            i += 1;
        }
        if !digits(&mut i) {
            return false;
        }
    }
    i == b.len()
}

/// Whether `t` reads as a value of `s` the way ply-rs-bw reads it (Rust's `FromStr`).
fn fits_scalar(t: &str, s: &ScalarType) -> bool {
    match s {
        ScalarType::Char => t.parse::<i8>().is_ok(),
        ScalarType::UChar => t.parse::<u8>().is_ok(),
        ScalarType::Short => t.parse::<i16>().is_ok(),
        ScalarType::UShort => t.parse::<u16>().is_ok(),
        ScalarType::Int => t.parse::<i32>().is_ok(),
        ScalarType::UInt => t.parse::<u32>().is_ok(),
        ScalarType::Float => t.parse::<f32>().is_ok(),
        ScalarType::Double => t.parse::<f64>().is_ok(),
    }
}

fn expected_scalar(s: &ScalarType) -> &'static str {
    match s {
        ScalarType::Char => "an integer -128..127",
        ScalarType::UChar => "an integer 0..255",
        ScalarType::Short => "an integer -32768..32767",
        ScalarType::UShort => "an integer 0..65535",
        ScalarType::Int => "a 32-bit integer",
        ScalarType::UInt => "a 32-bit unsigned integer",
        ScalarType::Float | ScalarType::Double => "a number",
    }
}

/// Checks one ASCII element line against its definition; `Err((column, message))`.
fn check_ascii_element(line: &str, def: &ElementDef) -> std::result::Result<(), (usize, String)> {
    let toks = tokens_with_columns(line);
    let end_col = line.chars().count() + 1;
    let mut it = toks.iter();
    let mut take = |what: String, ok: &dyn Fn(&str) -> bool| match it.next() {
        Some(&(_, t)) if is_ply_number(t) && ok(t) => Ok(t),
        Some(&(c, t)) => Err((c, format!("expected {what}, got '{t}'"))),
        None => Err((end_col, format!("expected {what}, the line ends"))),
    };
    for p in def.properties.values() {
        match &p.data_type {
            PropertyType::Scalar(s) => {
                take(
                    format!(
                        "{} for property '{}' ({})",
                        expected_scalar(s),
                        p.name,
                        scalar_name(s)
                    ),
                    &|t| fits_scalar(t, s),
                )?;
            }
            PropertyType::List(_, item) => {
                let n = take(
                    format!("the item count of list property '{}'", p.name),
                    &|t| t.parse::<usize>().is_ok(),
                )?;
                let n: usize = n.parse().unwrap_or(0);
                for k in 0..n {
                    take(
                        format!(
                            "{} for item {} of {n} of list property '{}' ({})",
                            expected_scalar(item),
                            k + 1,
                            p.name,
                            scalar_name(item)
                        ),
                        &|t| fits_scalar(t, item),
                    )?;
                }
            }
        }
    }
    Ok(())
}

/// Parses PLY bytes; `path` is used in errors.
pub fn parse_ply(path: &Path, data: &[u8]) -> Result<(PointCloud, PlyInfo)> {
    let parser = Parser::<DefaultElement>::new();
    let (header, header_len) = read_header(path, data, &parser)?;
    let info = ply_info(&header, header_len);
    let mut cloud = empty_cloud(path, &header)?;
    let file = PlyFile {
        path,
        data,
        header_len,
        header: &header,
        parser: &parser,
    };
    match header.encoding {
        Encoding::Ascii => file.read_ascii_payload(&mut cloud)?,
        Encoding::BinaryLittleEndian | Encoding::BinaryBigEndian => {
            file.read_binary_payload(&mut cloud)?
        }
    }
    Ok((cloud, info))
}

/// The header (`ply` magic through `end_header`), checked line by line, and its length in bytes.
fn read_header(
    path: &Path,
    data: &[u8],
    parser: &Parser<DefaultElement>,
) -> Result<(Header, usize)> {
    if !data.starts_with(b"ply") {
        return Err(Error::corrupt(
            path,
            "header",
            0,
            "not a PLY file (no 'ply' magic)",
        ));
    }
    let header_len = find_header_end(data)
        .ok_or_else(|| Error::corrupt(path, "header", data.len() as u64, "no 'end_header' line"))?;
    check_header(path, &data[..header_len])?;
    let header: Header = parser
        .read_header(&mut Reader::new(&data[..header_len]))
        .map_err(|e| {
            Error::corrupt(
                path,
                "header",
                0,
                format!("bad PLY header: {}", parser_message(&e)),
            )
        })?;
    Ok((header, header_len))
}

fn ply_info(header: &Header, header_len: usize) -> PlyInfo {
    let encoding = match header.encoding {
        Encoding::Ascii => PlyEncoding::Ascii,
        Encoding::BinaryLittleEndian => PlyEncoding::BinaryLittleEndian,
        Encoding::BinaryBigEndian => PlyEncoding::BinaryBigEndian,
    };
    PlyInfo {
        encoding,
        elements: header
            .elements
            .values()
            .map(|e| PlyElementInfo {
                name: e.name.clone(),
                count: e.count,
                properties: e
                    .properties
                    .values()
                    .map(|p| (p.name.clone(), type_name(&p.data_type)))
                    .collect(),
            })
            .collect(),
        comments: header.comments.clone(),
        header_len,
    }
}

/// A cloud with normals and colours exactly when the vertex element has all three scalar
/// properties of each; the vertex element must have scalar x, y, z.
fn empty_cloud(path: &Path, header: &Header) -> Result<PointCloud> {
    let vertex_def = header
        .elements
        .get("vertex")
        .ok_or_else(|| Error::corrupt(path, "header", 0, "no 'vertex' element"))?;
    let is_scalar = |name: &str| {
        matches!(
            vertex_def.properties.get(name).map(|p| &p.data_type),
            Some(PropertyType::Scalar(_))
        )
    };
    if let Some(c) = ["x", "y", "z"].into_iter().find(|c| !is_scalar(c)) {
        return Err(Error::corrupt(
            path,
            "header",
            0,
            format!("vertex element has no scalar property '{c}'"),
        ));
    }
    let has = |names: [&str; 3]| names.iter().all(|n| is_scalar(n));
    Ok(PointCloud {
        xyz: Vec::new(),
        normals: has(["nx", "ny", "nz"]).then(Vec::new),
        colors: has(["red", "green", "blue"]).then(Vec::new),
    })
}

impl PointCloud {
    /// Appends one vertex element (absent properties read as 0, colours clamped to 0-255).
    fn push_vertex(&mut self, e: &DefaultElement) {
        let g = |n: &str| e.get(n).and_then(number).unwrap_or(0.0);
        self.xyz.push([g("x"), g("y"), g("z")]);
        if let Some(v) = self.normals.as_mut() {
            v.push([g("nx") as f32, g("ny") as f32, g("nz") as f32]);
        }
        if let Some(v) = self.colors.as_mut() {
            v.push([
                g("red").clamp(0.0, 255.0) as u8,
                g("green").clamp(0.0, 255.0) as u8,
                g("blue").clamp(0.0, 255.0) as u8,
            ]);
        }
    }
}

/// A PLY file being read: its bytes, where the payload starts, and the parsed header.
#[derive(Clone, Copy)]
struct PlyFile<'a> {
    path: &'a Path,
    data: &'a [u8],
    header_len: usize,
    header: &'a Header,
    parser: &'a Parser<DefaultElement>,
}

impl PlyFile<'_> {
    /// The ASCII payload: one element per non-blank line, each checked against its definition
    /// (errors give the byte offset, line and column), nothing after the last declared element.
    fn read_ascii_payload(&self, cloud: &mut PointCloud) -> Result<()> {
        let text = std::str::from_utf8(&self.data[self.header_len..]).map_err(|e| {
            Error::corrupt(
                self.path,
                "payload",
                (self.header_len + e.valid_up_to()) as u64,
                "ASCII payload is not UTF-8",
            )
        })?;
        // Lines with their byte offsets and 1-based line numbers in the file; blank lines
        // carry no element.
        let header_lines = self.data[..self.header_len]
            .iter()
            .filter(|&&b| b == b'\n')
            .count();
        let mut lines = text
            .split('\n')
            .enumerate()
            .scan(self.header_len, |off, (n, l)| {
                let start = *off;
                *off += l.len() + 1;
                Some((start, header_lines + n + 1, l.trim()))
            });
        for def in self.header.elements.values() {
            for i in 0..def.count {
                let record = || format!("element '{}' {} of {}", def.name, i + 1, def.count);
                let Some((off, line_no, line)) = lines.by_ref().find(|(_, _, l)| !l.is_empty())
                else {
                    return Err(Error::corrupt(
                        self.path,
                        record(),
                        self.data.len() as u64,
                        format!(
                            "file ends after {i} of the {} '{}' elements the header declares",
                            def.count, def.name
                        ),
                    ));
                };
                check_ascii_element(line, def).map_err(|(col, message)| {
                    Error::corrupt(
                        self.path,
                        record(),
                        off as u64,
                        format!("line {line_no}, column {col}: {message}"),
                    )
                })?;
                let e = self.parser.read_ascii_element(line, def).map_err(|err| {
                    Error::corrupt(
                        self.path,
                        record(),
                        off as u64,
                        format!("line {line_no}: {}", parser_message(&err)),
                    )
                })?;
                if def.name == "vertex" {
                    cloud.push_vertex(&e);
                }
            }
        }
        if let Some((off, _, l)) = lines.find(|(_, _, l)| !l.is_empty()) {
            return Err(Error::corrupt(
                self.path,
                "payload",
                off as u64,
                format!(
                    "data after the last declared element (header counts too small?): '{}'",
                    l.chars().take(40).collect::<String>()
                ),
            ));
        }
        Ok(())
    }

    /// The binary payload (either byte order): each element's declared count checked against the
    /// bytes left before reading it, nothing after the last declared element.
    fn read_binary_payload(&self, cloud: &mut PointCloud) -> Result<()> {
        let payload = &self.data[self.header_len..];
        let mut cursor = Cursor::new(payload);
        for def in self.header.elements.values() {
            let min_size: usize = def
                .properties
                .values()
                .map(|p| match &p.data_type {
                    PropertyType::Scalar(s) => scalar_size(s),
                    PropertyType::List(i, _) => scalar_size(i),
                })
                .sum();
            let remaining = payload.len() - cursor.position() as usize;
            let at = self.header_len as u64 + cursor.position();
            if (min_size == 0 && def.count > 1 << 20)
                || (min_size > 0 && def.count > remaining / min_size)
            {
                return Err(Error::corrupt(
                    self.path,
                    format!("element '{}'", def.name),
                    at,
                    format!(
                        "header declares {} '{}' elements of at least {min_size} bytes but only {remaining} bytes follow",
                        def.count, def.name
                    ),
                ));
            }
            for i in 0..def.count {
                let at = self.header_len as u64 + cursor.position();
                let r = if self.header.encoding == Encoding::BinaryLittleEndian {
                    self.parser.read_little_endian_element(&mut cursor, def)
                } else {
                    self.parser.read_big_endian_element(&mut cursor, def)
                };
                let e = r.map_err(|err| {
                    Error::corrupt(
                        self.path,
                        format!("element '{}' {} of {}", def.name, i + 1, def.count),
                        at,
                        parser_message(&err),
                    )
                })?;
                if def.name == "vertex" {
                    cloud.push_vertex(&e);
                }
            }
        }
        let used = cursor.position() as usize;
        if used != payload.len() {
            return Err(Error::corrupt(
                self.path,
                "payload",
                (self.header_len + used) as u64,
                format!(
                    "{} bytes after the last declared element (header counts too small?)",
                    payload.len() - used
                ),
            ));
        }
        Ok(())
    }
}

/// Per-channel colour statistics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColorStats {
    /// Mean per channel (R, G, B; 0-255).
    pub mean: [f64; 3],
    /// Standard deviation per channel.
    pub std: [f64; 3],
    /// Smallest value per channel.
    pub min: [u8; 3],
    /// Largest value per channel.
    pub max: [u8; 3],
}

/// Nearest-neighbour distances (over all points, or an evenly spaced sample of large clouds).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpacingStats {
    /// Points whose nearest neighbour was searched.
    pub samples: usize,
    /// Mean nearest-neighbour distance (model units).
    pub mean: f64,
    /// Median nearest-neighbour distance.
    pub median: f64,
    /// Smallest nearest-neighbour distance.
    pub min: f64,
    /// Largest nearest-neighbour distance.
    pub max: f64,
}

/// What `endosfm ply inspect` prints.
#[derive(Debug, Clone, PartialEq)]
pub struct CloudStats {
    /// Number of points.
    pub count: usize,
    /// Per-axis minimum of the positions.
    pub bbox_min: [f64; 3],
    /// Per-axis maximum of the positions.
    pub bbox_max: [f64; 3],
    /// Mean position.
    pub centroid: [f64; 3],
    /// bbox_max - bbox_min.
    pub extent: [f64; 3],
    /// Colour statistics, when the cloud has colours.
    pub colors: Option<ColorStats>,
    /// Nearest-neighbour spacing (`None` below two points).
    pub spacing: Option<SpacingStats>,
}

/// At most this many nearest-neighbour queries (evenly spaced through the cloud).
const MAX_NN_SAMPLES: usize = 200_000;

/// Statistics of a cloud (None fields without points / colours / at least two points).
pub fn cloud_stats(cloud: &PointCloud) -> CloudStats {
    let n = cloud.len();
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    let mut sum = [0.0; 3];
    for p in &cloud.xyz {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
            sum[k] += p[k];
        }
    }
    if n == 0 {
        lo = [0.0; 3];
        hi = [0.0; 3];
    }
    let centroid = sum.map(|s| if n == 0 { 0.0 } else { s / n as f64 });
    let colors = cloud.colors.as_ref().filter(|c| !c.is_empty()).map(|c| {
        let mut mean = [0.0; 3];
        let mut sq = [0.0; 3];
        let mut min = [255u8; 3];
        let mut max = [0u8; 3];
        for col in c {
            for k in 0..3 {
                mean[k] += col[k] as f64;
                sq[k] += (col[k] as f64).powi(2);
                min[k] = min[k].min(col[k]);
                max[k] = max[k].max(col[k]);
            }
        }
        let m = c.len() as f64;
        let mean = mean.map(|v| v / m);
        let std = std::array::from_fn(|k| (sq[k] / m - mean[k] * mean[k]).max(0.0).sqrt());
        ColorStats {
            mean,
            std,
            min,
            max,
        }
    });
    let spacing = (n >= 2).then(|| nearest_neighbour_spacing(&cloud.xyz, lo, hi));
    CloudStats {
        count: n,
        bbox_min: lo,
        bbox_max: hi,
        centroid,
        extent: std::array::from_fn(|k| hi[k] - lo[k]),
        colors,
        spacing,
    }
}

fn nearest_neighbour_spacing(pts: &[[f64; 3]], lo: [f64; 3], hi: [f64; 3]) -> SpacingStats {
    let n = pts.len();
    let extent = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
    let mut dists = Vec::new();
    let step = n.div_ceil(MAX_NN_SAMPLES).max(1);
    if extent == 0.0 || !extent.is_finite() {
        dists = vec![0.0; n.div_ceil(step)];
    } else {
        // Uniform grid with about one point per cell; rings of cells are searched outwards until
        // the next ring cannot hold anything closer than the best found.
        let cell = (extent / (n as f64).cbrt()).max(extent * 1e-9);
        let key = |p: &[f64; 3]| -> [i64; 3] {
            std::array::from_fn(|k| ((p[k] - lo[k]) / cell).floor() as i64)
        };
        let mut grid: HashMap<[i64; 3], Vec<u32>> = HashMap::new();
        for (i, p) in pts.iter().enumerate() {
            grid.entry(key(p)).or_default().push(i as u32);
        }
        let dims: [i64; 3] = std::array::from_fn(|k| ((hi[k] - lo[k]) / cell).floor() as i64 + 1);
        let max_ring = dims.iter().copied().max().unwrap_or(1);
        for i in (0..n).step_by(step) {
            let p = &pts[i];
            let c = key(p);
            let mut best = f64::INFINITY;
            for r in 0..=max_ring {
                for dx in -r..=r {
                    for dy in -r..=r {
                        for dz in -r..=r {
                            if dx.abs().max(dy.abs()).max(dz.abs()) != r {
                                continue;
                            }
                            if let Some(list) = grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) {
                                for &j in list {
                                    if j as usize != i {
                                        let q = &pts[j as usize];
                                        let d = ((p[0] - q[0]).powi(2)
                                            + (p[1] - q[1]).powi(2)
                                            + (p[2] - q[2]).powi(2))
                                        .sqrt();
                                        best = best.min(d);
                                    }
                                }
                            }
                        }
                    }
                }
                if best <= r as f64 * cell {
                    break;
                }
            }
            dists.push(best);
        }
    }
    dists.sort_by(|a, b| a.total_cmp(b));
    let m = dists.len();
    let median = if m % 2 == 1 {
        dists[m / 2]
    } else {
        0.5 * (dists[m / 2 - 1] + dists[m / 2])
    };
    SpacingStats {
        samples: m,
        mean: dists.iter().sum::<f64>() / m as f64,
        median,
        min: dists[0],
        max: dists[m - 1],
    }
}

/// Renders three orthographic views side by side — top (X right, Y down), front (X right, Z up)
/// and side (Y right, Z up) — each `panel` pixels square, at one common scale, points drawn
/// back to front in their colours (grey when the cloud has none).
pub fn render_preview(cloud: &PointCloud, panel: u32) -> image::RgbImage {
    let panel = panel.max(16);
    let margin = 8u32;
    let width = 3 * panel + 4 * margin;
    let height = panel + 2 * margin;
    let mut img = image::RgbImage::from_pixel(width, height, image::Rgb([24, 24, 28]));
    // Robust scale: ignore the outermost 1% per axis so a few outliers do not shrink the cloud.
    let robust: Vec<(f64, f64)> = (0..3)
        .map(|k| {
            let mut v: Vec<f64> = cloud.xyz.iter().map(|p| p[k]).collect();
            if v.is_empty() {
                return (0.0, 1.0);
            }
            v.sort_by(|a, b| a.total_cmp(b));
            let a = v[(v.len() - 1) / 100];
            let b = v[v.len() - 1 - (v.len() - 1) / 100];
            (a, b)
        })
        .collect();
    let span = robust
        .iter()
        .map(|(a, b)| b - a)
        .fold(0.0, f64::max)
        .max(1e-12)
        * 1.05;
    let center: Vec<f64> = robust.iter().map(|(a, b)| 0.5 * (a + b)).collect();
    // (horizontal axis, vertical axis, flip vertical, depth axis, depth sign: larger = nearer).
    let views: [(usize, usize, bool, usize, f64); 3] = [
        (0, 1, false, 2, -1.0),
        (0, 2, true, 1, -1.0),
        (1, 2, true, 0, 1.0),
    ];
    for (v, &(ax, ay, flip, az, dsign)) in views.iter().enumerate() {
        let x0 = margin + v as u32 * (panel + margin);
        let y0 = margin;
        // Panel frame.
        for t in 0..panel {
            for (x, y) in [
                (x0 + t, y0),
                (x0 + t, y0 + panel - 1),
                (x0, y0 + t),
                (x0 + panel - 1, y0 + t),
            ] {
                img.put_pixel(x, y, image::Rgb([70, 70, 80]));
            }
        }
        let mut order: Vec<usize> = (0..cloud.len()).collect();
        order.sort_by(|&a, &b| (dsign * cloud.xyz[a][az]).total_cmp(&(dsign * cloud.xyz[b][az])));
        let s = (panel as f64 - 4.0) / span;
        for i in order {
            let p = cloud.xyz[i];
            let u = (p[ax] - center[ax]) * s + panel as f64 / 2.0;
            let mut w = (p[ay] - center[ay]) * s;
            if flip {
                w = -w;
            }
            let w = w + panel as f64 / 2.0;
            if !(1.0..panel as f64 - 2.0).contains(&u) || !(1.0..panel as f64 - 2.0).contains(&w) {
                continue;
            }
            let c = cloud.colors.as_ref().map_or([200, 200, 200], |c| c[i]);
            let (px, py) = (x0 + u as u32, y0 + w as u32);
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                img.put_pixel(px + dx, py + dy, image::Rgb(c));
            }
        }
    }
    img
}

#[cfg(test)]
mod tests;
