//! A result read in place from the daemon's response.

use std::time::{Duration, Instant};

use iceoryx2::prelude::ipc;
use iceoryx2::response::Response;
use ndarray::ArrayView2;
use s2m2_schemas::{
    Engine, MIN_PROTOCOL_VERSION, Outputs, PROTOCOL_MAGIC, PROTOCOL_VERSION, Plane, Reason,
    RemoteReply, ResponseHeader, Status, StreamStamp, Timings, response_layout,
};

use crate::error::WaitError;
use crate::trace::ResultTrace;

pub(crate) type RawResponse = Response<ipc::Service, [u8], ResponseHeader>;
pub(crate) type RawDepthSample = iceoryx2::sample::Sample<ipc::Service, [u8], ResponseHeader>;

/// What a result's planes are read from: a response to this client, a
/// sample of a stream's depth service shared by its subscribers, or (from
/// another host) a reply copied off the network.
#[derive(Debug)]
enum Held {
    Response(RawResponse),
    Sample(RawDepthSample),
    // Built by the remote client (feature `zenoh`).
    #[cfg_attr(not(feature = "zenoh"), allow(dead_code))]
    Remote {
        reply: Box<RemoteReply>,
        stream: bool,
    },
}

impl Held {
    fn payload(&self) -> &[u8] {
        match self {
            Held::Response(r) => r.payload(),
            Held::Sample(s) => s.payload(),
            Held::Remote { reply, .. } => reply.payload(),
        }
    }

    fn user_header(&self) -> &ResponseHeader {
        match self {
            Held::Response(r) => r.user_header(),
            Held::Sample(s) => s.user_header(),
            Held::Remote { reply, .. } => &reply.header,
        }
    }

    /// Whether this came from a stream (and carries a [`StreamStamp`]).
    fn is_stream(&self) -> bool {
        match self {
            Held::Response(_) => false,
            Held::Sample(_) => true,
            Held::Remote { stream, .. } => *stream,
        }
    }
}

/// A response or stream sample passed on unchecked, whatever its status:
/// what a relay forwards ([`Pending::next_relayed`](crate::Pending::next_relayed),
/// [`DepthSubscriber::next_relayed`](crate::DepthSubscriber::next_relayed)).
/// Dropping it hands the memory back to the daemon.
#[derive(Debug)]
pub struct Relayed(Held);

impl Relayed {
    pub(crate) fn response(r: RawResponse) -> Relayed {
        Relayed(Held::Response(r))
    }

    pub(crate) fn sample(s: RawDepthSample) -> Relayed {
        Relayed(Held::Sample(s))
    }

    /// The response header as the daemon wrote it.
    pub fn header(&self) -> &ResponseHeader {
        self.0.user_header()
    }

    /// The payload as the daemon wrote it (for a stream: the stamp, then
    /// the planes).
    pub fn payload(&self) -> &[u8] {
        self.0.payload()
    }

    /// Whether this ends its request (anything but a preview).
    pub fn is_final(&self) -> bool {
        self.header().status != Status::Preview as u32
    }
}

/// One answer of [`Pending::next`](crate::Pending::next), in the order the
/// daemon sends them: at most one preview, then the final answer.
#[derive(Debug)]
pub enum Answer {
    /// The early coarse answer (status `preview`), planes at
    /// `ceil(width / scale) × ceil(height / scale)`; the final one follows.
    Preview(DepthResult),
    /// The final answer (status `ok`), planes at the request's size.
    Final(DepthResult),
}

impl Answer {
    /// The result, preview or final.
    pub fn result(&self) -> &DepthResult {
        match self {
            Answer::Preview(r) | Answer::Final(r) => r,
        }
    }

    /// The result, preview or final, by value.
    pub fn into_result(self) -> DepthResult {
        match self {
            Answer::Preview(r) | Answer::Final(r) => r,
        }
    }

    /// Whether this is the preview.
    pub fn is_preview(&self) -> bool {
        matches!(self, Answer::Preview(_))
    }
}

/// A finished request: the header and the planes, borrowed from shared
/// memory. Dropping it hands the chunk back to the daemon.
#[derive(Debug)]
pub struct DepthResult {
    response: Held,
    header: ResponseHeader,
    round_trip: Duration,
    /// Set for a traced request: dropping the result records its `read`.
    trace: Option<ResultTrace>,
}

impl Drop for DepthResult {
    fn drop(&mut self) {
        if let Some(t) = &self.trace {
            t.out.read(t, Instant::now());
        }
    }
}

