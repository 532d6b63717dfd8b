//! PX4's ULog flight-log format, read: the definitions (formats, parameters,
//! subscriptions) and each subscription's data messages, as byte records
//! read field by field by name (`"q[0]"`, `"xyz[2]"`, `"nested.field"`).
//!
//! Format (PX4 docs `dev_log/ulog_file_format.md`): a 16-byte header
//! (`ULog` 0x01 0x12 0x35, version, start time µs), then messages of
//! `u16 size, u8 type, payload`: `B` flag bits (appended-data offsets,
//! incompatible flags), `F` formats (`name:type field;type[n] field;…`),
//! `I`/`M` information, `P`/`Q` parameters, `A` subscriptions (multi id,
//! msg id, format name), `R` unsubscribe, `D` data (msg id, the fields
//! packed, little-endian; the first field is the `u64 timestamp` in µs since
//! boot), `L`/`C` log text, `S` sync, `O` dropouts. Trailing `_padding`
//! fields of a topic are not written in its data messages.
//!
//! Written by hand: the format is a page long, and the Rust readers there
//! are either 0.0.x or pull a logger, regex and a second thiserror into a
//! daemon that needs six topics. A broken or cut file is never a panic: a
//! message cut by the end of the file ends the read (counted), an unknown
//! message type is skipped, a data message of an unknown subscription is
//! counted.

use std::collections::BTreeMap;

/// The magic bytes a ULog starts with.
pub const MAGIC: [u8; 7] = *b"ULog\x01\x12\x35";

/// Why bytes are not a ULog this reads.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UlogError {
    /// The header is missing.
    #[error("not a ULog (no ULog header)")]
    NotUlog,
    /// Incompatible flags this reader does not know.
    #[error("a ULog with incompatible flags {0:#x} this reader does not know")]
    Incompatible(u8),
    /// A definition that does not parse.
    #[error("a broken ULog definition: {0}")]
    Definition(String),
}

/// A primitive field type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Primitive {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
    Bool,
    Char,
}

impl Primitive {
    fn parse(name: &str) -> Option<Primitive> {
        Some(match name {
            "int8_t" => Primitive::I8,
            "uint8_t" => Primitive::U8,
            "int16_t" => Primitive::I16,
            "uint16_t" => Primitive::U16,
            "int32_t" => Primitive::I32,
            "uint32_t" => Primitive::U32,
            "int64_t" => Primitive::I64,
            "uint64_t" => Primitive::U64,
            "float" => Primitive::F32,
            "double" => Primitive::F64,
            "bool" => Primitive::Bool,
            "char" => Primitive::Char,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Primitive::I8 | Primitive::U8 | Primitive::Bool | Primitive::Char => 1,
            Primitive::I16 | Primitive::U16 => 2,
            Primitive::I32 | Primitive::U32 | Primitive::F32 => 4,
            Primitive::I64 | Primitive::U64 | Primitive::F64 => 8,
        }
    }

    fn read(self, b: &[u8]) -> f64 {
        let a = |n: usize| -> [u8; 8] {
            let mut x = [0u8; 8];
            x[..n].copy_from_slice(&b[..n]);
            x
        };
        match self {
            Primitive::I8 => f64::from(b[0] as i8),
            Primitive::U8 | Primitive::Bool | Primitive::Char => f64::from(b[0]),
            Primitive::I16 => f64::from(i16::from_le_bytes([b[0], b[1]])),
            Primitive::U16 => f64::from(u16::from_le_bytes([b[0], b[1]])),
            Primitive::I32 => f64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            Primitive::U32 => f64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            Primitive::F32 => f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            Primitive::I64 => i64::from_le_bytes(a(8)) as f64,
            Primitive::U64 => u64::from_le_bytes(a(8)) as f64,
            Primitive::F64 => f64::from_le_bytes(a(8)),
        }
    }
}

/// One field of a format: its type name, array length and name.
#[derive(Debug, Clone)]
struct FieldDef {
    ty: String,
    array: Option<usize>,
    name: String,
}

/// The formats of a log, by name.
type Formats = BTreeMap<String, Vec<FieldDef>>;

/// Where each field of a topic lies in its data messages, flattened:
/// arrays as `name[i]`, nested types as `name.field` (`name[i].field`).
#[derive(Debug, Clone, Default)]
pub struct Layout {
    fields: BTreeMap<String, (usize, Primitive)>,
    size: usize,
}

/// A topic whose layout cannot be built (its subscription is skipped).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
enum LayoutError {
    /// Formats nested deeper than any PX4 log's.
    #[error("{0}: nested too deep")]
    TooDeep(String),
    /// A format the log never defined.
    #[error("no format {0}")]
    NoFormat(String),
}

impl Layout {
    /// The layout of format `name` among `formats` (`type field` lists).
    fn build(name: &str, formats: &Formats, depth: usize) -> Result<Layout, LayoutError> {
        if depth > 8 {
            return Err(LayoutError::TooDeep(name.to_string()));
        }
        let fields = formats
            .get(name)
            .ok_or_else(|| LayoutError::NoFormat(name.to_string()))?;
        let mut layout = Layout::default();
        for FieldDef {
            ty,
            array,
            name: field,
        } in fields
        {
            let n = array.unwrap_or(1);
            let label = |i: usize| match array {
                Some(_) => format!("{field}[{i}]"),
                None => field.clone(),
            };
            if let Some(p) = Primitive::parse(ty) {
                for i in 0..n {
                    if !field.starts_with("_padding") {
                        layout.fields.insert(label(i), (layout.size, p));
                    }
                    layout.size += p.size();
                }
            } else {
                let inner = Layout::build(ty, formats, depth + 1)?;
                for i in 0..n {
                    for (f, (offset, p)) in &inner.fields {
                        layout
                            .fields
                            .insert(format!("{}.{f}", label(i)), (layout.size + offset, *p));
                    }
                    layout.size += inner.size;
                }
            }
        }
        Ok(layout)
    }

