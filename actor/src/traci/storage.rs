//! TraCI's value encoding: big-endian integers and doubles, strings as an `i32` byte length and
//! UTF-8 bytes, and a command length that is one byte, or a zero byte and an `i32` when longer.

/// A reply that does not decode: too short, a wrong type code, a bad length or bad UTF-8.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("reply ends at byte {len}, {needed} more bytes needed at byte {at}")]
    Truncated { at: usize, needed: usize, len: usize },
    #[error("negative or oversized length {value} at byte {at}")]
    BadLength { at: usize, value: i64 },
    #[error("expected type 0x{expected:02x} at byte {at}, found 0x{found:02x}")]
    WrongType { at: usize, expected: u8, found: u8 },
    #[error("string at byte {at} is not UTF-8")]
    BadUtf8 { at: usize },
    #[error("expected reply to command 0x{expected:02x}, found 0x{found:02x} at byte {at}")]
    WrongCommand { at: usize, expected: u8, found: u8 },
    #[error("unexpected type 0x{found:02x} at byte {at}")]
    UnknownType { at: usize, found: u8 },
}

/// Type codes of typed values.
pub mod ty {
    pub const UBYTE: u8 = 0x07;
    pub const BYTE: u8 = 0x08;
    pub const INTEGER: u8 = 0x09;
    pub const DOUBLE: u8 = 0x0B;
    pub const STRING: u8 = 0x0C;
    pub const STRINGLIST: u8 = 0x0E;
    pub const COMPOUND: u8 = 0x0F;
    pub const DOUBLELIST: u8 = 0x10;
    pub const COLOR: u8 = 0x11;
    pub const POSITION_2D: u8 = 0x01;
    pub const POSITION_3D: u8 = 0x03;
}

/// Reads values from a reply without copying; every read checks the remaining length.
#[derive(Debug, Clone)]
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    pub fn new(buf: &'a [u8]) -> Self {
        Self { buf, pos: 0 }
    }

    pub fn position(&self) -> usize {
        self.pos
    }

    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    pub fn is_empty(&self) -> bool {
        self.remaining() == 0
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        if self.remaining() < n {
            return Err(DecodeError::Truncated { at: self.pos, needed: n - self.remaining(), len: self.buf.len() });
        }
        let out = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(out)
    }

    pub fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.take(1)?[0])
    }

    pub fn i32(&mut self) -> Result<i32, DecodeError> {
        let b = self.take(4)?;
        Ok(i32::from_be_bytes([b[0], b[1], b[2], b[3]]))
    }

    pub fn f64(&mut self) -> Result<f64, DecodeError> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(f64::from_be_bytes(a))
    }

    /// A non-negative `i32` count or length that fits in what is left of the reply.
    pub fn count(&mut self, min_item_bytes: usize) -> Result<usize, DecodeError> {
        let at = self.pos;
        let value = self.i32()?;
        if value < 0 || (value as usize).saturating_mul(min_item_bytes) > self.remaining() {
            return Err(DecodeError::BadLength { at, value: value as i64 });
        }
        Ok(value as usize)
    }

    pub fn string(&mut self) -> Result<&'a str, DecodeError> {
        let len = self.count(1)?;
        let at = self.pos;
        std::str::from_utf8(self.take(len)?).map_err(|_| DecodeError::BadUtf8 { at })
    }

    /// A command or block length: one byte, or a zero byte then an `i32` counting itself too.
    /// Returns the length of what follows the length field, checked against the reply.
    pub fn command_length(&mut self) -> Result<usize, DecodeError> {
        let at = self.pos;
        let short = self.u8()?;
        let body = if short == 0 {
            let long = self.i32()?;
            if long < 5 {
                return Err(DecodeError::BadLength { at, value: long as i64 });
            }
            long as usize - 5
        } else {
            short as usize - 1
        };
        if body > self.remaining() {
            return Err(DecodeError::BadLength { at, value: body as i64 });
        }
        Ok(body)
    }

    /// A sub-reader over the next `len` bytes.
    pub fn sub(&mut self, len: usize) -> Result<Reader<'a>, DecodeError> {
        Ok(Reader::new(self.take(len)?))
    }

    fn expect_type(&mut self, expected: u8) -> Result<(), DecodeError> {
        let at = self.pos;
        let found = self.u8()?;
        if found != expected {
            return Err(DecodeError::WrongType { at, expected, found });
        }
        Ok(())
    }

    pub fn typed_i32(&mut self) -> Result<i32, DecodeError> {
        self.expect_type(ty::INTEGER)?;
        self.i32()
    }

    pub fn typed_f64(&mut self) -> Result<f64, DecodeError> {
        self.expect_type(ty::DOUBLE)?;
        self.f64()
    }

    pub fn typed_string(&mut self) -> Result<&'a str, DecodeError> {
        self.expect_type(ty::STRING)?;
        self.string()
    }

    /// Skips one typed value of any type this client knows.
    pub fn skip_typed(&mut self) -> Result<(), DecodeError> {
        let at = self.pos;
        match self.u8()? {
            ty::UBYTE | ty::BYTE => self.take(1).map(drop),
            ty::INTEGER => self.take(4).map(drop),
            ty::DOUBLE => self.take(8).map(drop),
            ty::STRING => self.string().map(drop),
            ty::STRINGLIST => {
                let n = self.count(4)?;
                (0..n).try_for_each(|_| self.string().map(drop))
            }
            ty::DOUBLELIST => {
                let n = self.count(8)?;
                self.take(n * 8).map(drop)
            }
            ty::COLOR => self.take(4).map(drop),
            ty::POSITION_2D => self.take(16).map(drop),
            ty::POSITION_3D => self.take(24).map(drop),
            ty::COMPOUND => {
                let n = self.count(1)?;
                (0..n).try_for_each(|_| self.skip_typed())
            }
            found => Err(DecodeError::UnknownType { at, found }),
        }
    }
}

