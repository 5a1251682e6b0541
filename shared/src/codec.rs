//! The little-endian bytes of the state files a run keeps on disk: the learner's state file
//! (`policy::file`) and the per-iteration states of an all-at-once method's workers
//! (`method::mdgps::state`). Integers and floats are little-endian; a "vec" is a u64 length
//! followed by that many f64. A reader checks every length against what the caller needs and
//! never allocates more than the bytes left can hold, so a cut or damaged file is an error that
//! names the field, never a panic.

/// Where a state file is wrong: the field, and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CodecError {
    /// The bytes end inside a field.
    #[error("truncated in field {field} at byte {offset}: needs {needed} bytes, {available} left")]
    Truncated {
        /// The field being read.
        field: &'static str,
        /// Byte offset of the field.
        offset: usize,
        /// Bytes the field needs.
        needed: usize,
        /// Bytes left.
        available: usize,
    },
    /// A field holds a value the caller cannot take (a length that does not match, a bad flag,
    /// trailing bytes).
    #[error("corrupt in field {field}: {reason}")]
    Corrupt {
        /// The field.
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
}

/// A [`CodecError::Corrupt`] of `field`.
pub fn corrupt(field: &'static str, reason: &str) -> CodecError {
    CodecError::Corrupt {
        field,
        reason: reason.to_string(),
    }
}

/// Bytes being written.
#[derive(Debug, Default)]
pub struct Writer(Vec<u8>);

impl Writer {
    /// The bytes written.
    pub fn into_bytes(self) -> Vec<u8> {
        self.0
    }

    /// Bytes as they are (a file's magic).
    pub fn raw(&mut self, bytes: &[u8]) {
        self.0.extend_from_slice(bytes);
    }

    /// One byte.
    pub fn u8(&mut self, v: u8) {
        self.0.push(v);
    }

    /// A u32.
    pub fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }

    /// A u64.
    pub fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }

    /// An f64 (its bits: a value reads back exactly).
    pub fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }

    /// A vec: its length, then its values.
    pub fn vec(&mut self, v: &[f64]) {
        self.u64(v.len() as u64);
        for x in v {
            self.f64(*x);
        }
    }
}

/// Bytes being read, from a position on.
#[derive(Debug)]
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    /// Who needs the lengths that [`Reader::vec`] checks ("the network", "this config's
    /// shapes"), for its error.
    needs: &'static str,
}

impl<'a> Reader<'a> {
    /// Reads `buf` from byte `pos` (at most its end); `needs` names who sets the expected
    /// lengths.
    pub fn new(buf: &'a [u8], pos: usize, needs: &'static str) -> Self {
        Reader {
            buf,
            pos: pos.min(buf.len()),
            needs,
        }
    }

    /// The position.
    pub fn pos(&self) -> usize {
        self.pos
    }

