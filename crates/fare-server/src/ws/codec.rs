//! msgpack with openpi's numpy extension, as LingBot-VA's websocket clients speak it.
//!
//! A numpy array travels as a map with **bin** keys `__ndarray__` (true), `data` (the raw
//! C-order bytes), `dtype` (a numpy dtype string: `|u1`, `<f4`, `<f8`, ...) and `shape`; a
//! numpy scalar as `{__npgeneric__, data, dtype}`. Keys may arrive as str or bin; this codec
//! treats them alike when reading and writes the numpy keys as bin (a client that got str
//! keys would see a dict instead of an array).
//!
//! Decoding is bounded by the message, in bytes: what a decoded message holds (every value
//! slot of every container, the bytes of every string and bin) is charged against a budget of
//! [`budget_for`] (twice the message plus [`DECODE_OVERHEAD_BYTES`]) before it is allocated,
//! and a message that would need more is refused; a container is pre-allocated at most to the
//! bytes that remain (each element takes at least one), an array's data is moved out of its
//! map, not copied, nesting is limited to [`MAX_DEPTH`], and an array's `data` must hold
//! exactly `shape`'s product times the item size. Object, void,
//! complex and string dtypes, big-endian data and extension types are refused: nothing is ever
//! evaluated or unpickled.

use std::fmt;

/// Deepest nesting accepted (the protocol needs 4: message, OBS list, OBS map, array).
pub const MAX_DEPTH: usize = 16;
/// Most dimensions of an array.
pub const MAX_DIMS: usize = 8;
/// The fixed part of the decoding budget: small messages (a reset, a few scalars, a list of
/// floats) decode whatever their shape.
pub const DECODE_OVERHEAD_BYTES: usize = 64 * 1024;

/// The memory a message of `len` bytes may decode into: `2 * len + DECODE_OVERHEAD_BYTES`.
pub fn budget_for(len: usize) -> usize {
    len.saturating_mul(2).saturating_add(DECODE_OVERHEAD_BYTES)
}

/// A codec error (the message says what and where).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct CodecError(pub String);

fn err<T>(msg: impl Into<String>) -> Result<T, CodecError> {
    Err(CodecError(msg.into()))
}

/// Element types an array may have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    /// `|b1`.
    Bool,
    /// `|u1`.
    U8,
    /// `|i1`.
    I8,
    /// `<u2`.
    U16,
    /// `<i2`.
    I16,
    /// `<u4`.
    U32,
    /// `<i4`.
    I32,
    /// `<u8`.
    U64,
    /// `<i8`.
    I64,
    /// `<f2`.
    F16,
    /// `<f4`.
    F32,
    /// `<f8`.
    F64,
}

impl Dtype {
    /// Parses a numpy dtype string; refuses what the protocol must not carry.
    pub fn parse(s: &str) -> Result<Self, CodecError> {
        let (order, rest) = match s.chars().next() {
            Some(c @ ('<' | '>' | '|' | '=')) => (c, &s[1..]),
            _ => ('=', s),
        };
        let kind = rest.chars().next().unwrap_or(' ');
        if matches!(kind, 'O' | 'V' | 'c' | 'U' | 'S' | 'M' | 'm' | 'a') {
            return err(format!(
                "dtype {s:?} is not accepted (object, void, complex, string and datetime arrays are refused)"
            ));
        }
        let d = match rest {
            "b1" | "?" => Dtype::Bool,
            "u1" | "B" => Dtype::U8,
            "i1" | "b" => Dtype::I8,
            "u2" => Dtype::U16,
            "i2" => Dtype::I16,
            "u4" => Dtype::U32,
            "i4" => Dtype::I32,
            "u8" => Dtype::U64,
            "i8" => Dtype::I64,
            "f2" => Dtype::F16,
            "f4" => Dtype::F32,
            "f8" => Dtype::F64,
            _ => {
                return err(format!(
                    "dtype {s:?} is not a numeric numpy dtype this server reads"
                ))
            }
        };
        if order == '>' && d.size() > 1 {
            return err(format!("dtype {s:?}: big-endian arrays are not accepted"));
        }
        Ok(d)
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Dtype::Bool | Dtype::U8 | Dtype::I8 => 1,
            Dtype::U16 | Dtype::I16 | Dtype::F16 => 2,
            Dtype::U32 | Dtype::I32 | Dtype::F32 => 4,
            Dtype::U64 | Dtype::I64 | Dtype::F64 => 8,
        }
    }

    /// The dtype string this server writes.
    pub fn as_str(self) -> &'static str {
        match self {
            Dtype::Bool => "|b1",
            Dtype::U8 => "|u1",
            Dtype::I8 => "|i1",
            Dtype::U16 => "<u2",
            Dtype::I16 => "<i2",
            Dtype::U32 => "<u4",
            Dtype::I32 => "<i4",
            Dtype::U64 => "<u8",
            Dtype::I64 => "<i8",
            Dtype::F16 => "<f2",
            Dtype::F32 => "<f4",
            Dtype::F64 => "<f8",
        }
    }
}

