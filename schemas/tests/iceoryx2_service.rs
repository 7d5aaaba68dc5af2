//! The headers work as iceoryx2 user headers: a request and its response go
//! through a real (process-local) request-response service created the way the
//! daemon will create it, with the pinned type names and the payload alignment.

#![allow(clippy::unwrap_used)]

use iceoryx2::prelude::*;
use s2m2_schemas::*;

#[test]
fn request_and_response_through_a_local_service() {
    let node = NodeBuilder::new().create::<local::Service>().unwrap();
    let name = format!("s2m2-schemas-test-{}", std::process::id());
    let name = request_service_name(&name);
    let service = node
        .service_builder(&name.as_str().try_into().unwrap())
        .request_response::<[u8], [u8]>()
        .request_user_header::<RequestHeader>()
        .response_user_header::<ResponseHeader>()
        .request_payload_alignment(Alignment::new(PAYLOAD_ALIGNMENT).unwrap())
        .response_payload_alignment(Alignment::new(PAYLOAD_ALIGNMENT).unwrap())
        .max_clients(1)
        .max_servers(1)
        .max_active_requests_per_client(1)
        .max_loaned_requests(1)
        .max_response_buffer_size(2)
        .max_borrowed_responses_per_pending_response(1)
        .create()
        .unwrap();

    let cfg = service.static_config();
    let req = cfg.request_message_type_details();
    assert_eq!(req.user_header.type_name().to_string(), "S2m2RequestHeader");
    assert_eq!(
        (req.user_header.size(), req.user_header.alignment()),
        (80, 8)
    );
    assert_eq!(req.payload.type_name().to_string(), "u8");
    assert_eq!(req.payload.alignment(), PAYLOAD_ALIGNMENT);
    let resp = cfg.response_message_type_details();
    assert_eq!(
        resp.user_header.type_name().to_string(),
        "S2m2ResponseHeader"
    );
    assert_eq!(
        (resp.user_header.size(), resp.user_header.alignment()),
        (256, 8)
    );

    // 4x2 gray images, side by side in one 8x2 frame.
    let (w, h) = (4u32, 2u32);
    let client = service
        .client_builder()
        .initial_max_slice_len(64)
        .create()
        .unwrap();
    let server = service
        .server_builder()
        .initial_max_slice_len(4096)
        .create()
        .unwrap();
    let mut request = client.loan_slice(16).unwrap();
    request.payload_mut().copy_from_slice(b"LLLLRRRRllllrrrr");
    *request.user_header_mut() = RequestHeader {
        request_id: 77,
        width: w,
        height: h,
        row_stride: 8,
        pixel_format: PixelFormat::Gray8 as u16,
        left_offset: 0,
        right_offset: 4,
        outputs: (Outputs::DISPARITY | Outputs::CONFIDENCE).bits(),
        ..RequestHeader::default()
    };
    let pending = request.send().unwrap();

    let active = server.receive().unwrap().unwrap();
    let payload = active.payload();
    assert_eq!(payload.as_ptr() as usize % PAYLOAD_ALIGNMENT, 0);
    let frame = validate_request(
        active.user_header(),
        payload.len(),
        &Limits::for_max_frame(64, 64),
    )
    .unwrap();
    assert_eq!(frame.row(payload, Eye::Left, 1), Some(&b"llll"[..]));
    assert_eq!(frame.row(payload, Eye::Right, 0), Some(&b"RRRR"[..]));

    let layout = response_layout(w, h, frame.options.outputs).unwrap();
    let mut response = active.loan_slice(layout.total_len).unwrap();
    let mut header = ResponseHeader::new(active.user_header().request_id, Status::Ok);
    layout.write_to(&mut header);
    header.backend = BackendKind::Cpu as u32;
    header.scale = 1;
    *response.user_header_mut() = header;
    let out = response.payload_mut();
    let disparity: &mut [f32] =
        bytemuck::cast_slice_mut(&mut out[layout.range(Plane::Disparity).unwrap()]);
    disparity
        .iter_mut()
        .enumerate()
        .for_each(|(i, d)| *d = i as f32 + 0.5);
    response.send().unwrap();
    drop(active);

    let answer = pending.receive().unwrap().unwrap();
    let h = answer.user_header();
    assert_eq!(
        (h.request_id, h.status(), h.reason()),
        (77, Ok(Status::Ok), Ok(None))
    );
    assert_eq!(h.occlusion_offset, 0);
    assert_eq!(h.scale, 1);
    let bytes = answer.payload();
    assert_eq!(bytes.as_ptr() as usize % PAYLOAD_ALIGNMENT, 0);
    let start = h.disparity_offset as usize;
    let plane: &[f32] = bytemuck::cast_slice(&bytes[start..start + (w * h.height * 4) as usize]);
    assert_eq!(plane, &[0.5, 1.5, 2.5, 3.5, 4.5, 5.5, 6.5, 7.5]);
}
