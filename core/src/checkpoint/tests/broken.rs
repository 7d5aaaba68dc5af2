//! Hand-made archives: one or more for every error, and the storage layouts
//! (dtypes, strides, shared storages) a loader must get right.

use std::collections::BTreeMap;
use std::path::Path;

use super::support::{Pkl, T, f32_bytes, golden, pth, safetensors, zip};
use crate::checkpoint::{
    CheckpointError, TensorMap, detect_config, load_tensors, load_tensors_from_bytes, validate,
};
use crate::tensor::HostTensor;

fn load(bytes: &[u8]) -> Result<TensorMap, CheckpointError> {
    load_tensors_from_bytes(bytes)
}

fn err(bytes: &[u8]) -> CheckpointError {
    match load(bytes) {
        Ok(t) => panic!("loaded {} tensors from a broken file", t.len()),
        Err(e) => e,
    }
}

/// A valid little archive: one 2×3 float32 tensor holding 0..6.
fn one_tensor() -> Vec<u8> {
    let pkl = Pkl::state_dict(&[T::f32("w", "0", &[2, 3])]);
    pth(
        "archive",
        &pkl,
        &[("0", f32_bytes(&[0., 1., 2., 3., 4., 5.]))],
    )
}

#[test]
fn a_hand_made_archive_loads() {
    let t = load(&one_tensor()).unwrap();
    assert_eq!(t.len(), 1);
    assert_eq!(
        t["w"],
        HostTensor {
            shape: vec![2, 3],
            data: vec![0., 1., 2., 3., 4., 5.]
        }
    );
}

#[test]
fn missing_file_is_io_error_naming_the_path() {
    let path = Path::new("/nonexistent/dir/CH128NTR1.pth");
    let e = load_tensors(path, &mut |_| {}).unwrap_err();
    assert!(
        matches!(&e, CheckpointError::Io { path: p, .. } if p == path),
        "{e}"
    );
    let msg = e.to_string();
    assert!(
        msg.starts_with("cannot read checkpoint /nonexistent/dir/CH128NTR1.pth: "),
        "{msg}"
    );
}

#[test]
fn random_bytes_are_not_a_checkpoint() {
    for bytes in [
        &b""[..],
        b"hello world, this is text",
        &[0x80, 0x02, b'}', b'.'],
        &[0xde, 0xad, 0xbe, 0xef, 0, 0, 0, 0],
    ] {
        let e = err(bytes);
        assert!(matches!(e, CheckpointError::NotACheckpoint { .. }), "{e}");
    }
    // A bare pickle gets a hint about the legacy format.
    assert!(
        err(&[0x80, 0x02, b'}', b'.'])
            .to_string()
            .contains("legacy")
    );
}

#[test]
fn empty_file_is_not_a_checkpoint() {
    let path = std::env::temp_dir().join(format!("s2m2-ckpt-empty-{}", std::process::id()));
    std::fs::write(&path, b"").unwrap();
    let e = load_tensors(&path, &mut |_| {}).unwrap_err();
    std::fs::remove_file(&path).unwrap();
    assert!(
        matches!(&e, CheckpointError::NotACheckpoint { reason } if reason.contains("empty")),
        "{e}"
    );
}

#[test]
fn zip_without_data_pkl_is_not_a_checkpoint() {
    let e = err(&zip(&[
        ("archive/readme.txt", b"hi"),
        ("data.pkl", b"not in a folder"),
    ]));
    assert!(
        matches!(&e, CheckpointError::NotACheckpoint { reason } if reason.contains("data.pkl")),
        "{e}"
    );
}

#[test]
fn two_data_pkl_folders_are_ambiguous() {
    let pkl = Pkl::state_dict(&[]);
    let e = err(&zip(&[("a/data.pkl", &pkl), ("b/data.pkl", &pkl)]));
    assert!(
        matches!(&e, CheckpointError::NotACheckpoint { reason } if reason.contains("a, b")),
        "{e}"
    );
}