/// A numpy array: dtype, shape and the raw little-endian C-order bytes.
#[derive(Clone, PartialEq)]
pub struct NdArray {
    /// Element type.
    pub dtype: Dtype,
    /// Shape.
    pub shape: Vec<usize>,
    /// `shape.product() * dtype.size()` bytes.
    pub data: Vec<u8>,
}

impl fmt::Debug for NdArray {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "NdArray({}, {:?})", self.dtype.as_str(), self.shape)
    }
}

impl NdArray {
    /// A `<f4` array.
    pub fn from_f32(shape: Vec<usize>, values: &[f32]) -> Self {
        let mut data = Vec::with_capacity(values.len() * 4);
        for v in values {
            data.extend_from_slice(&v.to_le_bytes());
        }
        NdArray {
            dtype: Dtype::F32,
            shape,
            data,
        }
    }

    /// Elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether it has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The values widened to f64 (any numeric dtype).
    pub fn to_f64(&self) -> Vec<f64> {
        let n = self.dtype.size();
        self.data
            .chunks_exact(n)
            .map(|b| match self.dtype {
                Dtype::Bool | Dtype::U8 => f64::from(b[0]),
                Dtype::I8 => f64::from(b[0] as i8),
                Dtype::U16 => f64::from(u16::from_le_bytes([b[0], b[1]])),
                Dtype::I16 => f64::from(i16::from_le_bytes([b[0], b[1]])),
                Dtype::F16 => f64::from(half_to_f32(u16::from_le_bytes([b[0], b[1]]))),
                Dtype::U32 => f64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                Dtype::I32 => f64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                Dtype::F32 => f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                Dtype::U64 => u64::from_le_bytes(b.try_into().expect("8 bytes")) as f64,
                Dtype::I64 => i64::from_le_bytes(b.try_into().expect("8 bytes")) as f64,
                Dtype::F64 => f64::from_le_bytes(b.try_into().expect("8 bytes")),
            })
            .collect()
    }
}

fn half_to_f32(h: u16) -> f32 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = i32::from((h >> 10) & 0x1f);
    let frac = f32::from(h & 0x3ff);
    match exp {
        0 => sign * frac * 2f32.powi(-24),
        31 if frac == 0.0 => sign * f32::INFINITY,
        31 => f32::NAN,
        e => sign * (1.0 + frac / 1024.0) * 2f32.powi(e - 15),
    }
}

/// A decoded message value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// nil.
    Nil,
    /// A bool.
    Bool(bool),
    /// An integer.
    Int(i128),
    /// A float.
    Float(f64),
    /// A string.
    Str(String),
    /// Raw bytes.
    Bin(Vec<u8>),
    /// A list.
    List(Vec<Value>),
    /// A map; keys that were str or bin both read as text here.
    Map(Vec<(String, Value)>),
    /// A numpy array.
    Array(NdArray),
}

