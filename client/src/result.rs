//! A result read in place from the daemon's response.

use std::time::Duration;

use iceoryx2::prelude::ipc;
use iceoryx2::response::Response;
use ndarray::ArrayView2;
use s2m2_schemas::{
    Outputs, PROTOCOL_MAGIC, PROTOCOL_VERSION, Plane, ResponseHeader, Status, Timings,
    response_layout,
};

use crate::error::WaitError;

pub(crate) type RawResponse = Response<ipc::Service, [u8], ResponseHeader>;

/// A finished request: the header and the planes, borrowed from shared
/// memory. Dropping it hands the chunk back to the daemon.
#[derive(Debug)]
pub struct DepthResult {
    response: RawResponse,
    header: ResponseHeader,
    round_trip: Duration,
}

impl DepthResult {
    /// Checks the response header against its payload: every present plane
    /// must lie inside it, be 4-byte aligned, and hold width·height values.
    pub(crate) fn new(
        response: RawResponse,
        round_trip: Duration,
    ) -> Result<DepthResult, WaitError> {
        let header = *response.user_header();
        let bad = |what: String| Err(WaitError::ProtocolMismatch(what));
        if header.magic != PROTOCOL_MAGIC || header.version != PROTOCOL_VERSION {
            return bad(format!(
                "magic {:#x} version {}",
                header.magic, header.version
            ));
        }
        let status = header
            .status()
            .map_err(|e| WaitError::ProtocolMismatch(e.to_string()))?;
        if status != Status::Ok && status != Status::Preview {
            return Err(WaitError::Rejected {
                request_id: header.request_id,
                status,
                reason: header.reason().ok().flatten(),
            });
        }
        let payload = response.payload();
        let mut outputs = 0u8;
        for (plane, offset) in [
            (Plane::Disparity, header.disparity_offset),
            (Plane::Confidence, header.confidence_offset),
            (Plane::Occlusion, header.occlusion_offset),
        ] {
            if offset != 0 {
                outputs |= plane.output().bits();
            }
        }
        let Some(outputs) = Outputs::from_bits(outputs) else {
            return bad("an ok response without planes".into());
        };
        let layout = response_layout(header.width, header.height, outputs)
            .map_err(|e| WaitError::ProtocolMismatch(e.to_string()))?;
        let offsets = [
            header.disparity_offset,
            header.confidence_offset,
            header.occlusion_offset,
        ];
        for (offset, expected) in offsets.iter().zip([
            layout.disparity_offset,
            layout.confidence_offset,
            layout.occlusion_offset,
        ]) {
            if *offset as usize != expected {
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
        })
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

    /// A plane as a slice into shared memory, `None` if it was not requested.
    pub fn plane(&self, plane: Plane) -> Option<&[f32]> {
        let offset = match plane {
            Plane::Disparity => self.header.disparity_offset,
            Plane::Confidence => self.header.confidence_offset,
            Plane::Occlusion => self.header.occlusion_offset,
        } as usize;
        if offset == 0 {
            return None;
        }
        let len = self.width() * self.height() * 4;
        // Checked in `new`: inside the payload and aligned.
        let bytes = self.response.payload().get(offset..offset + len)?;
        bytemuck::try_cast_slice(bytes).ok()
    }

    /// Disparity in pixels (row-major, width·height).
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

    /// A plane as a (height, width) ndarray view into shared memory.
    pub fn view(&self, plane: Plane) -> Option<ArrayView2<'_, f32>> {
        ArrayView2::from_shape((self.height(), self.width()), self.plane(plane)?).ok()
    }

    /// Start address and length of the response payload (for checks that
    /// it lies in shared memory).
    pub fn payload_span(&self) -> (usize, usize) {
        let p = self.response.payload();
        (p.as_ptr() as usize, p.len())
    }
}