#[test]
fn pickle_without_a_state_dict_is_not_a_checkpoint() {
    let cases = [
        // A bare OrderedDict of tensors (model.state_dict() saved directly).
        Pkl::new()
            .empty_ordered_dict()
            .op(b'(')
            .str("w")
            .tensor(&T::f32("w", "0", &[2, 3]))
            .op(b'u')
            .stop(),
        // {"model": {}}.
        Pkl::new().op(b'}').str("model").op(b'}').op(b's').stop(),
        // {"state_dict": [1]}.
        Pkl::new()
            .op(b'}')
            .str("state_dict")
            .op(b']')
            .int(1)
            .op(b'a')
            .op(b's')
            .stop(),
        // {"state_dict": {"w": 1.5}}.
        Pkl::new()
            .op(b'}')
            .str("state_dict")
            .op(b'}')
            .str("w")
            .op(b'G')
            .raw(&1.5f64.to_be_bytes())
            .op(b's')
            .op(b's')
            .stop(),
    ];
    for pkl in cases {
        let e = err(&pth("archive", &pkl, &[("0", f32_bytes(&[0.; 6]))]));
        assert!(matches!(e, CheckpointError::NotACheckpoint { .. }), "{e}");
    }
}

#[test]
fn empty_state_dict_loads_empty() {
    let t = load(&pth("x", &Pkl::state_dict(&[]), &[])).unwrap();
    assert!(t.is_empty());
}

#[test]
fn real_archive_cut_in_half_is_truncated() {
    let Some(path) = golden("tiny/weights.pth") else {
        return;
    };
    let bytes = std::fs::read(path).unwrap();
    for cut in [bytes.len() / 2, bytes.len() - 30, 100] {
        let e = err(&bytes[..cut]);
        assert!(
            matches!(e, CheckpointError::Truncated { .. }),
            "cut at {cut}: {e}"
        );
    }
}

#[test]
fn storage_shorter_than_numel_is_truncated() {
    let pkl = Pkl::state_dict(&[T::f32("w", "0", &[2, 3])]);
    let e = err(&pth("archive", &pkl, &[("0", f32_bytes(&[0.; 5]))]));
    assert!(
        matches!(&e, CheckpointError::Truncated { what } if what.contains("archive/data/0") && what.contains("20 bytes")),
        "{e}"
    );
}

#[test]
fn view_past_its_storage_is_truncated() {
    // 6 elements declared and present, but the view reaches element 6.
    let t = T {
        offset: 1,
        ..T::f32("w", "0", &[2, 3])
    };
    let e = err(&pth(
        "archive",
        &Pkl::state_dict(&[t]),
        &[("0", f32_bytes(&[0.; 6]))],
    ));
    assert!(
        matches!(&e, CheckpointError::Truncated { what } if what.contains("tensor w")),
        "{e}"
    );
}

#[test]
fn missing_storage_entry_is_reported() {
    let pkl = Pkl::state_dict(&[T::f32("w", "7", &[2])]);
    let e = err(&pth("archive", &pkl, &[("0", f32_bytes(&[0.; 2]))]));
    assert!(
        matches!(&e, CheckpointError::NotACheckpoint { reason } if reason.contains("archive/data/7")),
        "{e}"
    );
}

#[test]
fn malformed_pickles_report_the_offset() {
    let cases: [(Vec<u8>, usize, &str); 4] = [
        // PROTO 2, then an opcode outside the subset (0xff).
        (vec![0x80, 2, 0xff], 2, "opcode 0xff"),
        // PROTO 2, EMPTY_DICT, and no STOP.
        (vec![0x80, 2, b'}'], 3, "STOP"),
        // SETITEM on an empty stack.
        (vec![0x80, 2, b's'], 2, "underflow"),
        // BINUNICODE longer than the pickle.
        (vec![0x80, 2, b'X', 100, 0, 0, 0, b'a'], 2, "exceeds"),
    ];
    for (pkl, offset, needle) in cases {
        let e = err(&pth("archive", &pkl, &[]));
        match &e {
            CheckpointError::Pickle { offset: o, reason } => {
                assert_eq!(*o, offset, "{e}");
                assert!(reason.contains(needle), "{e}");
            }
            _ => panic!("{e}"),
        }
    }
}