impl Value {
    /// The value of `key` in a map.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Map(m) => m.iter().find(|(k, _)| k == key).map(|(_, v)| v),
            _ => None,
        }
    }

    /// A truthy flag (bool, non-zero number, numpy scalar); absent is false.
    pub fn flag(&self, key: &str) -> bool {
        match self.get(key) {
            Some(Value::Bool(b)) => *b,
            Some(Value::Int(i)) => *i != 0,
            Some(Value::Float(f)) => *f != 0.0,
            Some(Value::Array(a)) if a.len() == 1 => a.to_f64()[0] != 0.0,
            _ => false,
        }
    }

    /// A number (int, float or a one-element numpy value).
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Int(i) => Some(*i as f64),
            Value::Float(f) => Some(*f),
            Value::Array(a) if a.len() == 1 => Some(a.to_f64()[0]),
            _ => None,
        }
    }

    /// What kind of value this is (for error messages).
    pub fn kind(&self) -> &'static str {
        match self {
            Value::Nil => "nil",
            Value::Bool(_) => "a bool",
            Value::Int(_) => "an integer",
            Value::Float(_) => "a float",
            Value::Str(_) => "a string",
            Value::Bin(_) => "bytes",
            Value::List(_) => "a list",
            Value::Map(_) => "a map",
            Value::Array(_) => "an array",
        }
    }
}

/// Decodes one message (the whole input must be one value) within [`budget_for`] its size.
pub fn decode(bytes: &[u8]) -> Result<Value, CodecError> {
    decode_within(bytes, budget_for(bytes.len()))
}

/// Decodes one message, refusing it when what it decodes into would take more than `budget`
/// bytes (value slots, strings, bins; see the module docs).
pub fn decode_within(bytes: &[u8], budget: usize) -> Result<Value, CodecError> {
    let mut r = Reader {
        buf: bytes,
        pos: 0,
        budget,
        limit: budget,
    };
    let v = r.value(0)?;
    if r.pos != bytes.len() {
        return err(format!(
            "{} bytes after the message's end",
            bytes.len() - r.pos
        ));
    }
    Ok(v)
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    /// Bytes the decoded values may still take.
    budget: usize,
    /// The whole budget (for the error message).
    limit: usize,
}

impl<'a> Reader<'a> {
    /// Charges `n` items of `size` bytes against the budget before they are allocated.
    fn charge(&mut self, n: usize, size: usize) -> Result<(), CodecError> {
        let bytes = n.saturating_mul(size);
        if bytes > self.budget {
            return err(format!(
                "the message decodes to more than {} bytes (twice its {} bytes plus {} \
                 fixed): refused at offset {}",
                self.limit,
                self.buf.len(),
                DECODE_OVERHEAD_BYTES,
                self.pos
            ));
        }
        self.budget -= bytes;
        Ok(())
    }

    fn bin(&mut self, n: usize) -> Result<Value, CodecError> {
        let b = self.take(n)?;
        self.charge(b.len(), 1)?;
        Ok(Value::Bin(b.to_vec()))
    }

    fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], CodecError> {
        if n > self.remaining() {
            return err(format!(
                "truncated message: {n} bytes needed at offset {}, {} left",
                self.pos,
                self.remaining()
            ));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn be(&mut self, n: usize) -> Result<u64, CodecError> {
        Ok(self
            .take(n)?
            .iter()
            .fold(0u64, |acc, b| (acc << 8) | u64::from(*b)))
    }

    fn len(&mut self, n: usize) -> Result<usize, CodecError> {
        usize::try_from(self.be(n)?).map_err(|_| CodecError("length overflows".into()))
    }

    fn value(&mut self, depth: usize) -> Result<Value, CodecError> {
        if depth > MAX_DEPTH {
            return err(format!("nested deeper than {MAX_DEPTH} levels"));
        }
        let m = self.take(1)?[0];
        Ok(match m {
            0x00..=0x7f => Value::Int(i128::from(m)),
            0xe0..=0xff => Value::Int(i128::from(m as i8)),
            0xc0 => Value::Nil,
            0xc2 => Value::Bool(false),
            0xc3 => Value::Bool(true),
            0xcc => Value::Int(i128::from(self.be(1)?)),
            0xcd => Value::Int(i128::from(self.be(2)?)),
            0xce => Value::Int(i128::from(self.be(4)?)),
            0xcf => Value::Int(i128::from(self.be(8)?)),
            0xd0 => Value::Int(i128::from(self.be(1)? as u8 as i8)),
            0xd1 => Value::Int(i128::from(self.be(2)? as u16 as i16)),
            0xd2 => Value::Int(i128::from(self.be(4)? as u32 as i32)),
            0xd3 => Value::Int(i128::from(self.be(8)? as i64)),
            0xca => Value::Float(f64::from(f32::from_bits(self.be(4)? as u32))),
            0xcb => Value::Float(f64::from_bits(self.be(8)?)),
            0xa0..=0xbf => self.str(usize::from(m & 0x1f))?,
            0xd9 => {
                let n = self.len(1)?;
                self.str(n)?
            }
            0xda => {
                let n = self.len(2)?;
                self.str(n)?
            }
            0xdb => {
                let n = self.len(4)?;
                self.str(n)?
            }
            0xc4 => {
                let n = self.len(1)?;
                self.bin(n)?
            }
            0xc5 => {
                let n = self.len(2)?;
                self.bin(n)?
            }
            0xc6 => {
                let n = self.len(4)?;
                self.bin(n)?
            }
            0x90..=0x9f => self.list(usize::from(m & 0x0f), depth)?,
            0xdc => {
                let n = self.len(2)?;
                self.list(n, depth)?
            }
            0xdd => {
                let n = self.len(4)?;
                self.list(n, depth)?
            }
            0x80..=0x8f => self.map(usize::from(m & 0x0f), depth)?,
            0xde => {
                let n = self.len(2)?;
                self.map(n, depth)?
            }
            0xdf => {
                let n = self.len(4)?;
                self.map(n, depth)?
            }
            0xc7..=0xc9 | 0xd4..=0xd8 => {
                return err(format!(
                    "msgpack extension types are not accepted (marker 0x{m:02x})"
                ))
            }
            0xc1 => return err("invalid msgpack marker 0xc1"),
        })
    }

    fn str(&mut self, n: usize) -> Result<Value, CodecError> {
        let b = self.take(n)?;
        self.charge(b.len(), 1)?;
        Ok(Value::Str(
            std::str::from_utf8(b)
                .map_err(|_| CodecError("a string is not UTF-8".into()))?
                .to_owned(),
        ))
    }

    fn list(&mut self, n: usize, depth: usize) -> Result<Value, CodecError> {
        let cap = n.min(self.remaining());
        self.charge(cap, std::mem::size_of::<Value>())?;
        let mut v = Vec::with_capacity(cap);
        for _ in 0..n {
            v.push(self.value(depth + 1)?);
        }
        Ok(Value::List(v))
    }

    fn map(&mut self, n: usize, depth: usize) -> Result<Value, CodecError> {
        let cap = n.min(self.remaining() / 2);
        self.charge(cap, std::mem::size_of::<(String, Value)>())?;
        let mut m = Vec::with_capacity(cap);
        for _ in 0..n {
            let key = match self.value(depth + 1)? {
                Value::Str(s) => s,
                Value::Bin(b) => String::from_utf8(b)
                    .map_err(|_| CodecError("a bin map key is not UTF-8".into()))?,
                other => return err(format!("map keys must be str or bin, got {}", other.kind())),
            };
            let v = self.value(depth + 1)?;
            m.push((key, v));
        }
        let map = Value::Map(m);
        if map.get("__ndarray__").is_some() {
            return Ok(Value::Array(ndarray(map)?));
        }
        if map.get("__npgeneric__").is_some() {
            return npgeneric(&map);
        }
        Ok(map)
    }
}

fn text_of(v: Option<&Value>, what: &str) -> Result<String, CodecError> {
    match v {
        Some(Value::Str(s)) => Ok(s.clone()),
        Some(Value::Bin(b)) => {
            String::from_utf8(b.clone()).map_err(|_| CodecError(format!("{what} is not UTF-8")))
        }
        Some(o) => err(format!("{what} must be a string, got {}", o.kind())),
        None => err(format!("{what} is missing")),
    }
}

fn ndarray(mut m: Value) -> Result<NdArray, CodecError> {
    let dtype = Dtype::parse(&text_of(m.get("dtype"), "ndarray dtype")?)?;
    let shape = match m.get("shape") {
        Some(Value::List(l)) => {
            l.iter()
                .map(|d| match d {
                    Value::Int(i) if *i >= 0 => usize::try_from(*i)
                        .map_err(|_| CodecError("ndarray shape overflows".into())),
                    o => err(format!(
                        "ndarray shape entries must be integers >= 0, got {}",
                        o.kind()
                    )),
                })
                .collect::<Result<Vec<_>, _>>()?
        }
        Some(o) => return err(format!("ndarray shape must be a list, got {}", o.kind())),
        None => return err("ndarray shape is missing"),
    };
    if shape.len() > MAX_DIMS {
        return err(format!(
            "ndarray has {} dimensions, at most {MAX_DIMS}",
            shape.len()
        ));
    }
    // (moved out of the map: a large array is never held twice)
    let data = match &mut m {
        Value::Map(entries) => match entries.iter_mut().find(|(k, _)| k == "data") {
            Some((_, Value::Bin(b))) => std::mem::take(b),
            Some((_, o)) => return err(format!("ndarray data must be bytes, got {}", o.kind())),
            None => return err("ndarray data is missing"),
        },
        _ => return err("ndarray data is missing"),
    };
    let want = shape
        .iter()
        .try_fold(dtype.size(), |a, &d| a.checked_mul(d))
        .ok_or_else(|| CodecError("ndarray shape overflows".into()))?;
    if data.len() != want {
        return err(format!(
            "ndarray {} {shape:?} needs {want} bytes, data has {}",
            dtype.as_str(),
            data.len()
        ));
    }
    Ok(NdArray { dtype, shape, data })
}

fn npgeneric(m: &Value) -> Result<Value, CodecError> {
    let dtype = Dtype::parse(&text_of(m.get("dtype"), "npgeneric dtype")?)?;
    // openpi writes the scalar's Python value (`obj.item()`), not its bytes.
    match m.get("data") {
        Some(v @ (Value::Int(_) | Value::Float(_) | Value::Bool(_))) => Ok(v.clone()),
        Some(Value::Bin(b)) if b.len() == dtype.size() => Ok(Value::Array(NdArray {
            dtype,
            shape: Vec::new(),
            data: b.clone(),
        })),
        Some(o) => err(format!("npgeneric data must be a number, got {}", o.kind())),
        None => err("npgeneric data is missing"),
    }
}

/// Encodes a value; arrays as msgpack-numpy maps with bin keys.
pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    write(&mut out, v);
    out
}

