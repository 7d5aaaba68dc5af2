//! The C header `schemas/include/s2m2.h` against the Rust definitions.
//!
//! The test writes a C program that includes the header, takes the address
//! of every field as a pointer of the field's Rust type (a different type
//! does not compile with `-Werror`), and prints `name value` lines: the
//! size and alignment of every struct, the offset and size of every field,
//! and every constant. It compiles the program with `$CC` (default `cc`) as
//! C99 and as C11 (where the header's static asserts apply), and with
//! `$CXX` (default `c++`) as C++11 when that compiler exists, runs it, and
//! compares each line with the value computed here from `size_of`,
//! `offset_of!` and the Rust codes. The enums are listed from their `ALL`
//! arrays, so a Rust variant the header lacks does not compile; and every
//! `S2M2_*` name the header mentions must be one the test checks, so the
//! header carries nothing stale. A missing C compiler fails the test.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::io::ErrorKind;
use std::mem::{align_of, offset_of, size_of};
use std::path::{Path, PathBuf};
use std::process::Command;

use iceoryx2::prelude::ZeroCopySend;
use s2m2_schemas::{
    BackendKind, DEFAULT_IPC_PREFIX, DEFAULT_SERVICE_BASE, DEVICE_FIELD_SIZE,
    ENGINE_DAEMON_DEFAULT, Engine, HEADER_ALIGN, ITERATIONS_SERVER_DEFAULT, MAX_DISPARITY_DEFAULT,
    MAX_DISPARITY_SPAN, MAX_REFINEMENT_ITERATIONS, MAX_STREAM_NAME, MAX_TILING_STRIPS,
    MEMORY_BUDGET_DAEMON, MIN_PROTOCOL_VERSION, Outputs, PAYLOAD_ALIGNMENT, PLANE_ALIGN,
    PLANES_START, PREVIEW_SCALE_AUTO, PREVIEW_SCALE_DEFAULT, PROTOCOL_MAGIC, PROTOCOL_VERSION,
    PixelFormat, Plane, PlaneEncoding, REMOTE_ENVELOPE_SIZE, REMOTE_MAGIC, REMOTE_VERSION,
    REQUEST_HEADER_SIZE, RESPONSE_HEADER_SIZE, Reason, RemoteEnvelope, RequestHeader,
    ResponseHeader, STAGE_COUNT, STREAM_STAMP_MAGIC, STREAM_STAMP_SIZE, Stage, Status, StreamStamp,
    TILING_AUTO, TIMINGS_SIZE, Timings,
};
use s2m2_tests::workspace_root;

/// The header under test.
fn header_path() -> PathBuf {
    workspace_root().join("schemas/include/s2m2.h")
}

/// The C type of a Rust field type.
trait CType {
    /// The C element type.
    fn element() -> String;
    /// The array length, `None` for a plain field.
    const LEN: Option<usize> = None;
}

macro_rules! c_int {
    ($($t:ty => $c:literal),+ $(,)?) => {
        $(impl CType for $t {
            fn element() -> String {
                $c.to_owned()
            }
        })+
    };
}
c_int!(u8 => "uint8_t", u16 => "uint16_t", i16 => "int16_t", u32 => "uint32_t", u64 => "uint64_t");

impl<T: CType, const N: usize> CType for [T; N] {
    fn element() -> String {
        T::element()
    }
    const LEN: Option<usize> = Some(N);
}

impl CType for Timings {
    fn element() -> String {
        timings_name()
    }
}

/// One field: its name, offset and size in Rust, and its C type.
#[derive(Debug)]
struct Field {
    name: &'static str,
    offset: usize,
    size: usize,
    element: String,
    len: Option<usize>,
}

/// The type of the field a projection selects.
fn field_type<S, F: CType>(_: fn(&S) -> &F) -> (usize, String, Option<usize>) {
    (size_of::<F>(), F::element(), F::LEN)
}

/// One `#[repr(C)]` struct as the header must declare it.
#[derive(Debug)]
struct Struct {
    c_name: String,
    size: usize,
    align: usize,
    fields: Vec<Field>,
}

/// A [`Struct`] with the given fields, in declaration order.
macro_rules! layout {
    ($c_name:expr, $t:ty { $($f:ident),+ $(,)? }) => {
        Struct {
            c_name: $c_name,
            size: size_of::<$t>(),
            align: align_of::<$t>(),
            fields: vec![$({
                let (size, element, len) = field_type(|s: &$t| &s.$f);
                Field { name: stringify!($f), offset: offset_of!($t, $f), size, element, len }
            }),+],
        }
    };
}

