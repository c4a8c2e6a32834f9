//! Little-endian cursor over an in-memory file or blob that reports the exact byte offset of a
//! short read. Records are described lazily (kind + index) so reading millions of records does not
//! format a string per record.

use std::path::Path;

use crate::error::Error;

pub(crate) struct ByteReader<'a> {
    data: &'a [u8],
    pos: usize,
    path: &'a Path,
    /// Offset of `data[0]` in the file (non-zero when parsing a payload after a header).
    base: u64,
    record_kind: &'static str,
    record_index: u64,
    record_total: u64,
}

impl<'a> ByteReader<'a> {
    pub(crate) fn new(data: &'a [u8], path: &'a Path) -> Self {
        ByteReader {
            data,
            pos: 0,
            path,
            base: 0,
            record_kind: "header",
            record_index: 0,
            record_total: 0,
        }
    }

    /// Sets the record that subsequent errors name (`index` is 0-based, printed 1-based).
    pub(crate) fn set_record(&mut self, kind: &'static str, index: u64, total: u64) {
        self.record_kind = kind;
        self.record_index = index;
        self.record_total = total;
    }

    pub(crate) fn offset(&self) -> u64 {
        self.base + self.pos as u64
    }

    pub(crate) fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }

    pub(crate) fn is_empty(&self) -> bool {
        self.pos == self.data.len()
    }

    pub(crate) fn record_name(&self) -> String {
        if self.record_total == 0 {
            self.record_kind.to_string()
        } else {
            format!(
                "{} {} of {}",
                self.record_kind,
                self.record_index + 1,
                self.record_total
            )
        }
    }

    /// An error at the current offset for the current record.
    pub(crate) fn error(&self, message: impl Into<String>) -> Error {
        Error::corrupt(self.path, self.record_name(), self.offset(), message)
    }

    /// An error at an explicit offset (e.g. the start of a field already consumed).
    pub(crate) fn error_at(&self, offset: u64, message: impl Into<String>) -> Error {
        Error::corrupt(self.path, self.record_name(), offset, message)
    }

    pub(crate) fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], Error> {
        if self.remaining() < n {
            return Err(self.error(format!(
                "unexpected end of data reading {what}: need {n} bytes, {} left",
                self.remaining()
            )));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N], Error> {
        let s = self.take(N, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    pub(crate) fn u8(&mut self, what: &str) -> Result<u8, Error> {
        Ok(self.array::<1>(what)?[0])
    }
    pub(crate) fn u32(&mut self, what: &str) -> Result<u32, Error> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    pub(crate) fn i32(&mut self, what: &str) -> Result<i32, Error> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }
    pub(crate) fn u64(&mut self, what: &str) -> Result<u64, Error> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }
    pub(crate) fn f64(&mut self, what: &str) -> Result<f64, Error> {
        Ok(f64::from_le_bytes(self.array(what)?))
    }

    /// A count that is about to size a loop over records of at least `min_record_bytes` each:
    /// rejected when the remaining data cannot hold that many, so a corrupt count never triggers a
    /// huge allocation.
    pub(crate) fn count(&mut self, what: &str, min_record_bytes: usize) -> Result<u64, Error> {
        let at = self.offset();
        let n = self.u64(what)?;
        let capacity = (self.remaining() / min_record_bytes.max(1)) as u64;
        if n > capacity {
            return Err(self.error_at(
                at,
                format!(
                    "{what} is {n} but only {} bytes follow (at most {capacity} records)",
                    self.remaining()
                ),
            ));
        }
        Ok(n)
    }

    /// A NUL-terminated UTF-8 string.
    pub(crate) fn cstring(&mut self, what: &str) -> Result<String, Error> {
        let at = self.offset();
        let rest = &self.data[self.pos..];
        let Some(len) = rest.iter().position(|&b| b == 0) else {
            return Err(self.error(format!(
                "unterminated {what}: no NUL byte before the end of the data"
            )));
        };
        let s = std::str::from_utf8(&rest[..len])
            .map_err(|e| self.error_at(at, format!("{what} is not UTF-8: {e}")))?
            .to_string();
        self.pos += len + 1;
        Ok(s)
    }
}

