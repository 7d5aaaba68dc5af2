/*
 * s2m2.h - the s2m2 wire contract for C and C++ producers and consumers.
 *
 * Written by hand from the Rust definitions in schemas/src (header.rs,
 * codes.rs, stream.rs, remote.rs, lib.rs); schemas/README.md explains every
 * field. tests/tests/c_header.rs compiles a program against this file and
 * checks every sizeof, offsetof, field type and constant against the Rust
 * side, so the two cannot drift apart unnoticed. (A generator such as
 * cbindgen would be one more build dependency for five plain structs.)
 *
 * All integers are in the host's native byte order (the Zenoh bridge's
 * messages: little-endian). Times are CLOCK_MONOTONIC nanoseconds.
 *
 * Services, under the daemon's base (default S2M2_DEFAULT_SERVICE_BASE) and
 * iceoryx2 prefix (default S2M2_DEFAULT_IPC_PREFIX, config.global.prefix):
 *   {base}/depth                   request-response: [u8] payloads (alignment
 *                                  S2M2_PAYLOAD_ALIGNMENT) with user headers
 *                                  S2m2RequestHeader / S2m2ResponseHeader
 *   {base}/depth/request-event     event: notify after sending a request
 *   {base}/depth/response-event    event: the daemon wakes the listener named
 *                                  like the client port that sent the request
 *   {base}/status                  publish-subscribe: a JSON status report
 *   {base}/trace                   publish-subscribe: JSON trace batches
 *   {base}/stream/{name}/frames    publish-subscribe: S2m2RequestHeader + pair
 *   {base}/stream/{name}/depth     publish-subscribe: S2m2ResponseHeader +
 *   {base}/stream/{name}/preview     payload starting with S2m2StreamStamp
 *   {base}/stream/{name}/depth-event  event
 * Zenoh keys: {base}/remote/infer, {base}/remote/stream/{name}/depth and
 * .../preview, each message starting with an S2m2RemoteEnvelope.
 */
#ifndef S2M2_H
#define S2M2_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* ---- Protocol ---------------------------------------------------------- */

/* The bytes "S2M2" read as a little-endian uint32_t: first field of both headers. */
#define S2M2_PROTOCOL_MAGIC 0x324D3253u
/* Second field of both headers. */
#define S2M2_PROTOCOL_VERSION 5u
/* The oldest request version the daemon still accepts (read in its own layout). */
#define S2M2_MIN_PROTOCOL_VERSION 3u

/* iceoryx2 type names of the user headers (set them in the type details). */
#define S2M2_REQUEST_HEADER_TYPE_NAME "S2m2RequestHeader"
#define S2M2_RESPONSE_HEADER_TYPE_NAME "S2m2ResponseHeader"
#define S2M2_TIMINGS_TYPE_NAME "S2m2Timings"

#define S2M2_DEFAULT_SERVICE_BASE "s2m2"
#define S2M2_DEFAULT_IPC_PREFIX "iox2_"

/* ---- Sizes ------------------------------------------------------------- */

#define S2M2_REQUEST_HEADER_SIZE 80
#define S2M2_RESPONSE_HEADER_SIZE 256
#define S2M2_TIMINGS_SIZE 104
/* Alignment of both headers. */
#define S2M2_HEADER_ALIGN 8
/* Bytes of S2m2ResponseHeader.device. */
#define S2M2_DEVICE_FIELD_SIZE 64
/* Slots of S2m2Timings.stages_ns. */
#define S2M2_STAGE_COUNT 8
/* Alignment of the payload start, both directions. */
#define S2M2_PAYLOAD_ALIGNMENT 64
/* Bytes reserved at the start of a response payload; the first plane's offset. */
#define S2M2_PLANES_START 64
/* Every plane offset is a multiple of this. */
#define S2M2_PLANE_ALIGN 64

/* ---- Request option values --------------------------------------------- */