fn type_name<T: ZeroCopySend>() -> String {
    // SAFETY: `type_name` is unsafe only for implementors, who must keep
    // the layout behind a name in sync; calling it reads a constant.
    unsafe { <T as ZeroCopySend>::type_name() }.to_owned()
}

fn timings_name() -> String {
    type_name::<Timings>()
}

/// Every wire struct of the header.
#[rustfmt::skip]
fn structs() -> Vec<Struct> {
    vec![
        layout!(type_name::<RequestHeader>(), RequestHeader {
            magic, version, request_id, capture_timestamp_ns, deadline_ns, width, height,
            row_stride, pixel_format, rig, left_offset, right_offset, tiling, fallback,
            min_disparity, outputs, preview, allow_negative_disparity, refinement_iterations,
            memory_budget_mib, preview_scale, engine, max_disparity,
        }),
        layout!(timings_name(), Timings {
            queue_wait_ns, upload_ns, stages_ns, depth_offset, download_ns, total_ns,
        }),
        layout!(type_name::<ResponseHeader>(), ResponseHeader {
            magic, version, request_id, status, reason, width, height, disparity_offset,
            confidence_offset, occlusion_offset, model_channels, model_blocks, backend, scale,
            timings, device, memory_bytes, units, engine, fallback, rectified, reserved1,
        }),
        layout!("S2m2StreamStamp".to_owned(), StreamStamp {
            magic, version, sequence, capture_ns, published_ns, dropped_total, reserved,
        }),
        layout!("S2m2RemoteEnvelope".to_owned(), RemoteEnvelope {
            magic, version, encoding, reserved,
        }),
    ]
}

/// A constant's expected value: an integer or a string.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Value {
    Int(i128),
    Str(String),
}

fn int(v: impl Into<i128>) -> Value {
    Value::Int(v.into())
}

fn size(v: usize) -> Value {
    Value::Int(i128::try_from(v).expect("a size fits i128"))
}

/// `"invalid-request"` / `"global_matching"` → `INVALID_REQUEST` / `GLOBAL_MATCHING`.
fn upper(name: &str) -> String {
    name.replace('-', "_").to_ascii_uppercase()
}

/// Every plane encoding (the match fails to compile when one is added).
fn plane_encodings() -> [PlaneEncoding; 2] {
    match PlaneEncoding::F32 {
        PlaneEncoding::F32 | PlaneEncoding::F16 => {}
    }
    [PlaneEncoding::F32, PlaneEncoding::F16]
}

/// The one version `StreamStamp::read` accepts.
fn stream_stamp_version() -> u32 {
    let accepted: Vec<u32> = (0..=255u32)
        .filter(|&v| {
            let mut b = [0u8; STREAM_STAMP_SIZE];
            b[0..4].copy_from_slice(&STREAM_STAMP_MAGIC.to_ne_bytes());
            b[4..8].copy_from_slice(&v.to_ne_bytes());
            StreamStamp::read(&b).is_some()
        })
        .collect();
    assert_eq!(
        accepted.len(),
        1,
        "stream stamp versions accepted: {accepted:?}"
    );
    accepted[0]
}

