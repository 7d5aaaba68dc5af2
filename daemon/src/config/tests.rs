use super::*;

const EXAMPLE: &str = include_str!("../../s2m2d.example.toml");

fn with(extra: &str) -> Result<DaemonConfig, ConfigError> {
    DaemonConfig::from_toml_str(&format!("checkpoint = \"model.pth\"\n{extra}"))
}

fn invalid_key(e: &ConfigError) -> Option<&'static str> {
    match e {
        ConfigError::Invalid { key, .. } => Some(key),
        _ => None,
    }
}

#[test]
fn defaults() {
    let c = with("").unwrap();
    assert_eq!(c, DaemonConfig::new("model.pth"));
    assert_eq!(c.service_name, "s2m2");
    assert_eq!(c.checkpoint, Some(PathBuf::from("model.pth")));
    assert_eq!(c.backend, Backend::Auto);
    assert_eq!(c.max_clients, 8);
    assert_eq!(c.in_flight_per_client, 2);
    assert_eq!((c.max_frame_width, c.max_frame_height), (2448, 2048));
    assert_eq!(c.queue_policy, QueuePolicy::Latest);
    assert_eq!(c.refinement_iterations, 3);
    assert_eq!(c.log_filter, "info");
    assert_eq!(c.housekeeping_interval_ms, 500);
    assert_eq!(c.lane_depth, 1);
    assert_eq!(c.ipc_prefix, "iox2_");
    assert_eq!(c.housekeeping_interval(), Duration::from_millis(500));
    let l = c.limits();
    assert_eq!((l.max_width, l.max_height), (2448, 2048));
    assert_eq!(l.max_payload_bytes, 2 * 2448 * 2048 * 4);
    assert!(l.network, "a checkpoint serves the network");
}

#[test]
fn example_parses_validates_and_shows_the_defaults() {
    let c = DaemonConfig::from_toml_str(EXAMPLE).unwrap();
    assert_eq!(
        c,
        DaemonConfig::new("../core/tests/fixtures/tiny/weights.pth")
    );
    let table: toml::Table = toml::from_str(EXAMPLE).unwrap();
    let keys: Vec<&str> = table.keys().map(String::as_str).collect();
    let mut expected = KEYS.to_vec();
    expected.sort_unstable();
    assert_eq!(
        keys, expected,
        "the example must set every key exactly once"
    );
}

