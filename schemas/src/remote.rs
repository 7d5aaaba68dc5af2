//! The wire format across hosts (the Zenoh bridge, `s2m2-bridge`).
//!
//! Locally nothing is copied: headers and planes live in shared memory. A
//! remote peer gets the same headers and planes as bytes in a Zenoh
//! message, each message starting with a 16-byte [`RemoteEnvelope`]:
//!
//! * a query on [`remote_infer_key`] carries envelope · [`RequestHeader`]
//!   (80 bytes) · the pair, laid out as a local request's payload. The
//!   envelope's `encoding` asks for the planes' [`PlaneEncoding`]. The
//!   header's `deadline_ns` is **relative** there (nanoseconds the request
//!   may wait from its receipt by the bridge; 0 = none), because the
//!   peers' monotonic clocks are not comparable; `request_id` is echoed.
//! * each reply (a preview first when one was asked for, then the final
//!   answer) and each sample on [`remote_depth_key`] / [`remote_preview_key`]
//!   carries envelope · [`ResponseHeader`] · the body: the response payload
//!   as the daemon wrote it ([`PlaneEncoding::F32`]), or its first
//!   [`PLANES_START`] bytes (a stream's [`StreamStamp`](crate::StreamStamp))
//!   followed by each present plane as IEEE half floats
//!   ([`PlaneEncoding::F16`]). The header's plane offsets always describe
//!   the float32 layout a receiver rebuilds.
//!
//! Every field is little-endian. Everything received is untrusted: the
//! decoders here check lengths before any allocation they size.

use half::slice::HalfFloatSliceExt;

use crate::{Outputs, PLANES_START, Plane, RequestHeader, ResponseHeader, response_layout};

/// First field of a [`RemoteEnvelope`]: the bytes `"S2RZ"` as a little-endian `u32`.
pub const REMOTE_MAGIC: u32 = u32::from_le_bytes(*b"S2RZ");
/// Version of the remote wire format.
pub const REMOTE_VERSION: u32 = 1;
/// Size of [`RemoteEnvelope`] in bytes.
pub const REMOTE_ENVELOPE_SIZE: usize = 16;

/// How the planes travel over the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
#[repr(u32)]
pub enum PlaneEncoding {
    /// float32, as in shared memory: exact.
    #[default]
    F32 = 0,
    /// IEEE binary16: half the bytes. Rounding to nearest keeps a relative
    /// error ≤ 2⁻¹¹ (disparities below 512 px within 0.125 px) and an
    /// absolute error ≤ 2⁻¹² on confidence and occlusion (values in 0..1);
    /// NaN and infinities survive.
    F16 = 1,
}

impl PlaneEncoding {
    /// `"f32"` or `"f16"`.
    pub fn name(self) -> &'static str {
        match self {
            PlaneEncoding::F32 => "f32",
            PlaneEncoding::F16 => "f16",
        }
    }

    fn from_wire(v: u32) -> Option<PlaneEncoding> {
        match v {
            0 => Some(PlaneEncoding::F32),
            1 => Some(PlaneEncoding::F16),
            _ => None,
        }
    }
}

impl std::str::FromStr for PlaneEncoding {
    type Err = RemoteError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "f32" | "none" => Ok(PlaneEncoding::F32),
            "f16" | "half" => Ok(PlaneEncoding::F16),
            _ => Err(RemoteError::UnknownEncodingName(s.to_owned())),
        }
    }
}

/// The 16 bytes before every remote message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct RemoteEnvelope {
    /// [`REMOTE_MAGIC`].
    pub magic: u32,
    /// [`REMOTE_VERSION`].
    pub version: u32,
    /// A [`PlaneEncoding`] value: asked for (queries) or used (replies).
    pub encoding: u32,
    /// 0.
    pub reserved: u32,
}

const _: () = assert!(size_of::<RemoteEnvelope>() == REMOTE_ENVELOPE_SIZE);

impl RemoteEnvelope {
    /// The envelope of a message in `encoding`.
    pub fn new(encoding: PlaneEncoding) -> RemoteEnvelope {
        RemoteEnvelope {
            magic: REMOTE_MAGIC,
            version: REMOTE_VERSION,
            encoding: encoding as u32,
            reserved: 0,
        }
    }
}