/// Every constant of the header with its Rust value, in header order.
fn constants() -> Vec<(String, Value)> {
    assert_eq!(
        Outputs::ALL.bits(),
        Outputs::KNOWN_BITS_V4,
        "S2M2_OUTPUTS_ALL is the planes of every engine"
    );
    let mut c: Vec<(String, Value)> = vec![
        ("PROTOCOL_MAGIC".into(), int(PROTOCOL_MAGIC)),
        ("PROTOCOL_VERSION".into(), int(PROTOCOL_VERSION)),
        ("MIN_PROTOCOL_VERSION".into(), int(MIN_PROTOCOL_VERSION)),
        (
            "REQUEST_HEADER_TYPE_NAME".into(),
            Value::Str(type_name::<RequestHeader>()),
        ),
        (
            "RESPONSE_HEADER_TYPE_NAME".into(),
            Value::Str(type_name::<ResponseHeader>()),
        ),
        ("TIMINGS_TYPE_NAME".into(), Value::Str(timings_name())),
        (
            "DEFAULT_SERVICE_BASE".into(),
            Value::Str(DEFAULT_SERVICE_BASE.into()),
        ),
        (
            "DEFAULT_IPC_PREFIX".into(),
            Value::Str(DEFAULT_IPC_PREFIX.into()),
        ),
        ("REQUEST_HEADER_SIZE".into(), size(REQUEST_HEADER_SIZE)),
        ("RESPONSE_HEADER_SIZE".into(), size(RESPONSE_HEADER_SIZE)),
        ("TIMINGS_SIZE".into(), size(TIMINGS_SIZE)),
        ("HEADER_ALIGN".into(), size(HEADER_ALIGN)),
        ("DEVICE_FIELD_SIZE".into(), size(DEVICE_FIELD_SIZE)),
        ("STAGE_COUNT".into(), size(STAGE_COUNT)),
        ("PAYLOAD_ALIGNMENT".into(), size(PAYLOAD_ALIGNMENT)),
        ("PLANES_START".into(), size(PLANES_START)),
        ("PLANE_ALIGN".into(), size(PLANE_ALIGN)),
        (
            "ITERATIONS_SERVER_DEFAULT".into(),
            int(ITERATIONS_SERVER_DEFAULT),
        ),
        (
            "MAX_REFINEMENT_ITERATIONS".into(),
            int(MAX_REFINEMENT_ITERATIONS),
        ),
        ("TILING_AUTO".into(), int(TILING_AUTO)),
        ("MAX_TILING_STRIPS".into(), int(MAX_TILING_STRIPS)),
        ("ENGINE_DAEMON_DEFAULT".into(), int(ENGINE_DAEMON_DEFAULT)),
        ("MAX_DISPARITY_DEFAULT".into(), int(MAX_DISPARITY_DEFAULT)),
        ("MAX_DISPARITY_SPAN".into(), int(MAX_DISPARITY_SPAN)),
        ("PREVIEW_SCALE_AUTO".into(), int(PREVIEW_SCALE_AUTO)),
        ("PREVIEW_SCALE_DEFAULT".into(), int(PREVIEW_SCALE_DEFAULT)),
        ("MEMORY_BUDGET_DAEMON".into(), int(MEMORY_BUDGET_DAEMON)),
    ];
    for p in Plane::ALL {
        let name = format!("OUTPUT_{}", upper(&format!("{p:?}")));
        c.push((name, int(p.output().bits())));
    }
    c.push(("OUTPUTS_ALL".into(), int(Outputs::ALL.bits())));
    c.push(("OUTPUTS_KNOWN".into(), int(Outputs::KNOWN_BITS)));
    for &f in PixelFormat::ALL {
        c.push((format!("PIXEL_FORMAT_{}", upper(f.name())), int(f as u32)));
    }
    for &s in Status::ALL {
        c.push((format!("STATUS_{}", upper(s.name())), int(s as u32)));
    }
    for &r in Reason::ALL {
        c.push((format!("REASON_{}", upper(r.name())), int(r as u32)));
    }
    for &e in Engine::ALL {
        c.push((format!("ENGINE_{}", upper(e.name())), int(e as u32)));
    }
    for &b in BackendKind::ALL {
        c.push((format!("BACKEND_{}", upper(b.name())), int(b as u32)));
    }
    for s in Stage::ALL {
        c.push((format!("STAGE_{}", upper(s.name())), size(s.index())));
    }
    for e in plane_encodings() {
        c.push((format!("PLANE_ENCODING_{}", upper(e.name())), int(e as u32)));
    }
    c.extend([
        ("STREAM_STAMP_MAGIC".into(), int(STREAM_STAMP_MAGIC)),
        ("STREAM_STAMP_VERSION".into(), int(stream_stamp_version())),
        ("STREAM_STAMP_SIZE".into(), size(STREAM_STAMP_SIZE)),
        ("MAX_STREAM_NAME".into(), size(MAX_STREAM_NAME)),
        ("REMOTE_MAGIC".into(), int(REMOTE_MAGIC)),
        ("REMOTE_VERSION".into(), int(REMOTE_VERSION)),
        ("REMOTE_ENVELOPE_SIZE".into(), size(REMOTE_ENVELOPE_SIZE)),
    ]);
    c.into_iter()
        .map(|(name, v)| (format!("S2M2_{name}"), v))
        .collect()
}

