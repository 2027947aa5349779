//! msgpack-numpy as OpenPI speaks it (openpi-client's `msgpack_numpy`): an ndarray is a map with
//! the BIN keys `__ndarray__` (true), `data` (raw bytes), `dtype` (numpy's dtype string, e.g.
//! "<f4") and `shape` (an array of ints).

use rmpv::Value;

/// An f32 array as msgpack-numpy.
pub fn ndarray_f32(data: &[f32], shape: &[usize]) -> Value {
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(bytes)),
        (Value::Binary(b"dtype".to_vec()), Value::String("<f4".into())),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&s| Value::from(s as u64)).collect()),
        ),
    ])
}

/// An f64 array as msgpack-numpy (values given as f32, widened).
pub fn ndarray_f64(data: &[f32], shape: &[usize]) -> Value {
    let bytes: Vec<u8> = data.iter().flat_map(|&v| f64::from(v).to_le_bytes()).collect();
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(bytes)),
        (Value::Binary(b"dtype".to_vec()), Value::String("<f8".into())),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&s| Value::from(s as u64)).collect()),
        ),
    ])
}

/// A u8 array (images) as msgpack-numpy.
pub fn ndarray_u8(data: &[u8], shape: &[usize]) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data.to_vec())),
        (Value::Binary(b"dtype".to_vec()), Value::String("|u1".into())),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&s| Value::from(s as u64)).collect()),
        ),
    ])
}

/// Looks a key up in a map whose keys are msgpack str or bin.
pub fn get<'a>(map: &'a Value, key: &str) -> Option<&'a Value> {
    map.as_map()?
        .iter()
        .find(|(k, _)| k.as_str() == Some(key) || k.as_slice() == Some(key.as_bytes()))
        .map(|(_, v)| v)
}

/// A decoded array: dtype string, shape, raw little-endian bytes.
#[derive(Debug)]
pub struct NdArray<'a> {
    pub dtype: String,
    pub shape: Vec<usize>,
    pub data: &'a [u8],
}

pub fn as_ndarray(v: &Value) -> Result<NdArray<'_>, String> {
    if get(v, "__ndarray__").and_then(Value::as_bool) != Some(true) {
        return Err(
            "expected a msgpack-numpy ndarray (a map with __ndarray__, data, dtype, shape)".into(),
        );
    }
    let data = get(v, "data").and_then(Value::as_slice).ok_or("ndarray without `data` bytes")?;
    let dtype = get(v, "dtype")
        .and_then(|d| {
            d.as_str()
                .map(str::to_string)
                .or_else(|| d.as_slice().map(|b| String::from_utf8_lossy(b).into_owned()))
        })
        .ok_or("ndarray without `dtype`")?;
    let shape = get(v, "shape")
        .and_then(Value::as_array)
        .ok_or("ndarray without `shape`")?
        .iter()
        .map(|s| {
            s.as_u64().map(|u| u as usize).ok_or("shape entries must be non-negative integers")
        })
        .collect::<Result<Vec<_>, _>>()?;
    let size = match dtype.as_str() {
        "<f4" | "<i4" => 4,
        "<f8" | "<i8" => 8,
        "|u1" | "|b1" => 1,
        other => return Err(format!("dtype `{other}` is not supported, expected <f4, <f8 or |u1")),
    };
    // Checked: a shape whose byte count wraps would otherwise match a short (even empty) buffer
    // (found by fuzzing).
    let bytes = shape
        .iter()
        .try_fold(size, |acc: usize, &s| acc.checked_mul(s))
        .ok_or_else(|| format!("ndarray of shape {shape:?}: its byte count overflows"))?;
    if data.len() != bytes {
        return Err(format!(
            "ndarray of shape {shape:?} and dtype {dtype} needs {bytes} bytes, has {}",
            data.len()
        ));
    }
    Ok(NdArray { dtype, shape, data })
}

impl NdArray<'_> {
    /// The values as f32 (f32 as is, f64 rounded).
    pub fn to_f32(&self) -> Result<Vec<f32>, String> {
        match self.dtype.as_str() {
            "<f4" => Ok(self
                .data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect()),
            "<f8" => Ok(self
                .data
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as f32)
                .collect()),
            other => Err(format!("expected a float array, got dtype {other}")),
        }
    }
}

pub fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, v);
    out
}

pub fn unpack(bytes: &[u8]) -> Result<Value, String> {
    let mut r = bytes;
    let v = rmpv::decode::read_value(&mut r).map_err(|e| format!("not msgpack: {e}"))?;
    if !r.is_empty() {
        // One value is a message; bytes after it (text read as a fixint, say) mean it was not.
        return Err(format!(
            "not msgpack: {} of its {} bytes follow the first value",
            r.len(),
            bytes.len()
        ));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_after_the_first_value_are_not_msgpack() {
        // Text reads as a positive fixint ('h' = 104) and the rest used to be ignored.
        let e = unpack(b"hello, I am not msgpack").unwrap_err();
        assert!(e.contains("not msgpack: 22 of its 23 bytes follow the first value"), "{e}");
        let mut two = pack(&Value::from(1));
        two.extend(pack(&Value::from(2)));
        assert!(unpack(&two).is_err());
        assert_eq!(unpack(&pack(&Value::from("x"))).unwrap(), Value::from("x"));
    }

    #[test]
    fn ndarray_round_trip() {
        let v = ndarray_f32(&[1.0, 2.5, -3.0, 4.0, 5.0, 6.0], &[2, 3]);
        let back = unpack(&pack(&v)).unwrap();
        let a = as_ndarray(&back).unwrap();
        assert_eq!(a.shape, [2, 3]);
        assert_eq!(a.to_f32().unwrap(), [1.0, 2.5, -3.0, 4.0, 5.0, 6.0]);
        let bad = Value::Map(vec![(Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true))]);
        assert!(as_ndarray(&bad).unwrap_err().contains("data"));
        let short = ndarray_f32(&[1.0], &[2, 3]);
        assert!(as_ndarray(&short).unwrap_err().contains("needs 24 bytes"));
    }

    #[test]
    fn a_shape_whose_byte_count_wraps_is_refused() {
        // 2^32 x 2^32 elements wrap to 0 bytes: without the checked product an empty buffer
        // passed as an array of that shape.
        let huge = ndarray_f32(&[], &[1 << 32, 1 << 32]);
        assert!(as_ndarray(&huge).unwrap_err().contains("overflows"));
        let f8 = ndarray_f64(&[], &[1 << 61, 1]);
        assert!(as_ndarray(&f8).unwrap_err().contains("overflows"));
    }
}