fn write(out: &mut Vec<u8>, v: &Value) {
    // Writing into a Vec cannot fail.
    match v {
        Value::Nil => rmp::encode::write_nil(out).expect("vec"),
        Value::Bool(b) => rmp::encode::write_bool(out, *b).expect("vec"),
        Value::Int(i) => {
            if *i >= 0 {
                rmp::encode::write_uint(out, u64::try_from(*i).unwrap_or(u64::MAX)).expect("vec");
            } else {
                rmp::encode::write_sint(out, i64::try_from(*i).unwrap_or(i64::MIN)).expect("vec");
            }
        }
        Value::Float(f) => rmp::encode::write_f64(out, *f).expect("vec"),
        Value::Str(s) => rmp::encode::write_str(out, s).expect("vec"),
        Value::Bin(b) => rmp::encode::write_bin(out, b).expect("vec"),
        Value::List(l) => {
            rmp::encode::write_array_len(out, l.len() as u32).expect("vec");
            for x in l {
                write(out, x);
            }
        }
        Value::Map(m) => {
            rmp::encode::write_map_len(out, m.len() as u32).expect("vec");
            for (k, x) in m {
                rmp::encode::write_str(out, k).expect("vec");
                write(out, x);
            }
        }
        Value::Array(a) => {
            rmp::encode::write_map_len(out, 4).expect("vec");
            rmp::encode::write_bin(out, b"__ndarray__").expect("vec");
            rmp::encode::write_bool(out, true).expect("vec");
            rmp::encode::write_bin(out, b"data").expect("vec");
            rmp::encode::write_bin(out, &a.data).expect("vec");
            rmp::encode::write_bin(out, b"dtype").expect("vec");
            rmp::encode::write_str(out, a.dtype.as_str()).expect("vec");
            rmp::encode::write_bin(out, b"shape").expect("vec");
            rmp::encode::write_array_len(out, a.shape.len() as u32).expect("vec");
            for d in &a.shape {
                rmp::encode::write_uint(out, *d as u64).expect("vec");
            }
        }
    }
}