/// Appends values to an outgoing message.
#[derive(Debug, Default, Clone)]
pub struct Writer {
    pub buf: Vec<u8>,
}

impl Writer {
    pub fn u8(&mut self, v: u8) -> &mut Self {
        self.buf.push(v);
        self
    }

    pub fn i32(&mut self, v: i32) -> &mut Self {
        self.buf.extend_from_slice(&v.to_be_bytes());
        self
    }

    pub fn f64(&mut self, v: f64) -> &mut Self {
        self.buf.extend_from_slice(&v.to_be_bytes());
        self
    }

    pub fn string(&mut self, s: &str) -> &mut Self {
        self.i32(s.len() as i32);
        self.buf.extend_from_slice(s.as_bytes());
        self
    }

    pub fn typed_string(&mut self, s: &str) -> &mut Self {
        self.u8(ty::STRING).string(s)
    }

    pub fn typed_i32(&mut self, v: i32) -> &mut Self {
        self.u8(ty::INTEGER).i32(v)
    }

    pub fn typed_string_list(&mut self, items: &[&str]) -> &mut Self {
        self.u8(ty::STRINGLIST).i32(items.len() as i32);
        for s in items {
            self.string(s);
        }
        self
    }

    /// Appends one command: its length (short or long form), id and payload.
    pub fn command(&mut self, id: u8, payload: &[u8]) -> &mut Self {
        let short = payload.len() + 2;
        if short <= 255 {
            self.u8(short as u8);
        } else {
            self.u8(0).i32(payload.len() as i32 + 6);
        }
        self.u8(id);
        self.buf.extend_from_slice(payload);
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_commands_use_the_extended_length() {
        let payload = vec![7u8; 300];
        let mut w = Writer::default();
        w.command(0xc6, &payload);
        assert_eq!(&w.buf[..6], &[0, 0, 0, 0x01, 0x32, 0xc6]);
        let mut r = Reader::new(&w.buf);
        assert_eq!(r.command_length().unwrap(), 301);
        assert_eq!(r.u8().unwrap(), 0xc6);
    }

    #[test]
    fn short_reads_are_errors() {
        let mut r = Reader::new(&[0, 0, 0, 9, b'a']);
        assert!(matches!(r.string(), Err(DecodeError::BadLength { .. })));
        let mut r = Reader::new(&[0, 0]);
        assert!(matches!(r.i32(), Err(DecodeError::Truncated { .. })));
    }
}