impl DepthResult {
    /// Checks the response header against its payload and the request: an
    /// `ok` answer has `scale` 1 and the request's size, a `preview` has
    /// `scale` 2 or 4 and `ceil(size / scale)`; every present plane must lie
    /// inside the payload, be 4-byte aligned, and hold width·height values.
    pub(crate) fn new(
        response: RawResponse,
        round_trip: Duration,
        request_size: (u32, u32),
    ) -> Result<DepthResult, WaitError> {
        Self::checked(Held::Response(response), round_trip, request_size)
    }

    /// A stream's result: checked as an answer (final, or a preview at its
    /// scale) to a frame of the size its header implies. `round_trip` is
    /// the time since the frame's capture, as far as the subscriber knows it.
    pub(crate) fn from_sample(
        sample: RawDepthSample,
        round_trip: Duration,
    ) -> Result<DepthResult, WaitError> {
        let size = implied_frame_size(sample.user_header());
        Self::checked(Held::Sample(sample), round_trip, size)
    }

    /// A reply from another host to a `request_size` request, checked as a
    /// local response is.
    #[cfg_attr(not(feature = "zenoh"), allow(dead_code))]
    pub(crate) fn from_remote(
        reply: RemoteReply,
        round_trip: Duration,
        request_size: (u32, u32),
    ) -> Result<DepthResult, WaitError> {
        let held = Held::Remote {
            reply: Box::new(reply),
            stream: false,
        };
        Self::checked(held, round_trip, request_size)
    }

    /// A stream's result from another host, checked as a local sample is.
    #[cfg_attr(not(feature = "zenoh"), allow(dead_code))]
    pub(crate) fn from_remote_sample(
        reply: RemoteReply,
        round_trip: Duration,
    ) -> Result<DepthResult, WaitError> {
        let size = implied_frame_size(&reply.header);
        let held = Held::Remote {
            reply: Box::new(reply),
            stream: true,
        };
        Self::checked(held, round_trip, size)
    }

    fn checked(
        response: Held,
        round_trip: Duration,
        request_size: (u32, u32),
    ) -> Result<DepthResult, WaitError> {
        let header = *response.user_header();
        check_header(&header, request_size)?;
        let payload = response.payload();
        let bad = |what: String| Err(WaitError::ProtocolMismatch(what));
        let mut outputs = 0u8;
        for plane in Plane::ALL {
            if header.plane_offset(plane) != 0 {
                outputs |= plane.output().bits();
            }
        }
        let Some(outputs) = Outputs::from_bits(outputs) else {
            return bad("an ok response without planes".into());
        };
        let layout = response_layout(header.width, header.height, outputs)
            .map_err(|e| WaitError::ProtocolMismatch(e.to_string()))?;
        for plane in Plane::ALL {
            let (offset, expected) = (header.plane_offset(plane), layout.offset(plane));
            if offset as usize != expected.unwrap_or(0) {
                let expected = expected.unwrap_or(0);
                return bad(format!("plane offset {offset}, expected {expected}"));
            }
        }
        if payload.len() < layout.total_len || !(payload.as_ptr() as usize).is_multiple_of(4) {
            return bad(format!(
                "payload of {} bytes for {}x{}",
                payload.len(),
                header.width,
                header.height
            ));
        }
        Ok(DepthResult {
            response,
            header,
            round_trip,
            trace: None,
        })
    }

    /// Makes dropping this result record its `read` slice.
    pub(crate) fn set_trace(&mut self, t: ResultTrace) {
        self.trace = Some(t);
    }

    /// The response header (status, size, model, backend, per-stage timings).
    pub fn header(&self) -> &ResponseHeader {
        &self.header
    }

    /// The daemon-side timings, nanoseconds.
    pub fn timings(&self) -> &Timings {
        &self.header.timings
    }

    /// Time from submitting to receiving, as the client saw it.
    pub fn round_trip(&self) -> Duration {
        self.round_trip
    }

    /// Plane width.
    pub fn width(&self) -> usize {
        self.header.width as usize
    }

    /// Plane height.
    pub fn height(&self) -> usize {
        self.header.height as usize
    }

    /// Whether this is an early coarse answer (`preview` status); a final
    /// one follows on the same request.
    pub fn is_preview(&self) -> bool {
        self.header.status == Status::Preview as u32
    }

    /// The factor the planes are downscaled by relative to the request: 1 for
    /// the final answer, 2 or 4 for a preview (whose disparities are in its
    /// own pixels: multiply by `scale` for full-resolution pixels).
    pub fn scale(&self) -> u32 {
        self.header.scale
    }

