//! CDR as ROS 2 puts it on the wire: the 4-byte encapsulation header `00 01 00 00`
//! (plain CDR, little endian), then every field in declaration order, each primitive
//! aligned to its own size counted from the end of the header (OMG CDR / XCDR1).
//! Strings are a u32 length that counts the terminating NUL, the bytes, and the NUL;
//! sequences a u32 element count, then the elements.

/// The encapsulation header of a little-endian plain-CDR payload.
pub const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Writes one CDR payload.
#[derive(Debug, Clone)]
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::new()
    }
}

impl CdrWriter {
    /// A payload that holds only its encapsulation header.
    pub fn new() -> Self {
        let mut buf = Vec::with_capacity(256);
        buf.extend_from_slice(&CDR_LE);
        CdrWriter { buf }
    }

    fn align(&mut self, n: usize) {
        let offset = self.buf.len() - CDR_LE.len();
        let pad = (n - offset % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// A string: length with the NUL, bytes, NUL.
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    /// The element count that starts a sequence.
    pub fn sequence_len(&mut self, n: usize) {
        self.u32(n as u32);
    }

    pub fn f64_sequence(&mut self, v: &[f64]) {
        self.sequence_len(v.len());
        for &x in v {
            self.f64(x);
        }
    }

    pub fn string_sequence<S: AsRef<str>>(&mut self, v: &[S]) {
        self.sequence_len(v.len());
        for s in v {
            self.string(s.as_ref());
        }
    }

    /// The payload.
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// Why a payload did not read (only used to check payloads; Strata writes ROS 2 messages,
/// it does not take any).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CdrError {
    /// Not the little-endian plain-CDR header.
    Header([u8; 4]),
    /// The payload ends inside the field at this offset.
    Truncated(usize),
    /// A string without its NUL, or not UTF-8, at this offset.
    BadString(usize),
}

/// Reads a CDR payload field by field, mirroring [`CdrWriter`].
pub struct CdrReader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> CdrReader<'a> {
    pub fn new(buf: &'a [u8]) -> Result<Self, CdrError> {
        match buf.get(..4) {
            Some(h) if h == CDR_LE => Ok(CdrReader { buf, pos: 4 }),
            Some(h) => Err(CdrError::Header([h[0], h[1], h[2], h[3]])),
            None => Err(CdrError::Truncated(0)),
        }
    }

    fn take(&mut self, align: usize, n: usize) -> Result<&'a [u8], CdrError> {
        let offset = self.pos - 4;
        self.pos += (align - offset % align) % align;
        let s = self.buf.get(self.pos..self.pos + n).ok_or(CdrError::Truncated(self.pos))?;
        self.pos += n;
        Ok(s)
    }

    pub fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.take(1, 1)?[0])
    }

    pub fn i32(&mut self) -> Result<i32, CdrError> {
        Ok(i32::from_le_bytes(self.take(4, 4)?.try_into().unwrap()))
    }

    pub fn u32(&mut self) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.take(4, 4)?.try_into().unwrap()))
    }

    pub fn f64(&mut self) -> Result<f64, CdrError> {
        Ok(f64::from_le_bytes(self.take(8, 8)?.try_into().unwrap()))
    }

    pub fn string(&mut self) -> Result<String, CdrError> {
        let at = self.pos;
        let n = self.u32()? as usize;
        let bytes = self.take(1, n)?;
        match bytes.split_last() {
            Some((0, text)) => String::from_utf8(text.to_vec()).map_err(|_| CdrError::BadString(at)),
            _ => Err(CdrError::BadString(at)),
        }
    }

    pub fn f64_sequence(&mut self) -> Result<Vec<f64>, CdrError> {
        let n = self.u32()? as usize;
        (0..n).map(|_| self.f64()).collect()
    }

    pub fn string_sequence(&mut self) -> Result<Vec<String>, CdrError> {
        let n = self.u32()? as usize;
        (0..n).map(|_| self.string()).collect()
    }

    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.buf.len().saturating_sub(self.pos)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_string_is_length_with_nul_bytes_and_nul_after_the_header() {
        let mut w = CdrWriter::new();
        w.string("hi");
        assert_eq!(w.finish(), vec![0, 1, 0, 0, 3, 0, 0, 0, b'h', b'i', 0]);
    }

    #[test]
    fn a_double_after_a_byte_is_aligned_to_eight_from_the_end_of_the_header() {
        let mut w = CdrWriter::new();
        w.u8(7);
        w.f64(1.0);
        let b = w.finish();
        // Header, the byte, 7 bytes of padding, then the double at body offset 8.
        assert_eq!(b.len(), 4 + 8 + 8);
        assert_eq!(b[4], 7);
        assert!(b[5..12].iter().all(|&x| x == 0));
        assert_eq!(&b[12..], &1.0f64.to_le_bytes());
    }

    #[test]
    fn what_is_written_reads_back() {
        let mut w = CdrWriter::new();
        w.i32(-5);
        w.string("lwr_joint_1");
        w.f64_sequence(&[0.5, -1.25]);
        w.string_sequence(&["a", "bc"]);
        w.u8(2);
        let b = w.finish();
        let mut r = CdrReader::new(&b).unwrap();
        assert_eq!(r.i32().unwrap(), -5);
        assert_eq!(r.string().unwrap(), "lwr_joint_1");
        assert_eq!(r.f64_sequence().unwrap(), vec![0.5, -1.25]);
        assert_eq!(r.string_sequence().unwrap(), vec!["a".to_owned(), "bc".to_owned()]);
        assert_eq!(r.u8().unwrap(), 2);
        assert_eq!(r.remaining(), 0);
    }

    #[test]
    fn bad_payloads_are_refused_with_where() {
        assert_eq!(CdrReader::new(&[0, 0, 0, 0]).err(), Some(CdrError::Header([0, 0, 0, 0])));
        let mut w = CdrWriter::new();
        w.string("abc");
        let mut b = w.finish();
        b.pop(); // the NUL
        assert_eq!(CdrReader::new(&b).unwrap().string(), Err(CdrError::Truncated(8)));
        let mut w = CdrWriter::new();
        w.u32(2);
        w.u8(b'x');
        w.u8(b'y');
        assert_eq!(CdrReader::new(&w.finish()).unwrap().string(), Err(CdrError::BadString(4)));
    }
}