/// A remote message that cannot be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RemoteError {
    /// Shorter than the envelope and the header it must carry.
    #[error("remote message of {len} bytes is shorter than its {needed}-byte headers")]
    TooShort {
        /// Bytes received.
        len: usize,
        /// Bytes the envelope and header need.
        needed: usize,
    },
    /// The envelope's magic is not [`REMOTE_MAGIC`].
    #[error("remote message with magic {0:#x}: not an s2m2 message")]
    BadMagic(u32),
    /// The envelope's version is not [`REMOTE_VERSION`].
    #[error("remote message version {0}, this side speaks {REMOTE_VERSION}")]
    BadVersion(u32),
    /// The envelope's reserved field is not 0 (a newer format this side
    /// cannot read).
    #[error("remote message with reserved field {0:#x}: expected 0")]
    Reserved(u32),
    /// The envelope names no [`PlaneEncoding`].
    #[error("remote message asks for plane encoding {0}, known: 0 (f32), 1 (f16)")]
    UnknownEncoding(u32),
    /// A name that is not `f32` or `f16`.
    #[error("unknown plane encoding {0:?}: expected f32 or f16")]
    UnknownEncodingName(String),
    /// The body does not match what the response header describes.
    #[error("remote reply body of {len} bytes, its header describes {expected}")]
    BodyMismatch {
        /// Bytes of body received.
        len: usize,
        /// Bytes the header implies.
        expected: usize,
    },
    /// The header describes planes the layout rules refuse.
    #[error("remote reply header: {0}")]
    BadHeader(String),
}

fn envelope(bytes: &[u8], header_len: usize) -> Result<PlaneEncoding, RemoteError> {
    let needed = REMOTE_ENVELOPE_SIZE + header_len;
    if bytes.len() < needed {
        return Err(RemoteError::TooShort {
            len: bytes.len(),
            needed,
        });
    }
    let e: RemoteEnvelope = bytemuck::pod_read_unaligned(&bytes[..REMOTE_ENVELOPE_SIZE]);
    if e.magic != REMOTE_MAGIC {
        return Err(RemoteError::BadMagic(e.magic));
    }
    if e.version != REMOTE_VERSION {
        return Err(RemoteError::BadVersion(e.version));
    }
    if e.reserved != 0 {
        return Err(RemoteError::Reserved(e.reserved));
    }
    PlaneEncoding::from_wire(e.encoding).ok_or(RemoteError::UnknownEncoding(e.encoding))
}

/// A query's bytes: envelope asking for `encoding`, `header` (with a
/// relative `deadline_ns`), `payload`.
pub fn encode_request(encoding: PlaneEncoding, header: &RequestHeader, payload: &[u8]) -> Vec<u8> {
    let head = size_of::<RequestHeader>();
    let mut out = Vec::with_capacity(REMOTE_ENVELOPE_SIZE + head + payload.len());
    out.extend_from_slice(bytemuck::bytes_of(&RemoteEnvelope::new(encoding)));
    out.extend_from_slice(bytemuck::bytes_of(header));
    out.extend_from_slice(payload);
    out
}

/// Splits a query's bytes into the encoding it asks for, its header and
/// its payload (the payload is checked later, as a local request's is).
pub fn decode_request(bytes: &[u8]) -> Result<(PlaneEncoding, RequestHeader, &[u8]), RemoteError> {
    let head = size_of::<RequestHeader>();
    let encoding = envelope(bytes, head)?;
    let header: RequestHeader =
        bytemuck::pod_read_unaligned(&bytes[REMOTE_ENVELOPE_SIZE..REMOTE_ENVELOPE_SIZE + head]);
    Ok((encoding, header, &bytes[REMOTE_ENVELOPE_SIZE + head..]))
}

/// The planes a response header says are present, in payload order.
fn present(header: &ResponseHeader) -> Vec<(Plane, u64)> {
    Plane::ALL
        .map(|p| (p, header.plane_offset(p)))
        .into_iter()
        .filter(|&(_, offset)| offset != 0)
        .collect()
}