/// Appends little-endian values to a byte buffer.
pub(crate) trait PutLe {
    fn put_u8(&mut self, v: u8);
    fn put_u32(&mut self, v: u32);
    fn put_i32(&mut self, v: i32);
    fn put_u64(&mut self, v: u64);
    fn put_f64(&mut self, v: f64);
}

impl PutLe for Vec<u8> {
    fn put_u8(&mut self, v: u8) {
        self.push(v);
    }
    fn put_u32(&mut self, v: u32) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn put_i32(&mut self, v: i32) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn put_u64(&mut self, v: u64) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn put_f64(&mut self, v: f64) {
        self.extend_from_slice(&v.to_le_bytes());
    }
}

/// Appends `x` formatted like C's `%.17g` (identical to `endosfm_geometry::format_g17`) without
/// allocating: one exact 17-digit formatting into `scratch`, then the digits are laid out in
/// fixed or exponent form. Text models print millions of numbers, so this matters.
pub(crate) fn push_g17(out: &mut String, x: f64, scratch: &mut String) {
    use std::fmt::Write as _;
    if !x.is_finite() || x == 0.0 {
        out.push_str(&endosfm_geometry::format_g17(x));
        return;
    }
    scratch.clear();
    let _ = write!(scratch, "{:.16e}", x);
    let (mantissa, exp) = scratch.split_once('e').expect("exponent present");
    let exp: i32 = exp.parse().expect("integer exponent");
    let (neg, mantissa) = match mantissa.strip_prefix('-') {
        Some(m) => (true, m),
        None => (false, mantissa),
    };
    let mut digits = [0u8; 17];
    let mut n = 0;
    for b in mantissa.bytes().filter(|b| b.is_ascii_digit()) {
        if n < 17 {
            digits[n] = b;
            n += 1;
        }
    }
    while n > 1 && digits[n - 1] == b'0' {
        n -= 1;
    }
    let d = |i: usize| digits[i] as char;
    if neg {
        out.push('-');
    }
    if !(-4..17).contains(&exp) {
        out.push(d(0));
        if n > 1 {
            out.push('.');
            (1..n).for_each(|i| out.push(d(i)));
        }
        let _ = write!(out, "e{}{:02}", if exp < 0 { '-' } else { '+' }, exp.abs());
    } else if exp >= 0 {
        let int_len = exp as usize + 1;
        (0..int_len).for_each(|i| out.push(if i < n { d(i) } else { '0' }));
        if n > int_len {
            out.push('.');
            (int_len..n).for_each(|i| out.push(d(i)));
        }
    } else {
        out.push_str("0.");
        (0..(-exp - 1)).for_each(|_| out.push('0'));
        (0..n).for_each(|i| out.push(d(i)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn push_g17_equals_format_g17() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let (mut out, mut scratch) = (String::new(), String::new());
        let mut values = vec![
            0.0,
            -0.0,
            1.0,
            1280.0,
            0.05,
            1e-4,
            9.99999e-5,
            1e16,
            1e17,
            123456789012345678.0,
            -2.5e-300,
            f64::MAX,
        ];
        for _ in 0..20000 {
            let m: f64 = rng.random_range(-10.0..10.0);
            values.push(m * 10f64.powi(rng.random_range(-25..25)));
            values.push(rng.random_range(-5000i32..5000) as f64 / 4.0);
        }
        for x in values {
            out.clear();
            push_g17(&mut out, x, &mut scratch);
            assert_eq!(out, endosfm_geometry::format_g17(x), "{x:e}");
        }
    }

    #[test]
    fn short_reads_name_the_offset() {
        let data = [1u8, 0, 0];
        let p = Path::new("x.bin");
        let mut r = ByteReader::new(&data, p);
        r.set_record("camera", 0, 4);
        assert_eq!(r.u8("a").unwrap(), 1);
        let e = r.u32("model").unwrap_err().to_string();
        assert!(
            e.contains("x.bin") && e.contains("camera 1 of 4") && e.contains("byte offset 1"),
            "{e}"
        );
    }
}