/// A JSON value as a msgpack value (decision records and server info).
pub fn from_json(j: &serde_json::Value) -> Value {
    match j {
        serde_json::Value::Null => Value::Nil,
        serde_json::Value::Bool(b) => Value::Bool(*b),
        serde_json::Value::Number(n) => match (n.as_i64(), n.as_u64()) {
            (Some(i), _) => Value::Int(i128::from(i)),
            (None, Some(u)) => Value::Int(i128::from(u)),
            _ => Value::Float(n.as_f64().unwrap_or(f64::NAN)),
        },
        serde_json::Value::String(s) => Value::Str(s.clone()),
        serde_json::Value::Array(a) => Value::List(a.iter().map(from_json).collect()),
        serde_json::Value::Object(o) => {
            Value::Map(o.iter().map(|(k, v)| (k.clone(), from_json(v))).collect())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    /// Counts the bytes each thread has allocated and not freed, and their peak, so a test
    /// can measure what decoding one message costs (a unit-test binary's allocator: the
    /// library's own builds use the system one untouched).
    struct Counting;

    thread_local! {
        static LIVE: Cell<isize> = const { Cell::new(0) };
        static PEAK: Cell<isize> = const { Cell::new(0) };
    }

    fn bump(delta: isize) {
        let _ = LIVE.try_with(|l| {
            let now = l.get() + delta;
            l.set(now);
            let _ = PEAK.try_with(|p| p.set(p.get().max(now)));
        });
    }

    // SAFETY: every call forwards to the system allocator with the caller's arguments
    // unchanged; the counters are thread-local `Cell`s that never allocate.
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, l: Layout) -> *mut u8 {
            // SAFETY: the caller's contract for `alloc` is `System.alloc`'s.
            let p = unsafe { System.alloc(l) };
            if !p.is_null() {
                bump(l.size() as isize);
            }
            p
        }

        unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
            // SAFETY: `p` was allocated by `System` with layout `l` (see `alloc`).
            unsafe { System.dealloc(p, l) };
            bump(-(l.size() as isize));
        }

        unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
            // SAFETY: as for `dealloc`; `new` is the caller's valid size.
            let q = unsafe { System.realloc(p, l, new) };
            if !q.is_null() {
                bump(new as isize - l.size() as isize);
            }
            q
        }
    }

    #[global_allocator]
    static ALLOC: Counting = Counting;

    /// What `f` allocates at its peak on this thread, beyond what was live before it.
    fn peak_bytes<T>(f: impl FnOnce() -> T) -> (T, usize) {
        let before = LIVE.with(Cell::get);
        PEAK.with(|p| p.set(before));
        let out = f();
        let peak = PEAK.with(Cell::get) - before;
        (out, peak.max(0) as usize)
    }

    #[test]
    fn decoding_costs_at_most_twice_the_message_plus_a_fixed_overhead() {
        let mb = 4 << 20;
        // A list of nils: one byte each on the wire, a 64-byte value each decoded.
        let mut nils = vec![0xdd];
        nils.extend_from_slice(&(mb as u32).to_be_bytes());
        nils.resize(5 + mb, 0xc0);
        // Deep nesting: lists of one list, as deep as allowed, then a long list of nils.
        let mut deep = vec![0x91; MAX_DEPTH - 1];
        deep.push(0xdd);
        deep.extend_from_slice(&(mb as u32).to_be_bytes());
        deep.resize(deep.len() + mb, 0xc0);
        // Many small maps: {"": nil} repeated.
        let mut maps = vec![0xdd];
        maps.extend_from_slice(&((mb / 3) as u32).to_be_bytes());
        for _ in 0..mb / 3 {
            maps.extend_from_slice(&[0x81, 0xa0, 0xc0]);
        }
        // Strings and bins: their bytes once.
        let mut strs = vec![0xdd];
        strs.extend_from_slice(&1024u32.to_be_bytes());
        for _ in 0..1024 {
            strs.extend_from_slice(&[0xc6, 0, 0, 0x10, 0]); // bin of 4096 bytes
            strs.resize(strs.len() + 4096, 7);
        }
        for (name, msg, refused) in [
            ("nils", &nils, true),
            ("deep", &deep, true),
            ("maps", &maps, true),
            ("bins", &strs, false),
        ] {
            let (r, peak) = peak_bytes(|| decode(msg));
            assert!(
                peak <= budget_for(msg.len()),
                "{name}: decoding {} bytes peaked at {peak} bytes",
                msg.len()
            );
            match r {
                Ok(_) => assert!(!refused, "{name}: decoded"),
                Err(e) => {
                    assert!(refused, "{name}: {e}");
                    assert!(e.0.contains("decodes to more than"), "{name}: {e}");
                }
            }
        }
        // A real observation's array: its data is held once (moved out of its map).
        let data = vec![9u8; 3 * 256 * 320 * 8];
        let msg = array_map(true, "|u1", &[8, 256, 320, 3], &data);
        let (v, peak) = peak_bytes(|| decode(&msg).unwrap());
        let Value::Array(a) = &v else { panic!("{v:?}") };
        assert_eq!(a.data.len(), data.len());
        assert!(
            peak < data.len() + DECODE_OVERHEAD_BYTES,
            "an array of {} bytes peaked at {peak}",
            data.len()
        );
        // A small message of many small values stays within the fixed part.
        let mut floats = vec![0xdc, 0x01, 0x00];
        for i in 0..256u32 {
            floats.push(0xca);
            floats.extend_from_slice(&(i as f32).to_bits().to_be_bytes());
        }
        assert!(matches!(decode(&floats).unwrap(), Value::List(l) if l.len() == 256));
    }

    fn array_map(keys_as_bin: bool, dtype: &str, shape: &[u64], data: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        let key = |out: &mut Vec<u8>, k: &str| {
            if keys_as_bin {
                rmp::encode::write_bin(out, k.as_bytes()).unwrap();
            } else {
                rmp::encode::write_str(out, k).unwrap();
            }
        };
        rmp::encode::write_map_len(&mut out, 4).unwrap();
        key(&mut out, "__ndarray__");
        rmp::encode::write_bool(&mut out, true).unwrap();
        key(&mut out, "data");
        rmp::encode::write_bin(&mut out, data).unwrap();
        key(&mut out, "dtype");
        rmp::encode::write_str(&mut out, dtype).unwrap();
        key(&mut out, "shape");
        rmp::encode::write_array_len(&mut out, shape.len() as u32).unwrap();
        for d in shape {
            rmp::encode::write_uint(&mut out, *d).unwrap();
        }
        out
    }

    #[test]
    fn every_dtype_the_clients_send_round_trips() {
        for (dtype, size) in [
            ("|u1", 1),
            ("|b1", 1),
            ("|i1", 1),
            ("<u2", 2),
            ("<i2", 2),
            ("<f2", 2),
            ("<u4", 4),
            ("<i4", 4),
            ("<f4", 4),
            ("<u8", 8),
            ("<i8", 8),
            ("<f8", 8),
        ] {
            let data: Vec<u8> = (0..2 * 3 * size).map(|i| i as u8).collect();
            let msg = array_map(true, dtype, &[2, 3], &data);
            let Value::Array(a) = decode(&msg).unwrap() else {
                panic!("{dtype}: not an array")
            };
            assert_eq!(
                (a.shape.clone(), a.data.clone()),
                (vec![2, 3], data),
                "{dtype}"
            );
            assert_eq!(a.dtype.as_str(), dtype);
            // Our encoding reads back to the same array, with bin keys.
            let again = encode(&Value::Array(a.clone()));
            assert_eq!(decode(&again).unwrap(), Value::Array(a));
            assert_eq!(
                again, msg,
                "{dtype}: the same bytes as the client's encoding"
            );
        }
        let f = NdArray::from_f32(vec![2], &[1.5, -2.0]);
        assert_eq!(f.to_f64(), vec![1.5, -2.0]);
        let h = NdArray {
            dtype: Dtype::F16,
            shape: vec![2],
            data: vec![0x00, 0x3c, 0x00, 0xc0],
        };
        assert_eq!(h.to_f64(), vec![1.0, -2.0]);
    }

    #[test]
    fn str_and_bin_keys_read_alike_and_we_write_bin() {
        let data = [7u8; 12];
        let a = decode(&array_map(false, "|u1", &[2, 2, 3], &data)).unwrap();
        let b = decode(&array_map(true, "|u1", &[2, 2, 3], &data)).unwrap();
        assert_eq!(a, b);
        let bytes = encode(&a);
        // The first key is bin 0xc4 len 11 "__ndarray__", not a fixstr.
        assert_eq!(&bytes[..3], &[0x84, 0xc4, 11]);
        assert_eq!(&bytes[3..14], b"__ndarray__");
    }

    #[test]
    fn forbidden_dtypes_are_refused() {
        for d in [
            "|O", "|V8", "<c8", "<c16", "<U4", "|S3", "<M8[s]", ">f4", ">i8", "<f16", "x",
        ] {
            let e = decode(&array_map(true, d, &[1], &[0; 8])).unwrap_err();
            assert!(
                e.0.contains("dtype") || e.0.contains("big-endian"),
                "{d}: {e}"
            );
        }
    }

    #[test]
    fn truncated_and_garbage_frames_are_errors() {
        let msg = array_map(true, "<f4", &[4], &[0; 16]);
        for cut in 1..msg.len() {
            assert!(decode(&msg[..cut]).is_err(), "cut at {cut}");
        }
        for junk in [
            &[0xc1u8][..],
            &[0xd4, 1, 2],
            &[0x81, 0x01, 0x02],
            &[0xdd, 0xff, 0xff, 0xff, 0xff],
        ] {
            assert!(decode(junk).is_err(), "{junk:?}");
        }
        // Trailing bytes.
        assert!(decode(&[0xc0, 0xc0]).unwrap_err().0.contains("after"));
        // Data not matching the shape.
        let e = decode(&array_map(true, "<f4", &[4], &[0; 15])).unwrap_err();
        assert!(e.0.contains("needs 16 bytes"), "{e}");
        // Shape overflow.
        let e = decode(&array_map(true, "<f8", &[u64::MAX, 4], &[])).unwrap_err();
        assert!(e.0.contains("overflow"), "{e}");
        // A huge declared list with no elements fails without allocating it.
        assert!(decode(&[0xdd, 0x7f, 0xff, 0xff, 0xff]).is_err());
        // Too deep.
        let deep: Vec<u8> = std::iter::repeat_n(0x91u8, 40).chain([0xc0]).collect();
        assert!(decode(&deep).unwrap_err().0.contains("nested"));
    }

    #[test]
    fn plain_values_and_scalars() {
        let mut m = Vec::new();
        rmp::encode::write_map_len(&mut m, 3).unwrap();
        rmp::encode::write_str(&mut m, "reset").unwrap();
        rmp::encode::write_bool(&mut m, true).unwrap();
        rmp::encode::write_str(&mut m, "prompt").unwrap();
        rmp::encode::write_str(&mut m, "lift the cup").unwrap();
        rmp::encode::write_str(&mut m, "video_guidance_scale").unwrap();
        // A numpy scalar as openpi writes it.
        rmp::encode::write_map_len(&mut m, 3).unwrap();
        rmp::encode::write_bin(&mut m, b"__npgeneric__").unwrap();
        rmp::encode::write_bool(&mut m, true).unwrap();
        rmp::encode::write_bin(&mut m, b"data").unwrap();
        rmp::encode::write_f64(&mut m, 5.0).unwrap();
        rmp::encode::write_bin(&mut m, b"dtype").unwrap();
        rmp::encode::write_str(&mut m, "<f8").unwrap();
        let v = decode(&m).unwrap();
        assert!(v.flag("reset"));
        assert_eq!(v.get("prompt"), Some(&Value::Str("lift the cup".into())));
        assert_eq!(
            v.get("video_guidance_scale").and_then(Value::as_f64),
            Some(5.0)
        );
        assert_eq!(decode(&encode(&v)).unwrap(), v);
    }
}
