//! Enumerated codes carried as plain `u32`/`u8` in the headers.
//!
//! Every enum is `#[repr(u32)]`, converts to its wire value with `as u32`, and
//! back with `TryFrom<u32>`, which answers [`UnknownCode`] for a value this
//! version does not know. Zero is never a valid enum value, so a zeroed field is
//! always recognisably "unset".

use core::fmt;
use core::ops::BitOr;

/// A wire value that is not one of the known codes of an enum.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("unknown {kind} code {value}")]
pub struct UnknownCode {
    /// Which enum was being decoded (`"pixel format"`, `"status"`, ...).
    pub kind: &'static str,
    /// The value found on the wire.
    pub value: u32,
}

/// Declares a `#[repr(u32)]` enum with its `TryFrom<u32>`, `ALL` and `name()`.
macro_rules! wire_enum {
    (
        $(#[$meta:meta])*
        $name:ident, $kind:literal {
            $( $(#[$vmeta:meta])* $variant:ident = $value:literal => $text:literal, )+
        }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        #[repr(u32)]
        pub enum $name {
            $( $(#[$vmeta])* $variant = $value, )+
        }

        impl $name {
            /// Every value, in wire order.
            pub const ALL: &'static [$name] = &[$($name::$variant),+];

            /// A short lower-case name, for logs and tables.
            pub const fn name(self) -> &'static str {
                match self {
                    $( $name::$variant => $text, )+
                }
            }
        }

        impl TryFrom<u32> for $name {
            type Error = UnknownCode;

            fn try_from(value: u32) -> Result<Self, UnknownCode> {
                match value {
                    $( $value => Ok($name::$variant), )+
                    _ => Err(UnknownCode { kind: $kind, value }),
                }
            }
        }

        impl From<$name> for u32 {
            fn from(v: $name) -> u32 {
                v as u32
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.name())
            }
        }
    };
}

wire_enum! {
    /// Pixel format of the left and right images (both use the same one).
    PixelFormat, "pixel format" {
        /// 8-bit R, G, B per pixel, in that byte order.
        Rgb8 = 1 => "rgb8",
        /// One 8-bit luminance byte per pixel (replicated to three channels by the daemon).
        Gray8 = 2 => "gray8",
        /// 8-bit B, G, R per pixel, in that byte order (OpenCV's default).
        Bgr8 = 3 => "bgr8",
    }
}

impl PixelFormat {
    /// Bytes one pixel occupies in a row.
    pub const fn bytes_per_pixel(self) -> u32 {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3,
            PixelFormat::Gray8 => 1,
        }
    }
}

wire_enum! {
    /// Outcome carried in [`ResponseHeader::status`](crate::ResponseHeader::status).
    Status, "status" {
        /// Final result; the requested planes are present.
        Ok = 1 => "ok",
        /// An early coarse result; planes present at the request's size divided
        /// by the response's `scale` (rounded up), a final response with another
        /// status follows on the same request.
        Preview = 2 => "preview",
        /// The request failed validation; `reason` says why. No planes.
        InvalidRequest = 3 => "invalid-request",
        /// The daemon refused the request because its queue or client limit was full. No planes.
        Overloaded = 4 => "overloaded",
        /// The deadline had passed before the work started. No planes.
        Expired = 5 => "expired",
        /// The engine failed while computing (for example out of device memory). No planes.
        EngineError = 6 => "engine-error",
        /// The daemon is stopping and did not compute the request. No planes.
        ShuttingDown = 7 => "shutting-down",
        /// Replaced by a newer request from the same client (queue policy
        /// "latest"); not computed. No planes.
        Dropped = 8 => "dropped",
    }
}

wire_enum! {
    /// Why a request was rejected with [`Status::InvalidRequest`]; the header
    /// field is 0 for every other status.
    Reason, "reason" {
        /// `magic` is not [`PROTOCOL_MAGIC`](crate::PROTOCOL_MAGIC).
        BadMagic = 1 => "bad-magic",
        /// `version` is not [`PROTOCOL_VERSION`](crate::PROTOCOL_VERSION).
        BadVersion = 2 => "bad-version",
        /// `width` or `height` is 0.
        ZeroSize = 3 => "zero-size",
        /// `pixel_format` is not a [`PixelFormat`] value.
        UnknownPixelFormat = 4 => "unknown-pixel-format",
        /// Width, height or payload length exceed the daemon's limits.
        FrameTooLarge = 5 => "frame-too-large",
        /// `row_stride` is smaller than `width` × bytes per pixel.
        StrideTooSmall = 6 => "stride-too-small",
        /// An image offset lies at or past the end of the payload.
        OffsetOutOfRange = 7 => "offset-out-of-range",
        /// An image starts inside the payload but its last row ends past it.
        PayloadTooShort = 8 => "payload-too-short",
        /// A pixel byte of the left image is also a pixel byte of the right one.
        ImagesOverlap = 9 => "images-overlap",
        /// An option field has a value outside its range (including
        /// `preview_scale` not 0, 2 or 4, and non-zero `reserved` bytes).
        BadOptions = 10 => "bad-options",
        /// The memory budget — the request's `memory_budget_mib` or the
        /// daemon's — is below the minimum the planner can reach for this
        /// frame; the response's `memory_bytes` names that minimum. Decided by
        /// the daemon's planner, not by [`validate_request`](crate::validate_request).
        BudgetTooSmall = 11 => "budget-too-small",
        /// `memory_budget_mib` asks for more than the daemon's `memory_budget`.
        BudgetAboveLimit = 12 => "budget-above-limit",
        /// `engine` is not 0 (the daemon's default) or an [`Engine`] value.
        UnknownEngine = 13 => "unknown-engine",
        /// `engine` names an engine this daemon does not serve: the S²M²
        /// network when it has no checkpoint.
        EngineUnavailable = 14 => "engine-unavailable",
        /// The classical engine's disparity range (`min_disparity`,
        /// `max_disparity`) is empty, wider than 4096, or does not fit the
        /// frame's width.
        BadDisparityRange = 15 => "bad-disparity-range",
        /// `outputs` asks for the depth plane (bit 8) but `rig` is 0: depth
        /// needs a calibration (version 5).
        DepthWithoutRig = 16 => "depth-without-rig",
        /// `rig` names no rig of the daemon's configuration. Decided by the
        /// daemon, not by [`validate_request`](crate::validate_request).
        UnknownRig = 17 => "unknown-rig",
        /// The frame's size is not the size the rig was calibrated for.
        /// Decided by the daemon.
        RigSizeMismatch = 18 => "rig-size-mismatch",
    }
}

wire_enum! {
    /// The engine that computes a request: asked for in the request's
    /// `engine` byte (0 there = the daemon's default), named in the
    /// response's `engine` byte (0 there = none ran).
    Engine, "engine" {
        /// The S²M² network (needs the daemon to have a checkpoint).
        S2m2 = 1 => "s2m2",
        /// The classical engine: census + semi-global matching on the CPU.
        Classical = 2 => "classical",
    }
}

wire_enum! {
    /// The compute backend that answered, in [`ResponseHeader::backend`](crate::ResponseHeader::backend)
    /// (0 there when no engine ran, as for a rejected request).
    BackendKind, "backend" {
        /// The CPU backend of `s2m2-core`.
        Cpu = 1 => "cpu",
        /// The wgpu (GPU) backend of `s2m2-core`.
        Wgpu = 2 => "wgpu",
    }
}

/// Number of per-stage timing slots in [`Timings::stages_ns`](crate::Timings::stages_ns).
pub const STAGE_COUNT: usize = 8;

/// The network stages timed in the response, in the order of
/// [`Timings::stages_ns`](crate::Timings::stages_ns). The value is the slot index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(usize)]
pub enum Stage {
    /// CNN stem (NETWORK.md §1).
    Features = 0,
    /// Feature pyramid (§3).
    Pyramid = 1,
    /// Multi-resolution transformer (§3).
    Transformer = 2,
    /// Global matching (§4).
    GlobalMatching = 3,
    /// Global refinement (§5).
    GlobalRefinement = 4,
    /// Local iterative refinement (§6).
    LocalRefinement = 5,
    /// Upsampling to full resolution (§7).
    Upsampling = 6,
    /// Reserved slot, 0 in this version.
    Spare = 7,
}

impl Stage {
    /// Every stage, in slot order.
    pub const ALL: [Stage; STAGE_COUNT] = [
        Stage::Features,
        Stage::Pyramid,
        Stage::Transformer,
        Stage::GlobalMatching,
        Stage::GlobalRefinement,
        Stage::LocalRefinement,
        Stage::Upsampling,
        Stage::Spare,
    ];

    /// The slot index in `stages_ns`.
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The stage's name in the paper's words, snake_case.
    pub const fn name(self) -> &'static str {
        match self {
            Stage::Features => "features",
            Stage::Pyramid => "pyramid",
            Stage::Transformer => "transformer",
            Stage::GlobalMatching => "global_matching",
            Stage::GlobalRefinement => "global_refinement",
            Stage::LocalRefinement => "local_refinement",
            Stage::Upsampling => "upsampling",
            Stage::Spare => "spare",
        }
    }
}

impl fmt::Display for Stage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The set of output planes a request asks for (the `outputs` byte of the
/// request header). Always non-empty and made of known bits only.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Outputs(u8);

impl Outputs {
    /// Bit 0: disparity plane.
    pub const DISPARITY: Outputs = Outputs(1);
    /// Bit 1: confidence plane.
    pub const CONFIDENCE: Outputs = Outputs(2);
    /// Bit 2: occlusion plane.
    pub const OCCLUSION: Outputs = Outputs(4);
    /// Bit 3: depth plane, metres (version 5; needs a rig).
    pub const DEPTH: Outputs = Outputs(8);
    /// The three planes every engine computes: disparity, confidence and
    /// occlusion (not depth, which needs a rig).
    pub const ALL: Outputs = Outputs(7);
    /// The bits this version knows.
    pub const KNOWN_BITS: u8 = 15;
    /// The bits versions 3 and 4 know (no depth).
    pub const KNOWN_BITS_V4: u8 = 7;

    /// The set for a wire byte; `None` when it is 0 or has an unknown bit set.
    pub const fn from_bits(bits: u8) -> Option<Outputs> {
        if bits == 0 || bits & !Self::KNOWN_BITS != 0 {
            None
        } else {
            Some(Outputs(bits))
        }
    }

    /// This set without the planes of `other`; `None` when nothing is left.
    pub const fn without(self, other: Outputs) -> Option<Outputs> {
        let bits = self.0 & !other.0;
        if bits == 0 { None } else { Some(Outputs(bits)) }
    }

    /// The wire byte.
    pub const fn bits(self) -> u8 {
        self.0
    }

    /// Whether every plane of `other` is in `self`.
    pub const fn contains(self, other: Outputs) -> bool {
        self.0 & other.0 == other.0
    }
}

impl BitOr for Outputs {
    type Output = Outputs;

    fn bitor(self, rhs: Outputs) -> Outputs {
        Outputs(self.0 | rhs.0)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn enums_round_trip_and_reject_unknown_values() {
        for &f in PixelFormat::ALL {
            assert_eq!(PixelFormat::try_from(f as u32), Ok(f));
        }
        for &s in Status::ALL {
            assert_eq!(Status::try_from(s as u32), Ok(s));
        }
        for &r in Reason::ALL {
            assert_eq!(Reason::try_from(u32::from(r)), Ok(r));
        }
        for &b in BackendKind::ALL {
            assert_eq!(BackendKind::try_from(b as u32), Ok(b));
        }
        for &e in Engine::ALL {
            assert_eq!(Engine::try_from(e as u32), Ok(e));
        }
        assert!(Engine::try_from(0).is_err());
        assert!(Engine::try_from(3).is_err());
        for bad in [0, 4, 99, u32::MAX] {
            let e = PixelFormat::try_from(bad).unwrap_err();
            assert_eq!(
                e,
                UnknownCode {
                    kind: "pixel format",
                    value: bad
                }
            );
            assert!(e.to_string().contains(&bad.to_string()));
        }
        assert!(Status::try_from(0).is_err());
        assert!(Status::try_from(9).is_err());
        assert!(Reason::try_from(0).is_err());
        assert!(Reason::try_from(19).is_err());
        assert!(BackendKind::try_from(0).is_err());
    }

    #[test]
    fn pinned_enum_values() {
        assert_eq!(PixelFormat::Rgb8 as u32, 1);
        assert_eq!(PixelFormat::Gray8 as u32, 2);
        assert_eq!(PixelFormat::Bgr8 as u32, 3);
        let statuses: Vec<u32> = Status::ALL.iter().map(|&s| s as u32).collect();
        assert_eq!(statuses, (1..=8).collect::<Vec<_>>());
        let reasons: Vec<u32> = Reason::ALL.iter().map(|&r| r as u32).collect();
        assert_eq!(reasons, (1..=18).collect::<Vec<_>>());
        assert_eq!(Reason::DepthWithoutRig.name(), "depth-without-rig");
        assert_eq!(Reason::UnknownRig.name(), "unknown-rig");
        assert_eq!(Reason::RigSizeMismatch.name(), "rig-size-mismatch");
        assert_eq!(Reason::UnknownEngine.name(), "unknown-engine");
        assert_eq!(Reason::EngineUnavailable.name(), "engine-unavailable");
        assert_eq!(Reason::BadDisparityRange.name(), "bad-disparity-range");
        assert_eq!((Engine::S2m2 as u32, Engine::Classical as u32), (1, 2));
        assert_eq!(
            (Engine::S2m2.name(), Engine::Classical.name()),
            ("s2m2", "classical")
        );
        assert_eq!(Reason::BudgetTooSmall.name(), "budget-too-small");
        assert_eq!(Reason::BudgetAboveLimit.name(), "budget-above-limit");
        assert_eq!(Stage::ALL.map(Stage::index), [0, 1, 2, 3, 4, 5, 6, 7]);
    }

    #[test]
    fn outputs_bits() {
        assert_eq!(Outputs::from_bits(0), None);
        assert_eq!(Outputs::from_bits(16), None);
        assert_eq!(Outputs::from_bits(8), Some(Outputs::DEPTH));
        assert_eq!(
            Outputs::from_bits(15).unwrap().without(Outputs::DEPTH),
            Some(Outputs::ALL)
        );
        assert_eq!(Outputs::DEPTH.without(Outputs::DEPTH), None);
        assert_eq!(Outputs::from_bits(0x81), None);
        assert_eq!(Outputs::from_bits(7), Some(Outputs::ALL));
        let dc = Outputs::DISPARITY | Outputs::CONFIDENCE;
        assert_eq!(dc.bits(), 3);
        assert!(dc.contains(Outputs::DISPARITY));
        assert!(!dc.contains(Outputs::OCCLUSION));
        assert!(Outputs::ALL.contains(dc));
    }
}