/// A reply's (or a remote sample's) bytes: the envelope, `header` and the
/// response `payload` in `encoding`. A header without planes sends no body.
/// `payload` is the daemon's own, already checked against `header`; a plane
/// it lacks is sent as zeros rather than read out of bounds.
pub fn encode_reply(encoding: PlaneEncoding, header: &ResponseHeader, payload: &[u8]) -> Vec<u8> {
    let head = size_of::<ResponseHeader>();
    let planes = present(header);
    let n = header.width as usize * header.height as usize;
    let body = match (planes.is_empty(), encoding) {
        (true, _) => 0,
        (false, PlaneEncoding::F32) => payload.len(),
        (false, PlaneEncoding::F16) => PLANES_START + planes.len() * n * 2,
    };
    let mut out = Vec::with_capacity(REMOTE_ENVELOPE_SIZE + head + body);
    out.extend_from_slice(bytemuck::bytes_of(&RemoteEnvelope::new(encoding)));
    out.extend_from_slice(bytemuck::bytes_of(header));
    if planes.is_empty() {
        return out;
    }
    match encoding {
        PlaneEncoding::F32 => out.extend_from_slice(payload),
        PlaneEncoding::F16 => {
            let mut prefix = [0u8; PLANES_START];
            let have = payload.len().min(PLANES_START);
            prefix[..have].copy_from_slice(&payload[..have]);
            out.extend_from_slice(&prefix);
            let mut values = vec![0f32; n];
            let mut halves = vec![half::f16::ZERO; n];
            for (_, offset) in planes {
                values.fill(0.0);
                let start = usize::try_from(offset).unwrap_or(usize::MAX);
                if let Some(bytes) = start
                    .checked_add(n * 4)
                    .and_then(|end| payload.get(start..end))
                {
                    for (v, b) in values.iter_mut().zip(bytes.chunks_exact(4)) {
                        *v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                    }
                }
                halves.convert_from_f32_slice(&values);
                out.extend_from_slice(bytemuck::cast_slice(&halves));
            }
        }
    }
    out
}

/// A decoded reply: the header and the float32 payload rebuilt in an
/// aligned buffer (the planes at the header's offsets).
#[derive(Debug, Clone, PartialEq)]
pub struct RemoteReply {
    /// The response header, as the daemon wrote it.
    pub header: ResponseHeader,
    /// How the planes travelled.
    pub encoding: PlaneEncoding,
    /// The payload, 4-byte aligned (read it with [`RemoteReply::payload`]).
    words: Vec<u32>,
    len: usize,
}

impl RemoteReply {
    /// The float32 payload bytes (empty for a header without planes).
    pub fn payload(&self) -> &[u8] {
        &bytemuck::cast_slice(&self.words)[..self.len]
    }
}

/// Reads a reply's bytes. For [`PlaneEncoding::F16`] the body must hold
/// exactly the prefix and one half-float plane per plane the header names;
/// the float32 layout is rebuilt from the header only after that check, so
/// a forged header cannot make this allocate more than twice what arrived.
pub fn decode_reply(bytes: &[u8]) -> Result<RemoteReply, RemoteError> {
    let head = size_of::<ResponseHeader>();
    let encoding = envelope(bytes, head)?;
    let header: ResponseHeader =
        bytemuck::pod_read_unaligned(&bytes[REMOTE_ENVELOPE_SIZE..REMOTE_ENVELOPE_SIZE + head]);
    let body = &bytes[REMOTE_ENVELOPE_SIZE + head..];
    let planes = present(&header);
    let copy = |body: &[u8]| {
        let mut words = vec![0u32; body.len().div_ceil(4)];
        bytemuck::cast_slice_mut::<u32, u8>(&mut words)[..body.len()].copy_from_slice(body);
        RemoteReply {
            header,
            encoding,
            words,
            len: body.len(),
        }
    };
    if planes.is_empty() || encoding == PlaneEncoding::F32 {
        // The client checks the planes against the payload as it does a
        // local response's.
        return Ok(copy(body));
    }
    let n = (header.width as usize)
        .checked_mul(header.height as usize)
        .ok_or_else(|| RemoteError::BadHeader("plane size overflows".into()))?;
    let expected = n
        .checked_mul(2 * planes.len())
        .and_then(|b| b.checked_add(PLANES_START));
    if expected != Some(body.len()) {
        return Err(RemoteError::BodyMismatch {
            len: body.len(),
            expected: expected.unwrap_or(usize::MAX),
        });
    }
    let bits = planes.iter().fold(0u8, |b, (p, _)| b | p.output().bits());
    let layout = Outputs::from_bits(bits)
        .ok_or_else(|| RemoteError::BadHeader("no planes".into()))
        .and_then(|o| {
            response_layout(header.width, header.height, o)
                .map_err(|e| RemoteError::BadHeader(e.to_string()))
        })?;
    let mut words = vec![0u32; layout.total_len.div_ceil(4)];
    let out: &mut [u8] = bytemuck::cast_slice_mut(&mut words);
    out[..PLANES_START].copy_from_slice(&body[..PLANES_START]);
    let mut halves = vec![half::f16::ZERO; n];
    let mut values = vec![0f32; n];
    for (k, (plane, offset)) in planes.iter().enumerate() {
        if layout.offset(*plane).map(|o| o as u64) != Some(*offset) {
            return Err(RemoteError::BadHeader(format!(
                "{plane:?} plane at offset {offset}, the layout puts it at {:?}",
                layout.offset(*plane)
            )));
        }
        let src = &body[PLANES_START + k * n * 2..PLANES_START + (k + 1) * n * 2];
        for (h, b) in halves.iter_mut().zip(src.chunks_exact(2)) {
            *h = half::f16::from_le_bytes([b[0], b[1]]);
        }
        halves.convert_to_f32_slice(&mut values);
        let start = *offset as usize;
        out[start..start + n * 4].copy_from_slice(bytemuck::cast_slice(&values));
    }
    Ok(RemoteReply {
        header,
        encoding,
        words,
        len: layout.total_len,
    })
}

