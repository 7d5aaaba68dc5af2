//! The parameter names and shapes the network asks for match the released
//! checkpoints' key manifests exactly, for every released size.

use std::collections::BTreeMap;
use std::path::Path;

use s2m2_core::NetworkConfig;

fn manifest(size: &str) -> (BTreeMap<String, Vec<usize>>, usize) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(format!("tests/fixtures/manifests/manifest_{size}.txt"));
    let text = std::fs::read_to_string(&path).expect("manifest readable");
    let mut keys = BTreeMap::new();
    let mut total = 0;
    for line in text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
    {
        let mut cols = line.split('\t');
        let key = cols.next().expect("key column");
        let shape = cols.next().expect("shape column");
        if key == "TOTAL_PARAMS" {
            total = shape.trim().parse().expect("total");
            continue;
        }
        let dims: Vec<usize> = shape
            .trim_matches(|c| c == '[' || c == ']')
            .split(',')
            .filter(|s| !s.trim().is_empty())
            .map(|s| s.trim().parse().expect("dimension"))
            .collect();
        assert_eq!(cols.next(), Some("float32"), "{key}");
        keys.insert(key.to_string(), dims);
    }
    (keys, total)
}

#[test]
fn every_released_size_matches_its_manifest() {
    for (name, config) in NetworkConfig::RELEASED {
        let (want, total) = manifest(name);
        let got: BTreeMap<String, Vec<usize>> = config.expected_parameters().into_iter().collect();
        assert_eq!(
            got.len(),
            config.expected_parameters().len(),
            "{name}: a key is requested twice"
        );
        let missing: Vec<_> = want.keys().filter(|k| !got.contains_key(*k)).collect();
        let extra: Vec<_> = got.keys().filter(|k| !want.contains_key(*k)).collect();
        assert!(
            missing.is_empty() && extra.is_empty(),
            "{name}: missing {missing:?}, unexpected {extra:?}"
        );
        for (key, shape) in &want {
            assert_eq!(&got[key], shape, "{name}: shape of {key}");
        }
        assert_eq!(
            want.len(),
            380 + 280 * config.blocks,
            "{name}: key count formula of the golden README"
        );
        assert_eq!(config.parameter_count(), total, "{name}: parameter count");
        assert_eq!(config.size_name(), Some(name));
    }
}

#[test]
fn custom_sizes_are_not_named() {
    assert_eq!(
        NetworkConfig {
            channels: 32,
            blocks: 1
        }
        .size_name(),
        None
    );
}