/// The `name value` lines the C program must print.
fn expected_lines() -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    for s in structs() {
        // The fields listed here must tile the struct: Rust has no implicit
        // padding in these (they are `Pod`), so a gap is a field missing
        // from this list.
        let mut end = 0;
        for f in &s.fields {
            assert_eq!(
                f.offset, end,
                "{}.{}: the test's field list misses a field before it",
                s.c_name, f.name
            );
            end = f.offset + f.size;
            out.insert(
                format!("{}.{}.offset", s.c_name, f.name),
                f.offset.to_string(),
            );
            out.insert(format!("{}.{}.size", s.c_name, f.name), f.size.to_string());
        }
        assert_eq!(end, s.size, "{}: fields after the last listed", s.c_name);
        out.insert(format!("{}.size", s.c_name), s.size.to_string());
        out.insert(format!("{}.align", s.c_name), s.align.to_string());
    }
    for (name, v) in constants() {
        let text = match v {
            Value::Int(i) => i.to_string(),
            Value::Str(s) => s,
        };
        out.insert(name, text);
    }
    out
}

/// The C (and C++) program printing the header's layout and constants.
fn program() -> String {
    let mut p = String::from(
        "#include \"s2m2.h\"\n#include <stddef.h>\n#include <stdio.h>\n\n\
         #define INT(name, value) printf(\"%s %lld\\n\", name, (long long)(value))\n\n",
    );
    let structs = structs();
    for s in &structs {
        let n = &s.c_name;
        writeln!(p, "static {n} v_{n};").expect("write");
        writeln!(p, "struct align_{n} {{ char c; {n} t; }};").expect("write");
    }
    p.push_str("\nint main(void) {\n");
    for s in &structs {
        let n = &s.c_name;
        writeln!(p, "    INT(\"{n}.size\", sizeof({n}));").expect("write");
        writeln!(p, "    INT(\"{n}.align\", offsetof(struct align_{n}, t));").expect("write");
        for f in &s.fields {
            let (e, name) = (&f.element, f.name);
            // The field's address as a pointer to its Rust type: another
            // type is an incompatible pointer (an error with -Werror).
            let ptr = match f.len {
                None => format!("{e} *p = &v_{n}.{name};"),
                Some(len) => format!("{e} (*p)[{len}] = &v_{n}.{name};"),
            };
            writeln!(p, "    {{ {ptr} (void)p; }}").expect("write");
            writeln!(p, "    INT(\"{n}.{name}.offset\", offsetof({n}, {name}));").expect("write");
            writeln!(p, "    INT(\"{n}.{name}.size\", sizeof(v_{n}.{name}));").expect("write");
        }
    }
    for (name, v) in constants() {
        match v {
            Value::Int(_) => writeln!(p, "    INT(\"{name}\", {name});"),
            Value::Str(_) => writeln!(p, "    printf(\"%s %s\\n\", \"{name}\", {name});"),
        }
        .expect("write");
    }
    p.push_str("    return 0;\n}\n");
    p
}

/// A fresh, empty scratch folder for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("c-header-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create scratch folder");
    dir
}

/// Which compiler, as which language.
struct Compiler {
    /// The environment variable naming the compiler.
    env: &'static str,
    /// The compiler when that variable is not set.
    default: &'static str,
    /// `-std=` value.
    std: &'static str,
    /// The source file's extension.
    ext: &'static str,
}

