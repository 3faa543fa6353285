//! Little-endian number buffers: how float vectors cross the wire (inside
//! [`crate::Floats`] and [`crate::Doubles`]), cross into Python and are
//! stored in files. The one place that converts them.

/// A number stored as a fixed number of little-endian bytes.
pub trait LeNumber: Copy {
    const SIZE: usize;
    fn from_le(bytes: &[u8]) -> Self;
    fn extend_le(self, out: &mut Vec<u8>);
}

impl LeNumber for f32 {
    const SIZE: usize = 4;
    fn from_le(b: &[u8]) -> Self {
        f32::from_le_bytes([b[0], b[1], b[2], b[3]])
    }
    fn extend_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl LeNumber for f64 {
    const SIZE: usize = 8;
    fn from_le(b: &[u8]) -> Self {
        f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]])
    }
    fn extend_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

/// The numbers in `bytes`; a trailing partial number is ignored (check
/// [`is_whole`] first where that matters).
pub fn decode<T: LeNumber>(bytes: &[u8]) -> Vec<T> {
    bytes.chunks_exact(T::SIZE).map(T::from_le).collect()
}

/// Whether `bytes` holds a whole number of `T`.
pub fn is_whole<T: LeNumber>(bytes: &[u8]) -> bool {
    bytes.len().is_multiple_of(T::SIZE)
}

/// `values` as little-endian bytes.
pub fn encode<T: LeNumber>(values: &[T]) -> Vec<u8> {
    let mut out = Vec::with_capacity(values.len() * T::SIZE);
    for v in values {
        v.extend_le(&mut out);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_bit_exactly_and_ignores_a_partial_tail() {
        let v = [0.1f64, -0.0, f64::MIN_POSITIVE, f64::NAN];
        let back: Vec<f64> = decode(&encode(&v));
        assert_eq!(back.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), v.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
        assert_eq!(encode(&[1.0f32]), vec![0, 0, 0x80, 0x3f]);
        let mut b = encode(&[1.5f32, 2.5]);
        b.push(7);
        assert!(!is_whole::<f32>(&b));
        assert_eq!(decode::<f32>(&b), vec![1.5, 2.5]);
    }
}