/// The Zenoh key the bridge answers depth queries on: `"{base}/remote/infer"`.
pub fn remote_infer_key(base: &str) -> String {
    format!("{base}/remote/infer")
}

/// The Zenoh liveliness token a running bridge holds: `"{base}/remote/bridge"`.
pub fn remote_bridge_key(base: &str) -> String {
    format!("{base}/remote/bridge")
}

/// The Zenoh key a stream's results are published on:
/// `"{base}/remote/stream/{name}/depth"`.
pub fn remote_depth_key(base: &str, name: &str) -> String {
    format!("{base}/remote/stream/{name}/depth")
}

/// The Zenoh key a stream's previews are published on:
/// `"{base}/remote/stream/{name}/preview"`.
pub fn remote_preview_key(base: &str, name: &str) -> String {
    format!("{base}/remote/stream/{name}/preview")
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::{Status, StreamStamp};

    /// A header and payload as the daemon writes them, planes filled from `f`.
    fn response(
        w: u32,
        h: u32,
        outputs: Outputs,
        f: impl Fn(usize) -> f32,
    ) -> (ResponseHeader, Vec<u8>) {
        let layout = response_layout(w, h, outputs).unwrap();
        let mut header = ResponseHeader::new(7, Status::Ok);
        header.scale = 1;
        layout.write_to(&mut header);
        let mut payload = vec![0u8; layout.total_len];
        payload[..4].copy_from_slice(&0xabcd_1234u32.to_le_bytes());
        let mut i = 0;
        for plane in Plane::ALL {
            if let Some(r) = layout.range(plane) {
                for c in payload[r].chunks_exact_mut(4) {
                    c.copy_from_slice(&f(i).to_le_bytes());
                    i += 1;
                }
            }
        }
        (header, payload)
    }

    fn floats(bytes: &[u8]) -> Vec<f32> {
        bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    }

    #[test]
    fn requests_round_trip_and_refuse_foreign_bytes() {
        let header = RequestHeader {
            request_id: 41,
            width: 3,
            ..RequestHeader::default()
        };
        let bytes = encode_request(PlaneEncoding::F16, &header, &[1, 2, 3]);
        let (enc, h, payload) = decode_request(&bytes).unwrap();
        assert_eq!(
            (enc, h, payload),
            (PlaneEncoding::F16, header, &[1u8, 2, 3][..])
        );

        assert!(matches!(
            decode_request(&bytes[..REMOTE_ENVELOPE_SIZE + 79]),
            Err(RemoteError::TooShort { needed: 96, .. })
        ));
        let mut bad = bytes.clone();
        bad[0] ^= 1;
        assert!(matches!(
            decode_request(&bad),
            Err(RemoteError::BadMagic(_))
        ));
        let mut bad = bytes.clone();
        bad[4] = 9;
        assert_eq!(
            decode_request(&bad).unwrap_err(),
            RemoteError::BadVersion(9)
        );
        let mut bad = bytes;
        bad[8] = 2;
        assert_eq!(
            decode_request(&bad).unwrap_err(),
            RemoteError::UnknownEncoding(2)
        );
    }

    #[test]
    fn f32_replies_are_exact() {
        let (header, payload) = response(5, 3, Outputs::ALL, |i| i as f32 * 0.37 - 2.0);
        let reply = decode_reply(&encode_reply(PlaneEncoding::F32, &header, &payload)).unwrap();
        assert_eq!(reply.header, header);
        assert_eq!(reply.payload(), &payload[..]);
        assert_eq!(reply.payload().as_ptr() as usize % 4, 0);
    }

    #[test]
    fn f16_replies_keep_the_documented_error_and_the_stamp() {
        // Disparities up to 600 px, confidences and occlusions in 0..1,
        // depths up to 60 m.
        let value = |i: usize| {
            if i < 400 {
                (i as f32) * 1.503
            } else if i >= 1200 {
                (i - 1200) as f32 * 0.1503
            } else {
                ((i * 7919) % 1000) as f32 / 999.0
            }
        };
        let every = Outputs::from_bits(15).unwrap();
        let (header, mut payload) = response(20, 20, every, value);
        let stamp = StreamStamp {
            magic: crate::STREAM_STAMP_MAGIC,
            version: 1,
            sequence: 12,
            ..StreamStamp::default()
        };
        payload[..crate::STREAM_STAMP_SIZE].copy_from_slice(bytemuck::bytes_of(&stamp));
        let wire = encode_reply(PlaneEncoding::F16, &header, &payload);
        // Half the plane bytes of float32.
        assert_eq!(
            wire.len(),
            REMOTE_ENVELOPE_SIZE + size_of::<ResponseHeader>() + 64 + 4 * 400 * 2
        );
        let reply = decode_reply(&wire).unwrap();
        assert_eq!(reply.encoding, PlaneEncoding::F16);
        assert_eq!(reply.payload().len(), payload.len());
        assert_eq!(StreamStamp::read(reply.payload()).unwrap().sequence, 12);
        let layout = response_layout(20, 20, every).unwrap();
        for plane in Plane::ALL {
            let r = layout.range(plane).unwrap();
            let (got, want) = (floats(&reply.payload()[r.clone()]), floats(&payload[r]));
            for (g, w) in got.iter().zip(&want) {
                let err = (g - w).abs();
                if matches!(plane, Plane::Disparity | Plane::Depth) {
                    assert!(err <= w.abs() * 2f32.powi(-11), "{w} → {g}");
                } else {
                    assert!(err <= 2f32.powi(-12), "{w} → {g}");
                }
            }
        }
        // NaN and infinities survive.
        let (header, payload) =
            response(2, 1, Outputs::DISPARITY, |i| [f32::NAN, f32::INFINITY][i]);
        let reply = decode_reply(&encode_reply(PlaneEncoding::F16, &header, &payload)).unwrap();
        let d = floats(&reply.payload()[64..72]);
        assert!(d[0].is_nan() && d[1] == f32::INFINITY, "{d:?}");
    }

    #[test]
    fn f16_bodies_that_do_not_match_their_header_are_refused_before_allocating() {
        let (header, payload) = response(4, 4, Outputs::ALL, |i| i as f32);
        let wire = encode_reply(PlaneEncoding::F16, &header, &payload);
        assert!(matches!(
            decode_reply(&wire[..wire.len() - 2]),
            Err(RemoteError::BodyMismatch { .. })
        ));
        // A forged header claiming enormous planes over a small body.
        let mut forged = header;
        forged.width = u32::MAX;
        forged.height = u32::MAX;
        let mut bytes = wire.clone();
        bytes[REMOTE_ENVELOPE_SIZE..REMOTE_ENVELOPE_SIZE + size_of::<ResponseHeader>()]
            .copy_from_slice(bytemuck::bytes_of(&forged));
        assert!(decode_reply(&bytes).is_err());
        // Offsets that are not the layout's.
        let mut moved = header;
        moved.confidence_offset += 64;
        let mut bytes = wire;
        bytes[REMOTE_ENVELOPE_SIZE..REMOTE_ENVELOPE_SIZE + size_of::<ResponseHeader>()]
            .copy_from_slice(bytemuck::bytes_of(&moved));
        assert!(matches!(
            decode_reply(&bytes),
            Err(RemoteError::BadHeader(_))
        ));
    }

    #[test]
    fn headers_without_planes_send_no_body() {
        let header = ResponseHeader::new(3, Status::Overloaded);
        for enc in [PlaneEncoding::F32, PlaneEncoding::F16] {
            let wire = encode_reply(enc, &header, &[]);
            assert_eq!(
                wire.len(),
                REMOTE_ENVELOPE_SIZE + size_of::<ResponseHeader>()
            );
            let reply = decode_reply(&wire).unwrap();
            assert_eq!(reply.header, header);
            assert!(reply.payload().is_empty());
        }
    }

    #[test]
    fn encoding_names() {
        assert_eq!("f16".parse::<PlaneEncoding>(), Ok(PlaneEncoding::F16));
        assert_eq!("F32".parse::<PlaneEncoding>(), Ok(PlaneEncoding::F32));
        assert!("bf16".parse::<PlaneEncoding>().is_err());
        assert_eq!(remote_infer_key("s2m2"), "s2m2/remote/infer");
        assert_eq!(
            remote_depth_key("s2m2", "front"),
            "s2m2/remote/stream/front/depth"
        );
    }
}