    /// Whether the topic has field `name`.
    pub fn has(&self, name: &str) -> bool {
        self.fields.contains_key(name)
    }
}

/// One subscription: a topic instance and its data messages.
#[derive(Debug, Clone)]
pub struct Subscription<'a> {
    /// The topic (format) name, e.g. `vehicle_attitude`.
    pub topic: String,
    /// Its instance (`multi_id`).
    pub multi_id: u8,
    /// Where its fields are.
    pub layout: Layout,
    /// Its data messages, in file order (the bytes after the msg id).
    pub records: Vec<&'a [u8]>,
}

impl Subscription<'_> {
    /// Field `name` of `record` as a number; `None` if the topic has no such
    /// field or the record is too short to hold it.
    pub fn get(&self, record: &[u8], name: &str) -> Option<f64> {
        let &(offset, p) = self.layout.fields.get(name)?;
        record.get(offset..offset + p.size()).map(|b| p.read(b))
    }

    /// The record's `timestamp` (µs since boot).
    pub fn timestamp_us(&self, record: &[u8]) -> Option<u64> {
        let b = record.get(..8)?;
        Some(u64::from_le_bytes(b.try_into().ok()?))
    }
}

/// A ULog, read.
#[derive(Debug, Clone, Default)]
pub struct Ulog<'a> {
    /// Header: the log's start (µs since boot).
    pub start_us: u64,
    /// Information (`I`) messages: key (without its type) → text or number.
    pub info: BTreeMap<String, String>,
    /// Parameters: the first value logged of each (the one at the start).
    pub parameters: BTreeMap<String, f64>,
    /// Subscriptions by msg id.
    pub subscriptions: BTreeMap<u16, Subscription<'a>>,
    /// Messages skipped: data of no subscription, unknown types, subscriptions
    /// whose format did not resolve.
    pub skipped: u64,
    /// Whether the file ended inside a message (a log cut short).
    pub truncated: bool,
    /// Dropouts the logger marked (`O`): count and total ms.
    pub dropouts: (u64, u64),
}