/* refinement_iterations: the daemon's default; explicit values are 0..3. */
#define S2M2_ITERATIONS_SERVER_DEFAULT 255
#define S2M2_MAX_REFINEMENT_ITERATIONS 3
/* tiling: the planner decides; explicit values are 1..64 strips. */
#define S2M2_TILING_AUTO 0
#define S2M2_MAX_TILING_STRIPS 64
/* engine: the daemon's default engine. */
#define S2M2_ENGINE_DAEMON_DEFAULT 0
/* max_disparity: the default maximum. */
#define S2M2_MAX_DISPARITY_DEFAULT 0
/* Largest max_disparity - min_disparity. */
#define S2M2_MAX_DISPARITY_SPAN 4096
/* preview_scale: the default scale, S2M2_PREVIEW_SCALE_DEFAULT; else 2 or 4. */
#define S2M2_PREVIEW_SCALE_AUTO 0
#define S2M2_PREVIEW_SCALE_DEFAULT 4
/* memory_budget_mib: the daemon's budget. */
#define S2M2_MEMORY_BUDGET_DAEMON 0

/* outputs: a non-empty set of these bits. */
#define S2M2_OUTPUT_DISPARITY 1
#define S2M2_OUTPUT_CONFIDENCE 2
#define S2M2_OUTPUT_OCCLUSION 4
/* Version 5: depth in metres, for a request that names a rig. */
#define S2M2_OUTPUT_DEPTH 8
/* The planes every engine computes (not depth). */
#define S2M2_OUTPUTS_ALL 7
/* Every bit version 5 knows. */
#define S2M2_OUTPUTS_KNOWN 15

/* ---- Codes (carried as plain integers; 0 is never a valid code) -------- */

/* S2m2RequestHeader.pixel_format */
enum S2m2PixelFormat {
    S2M2_PIXEL_FORMAT_RGB8 = 1,  /* R, G, B bytes */
    S2M2_PIXEL_FORMAT_GRAY8 = 2, /* one luminance byte */
    S2M2_PIXEL_FORMAT_BGR8 = 3   /* B, G, R bytes */
};

/* S2m2ResponseHeader.status */
enum S2m2Status {
    S2M2_STATUS_OK = 1,
    S2M2_STATUS_PREVIEW = 2, /* a final response follows */
    S2M2_STATUS_INVALID_REQUEST = 3, /* see reason */
    S2M2_STATUS_OVERLOADED = 4,
    S2M2_STATUS_EXPIRED = 5,
    S2M2_STATUS_ENGINE_ERROR = 6,
    S2M2_STATUS_SHUTTING_DOWN = 7,
    S2M2_STATUS_DROPPED = 8
};

/* S2m2ResponseHeader.reason, for S2M2_STATUS_INVALID_REQUEST (else 0). */
enum S2m2Reason {
    S2M2_REASON_BAD_MAGIC = 1,
    S2M2_REASON_BAD_VERSION = 2,
    S2M2_REASON_ZERO_SIZE = 3,
    S2M2_REASON_UNKNOWN_PIXEL_FORMAT = 4,
    S2M2_REASON_FRAME_TOO_LARGE = 5,
    S2M2_REASON_STRIDE_TOO_SMALL = 6,
    S2M2_REASON_OFFSET_OUT_OF_RANGE = 7,
    S2M2_REASON_PAYLOAD_TOO_SHORT = 8,
    S2M2_REASON_IMAGES_OVERLAP = 9,
    S2M2_REASON_BAD_OPTIONS = 10,
    S2M2_REASON_BUDGET_TOO_SMALL = 11, /* memory_bytes: the minimum budget */
    S2M2_REASON_BUDGET_ABOVE_LIMIT = 12,
    S2M2_REASON_UNKNOWN_ENGINE = 13,
    S2M2_REASON_ENGINE_UNAVAILABLE = 14,
    S2M2_REASON_BAD_DISPARITY_RANGE = 15,
    S2M2_REASON_DEPTH_WITHOUT_RIG = 16,
    S2M2_REASON_UNKNOWN_RIG = 17,
    S2M2_REASON_RIG_SIZE_MISMATCH = 18
};

/* The engine byte of both headers (request: 0 = daemon's default; response: 0 = none ran). */
enum S2m2Engine {
    S2M2_ENGINE_S2M2 = 1,     /* the network */
    S2M2_ENGINE_CLASSICAL = 2 /* census + semi-global matching, CPU */
};