#[test]
fn from_file_resolves_a_relative_checkpoint_next_to_the_file() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let c = DaemonConfig::from_file(dir.join("s2m2d.example.toml")).unwrap();
    assert_eq!(
        c.checkpoint,
        Some(dir.join("../core/tests/fixtures/tiny/weights.pth"))
    );
    assert!(
        c.checkpoint.as_ref().is_some_and(|p| p.is_file()),
        "the example points at the bundled checkpoint"
    );

    let tmp = std::env::temp_dir().join(format!("s2m2d-config-test-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let file = tmp.join("abs.toml");
    std::fs::write(&file, "checkpoint = \"/models/m.safetensors\"\n").unwrap();
    let c = DaemonConfig::from_file(&file).unwrap();
    assert_eq!(c.checkpoint, Some(PathBuf::from("/models/m.safetensors")));
    // Without the key: no checkpoint, nothing to resolve.
    let none = tmp.join("none.toml");
    std::fs::write(&none, "backend = \"cpu\"\n").unwrap();
    assert_eq!(DaemonConfig::from_file(&none).unwrap().checkpoint, None);
    std::fs::remove_dir_all(&tmp).unwrap();
}

#[test]
fn missing_file_names_the_path() {
    let e = DaemonConfig::from_file("/nonexistent/s2m2d.toml").unwrap_err();
    assert!(matches!(e, ConfigError::Read { .. }), "{e:?}");
    assert!(e.to_string().contains("/nonexistent/s2m2d.toml"), "{e}");
}

#[test]
fn checkpoint_is_optional() {
    // Without one the daemon serves the classical engine only.
    let c = DaemonConfig::from_toml_str("backend = \"cpu\"\n").unwrap();
    assert_eq!(c.checkpoint, None);
    assert_eq!(
        c,
        DaemonConfig {
            backend: Backend::Cpu,
            ..DaemonConfig::classical()
        }
    );
    assert!(!c.limits().network);
    let c = DaemonConfig::from_toml_str("").unwrap();
    assert_eq!(c, DaemonConfig::classical());
    // An empty path is a mistake, not "none".
    let e = DaemonConfig::from_toml_str("checkpoint = \"\"\n").unwrap_err();
    assert_eq!(invalid_key(&e), Some("checkpoint"));
    assert!(e.to_string().contains("leave the key out"), "{e}");
    // --checkpoint on a configuration without one sets it.
    let mut c = DaemonConfig::classical();
    c.apply_overrides(&Overrides {
        checkpoint: Some("m.pth".into()),
        ..Overrides::default()
    })
    .unwrap();
    assert_eq!(c.checkpoint, Some(PathBuf::from("m.pth")));
    assert!(c.limits().network);
}

#[test]
fn unknown_key_is_rejected_by_name() {
    let e = with("max_clientz = 3\n").unwrap_err();
    assert!(matches!(e, ConfigError::Parse { .. }), "{e:?}");
    let msg = e.to_string();
    assert!(msg.contains("max_clientz"), "{msg}");
    assert!(msg.contains("<string>"), "{msg}");
    // Tables are unknown keys too.
    let e = with("[server]\nport = 1\n").unwrap_err();
    assert!(e.to_string().contains("server"), "{e}");
}

#[test]
fn out_of_range_values_are_rejected_with_key_and_value() {
    let cases: &[(&str, &str, &str)] = &[
        ("service_name = \"\"", "service_name", "\"\""),
        ("service_name = \"has space\"", "service_name", "has space"),
        ("service_name = \"/lead\"", "service_name", "/lead"),
        ("service_name = \"trail/\"", "service_name", "trail/"),
        ("service_name = \"caf\u{e9}\"", "service_name", "caf"),
        ("max_clients = 0", "max_clients", "0"),
        ("max_clients = 65", "max_clients", "65"),
        ("in_flight_per_client = 0", "in_flight_per_client", "0"),
        ("in_flight_per_client = 9", "in_flight_per_client", "9"),
        ("lane_depth = 0", "lane_depth", "0"),
        ("lane_depth = 9", "lane_depth", "9"),
        ("lane_depth = 3", "lane_depth", "in_flight_per_client (2)"),
        ("ipc_prefix = \"\"", "ipc_prefix", "\"\""),
        ("ipc_prefix = \"a/b\"", "ipc_prefix", "a/b"),
        ("max_frame_width = 0", "max_frame_width", "0"),
        ("max_frame_width = 16385", "max_frame_width", "16385"),
        ("max_frame_height = 0", "max_frame_height", "0"),
        ("max_frame_height = 20000", "max_frame_height", "20000"),
        ("refinement_iterations = 4", "refinement_iterations", "4"),
        ("log_filter = \"\"", "log_filter", "\"\""),
        ("log_filter = \"info,s2m2=loud\"", "log_filter", "loud"),
        (
            "housekeeping_interval_ms = 9",
            "housekeeping_interval_ms",
            "9",
        ),
        (
            "housekeeping_interval_ms = 60001",
            "housekeeping_interval_ms",
            "60001",
        ),
    ];
    for &(line, key, value) in cases {
        let e = with(line).unwrap_err();
        assert_eq!(invalid_key(&e), Some(key), "{line}: {e:?}");
        let msg = e.to_string();
        assert!(msg.contains(key) && msg.contains(value), "{line}: {msg}");
    }
}

#[test]
fn service_name_too_long_for_iceoryx2() {
    let base = "a".repeat(250);
    let e = with(&format!("service_name = \"{base}\"")).unwrap_err();
    assert_eq!(invalid_key(&e), Some("service_name"));
    assert!(e.to_string().contains("255"), "{e}");
    // The longest derived name is "<base>/depth/response-event" (+21 bytes).
    let fits = "a".repeat(255 - "/depth/response-event".len());
    assert!(with(&format!("service_name = \"{fits}\"")).is_ok());
}

#[test]
fn wrongly_typed_values_are_rejected_with_the_key() {
    let cases: &[(&str, &str)] = &[
        ("backend = \"gpu\"", "gpu"),
        ("queue_policy = \"fifo\"", "fifo"),
        ("refinement_iterations = 300", "refinement_iterations"),
        ("max_clients = -1", "max_clients"),
        ("max_frame_width = \"wide\"", "max_frame_width"),
        ("housekeeping_interval_ms = 1.5", "housekeeping_interval_ms"),
    ];
    for &(line, needle) in cases {
        let e = with(line).unwrap_err();
        assert!(matches!(e, ConfigError::Parse { .. }), "{line}: {e:?}");
        assert!(e.to_string().contains(needle), "{line}: {e}");
    }
}

#[test]
fn accepted_edge_values() {
    let c = with(
        "backend = \"wgpu\"\nqueue_policy = \"reject\"\nmax_clients = 64\n\
         in_flight_per_client = 8\nrefinement_iterations = 0\n\
         housekeeping_interval_ms = 10\nmax_frame_width = 16384\nmax_frame_height = 1\n\
         service_name = \"lab/cam-0_a\"\nlog_filter = \"warn,s2m2_daemon=debug\"",
    )
    .unwrap();
    assert_eq!(c.backend, Backend::Wgpu);
    assert_eq!(c.queue_policy, QueuePolicy::Reject);
    assert_eq!(with("backend = \"cpu\"").unwrap().backend, Backend::Cpu);
    let named = with("backend = \"auto\"\nadapter = \"NVIDIA\"").unwrap();
    assert_eq!(named.adapter, "NVIDIA");
}

#[test]
fn adapter_is_checked() {
    for (line, needle) in [
        (
            "backend = \"cpu\"\nadapter = \"llvmpipe\"",
            "needs wgpu or auto",
        ),
        ("adapter = \"a\\u0007b\"", "control characters"),
    ] {
        let e = with(line).unwrap_err();
        assert!(
            e.to_string().contains("adapter") && e.to_string().contains(needle),
            "{line}: {e}"
        );
    }
    let e = with("backend = \"cpu\"\nf16 = true").unwrap_err();
    assert!(e.to_string().contains("half precision needs wgpu"), "{e}");
    let long = format!("adapter = \"{}\"", "x".repeat(257));
    assert!(with(&long).is_err(), "a 257-byte adapter name is refused");
}

#[test]
fn overrides_win() {
    let mut c = DaemonConfig::from_toml_str(EXAMPLE).unwrap();
    let o = Overrides {
        service_name: Some("test/x".into()),
        checkpoint: Some("other.safetensors".into()),
        backend: Some(Backend::Wgpu),
        adapter: Some("llvmpipe".into()),
        f16: Some(true),
        max_clients: Some(2),
        in_flight_per_client: Some(1),
        lane_depth: Some(1),
        max_frame_width: Some(640),
        max_frame_height: Some(480),
        queue_policy: Some(QueuePolicy::Reject),
        refinement_iterations: Some(1),
        log_filter: Some("debug".into()),
        housekeeping_interval_ms: Some(250),
        ipc_prefix: Some("t_1_".into()),
        memory_budget: Some("768MiB".into()),
        unit_target_ms: Some(50),
        preemption: Some(false),
        max_in_progress: Some(2),
    };
    c.apply_overrides(&o).unwrap();
    assert_eq!(
        c,
        DaemonConfig {
            service_name: "test/x".into(),
            checkpoint: Some("other.safetensors".into()),
            backend: Backend::Wgpu,
            adapter: "llvmpipe".into(),
            f16: true,
            max_clients: 2,
            in_flight_per_client: 1,
            lane_depth: 1,
            max_frame_width: 640,
            max_frame_height: 480,
            queue_policy: QueuePolicy::Reject,
            refinement_iterations: 1,
            log_filter: "debug".into(),
            housekeeping_interval_ms: 250,
            ipc_prefix: "t_1_".into(),
            memory_budget: "768MiB".into(),
            unit_target_ms: 50,
            preemption: false,
            max_in_progress: 2,
            classical_paths: 5,
            streams: Vec::new(),
            rigs: Vec::new(),
        }
    );
}

#[test]
fn rigs_are_checked_and_written_back() {
    let text = "[[rig]]\nname = \"front\"\nid = 3\ncalibration = \"calib.txt\"\n\
                min_confidence = 0.5\n\n[[rig]]\nname = \"raw\"\nid = 9\n\
                calibration = \"stereo.yaml\"\nalpha = 1.0\n";
    let c = DaemonConfig::from_toml_str(text).unwrap();
    assert_eq!(c.rigs.len(), 2);
    assert_eq!(
        (c.rigs[0].id, c.rigs[0].alpha, c.rigs[0].min_confidence),
        (3, 0.0, 0.5)
    );
    assert_eq!((c.rigs[1].name.as_str(), c.rigs[1].alpha), ("raw", 1.0));
    let back = c.effective_toml(&Origins::default()).unwrap();
    assert_eq!(DaemonConfig::from_toml_str(&back).unwrap(), c, "{back}");
    for (bad, key) in [
        ("name = \"a b\"\nid = 1\ncalibration = \"c\"", "rig.name"),
        ("name = \"a\"\nid = 0\ncalibration = \"c\"", "rig.id"),
        (
            "name = \"a\"\nid = 1\ncalibration = \"\"",
            "rig.calibration",
        ),
        (
            "name = \"a\"\nid = 1\ncalibration = \"c\"\nalpha = -1.5",
            "rig.alpha",
        ),
        (
            "name = \"a\"\nid = 1\ncalibration = \"c\"\nmin_confidence = -1",
            "rig.min_confidence",
        ),
    ] {
        let e = DaemonConfig::from_toml_str(&format!("[[rig]]\n{bad}\n")).unwrap_err();
        assert!(e.to_string().contains(key), "{bad}: {e}");
    }
    let twice = "[[rig]]\nname = \"a\"\nid = 1\ncalibration = \"c\"\n\
                 [[rig]]\nname = \"b\"\nid = 1\ncalibration = \"c\"\n";
    let e = DaemonConfig::from_toml_str(twice).unwrap_err();
    assert!(e.to_string().contains("rig.id"), "{e}");
}

#[test]
fn classical_paths_are_eight_five_or_three() {
    for (text, paths) in [
        ("8", s2m2_core::sgm::SgmPaths::Eight),
        ("3", s2m2_core::sgm::SgmPaths::Three),
    ] {
        let c = with(&format!("classical_paths = {text}")).unwrap();
        assert_eq!(c.classical_paths_set(), Some(paths));
    }
    for bad in ["0", "4", "7"] {
        let e = with(&format!("classical_paths = {bad}")).unwrap_err();
        assert_eq!(invalid_key(&e), Some("classical_paths"), "{bad}");
    }
}

#[test]
fn empty_overrides_change_nothing_and_bad_ones_are_rejected() {
    let original = with("max_clients = 3").unwrap();
    let mut c = original.clone();
    c.apply_overrides(&Overrides::default()).unwrap();
    assert_eq!(c, original);
    let partial = Overrides {
        backend: Some(Backend::Wgpu),
        ..Overrides::default()
    };
    c.apply_overrides(&partial).unwrap();
    assert_eq!((c.backend, c.max_clients), (Backend::Wgpu, 3));

    let before = c.clone();
    let bad = Overrides {
        max_clients: Some(1),
        refinement_iterations: Some(7),
        ..Overrides::default()
    };
    let e = c.apply_overrides(&bad).unwrap_err();
    assert_eq!(invalid_key(&e), Some("refinement_iterations"));
    assert!(e.to_string().contains('7'), "{e}");
    assert_eq!(c, before, "a rejected override leaves the config unchanged");
}

#[test]
fn new_is_not_valid_with_an_empty_checkpoint() {
    let e = DaemonConfig::new("").validate().unwrap_err();
    assert_eq!(invalid_key(&e), Some("checkpoint"));
    assert!(DaemonConfig::new("m.pth").validate().is_ok());
    assert!(DaemonConfig::classical().validate().is_ok());
}

#[test]
fn scheduling_keys_parse_and_are_checked() {
    let c = DaemonConfig::from_toml_str(
        "checkpoint = \"m.pth\"\nmemory_budget = \"1.25GiB\"\nunit_target_ms = 100\npreemption = false\nmax_in_progress = 3\n",
    )
    .unwrap();
    assert_eq!(c.memory_budget_bytes(), Some(1280 << 20));
    assert_eq!(c.limits().max_memory_budget, Some(1280 << 20));
    assert_eq!(c.unit_target_ms, 100);
    assert_eq!(c.in_progress_limit(), 1, "no preemption: one at a time");
    let d = DaemonConfig::new("m.pth");
    assert_eq!(d.memory_budget_bytes(), None);
    assert!(d.preemption);
    assert_eq!(d.in_progress_limit(), 4);
    for bad in [
        "memory_budget = \"lots\"",
        "memory_budget = \"10KiB\"",
        "unit_target_ms = 0",
        "max_in_progress = 0",
        "max_in_progress = 17",
    ] {
        let text = format!("checkpoint = \"m.pth\"\n{bad}\n");
        assert!(
            DaemonConfig::from_toml_str(&text).is_err(),
            "{bad} accepted"
        );
    }
}

#[test]
fn stream_tables_parse_and_are_checked() {
    let c = DaemonConfig::from_toml_str(
        "[[stream]]\nname = \"front\"\n\n[[stream]]\nname = \"rear.cam-2\"\nmax_subscribers = 9\n",
    )
    .unwrap();
    assert_eq!(c.streams.len(), 2);
    assert_eq!(
        (c.streams[0].name.as_str(), c.streams[0].max_subscribers),
        ("front", 4)
    );
    assert_eq!(
        (c.streams[1].name.as_str(), c.streams[1].max_subscribers),
        ("rear.cam-2", 9)
    );
    assert!(
        DaemonConfig::classical().streams.is_empty(),
        "no stream unless configured"
    );

    let bad = |toml: &str, key: &str| match DaemonConfig::from_toml_str(toml) {
        Err(ConfigError::Invalid { key: k, .. }) => assert_eq!(k, key, "{toml}"),
        other => panic!("{toml}: {other:?}"),
    };
    bad("[[stream]]\nname = \"a/b\"\n", "stream.name");
    bad("[[stream]]\nname = \"\"\n", "stream.name");
    bad(
        "[[stream]]\nname = \"x\"\n[[stream]]\nname = \"x\"\n",
        "stream.name",
    );
    bad(
        "[[stream]]\nname = \"x\"\nmax_subscribers = 0\n",
        "stream.max_subscribers",
    );
    bad(
        "[[stream]]\nname = \"x\"\nmax_subscribers = 33\n",
        "stream.max_subscribers",
    );
    let many: String = (0..17)
        .map(|i| format!("[[stream]]\nname = \"s{i}\"\n"))
        .collect();
    bad(&many, "stream");
    assert!(
        DaemonConfig::from_toml_str("[[stream]]\nname = \"x\"\nfps = 3\n").is_err(),
        "unknown keys in a stream table are refused"
    );
}

#[test]
fn the_effective_toml_reads_back_to_the_same_configuration() {
    let text = r#"
service_name = "cam-svc"
checkpoint = "/models/m.pth"
backend = "wgpu"
adapter = "llvm \"pipe\""
f16 = true
max_clients = 3
in_flight_per_client = 4
lane_depth = 2
max_frame_width = 640
max_frame_height = 480
queue_policy = "reject"
refinement_iterations = 1
log_filter = "warn,s2m2_daemon=debug"
housekeeping_interval_ms = 100
ipc_prefix = "x.y-z_"
memory_budget = "1.25GiB"
unit_target_ms = 50
preemption = false
max_in_progress = 2
classical_paths = 8

[[stream]]
name = "front.cam"

[[stream]]
name = "rear"
max_subscribers = 7
"#;
    let c = DaemonConfig::from_toml_str(text).unwrap();
    let origins = Origins {
        file: ["max_clients".to_owned(), "stream".to_owned()].into(),
        flags: ["lane_depth"].into(),
    };
    let out = c.effective_toml(&origins).unwrap();
    assert_eq!(DaemonConfig::from_toml_str(&out).unwrap(), c, "{out}");
    let line = |key: &str| {
        out.lines()
            .find(|l| l.starts_with(&format!("{key} = ")))
            .unwrap_or_else(|| panic!("no {key} in\n{out}"))
            .to_owned()
    };
    assert!(line("max_clients").ends_with("# file"), "{out}");
    assert!(line("lane_depth").ends_with("# flag"), "{out}");
    assert!(line("unit_target_ms").ends_with("# default"), "{out}");
    assert!(out.contains("[[stream]]  # file"), "{out}");
    // Every key, in the order of KEYS.
    let keys: Vec<&str> = out
        .lines()
        .take_while(|l| !l.is_empty())
        .filter_map(|l| l.split_once(" = ").map(|(k, _)| k))
        .collect();
    assert_eq!(keys, KEYS);

    let classical = DaemonConfig::classical();
    let out = classical.effective_toml(&Origins::default()).unwrap();
    assert_eq!(
        DaemonConfig::from_toml_str(&out).unwrap(),
        classical,
        "{out}"
    );
    assert!(out.contains("# checkpoint: none"), "{out}");
}

#[test]
fn from_file_with_keys_names_the_keys_the_file_sets() {
    let dir = std::env::temp_dir().join(format!("s2m2d-keys-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("c.toml");
    std::fs::write(&file, "max_clients = 3\n[[stream]]\nname = \"a\"\n").unwrap();
    let (c, keys) = DaemonConfig::from_file_with_keys(&file).unwrap();
    assert_eq!(c, DaemonConfig::from_file(&file).unwrap());
    assert_eq!(c.max_clients, 3);
    let keys: Vec<&str> = keys.iter().map(String::as_str).collect();
    assert_eq!(keys, ["max_clients", "stream"]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn overrides_name_the_keys_they_set() {
    let o = Overrides {
        lane_depth: Some(2),
        max_frame_width: Some(64),
        max_frame_height: Some(64),
        preemption: Some(false),
        ..Overrides::default()
    };
    assert_eq!(
        o.keys(),
        [
            "lane_depth",
            "max_frame_width",
            "max_frame_height",
            "preemption"
        ]
    );
    assert!(Overrides::default().keys().is_empty());
    assert!(o.keys().iter().all(|k| KEYS.contains(k)));
}