#[test]
fn forbidden_globals_are_refused_before_anything_else() {
    for (module, name) in [
        ("os", "system"),
        ("builtins", "eval"),
        ("torch", "load"),
        ("torch._utils", "_rebuild_qtensor"),
    ] {
        let pkl = Pkl::new()
            .global(module, name)
            .str("touch /tmp/pwned")
            .op(0x85)
            .op(b'R')
            .stop();
        let e = err(&pth("archive", &pkl, &[]));
        assert!(
            matches!(&e, CheckpointError::ForbiddenGlobal { module: m, name: n } if m == module && n == name),
            "{e}"
        );
        assert!(e.to_string().contains(&format!("{module}.{name}")), "{e}");
    }
}

#[test]
fn long_storage_is_an_unsupported_dtype() {
    let t = T {
        class: "LongStorage",
        ..T::f32("num_batches_tracked", "0", &[])
    };
    let e = err(&pth(
        "archive",
        &Pkl::state_dict(&[t]),
        &[("0", 7i64.to_le_bytes().to_vec())],
    ));
    assert!(
        matches!(&e, CheckpointError::UnsupportedDtype { key, dtype } if key == "num_batches_tracked" && dtype.contains("int64")),
        "{e}"
    );
}

#[test]
fn safetensors_int32_is_an_unsupported_dtype() {
    let bytes = safetensors(&[
        ("a", "F32", &[1], &f32_bytes(&[1.])),
        ("idx", "I32", &[2], &[1, 0, 0, 0, 2, 0, 0, 0]),
    ]);
    let e = err(&bytes);
    assert!(
        matches!(&e, CheckpointError::UnsupportedDtype { key, dtype } if key == "idx" && dtype == "I32"),
        "{e}"
    );
}

#[test]
fn half_bfloat16_and_double_storages_convert_to_f32() {
    let half = [0x3c00u16, 0xc000, 0x7bff, 0x0001, 0x3555, 0xfc00];
    let bf16 = [0x3f80u16, 0xc040, 0x4049, 0x0000];
    let double = [0.1f64, -1e-300, 3.0, 1e300];
    let ts = [
        T {
            class: "HalfStorage",
            ..T::f32("h", "0", &[6])
        },
        T {
            class: "BFloat16Storage",
            ..T::f32("b", "1", &[2, 2])
        },
        T {
            class: "DoubleStorage",
            ..T::f32("d", "2", &[4])
        },
    ];
    let storages = [
        ("0", half.iter().flat_map(|v| v.to_le_bytes()).collect()),
        ("1", bf16.iter().flat_map(|v| v.to_le_bytes()).collect()),
        ("2", double.iter().flat_map(|v| v.to_le_bytes()).collect()),
    ];
    let t = load(&pth("archive", &Pkl::state_dict(&ts), &storages)).unwrap();
    assert_eq!(
        t["h"].data,
        [
            1.0,
            -2.0,
            65504.0,
            2f32.powi(-24),
            0.333_251_95,
            f32::NEG_INFINITY
        ]
    );
    assert_eq!(t["b"].data, [1.0, -3.0, 3.140625, 0.0]);
    assert_eq!(t["b"].shape, [2, 2]);
    assert_eq!(t["d"].data, [0.1f32, -0.0, 3.0, f32::INFINITY]);

    // The same through safetensors.
    let st = safetensors(&[
        ("h", "F16", &[6], &storages[0].1),
        ("b", "BF16", &[2, 2], &storages[1].1),
        ("d", "F64", &[4], &storages[2].1),
    ]);
    assert_eq!(load(&st).unwrap(), t);
}