/* S2m2ResponseHeader.backend (0 = no engine ran). */
enum S2m2Backend {
    S2M2_BACKEND_CPU = 1,
    S2M2_BACKEND_WGPU = 2
};

/* Index into S2m2Timings.stages_ns. */
enum S2m2Stage {
    S2M2_STAGE_FEATURES = 0,
    S2M2_STAGE_PYRAMID = 1,
    S2M2_STAGE_TRANSFORMER = 2,
    S2M2_STAGE_GLOBAL_MATCHING = 3,
    S2M2_STAGE_GLOBAL_REFINEMENT = 4,
    S2M2_STAGE_LOCAL_REFINEMENT = 5,
    S2M2_STAGE_UPSAMPLING = 6,
    S2M2_STAGE_SPARE = 7 /* 0 in this version */
};

/* S2m2RemoteEnvelope.encoding: how planes travel across hosts. */
enum S2m2PlaneEncoding {
    S2M2_PLANE_ENCODING_F32 = 0,
    S2M2_PLANE_ENCODING_F16 = 1
};

/* ---- Headers ----------------------------------------------------------- */

/* The user header of every request. 80 bytes, alignment 8, no padding. */
typedef struct S2m2RequestHeader {
    uint32_t magic;                    /* S2M2_PROTOCOL_MAGIC */
    uint32_t version;                  /* S2M2_PROTOCOL_VERSION */
    uint64_t request_id;               /* echoed in every response */
    uint64_t capture_timestamp_ns;     /* 0 = unknown */
    uint64_t deadline_ns;              /* absolute; 0 = none */
    uint32_t width;                    /* pixels, both images */
    uint32_t height;
    uint32_t row_stride;               /* bytes, both images */
    uint16_t pixel_format;             /* enum S2m2PixelFormat (a uint32_t below version 5) */
    uint16_t rig;                      /* 0 = none, or a [[rig]] id of the daemon (version 5) */
    uint64_t left_offset;              /* first row's byte offset in the payload */
    uint64_t right_offset;
    uint8_t tiling;                    /* S2M2_TILING_AUTO or 1..64 */
    uint8_t fallback;                  /* 1 = classical answer instead of expired */
    int16_t min_disparity;             /* classical engine; default 0 */
    uint8_t outputs;                   /* a non-empty subset of S2M2_OUTPUTS_KNOWN */
    uint8_t preview;                   /* 1 = early coarse response too */
    uint8_t allow_negative_disparity;  /* 0 or 1 */
    uint8_t refinement_iterations;     /* 0..3 or S2M2_ITERATIONS_SERVER_DEFAULT */
    uint32_t memory_budget_mib;        /* S2M2_MEMORY_BUDGET_DAEMON or MiB */
    uint8_t preview_scale;             /* S2M2_PREVIEW_SCALE_AUTO, 2 or 4 */
    uint8_t engine;                    /* S2M2_ENGINE_DAEMON_DEFAULT or enum S2m2Engine */
    int16_t max_disparity;             /* exclusive; S2M2_MAX_DISPARITY_DEFAULT */
} S2m2RequestHeader;

/* Nanosecond timings of one response; 0 = not measured. 104 bytes. */
typedef struct S2m2Timings {
    uint64_t queue_wait_ns;
    uint64_t upload_ns;
    uint64_t stages_ns[S2M2_STAGE_COUNT]; /* indexed by enum S2m2Stage */
    uint64_t depth_offset;             /* not a time: the depth plane's offset, 0 = absent (v5) */
    uint64_t download_ns;
    uint64_t total_ns;
} S2m2Timings;