impl<'a> Ulog<'a> {
    /// Read `bytes`.
    pub fn read(bytes: &'a [u8]) -> Result<Ulog<'a>, UlogError> {
        if bytes.len() < 16 || bytes[..7] != MAGIC {
            return Err(UlogError::NotUlog);
        }
        let mut log = Ulog {
            start_us: u64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes")),
            ..Ulog::default()
        };
        let mut formats = Formats::new();
        let mut appended: Vec<usize> = Vec::new();
        let mut at = 16usize;
        while at + 3 <= bytes.len() {
            let size = usize::from(u16::from_le_bytes([bytes[at], bytes[at + 1]]));
            let kind = bytes[at + 2];
            // Appended data: what lies before the next offset is the first
            // write's end, possibly cut; the log goes on at the offset.
            if let Some(&next) = appended.first() {
                if at < next && at + 3 + size > next {
                    at = next;
                    appended.remove(0);
                    continue;
                }
                if at >= next {
                    appended.remove(0);
                }
            }
            let Some(payload) = bytes.get(at + 3..at + 3 + size) else {
                log.truncated = true;
                break;
            };
            at += 3 + size;
            match kind {
                b'B' if payload.len() >= 40 => {
                    let incompatible = payload[8];
                    if incompatible & !1 != 0 || payload[9..16].iter().any(|&b| b != 0) {
                        return Err(UlogError::Incompatible(incompatible));
                    }
                    if incompatible & 1 != 0 {
                        appended = (0..3)
                            .map(|i| {
                                let o = 16 + 8 * i;
                                u64::from_le_bytes(payload[o..o + 8].try_into().expect("8 bytes")) as usize
                            })
                            .filter(|&o| o > 0)
                            .collect();
                    }
                }
                b'F' => {
                    let text = String::from_utf8_lossy(payload);
                    let (name, fields) = parse_format(&text).map_err(UlogError::Definition)?;
                    formats.insert(name, fields);
                }
                b'I' => {
                    if let Some((key, value)) = key_value(payload) {
                        let (ty, name) = key;
                        let text = if ty.starts_with("char") {
                            String::from_utf8_lossy(value).trim_end_matches('\0').to_string()
                        } else {
                            Primitive::parse(ty)
                                .filter(|p| value.len() >= p.size())
                                .map_or_else(String::new, |p| p.read(value).to_string())
                        };
                        log.info.insert(name.to_string(), text);
                    }
                }
                b'P' => {
                    if let Some(((ty, name), value)) = key_value(payload) {
                        // The first value of each is the one at the start.
                        if let Some(p) = Primitive::parse(ty).filter(|p| value.len() >= p.size()) {
                            log.parameters.entry(name.to_string()).or_insert(p.read(value));
                        }
                    }
                }
                b'A' if payload.len() >= 3 => {
                    let multi_id = payload[0];
                    let msg_id = u16::from_le_bytes([payload[1], payload[2]]);
                    let topic = String::from_utf8_lossy(&payload[3..])
                        .trim_end_matches('\0')
                        .to_string();
                    match Layout::build(&topic, &formats, 0) {
                        Ok(layout) => {
                            log.subscriptions.insert(
                                msg_id,
                                Subscription {
                                    topic,
                                    multi_id,
                                    layout,
                                    records: Vec::new(),
                                },
                            );
                        }
                        Err(_) => log.skipped += 1,
                    }
                }
                b'R' => {}
                b'D' if payload.len() >= 2 => {
                    let msg_id = u16::from_le_bytes([payload[0], payload[1]]);
                    match log.subscriptions.get_mut(&msg_id) {
                        Some(s) => s.records.push(&payload[2..]),
                        None => log.skipped += 1,
                    }
                }
                b'O' if payload.len() >= 2 => {
                    log.dropouts.0 += 1;
                    log.dropouts.1 += u64::from(u16::from_le_bytes([payload[0], payload[1]]));
                }
                b'M' | b'Q' | b'L' | b'C' | b'S' => {}
                _ => log.skipped += 1,
            }
        }
        if at < bytes.len() && at + 3 > bytes.len() {
            log.truncated = true;
        }
        Ok(log)
    }

    /// The subscription of `topic` instance `multi_id`, if logged.
    pub fn topic(&self, topic: &str, multi_id: u8) -> Option<&Subscription<'a>> {
        self.subscriptions
            .values()
            .find(|s| s.topic == topic && s.multi_id == multi_id)
    }
}

/// `name:type field;type[n] field;…` → (name, its fields).
fn parse_format(text: &str) -> Result<(String, Vec<FieldDef>), String> {
    let text = text.trim_end_matches('\0');
    let (name, body) = text
        .split_once(':')
        .ok_or_else(|| format!("format without a name: {text:?}"))?;
    let mut fields = Vec::new();
    for f in body.split(';').filter(|f| !f.is_empty()) {
        let (ty, field) = f
            .split_once(' ')
            .ok_or_else(|| format!("{name}: field without a type: {f:?}"))?;
        let (ty, array) = match ty.split_once('[') {
            Some((t, n)) => {
                let n = n
                    .trim_end_matches(']')
                    .parse::<usize>()
                    .map_err(|_| format!("{name}: bad array length in {f:?}"))?;
                (t, Some(n))
            }
            None => (ty, None),
        };
        fields.push(FieldDef {
            ty: ty.to_string(),
            array,
            name: field.to_string(),
        });
    }
    Ok((name.to_string(), fields))
}