#[test]
fn strided_views_and_shared_storages() {
    // One 12-element storage "s" behind three tensors, plus a separate one.
    let ts = [
        // The transpose of the 3×4 matrix at the start.
        T {
            name: "t",
            key: "s",
            numel: 12,
            offset: 0,
            size: vec![4, 3],
            stride: vec![1, 4],
            ..T::f32("", "", &[])
        },
        // Elements 6..10 as a 2×2 block, contiguous from offset 6.
        T {
            name: "o",
            key: "s",
            numel: 12,
            offset: 6,
            size: vec![2, 2],
            stride: vec![2, 1],
            ..T::f32("", "", &[])
        },
        // Every third element from offset 2, with a size-1 axis carrying a junk stride.
        T {
            name: "e",
            key: "s",
            numel: 12,
            offset: 2,
            size: vec![1, 4],
            stride: vec![99, 3],
            ..T::f32("", "", &[])
        },
        // A 0-d tensor and an empty one.
        T {
            name: "scalar",
            key: "s",
            numel: 12,
            offset: 11,
            size: vec![],
            stride: vec![],
            ..T::f32("", "", &[])
        },
        T {
            name: "empty",
            key: "s",
            numel: 12,
            offset: 0,
            size: vec![0, 5],
            stride: vec![5, 1],
            ..T::f32("", "", &[])
        },
        T::f32("own", "x", &[2]),
    ];
    let s: Vec<f32> = (0..12).map(|v| v as f32).collect();
    let t = load(&pth(
        "archive",
        &Pkl::state_dict(&ts),
        &[("s", f32_bytes(&s)), ("x", f32_bytes(&[7., 8.]))],
    ))
    .unwrap();
    let want = BTreeMap::from([
        (
            "t",
            (
                vec![4, 3],
                vec![0., 4., 8., 1., 5., 9., 2., 6., 10., 3., 7., 11.],
            ),
        ),
        ("o", (vec![2, 2], vec![6., 7., 8., 9.])),
        ("e", (vec![1, 4], vec![2., 5., 8., 11.])),
        ("scalar", (vec![], vec![11.])),
        ("empty", (vec![0, 5], vec![])),
        ("own", (vec![2], vec![7., 8.])),
    ]);
    assert_eq!(t.len(), want.len());
    for (name, (shape, data)) in want {
        assert_eq!(t[name], HostTensor { shape, data }, "{name}");
    }
}

#[test]
fn overlapping_views_cannot_blow_up_memory() {
    // A 1-element storage broadcast to 2^30 elements by stride 0.
    let t = T {
        numel: 1,
        size: vec![1 << 15, 1 << 15],
        stride: vec![0, 0],
        ..T::f32("w", "0", &[])
    };
    let e = err(&pth(
        "archive",
        &Pkl::state_dict(&[t]),
        &[("0", f32_bytes(&[1.]))],
    ));
    assert!(
        matches!(&e, CheckpointError::NotACheckpoint { reason } if reason.contains("overlapping")),
        "{e}"
    );
}

#[test]
fn rebuild_parameter_and_protocol4_opcodes_are_understood() {
    // {"state_dict": OrderedDict(p=_rebuild_parameter(tensor, True, OrderedDict()))}
    // written with FRAME, MEMOIZE, SHORT_BINUNICODE and NEWTRUE.
    let pkl = Pkl::new()
        .raw(&[0x95, 0, 0, 0, 0, 0, 0, 0, 0])
        .op(b'}')
        .op(0x94)
        .raw(b"\x8c\x0astate_dict")
        .empty_ordered_dict()
        .op(b'(')
        .str("p")
        .global("torch._utils", "_rebuild_parameter")
        .op(b'(')
        .tensor(&T::f32("", "0", &[3]))
        .op(0x88)
        .empty_ordered_dict()
        .op(b't')
        .op(b'R')
        .op(b'u')
        .op(b's')
        .stop();
    let t = load(&pth("archive", &pkl, &[("0", f32_bytes(&[1., 2., 3.]))])).unwrap();
    assert_eq!(
        t["p"],
        HostTensor {
            shape: vec![3],
            data: vec![1., 2., 3.]
        }
    );
}

#[test]
fn compressed_entries_are_refused_clearly() {
    let mut bytes = one_tensor();
    // Rewrite the method field (0 = stored) of every local and central header to 8 (deflate).
    let mut patched = 0;
    for at in 0..bytes.len() - 4 {
        let field = match &bytes[at..at + 4] {
            b"PK\x03\x04" => at + 8,
            b"PK\x01\x02" => at + 10,
            _ => continue,
        };
        bytes[field] = 8;
        patched += 1;
    }
    assert!(patched >= 6);
    let e = err(&bytes);
    assert!(
        matches!(&e, CheckpointError::NotACheckpoint { reason } if reason.contains("compressed")),
        "{e}"
    );
}