/* The user header of every response. 256 bytes, alignment 8, no padding. */
typedef struct S2m2ResponseHeader {
    uint32_t magic;                    /* S2M2_PROTOCOL_MAGIC */
    uint32_t version;                  /* the request's version, 3, 4 or 5 */
    uint64_t request_id;
    uint32_t status;                   /* enum S2m2Status */
    uint32_t reason;                   /* enum S2m2Reason, or 0 */
    uint32_t width;                    /* of every plane; 0 = no planes */
    uint32_t height;
    uint64_t disparity_offset;         /* in the payload; 0 = absent */
    uint64_t confidence_offset;
    uint64_t occlusion_offset;
    uint32_t model_channels;           /* 0 if no network ran */
    uint32_t model_blocks;
    uint32_t backend;                  /* enum S2m2Backend, or 0 */
    uint32_t scale;                    /* 1 final, 2 or 4 preview, 0 no planes */
    S2m2Timings timings;
    uint8_t device[S2M2_DEVICE_FIELD_SIZE]; /* UTF-8, NUL-padded */
    uint64_t memory_bytes;             /* predicted peak, or the minimum budget */
    uint32_t units;                    /* work units of the pass */
    uint8_t engine;                    /* enum S2m2Engine, or 0 */
    uint8_t fallback;                  /* 1 = classical in place of the network */
    uint8_t rectified;                 /* 1 = the daemon rectified the pair (version 5) */
    uint8_t reserved1;                 /* 0 */
} S2m2ResponseHeader;

/* ---- Camera streams ---------------------------------------------------- */

/* The bytes "STRM" as a little-endian uint32_t. */
#define S2M2_STREAM_STAMP_MAGIC 0x4D525453u
#define S2M2_STREAM_STAMP_VERSION 1u
#define S2M2_STREAM_STAMP_SIZE 64
/* Longest stream name: 1 to 64 of A-Z a-z 0-9 _ - . */
#define S2M2_MAX_STREAM_NAME 64

/* The first 64 bytes of a stream's depth or preview payload. */
typedef struct S2m2StreamStamp {
    uint32_t magic;                    /* S2M2_STREAM_STAMP_MAGIC */
    uint32_t version;                  /* S2M2_STREAM_STAMP_VERSION */
    uint64_t sequence;                 /* the frame's request_id */
    uint64_t capture_ns;               /* the frame's capture_timestamp_ns */
    uint64_t published_ns;
    uint64_t dropped_total;            /* frames of the stream dropped so far */
    uint64_t reserved[3];              /* 0 */
} S2m2StreamStamp;

/* ---- Across hosts (Zenoh) ---------------------------------------------- */

/* The bytes "S2RZ" as a little-endian uint32_t. */
#define S2M2_REMOTE_MAGIC 0x5A523253u
#define S2M2_REMOTE_VERSION 1u
#define S2M2_REMOTE_ENVELOPE_SIZE 16

/* The 16 bytes before every remote message (then a header, then the body). */
typedef struct S2m2RemoteEnvelope {
    uint32_t magic;                    /* S2M2_REMOTE_MAGIC */
    uint32_t version;                  /* S2M2_REMOTE_VERSION */
    uint32_t encoding;                 /* enum S2m2PlaneEncoding */
    uint32_t reserved;                 /* 0 */
} S2m2RemoteEnvelope;

/* Compile-time size checks where the language has them (C11, C++11). */
#if defined(__cplusplus) && __cplusplus >= 201103L
#define S2M2_STATIC_ASSERT(cond, msg) static_assert(cond, msg)
#elif defined(__STDC_VERSION__) && __STDC_VERSION__ >= 201112L
#define S2M2_STATIC_ASSERT(cond, msg) _Static_assert(cond, msg)
#endif
#ifdef S2M2_STATIC_ASSERT
S2M2_STATIC_ASSERT(sizeof(S2m2RequestHeader) == S2M2_REQUEST_HEADER_SIZE, "S2m2RequestHeader size");
S2M2_STATIC_ASSERT(sizeof(S2m2ResponseHeader) == S2M2_RESPONSE_HEADER_SIZE, "S2m2ResponseHeader size");
S2M2_STATIC_ASSERT(sizeof(S2m2Timings) == S2M2_TIMINGS_SIZE, "S2m2Timings size");
S2M2_STATIC_ASSERT(sizeof(S2m2StreamStamp) == S2M2_STREAM_STAMP_SIZE, "S2m2StreamStamp size");
S2M2_STATIC_ASSERT(sizeof(S2m2RemoteEnvelope) == S2M2_REMOTE_ENVELOPE_SIZE, "S2m2RemoteEnvelope size");
#undef S2M2_STATIC_ASSERT
#endif

#ifdef __cplusplus
} /* extern "C" */
#endif

#endif /* S2M2_H */