    /// For a stream's result: its sequence number, capture and publish
    /// times and the stream's drops so far (`None` for a response).
    pub fn stream_stamp(&self) -> Option<StreamStamp> {
        if self.response.is_stream() {
            StreamStamp::read(self.response.payload())
        } else {
            None
        }
    }

    /// The number of work units the daemon ran this pass as.
    pub fn units(&self) -> u32 {
        self.header.units
    }

    /// The daemon planner's predicted peak working memory of this pass, bytes.
    pub fn memory_bytes(&self) -> u64 {
        self.header.memory_bytes
    }

    /// The engine that computed these planes: the S²M² network or the
    /// classical engine (`None` from a protocol-3 daemon, which does not say).
    pub fn engine(&self) -> Option<Engine> {
        self.header.engine().ok().flatten()
    }

    /// Whether the daemon rectified the pair with the request's rig before
    /// matching ([`SubmitOptions::rig`](crate::SubmitOptions::rig)): then
    /// every plane is in the rectified left image.
    pub fn is_rectified(&self) -> bool {
        self.header.is_rectified()
    }

    /// Whether the classical engine answered in place of the network because
    /// the network could not meet the deadline ([`SubmitOptions::fallback`](crate::SubmitOptions::fallback)).
    pub fn is_fallback(&self) -> bool {
        self.header.is_fallback()
    }

    /// A plane as a slice into shared memory, `None` if it was not requested.
    pub fn plane(&self, plane: Plane) -> Option<&[f32]> {
        let offset = self.header.plane_offset(plane) as usize;
        if offset == 0 {
            return None;
        }
        let len = self.width() * self.height() * 4;
        // Checked in `new`: inside the payload and aligned.
        let bytes = self.response.payload().get(offset..offset + len)?;
        bytemuck::try_cast_slice(bytes).ok()
    }

    /// Disparity in pixels of this answer's planes (row-major, width·height):
    /// full-resolution pixels for the final answer, the preview's own for a
    /// preview.
    pub fn disparity(&self) -> Option<&[f32]> {
        self.plane(Plane::Disparity)
    }

    /// Confidence, 0..1.
    pub fn confidence(&self) -> Option<&[f32]> {
        self.plane(Plane::Confidence)
    }

    /// Occlusion, 0..1 (≈1 visible).
    pub fn occlusion(&self) -> Option<&[f32]> {
        self.plane(Plane::Occlusion)
    }

    /// Depth, metres along the rectified left camera's axis, 0 = no depth
    /// (asked for with [`Outputs::DEPTH`] and a rig).
    pub fn depth(&self) -> Option<&[f32]> {
        self.plane(Plane::Depth)
    }

    /// A plane as a (height, width) ndarray view into shared memory.
    pub fn view(&self, plane: Plane) -> Option<ArrayView2<'_, f32>> {
        ArrayView2::from_shape((self.height(), self.width()), self.plane(plane)?).ok()
    }

    /// A 64-bit FNV-1a hash of every plane's bits, disparity first: equal
    /// for answers with bit-identical planes (a quick check that two answers
    /// to one input agree; not a cryptographic digest).
    pub fn fingerprint(&self) -> u64 {
        let mut h = 0xcbf2_9ce4_8422_2325u64;
        for plane in [self.disparity(), self.confidence(), self.occlusion()]
            .into_iter()
            .flatten()
        {
            for b in plane.iter().flat_map(|v| v.to_bits().to_le_bytes()) {
                h = (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3);
            }
        }
        h
    }

    /// Start address and length of the response payload (for checks that
    /// it lies in shared memory).
    pub fn payload_span(&self) -> (usize, usize) {
        let p = self.response.payload();
        (p.as_ptr() as usize, p.len())
    }
}

/// The frame size a stream result implies. A preview's planes are
/// ⌈size / scale⌉: any frame size that rounds to them passes the same
/// check, so the largest one stands in.
fn implied_frame_size(h: &ResponseHeader) -> (u32, u32) {
    let s = if h.status == Status::Preview as u32 {
        h.scale
    } else {
        1
    };
    (h.width.saturating_mul(s), h.height.saturating_mul(s))
}