/// An `I`/`P` payload: `u8 key length, "type name", value`.
fn key_value(payload: &[u8]) -> Option<((&str, &str), &[u8])> {
    let n = usize::from(*payload.first()?);
    let key = std::str::from_utf8(payload.get(1..1 + n)?).ok()?;
    let (ty, name) = key.split_once(' ')?;
    Some(((ty, name), &payload[1 + n..]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn message(kind: u8, payload: &[u8]) -> Vec<u8> {
        let mut m = (payload.len() as u16).to_le_bytes().to_vec();
        m.push(kind);
        m.extend_from_slice(payload);
        m
    }

    fn header() -> Vec<u8> {
        let mut b = MAGIC.to_vec();
        b.push(1);
        b.extend_from_slice(&5u64.to_le_bytes());
        b
    }

    /// A log with a nested type, an array, trailing padding and a parameter.
    fn small_log() -> Vec<u8> {
        let mut b = header();
        b.extend(message(b'F', b"pair:float a;uint8_t b;uint8_t[3] _padding0;"));
        b.extend(message(
            b'F',
            b"thing:uint64_t timestamp;float[2] v;pair p;int16_t k;uint8_t[6] _padding0;",
        ));
        let mut p = vec![11u8];
        p.extend_from_slice(b"float MC_KP");
        p.extend_from_slice(&2.5f32.to_le_bytes());
        b.extend(message(b'P', &p));
        let mut a = vec![0u8];
        a.extend_from_slice(&7u16.to_le_bytes());
        a.extend_from_slice(b"thing");
        b.extend(message(b'A', &a));
        let mut d = 7u16.to_le_bytes().to_vec();
        d.extend_from_slice(&1234u64.to_le_bytes());
        d.extend_from_slice(&1.5f32.to_le_bytes());
        d.extend_from_slice(&(-2.0f32).to_le_bytes());
        d.extend_from_slice(&0.25f32.to_le_bytes());
        d.push(9);
        d.extend_from_slice(&[0, 0, 0]);
        d.extend_from_slice(&(-300i16).to_le_bytes());
        b.extend(message(b'D', &d));
        b
    }

    #[test]
    fn fields_are_read_by_name_through_arrays_and_nested_types() {
        let bytes = small_log();
        let log = Ulog::read(&bytes).unwrap();
        assert_eq!(log.start_us, 5);
        assert_eq!(log.parameters.get("MC_KP"), Some(&2.5));
        let s = log.topic("thing", 0).unwrap();
        assert_eq!(s.records.len(), 1);
        let r = s.records[0];
        assert_eq!(s.timestamp_us(r), Some(1234));
        assert_eq!(s.get(r, "v[0]"), Some(1.5));
        assert_eq!(s.get(r, "v[1]"), Some(-2.0));
        assert_eq!(s.get(r, "p.a"), Some(0.25));
        assert_eq!(s.get(r, "p.b"), Some(9.0));
        assert_eq!(s.get(r, "k"), Some(-300.0));
        assert_eq!(s.get(r, "nothing"), None);
        assert!(!log.truncated);
    }

    #[test]
    fn cut_and_foreign_bytes_are_errors_or_counted_never_a_panic() {
        let bytes = small_log();
        assert_eq!(Ulog::read(b"not a log").unwrap_err(), UlogError::NotUlog);
        // Every cut of the file reads without a panic.
        for n in 16..bytes.len() {
            Ulog::read(&bytes[..n]).unwrap();
        }
        assert!(Ulog::read(&bytes[..bytes.len() - 1]).unwrap().truncated);
        // A data message of no subscription is counted.
        let mut b = header();
        b.extend(message(b'D', &[3, 0, 1, 2]));
        assert_eq!(Ulog::read(&b).unwrap().skipped, 1);
        // Unknown incompatible flags.
        let mut b = header();
        let mut flags = vec![0u8; 40];
        flags[8] = 2;
        b.extend(message(b'B', &flags));
        assert_eq!(Ulog::read(&b).unwrap_err(), UlogError::Incompatible(2));
    }
}