#[test]
fn big_endian_archives_are_refused() {
    let pkl = Pkl::state_dict(&[T::f32("w", "0", &[1])]);
    let bytes = zip(&[
        ("a/data.pkl", &pkl),
        ("a/byteorder", b"big"),
        ("a/data/0", &f32_bytes(&[1.])),
    ]);
    let e = err(&bytes);
    assert!(
        matches!(&e, CheckpointError::NotACheckpoint { reason } if reason.contains("\"big\"")),
        "{e}"
    );
    // Without a byteorder entry the archive is taken as little-endian.
    let bytes = zip(&[("a/data.pkl", &pkl), ("a/data/0", &f32_bytes(&[1.]))]);
    assert_eq!(load(&bytes).unwrap()["w"].data, [1.]);
}

#[test]
fn bad_safetensors_headers() {
    // Starts like safetensors, but the JSON is broken.
    let mut bytes = 7u64.to_le_bytes().to_vec();
    bytes.extend(b"{\"a\": ,");
    let e = err(&bytes);
    assert!(matches!(e, CheckpointError::SafeTensors { .. }), "{e}");
    // Offsets that do not tile the data section.
    let mut good = safetensors(&[("a", "F32", &[2], &f32_bytes(&[1., 2.]))]);
    good.extend([0; 4]);
    assert!(matches!(err(&good), CheckpointError::SafeTensors { .. }));
}

#[test]
fn truncated_safetensors() {
    let bytes = safetensors(&[("a", "F32", &[4], &f32_bytes(&[1., 2., 3., 4.]))]);
    let e = err(&bytes[..bytes.len() - 3]);
    assert!(
        matches!(&e, CheckpointError::Truncated { what } if what.contains("tensor a")),
        "{e}"
    );
    // Header length larger than the file.
    let e = err(&bytes[..20]);
    assert!(matches!(e, CheckpointError::Truncated { .. }), "{e}");
}

#[test]
fn offsets_summing_past_usize_are_caught_before_the_crate_adds_them() {
    // Eight F32 tensors of 2^61 - 4 bytes: each passes the crate's own size
    // check, but their end offset plus the header length overflows a u64 (a
    // panic inside safetensors 0.7 when overflow checks are on).
    let size = (1u64 << 61) - 4;
    let fields: Vec<String> = (0..8u64)
        .map(|i| {
            let (a, b) = (i * size, (i + 1) * size);
            format!(
                r#""t{i}":{{"dtype":"F32","shape":[{}],"data_offsets":[{a},{b}]}}"#,
                size / 4
            )
        })
        .collect();
    let header = format!("{{{}}}", fields.join(","));
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend(header.as_bytes());
    let e = err(&bytes);
    assert!(
        matches!(&e, CheckpointError::Truncated { what } if what.contains("past the 0-byte data section")),
        "{e}"
    );
}

fn map(entries: &[(&str, &[usize])]) -> TensorMap {
    entries
        .iter()
        .map(|(k, s)| (k.to_string(), HostTensor::zeros(s.to_vec())))
        .collect()
}

fn expected(entries: &[(&str, &[usize])]) -> Vec<(String, Vec<usize>)> {
    entries
        .iter()
        .map(|(k, s)| (k.to_string(), s.to_vec()))
        .collect()
}

#[test]
fn validate_reports_all_missing_keys_sorted() {
    let t = map(&[("b", &[1])]);
    let e = validate(
        &t,
        &expected(&[("z", &[1]), ("b", &[1]), ("a", &[2]), ("m", &[3])]),
    )
    .unwrap_err();
    assert!(
        matches!(&e, CheckpointError::MissingKeys { keys } if keys == &["a", "m", "z"]),
        "{e}"
    );
    assert_eq!(
        e.to_string(),
        "checkpoint lacks 3 expected tensor(s): a, m, z"
    );

    let many: Vec<(String, Vec<usize>)> = (0..25).map(|i| (format!("k{i:02}"), vec![1])).collect();
    let e = validate(&TensorMap::new(), &many).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("k19 and 5 more") && !msg.contains("k20"),
        "{msg}"
    );
}

