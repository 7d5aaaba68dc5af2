//! The wire format across hosts (`s2m2_schemas::remote`), as the bridge and
//! a remote client receive it off the network: the first byte picks the
//! decoder (even: a query for the bridge, odd: a reply or stream sample for
//! a client), the rest is the message. Whatever it holds, decoding returns
//! an error or parts that encode back to the same message, and a reply's
//! decoder allocates at most a few times what arrived (a forged header must
//! not size an allocation).
#![no_main]

use libfuzzer_sys::fuzz_target;
use s2m2_fuzz::Budget;
use s2m2_schemas::{decode_reply, decode_request, encode_reply, encode_request};

/// The f16 path rebuilds float32 planes (2× the body) through two plane
/// buffers (3× more); 64 KiB for the header and padding.
const BUDGET: Budget = Budget {
    per_byte: 6,
    fixed: 1 << 16,
};

fuzz_target!(|data: &[u8]| {
    let Some((&which, message)) = data.split_first() else {
        return;
    };
    if which % 2 == 0 {
        let Ok((encoding, header, payload)) = BUDGET.check(message.len(), || decode_request(message))
        else {
            return;
        };
        assert_eq!(encode_request(encoding, &header, payload), message);
    } else {
        let Ok(reply) = BUDGET.check(message.len(), || decode_reply(message)) else {
            return;
        };
        // Encoding what was decoded and decoding it again is stable.
        let again = encode_reply(reply.encoding, &reply.header, reply.payload());
        let twice = decode_reply(&again).expect("a re-encoded reply decodes");
        assert_eq!(twice.header, reply.header);
        let planes = [
            reply.header.disparity_offset,
            reply.header.confidence_offset,
            reply.header.occlusion_offset,
        ];
        if planes.iter().any(|&o| o != 0) {
            let (a, b) = (twice.payload(), reply.payload());
            assert_eq!(a.len(), b.len());
            // NaN payload bits may change through f16; compare as numbers.
            for (x, y) in a.chunks_exact(4).zip(b.chunks_exact(4)) {
                let (x, y) = (
                    f32::from_le_bytes([x[0], x[1], x[2], x[3]]),
                    f32::from_le_bytes([y[0], y[1], y[2], y[3]]),
                );
                assert!(x == y || (x.is_nan() && y.is_nan()), "{x} != {y}");
            }
        }
    }
});