    /// The next `needed` bytes.
    pub fn take(&mut self, field: &'static str, needed: usize) -> Result<&'a [u8], CodecError> {
        let available = self.buf.len() - self.pos;
        if needed > available {
            return Err(CodecError::Truncated {
                field,
                offset: self.pos,
                needed,
                available,
            });
        }
        let s = &self.buf[self.pos..self.pos + needed];
        self.pos += needed;
        Ok(s)
    }

    /// The next N bytes.
    pub fn array<const N: usize>(&mut self, field: &'static str) -> Result<[u8; N], CodecError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(field, N)?);
        Ok(a)
    }

    /// One byte.
    pub fn u8(&mut self, field: &'static str) -> Result<u8, CodecError> {
        Ok(self.array::<1>(field)?[0])
    }

    /// A u32.
    pub fn u32(&mut self, field: &'static str) -> Result<u32, CodecError> {
        Ok(u32::from_le_bytes(self.array::<4>(field)?))
    }

    /// A u64.
    pub fn u64(&mut self, field: &'static str) -> Result<u64, CodecError> {
        Ok(u64::from_le_bytes(self.array::<8>(field)?))
    }

    /// An f64.
    pub fn f64(&mut self, field: &'static str) -> Result<f64, CodecError> {
        Ok(f64::from_le_bytes(self.array::<8>(field)?))
    }

    /// A u64 that must fit a usize.
    pub fn usize(&mut self, field: &'static str) -> Result<usize, CodecError> {
        usize::try_from(self.u64(field)?).map_err(|_| corrupt(field, "value overflows usize"))
    }

    /// A count of items of at least `item_bytes` each; a count the rest of the bytes cannot hold
    /// is reported as truncation (and never allocated).
    pub fn len(&mut self, field: &'static str, item_bytes: usize) -> Result<usize, CodecError> {
        let offset = self.pos;
        let n = self.u64(field)?;
        let available = self.buf.len() - self.pos;
        let max = (available / item_bytes.max(1)) as u64;
        if n > max {
            return Err(CodecError::Truncated {
                field,
                offset,
                needed: usize::try_from(n)
                    .unwrap_or(usize::MAX)
                    .saturating_mul(item_bytes),
                available,
            });
        }
        Ok(n as usize)
    }

    /// A vec, of length `expected` if given.
    pub fn vec(
        &mut self,
        field: &'static str,
        expected: Option<usize>,
    ) -> Result<Vec<f64>, CodecError> {
        let offset = self.pos;
        let n = self.u64(field)?;
        if let Some(e) = expected
            && n != e as u64
        {
            return Err(corrupt(
                field,
                &format!("length {n} at byte {offset}, {} needs {e}", self.needs),
            ));
        }
        self.pos = offset;
        let n = self.len(field, 8)?;
        let bytes = self.take(field, n * 8)?;
        Ok(bytes
            .chunks_exact(8)
            .map(|c| {
                let mut a = [0u8; 8];
                a.copy_from_slice(c);
                f64::from_le_bytes(a)
            })
            .collect())
    }

    /// A vec of exactly `n` values, every one finite.
    pub fn finite_vec(&mut self, field: &'static str, n: usize) -> Result<Vec<f64>, CodecError> {
        let v = self.vec(field, Some(n))?;
        match v.iter().position(|x| !x.is_finite()) {
            None => Ok(v),
            Some(i) => Err(corrupt(field, &format!("entry {i} is {}", v[i]))),
        }
    }

    /// Nothing may follow: trailing bytes are an error.
    pub fn finish(&self) -> Result<(), CodecError> {
        if self.pos != self.buf.len() {
            return Err(corrupt(
                "end",
                &format!("{} trailing bytes", self.buf.len() - self.pos),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_read_back_exactly_and_a_cut_names_its_field() {
        let mut w = Writer::default();
        w.u8(7);
        w.u32(0xdead_beef);
        w.u64(u64::MAX - 1);
        w.f64(-0.1);
        w.vec(&[1.0, f64::MIN_POSITIVE, -3.5e300]);
        let bytes = w.into_bytes();
        let mut r = Reader::new(&bytes, 0, "the test");
        assert_eq!(r.u8("a"), Ok(7));
        assert_eq!(r.u32("b"), Ok(0xdead_beef));
        assert_eq!(r.u64("c"), Ok(u64::MAX - 1));
        assert_eq!(r.f64("d").map(f64::to_bits), Ok((-0.1f64).to_bits()));
        assert_eq!(
            r.vec("e", Some(3)),
            Ok(vec![1.0, f64::MIN_POSITIVE, -3.5e300])
        );
        assert_eq!(r.finish(), Ok(()));

        // Cut inside the vec: truncation of that field, at its offset.
        let cut = &bytes[..bytes.len() - 4];
        let mut r = Reader::new(cut, 21, "the test");
        match r.vec("e", None) {
            Err(CodecError::Truncated { field, offset, .. }) => {
                assert_eq!((field, offset), ("e", 21));
            }
            other => panic!("{other:?}"),
        }
        // A length other than the caller's: corrupt, naming who needs which.
        let mut r = Reader::new(&bytes, 21, "the test");
        let e = r.vec("e", Some(4)).unwrap_err().to_string();
        assert!(
            e.contains("field e") && e.contains("the test needs 4"),
            "{e}"
        );
        // A huge count is refused before any allocation.
        let mut huge = Writer::default();
        huge.u64(u64::MAX / 2);
        let huge = huge.into_bytes();
        let mut r = Reader::new(&huge, 0, "the test");
        assert!(matches!(
            r.vec("h", None),
            Err(CodecError::Truncated { field: "h", .. })
        ));
        // Trailing bytes and non-finite values.
        let r = Reader::new(&bytes, 1, "the test");
        assert!(r.finish().is_err());
        let mut nan = Writer::default();
        nan.vec(&[0.0, f64::NAN]);
        let nan = nan.into_bytes();
        let mut r = Reader::new(&nan, 0, "the test");
        assert!(
            r.finite_vec("n", 2)
                .unwrap_err()
                .to_string()
                .contains("entry 1")
        );
    }
}