#[test]
fn validate_reports_all_unexpected_keys() {
    let t = map(&[("a", &[1]), ("x.extra", &[2]), ("b.extra", &[3])]);
    let e = validate(&t, &expected(&[("a", &[1])])).unwrap_err();
    assert!(
        matches!(&e, CheckpointError::UnexpectedKeys { keys } if keys == &["b.extra", "x.extra"]),
        "{e}"
    );
    assert!(e.to_string().contains("b.extra, x.extra"));
}

#[test]
fn validate_reports_the_first_wrong_shape() {
    let t = map(&[("a", &[1]), ("b", &[2, 3]), ("c", &[4])]);
    let e = validate(&t, &expected(&[("a", &[1]), ("b", &[3, 2]), ("c", &[5])])).unwrap_err();
    assert!(
        matches!(&e, CheckpointError::WrongShape { key, expected, found } if key == "b" && expected == &[3, 2] && found == &[2, 3]),
        "{e}"
    );
    assert_eq!(
        e.to_string(),
        "tensor b has shape [2, 3], the network expects [3, 2]"
    );
    validate(&t, &expected(&[("c", &[4]), ("b", &[2, 3]), ("a", &[1])])).unwrap();
}

#[test]
fn detect_config_reads_channels_and_blocks() {
    let conv = "cnn_backbone.conv1_down.2.weight";
    let ok = map(&[
        (conv, &[48, 64, 3, 3]),
        ("transformer.uformer_list.0.a", &[1]),
        ("transformer.uformer_list.1.b", &[1]),
        ("transformer.uformer_list.1.c", &[1]),
    ]);
    assert_eq!(detect_config(&ok).unwrap(), (48, 2));

    let bad_cases: [(TensorMap, &str); 6] = [
        (
            map(&[("transformer.uformer_list.0.a", &[1])]),
            "no tensor cnn_backbone.conv1_down.2.weight",
        ),
        (
            map(&[(conv, &[48, 64, 3]), ("transformer.uformer_list.0.a", &[1])]),
            "[48, 64, 3]",
        ),
        (
            map(&[(conv, &[48, 64, 3, 3])]),
            "no transformer.uformer_list",
        ),
        (
            map(&[
                (conv, &[48, 64, 3, 3]),
                ("transformer.uformer_list.0.a", &[1]),
                ("transformer.uformer_list.2.a", &[1]),
            ]),
            "[0, 2]",
        ),
        (
            map(&[
                (conv, &[48, 64, 3, 3]),
                ("transformer.uformer_list.1.a", &[1]),
            ]),
            "[1]",
        ),
        (
            map(&[
                (conv, &[48, 64, 3, 3]),
                ("transformer.uformer_list.00.a", &[1]),
            ]),
            "uformer_list.00.a",
        ),
    ];
    for (t, needle) in bad_cases {
        let e = detect_config(&t).unwrap_err();
        assert!(matches!(e, CheckpointError::BadConfig { .. }), "{e}");
        assert!(e.to_string().contains(needle), "{e} lacks {needle}");
    }
}

#[test]
fn every_message_names_the_problem() {
    let cases = [
        (
            CheckpointError::Truncated {
                what: "storage a/data/3".into(),
            },
            "truncated: storage a/data/3",
        ),
        (
            CheckpointError::Pickle {
                offset: 17,
                reason: "bad".into(),
            },
            "at byte 17: bad",
        ),
        (
            CheckpointError::UnsupportedDtype {
                key: "k".into(),
                dtype: "I32".into(),
            },
            "tensor k has unsupported dtype I32",
        ),
        (
            CheckpointError::BadConfig { reason: "r".into() },
            "configuration: r",
        ),
        (
            CheckpointError::SafeTensors { reason: "r".into() },
            "invalid safetensors file: r",
        ),
        (
            CheckpointError::NotACheckpoint { reason: "r".into() },
            "not a checkpoint: r",
        ),
    ];
    for (e, needle) in cases {
        assert!(e.to_string().contains(needle), "{e}");
    }
}