/// The checks of [`DepthResult::new`] that need only the header: magic and
/// version (3 or 4: a protocol-3 daemon answers a version-4 request's
/// `bad-version` in version 3), a status with planes (other final statuses are errors), and the
/// plane size and `scale` against the request's `request_size`.
pub(crate) fn check_header(h: &ResponseHeader, request_size: (u32, u32)) -> Result<(), WaitError> {
    let bad = |what: String| Err(WaitError::ProtocolMismatch(what));
    if h.magic != PROTOCOL_MAGIC || !(MIN_PROTOCOL_VERSION..=PROTOCOL_VERSION).contains(&h.version)
    {
        return bad(format!("magic {:#x} version {}", h.magic, h.version));
    }
    let status = h
        .status()
        .map_err(|e| WaitError::ProtocolMismatch(e.to_string()))?;
    let reason = h.reason().ok().flatten();
    if status == Status::InvalidRequest && reason == Some(Reason::BudgetTooSmall) {
        return Err(WaitError::BudgetTooSmall {
            request_id: h.request_id,
            minimum_bytes: h.memory_bytes,
        });
    }
    if status != Status::Ok && status != Status::Preview {
        return Err(WaitError::Rejected {
            request_id: h.request_id,
            status,
            reason,
        });
    }
    let (rw, rh) = request_size;
    let expected = match (status, h.scale) {
        (Status::Ok, 1) => (rw, rh),
        (Status::Preview, s @ (2 | 4)) => (rw.div_ceil(s), rh.div_ceil(s)),
        (_, s) => return bad(format!("{status} response with scale {s}")),
    };
    if (h.width, h.height) != expected {
        return bad(format!(
            "{status} planes of {}x{} (scale {}) for a {rw}x{rh} request, expected {}x{}",
            h.width, h.height, h.scale, expected.0, expected.1
        ));
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn answer(status: Status, scale: u32, w: u32, h: u32) -> ResponseHeader {
        ResponseHeader {
            scale,
            width: w,
            height: h,
            ..ResponseHeader::new(3, status)
        }
    }

    #[test]
    fn final_answers_have_the_request_size_and_scale_1() {
        assert!(check_header(&answer(Status::Ok, 1, 640, 480), (640, 480)).is_ok());
        for (scale, w, h) in [(0, 640, 480), (2, 640, 480), (1, 320, 240), (1, 640, 479)] {
            let e = check_header(&answer(Status::Ok, scale, w, h), (640, 480)).unwrap_err();
            assert!(matches!(e, WaitError::ProtocolMismatch(_)), "{e}");
        }
    }

    #[test]
    fn previews_are_the_request_size_divided_by_the_scale_rounded_up() {
        assert!(check_header(&answer(Status::Preview, 4, 160, 120), (640, 480)).is_ok());
        assert!(check_header(&answer(Status::Preview, 2, 371, 250), (741, 500)).is_ok());
        assert!(check_header(&answer(Status::Preview, 4, 186, 125), (741, 500)).is_ok());
        for (scale, w, h) in [
            (4, 185, 125),
            (2, 186, 125),
            (1, 741, 500),
            (3, 247, 167),
            (0, 0, 0),
        ] {
            let e = check_header(&answer(Status::Preview, scale, w, h), (741, 500)).unwrap_err();
            assert!(
                matches!(e, WaitError::ProtocolMismatch(_)),
                "{scale} {w}x{h}: {e}"
            );
        }
    }

    #[test]
    fn rejections_are_errors_and_a_budget_too_small_carries_the_minimum() {
        let e =
            check_header(&ResponseHeader::budget_too_small(9, 3 << 29), (640, 480)).unwrap_err();
        match &e {
            WaitError::BudgetTooSmall {
                request_id: 9,
                minimum_bytes,
            } => assert_eq!(*minimum_bytes, 3 << 29),
            other => panic!("{other:?}"),
        }
        let text = e.to_string();
        assert!(
            text.contains("1.50 GiB") && text.contains("1610612736 bytes"),
            "{text}"
        );

        let e =
            check_header(&ResponseHeader::rejected(4, Reason::BadOptions), (64, 48)).unwrap_err();
        assert!(
            matches!(
                e,
                WaitError::Rejected {
                    request_id: 4,
                    status: Status::InvalidRequest,
                    reason: Some(Reason::BadOptions)
                }
            ),
            "{e:?}"
        );
        let overloaded = ResponseHeader::new(5, Status::Overloaded);
        assert!(matches!(
            check_header(&overloaded, (64, 48)),
            Err(WaitError::Rejected {
                status: Status::Overloaded,
                ..
            })
        ));
        let mut old = answer(Status::Ok, 1, 64, 48);
        old.version = 2;
        assert!(matches!(
            check_header(&old, (64, 48)),
            Err(WaitError::ProtocolMismatch(_))
        ));
    }
}