/// Compiles [`program`] with `compiler`, runs it and returns its output;
/// `None` when the compiler does not exist and `required` is false.
///
/// # Panics
/// When compiling or running fails, or a required compiler is missing.
fn compile_and_run(compiler: &Compiler, required: bool) -> Option<String> {
    let dir = scratch(compiler.std);
    let src = dir.join(format!("layout.{}", compiler.ext));
    let exe = dir.join("layout");
    std::fs::write(&src, program()).expect("write the C program");
    let cc = std::env::var(compiler.env).unwrap_or_else(|_| compiler.default.to_owned());
    let include = header_path()
        .parent()
        .expect("the header's folder")
        .to_path_buf();
    let out = Command::new(&cc)
        .arg(format!("-std={}", compiler.std))
        .args(["-Wall", "-Wextra", "-pedantic", "-Werror", "-I"])
        .arg(&include)
        .arg(&src)
        .arg("-o")
        .arg(&exe)
        .output();
    let out = match out {
        Ok(out) => out,
        // Only a default compiler may be missing, outside CI: one named in
        // the environment must exist.
        Err(e)
            if e.kind() == ErrorKind::NotFound
                && !required
                && std::env::var_os(compiler.env).is_none()
                // CI installs every compiler: there a missing one fails.
                && std::env::var_os("CI").is_none() =>
        {
            println!(
                "skipped: no {} compiler `{cc}` (install one or set {})",
                compiler.std, compiler.env
            );
            return None;
        }
        Err(e) => panic!(
            "cannot run the compiler `{cc}` ({e}): tests/tests/c_header.rs needs a C \
             compiler (install build-essential, or set {} to one)",
            compiler.env
        ),
    };
    assert!(
        out.status.success(),
        "`{cc} -std={}` failed on {} with {}:\n{}\n{}",
        compiler.std,
        src.display(),
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let run = Command::new(&exe).output().expect("run the C program");
    assert!(
        run.status.success(),
        "{} failed: {}",
        exe.display(),
        run.status
    );
    Some(String::from_utf8(run.stdout).expect("UTF-8 output"))
}

/// Compares the program's lines with [`expected_lines`], all at once.
fn check(output: &str, what: &str) {
    let expected = expected_lines();
    let mut got = BTreeMap::new();
    for line in output.lines() {
        let (name, value) = line.split_once(' ').expect("a `name value` line");
        assert!(
            got.insert(name.to_owned(), value.to_owned()).is_none(),
            "{name} printed twice"
        );
    }
    let mut wrong = Vec::new();
    for (name, want) in &expected {
        match got.get(name) {
            Some(v) if v == want => {}
            Some(v) => wrong.push(format!("{name}: header {v}, Rust {want}")),
            None => wrong.push(format!("{name}: not printed")),
        }
    }
    for name in got.keys().filter(|n| !expected.contains_key(*n)) {
        wrong.push(format!("{name}: not expected"));
    }
    assert!(
        wrong.is_empty(),
        "{what}: schemas/include/s2m2.h differs from the Rust layout:\n  {}",
        wrong.join("\n  ")
    );
    println!("{what}: {} lines match", expected.len());
}

#[test]
fn c99_layout_and_constants_match_rust() {
    let c = Compiler {
        env: "CC",
        default: "cc",
        std: "c99",
        ext: "c",
    };
    let out = compile_and_run(&c, true).expect("a required compiler");
    check(&out, "C99");
}

#[test]
fn c11_static_asserts_hold_and_layout_matches_rust() {
    let c = Compiler {
        env: "CC",
        default: "cc",
        std: "c11",
        ext: "c",
    };
    let out = compile_and_run(&c, true).expect("a required compiler");
    check(&out, "C11");
}

#[test]
fn cpp11_layout_and_constants_match_rust() {
    let c = Compiler {
        env: "CXX",
        default: "c++",
        std: "c++11",
        ext: "cpp",
    };
    if let Some(out) = compile_and_run(&c, false) {
        check(&out, "C++11");
    }
}

/// Every `S2M2_*` name and every struct the header declares is one this
/// test checks: nothing stale or unchecked in the header.
#[test]
fn header_declares_only_checked_names() {
    let text = std::fs::read_to_string(header_path()).expect("read schemas/include/s2m2.h");
    let checked: BTreeSet<String> = constants().into_iter().map(|(n, _)| n).collect();
    // The include guard and the static-assert helper.
    let helpers = ["S2M2_H", "S2M2_STATIC_ASSERT"];
    let words = text.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_'));
    let unknown: BTreeSet<&str> = words
        .filter(|w| w.starts_with("S2M2_"))
        .filter(|w| !checked.contains(*w) && !helpers.contains(w))
        .collect();
    assert!(
        unknown.is_empty(),
        "s2m2.h names constants tests/tests/c_header.rs does not check: {unknown:?}"
    );
    let declared: BTreeSet<String> = text
        .split("typedef struct ")
        .skip(1)
        .filter_map(|rest| rest.split_whitespace().next())
        .map(str::to_owned)
        .collect();
    let rust: BTreeSet<String> = structs().into_iter().map(|s| s.c_name).collect();
    assert_eq!(declared, rust, "the structs s2m2.h declares");
}
