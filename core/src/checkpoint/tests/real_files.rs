//! The real checkpoints written by torch.save in `shared/golden`.

use std::io::Read;

use super::support::{golden, golden_dir, manifest, safetensors, safetensors_raw};
use crate::checkpoint::{
    CheckpointError, LoadProgress, TensorMap, detect_config, load_tensors, load_tensors_from_bytes,
    validate,
};

fn load(rel: &str) -> Option<TensorMap> {
    let path = golden(rel)?;
    Some(load_tensors(&path, &mut |_| {}).unwrap_or_else(|e| panic!("{rel}: {e}")))
}

fn manifest_s() -> Option<Vec<(String, Vec<usize>)>> {
    let path = golden_dir().join("manifest_S.txt");
    match std::fs::read_to_string(&path) {
        Ok(text) => Some(manifest(&text)),
        Err(_) if std::env::var_os("CI").is_none() => {
            eprintln!("skipped: {} not found", path.display());
            None
        }
        Err(e) => panic!("{}: {e}", path.display()),
    }
}

#[test]
fn tiny_pth_and_safetensors_load_identically() {
    let (Some(pth), Some(st)) = (load("tiny/weights.pth"), load("tiny/weights.safetensors")) else {
        return;
    };
    assert_eq!(pth.len(), 660);
    assert!(pth.keys().eq(st.keys()), "key sets differ");
    for (key, a) in &pth {
        let b = &st[key];
        assert_eq!(a.shape, b.shape, "{key}");
        assert_eq!(a.data.len(), a.shape.iter().product::<usize>(), "{key}");
        let same = a
            .data
            .iter()
            .zip(&b.data)
            .all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same && a.data.len() == b.data.len(), "{key}: data differ");
    }
    assert_eq!(detect_config(&pth).unwrap(), (32, 1));
    assert_eq!(detect_config(&st).unwrap(), (32, 1));
}

#[test]
fn tiny_values_match_independent_reads() {
    let (Some(pth_path), Some(st_path)) = (
        golden("tiny/weights.pth"),
        golden("tiny/weights.safetensors"),
    ) else {
        return;
    };
    let t = load_tensors(&pth_path, &mut |_| {}).unwrap();

    // The safetensors bytes, located by a hand parse of its JSON header.
    let st = std::fs::read(&st_path).unwrap();
    for key in [
        "cnn_backbone.conv0.0.weight",
        "cnn_backbone.conv1_down.2.weight",
        "transformer.uformer_list.0.down_conv1.1.weight",
    ] {
        let tensor = &t[key];
        let (raw, dtype) = safetensors_raw(&st, key);
        assert_eq!(dtype, "F32");
        let want: Vec<u32> = raw
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let got: Vec<u32> = tensor.data.iter().map(|x| x.to_bits()).collect();
        assert_eq!(got, want, "{key}");
    }

    // The first storage, read (and CRC-checked) by the zip crate's own reader:
    // data.pkl says conv0.0.weight is storage "0", 48 elements from offset 0.
    let file = std::fs::File::open(&pth_path).unwrap();
    let mut zip = zip::ZipArchive::new(file).unwrap();
    let name = zip
        .file_names()
        .find(|n| n.ends_with("/data/0"))
        .unwrap()
        .to_owned();
    let mut raw = Vec::new();
    zip.by_name(&name).unwrap().read_to_end(&mut raw).unwrap();
    let want: Vec<f32> = raw
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(t["cnn_backbone.conv0.0.weight"].data, want);
    assert_eq!(t["cnn_backbone.conv0.0.weight"].shape, [16, 3, 1, 1]);
}

#[test]
fn tiny_keys_are_those_of_the_released_s_checkpoint() {
    let (Some(t), Some(m)) = (load("tiny/weights.pth"), manifest_s()) else {
        return;
    };
    // Same module tree as S (N = 1); only the channel count differs.
    assert_eq!(m.len(), 660);
    assert!(
        t.keys().eq(m
            .iter()
            .map(|(k, _)| k)
            .collect::<std::collections::BTreeSet<_>>())
    );
    let err = validate(&t, &m).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::WrongShape { key, expected, found }
            if key == "cnn_backbone.conv1_down.2.weight" && expected == &[128, 64, 3, 3] && found == &[32, 64, 3, 3]),
        "{err}"
    );
}

#[test]
fn tiny_ntr2_has_two_transformer_blocks() {
    let Some(t) = load("tiny_ntr2/weights.pth") else {
        return;
    };
    assert_eq!(t.len(), 380 + 280 * 2);
    assert_eq!(detect_config(&t).unwrap(), (32, 2));
}

#[test]
fn small_s_matches_the_s_manifest_exactly() {
    let (Some(path), Some(m)) = (golden("small_S/weights.pth"), manifest_s()) else {
        return;
    };
    let mut last = LoadProgress {
        bytes_done: 0,
        bytes_total: 0,
    };
    let t = load_tensors(&path, &mut |p| last = p).unwrap();
    assert_eq!(detect_config(&t).unwrap(), (128, 1));
    validate(&t, &m).unwrap();
    // manifest_S.txt: "float32 bytes: 106004172".
    assert_eq!(
        last,
        LoadProgress {
            bytes_done: 106_004_172,
            bytes_total: 106_004_172
        }
    );
    assert_eq!(t.values().map(|x| x.data.len()).sum::<usize>(), 26_501_043);
}

#[test]
fn progress_is_reported_per_tensor_and_ends_at_the_total() {
    let Some(path) = golden("tiny/weights.pth") else {
        return;
    };
    let mut calls = Vec::new();
    let t = load_tensors(&path, &mut |p| calls.push(p)).unwrap();
    let total = 4 * t.values().map(|x| x.data.len() as u64).sum::<u64>();
    assert_eq!(calls.len(), t.len() + 1);
    assert_eq!(
        calls[0],
        LoadProgress {
            bytes_done: 0,
            bytes_total: total
        }
    );
    assert!(
        calls
            .windows(2)
            .all(|w| w[0].bytes_done < w[1].bytes_done && w[1].bytes_total == total)
    );
    assert_eq!(calls.last().unwrap().bytes_done, total);
}

#[test]
fn bytes_and_file_load_the_same() {
    let Some(path) = golden("tiny/weights.pth") else {
        return;
    };
    let from_file = load_tensors(&path, &mut |_| {}).unwrap();
    let from_bytes = load_tensors_from_bytes(&std::fs::read(&path).unwrap()).unwrap();
    assert_eq!(from_file, from_bytes);
}

#[test]
fn golden_safetensors_with_int_tensors_is_refused_by_name() {
    let Some(path) = golden("tiny/golden.safetensors") else {
        return;
    };
    let err = load_tensors(&path, &mut |_| {}).unwrap_err();
    // The first non-float tensor in name order.
    assert!(
        matches!(&err, CheckpointError::UnsupportedDtype { key, dtype } if key == "f32.disp_init.argmax" && dtype == "I32"),
        "{err}"
    );
    assert!(
        err.to_string().contains("f32.disp_init.argmax") && err.to_string().contains("I32"),
        "{err}"
    );
}

#[test]
fn safetensors_f64_rounds_like_numpy() {
    // golden.safetensors stores the float64 output both as F64 and rounded to F32.
    let Some(path) = golden("tiny/golden.safetensors") else {
        return;
    };
    let file = std::fs::read(path).unwrap();
    let (f64_raw, dtype) = safetensors_raw(&file, "f64.out.disp.float64");
    assert_eq!(dtype, "F64");
    let (f32_raw, _) = safetensors_raw(&file, "f64.out.disp");
    let shape = [1, 1, 64, 96];
    let t = load_tensors_from_bytes(&safetensors(&[("disp", "F64", &shape, f64_raw)])).unwrap();
    let want: Vec<u32> = f32_raw
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    let got: Vec<u32> = t["disp"].data.iter().map(|x| x.to_bits()).collect();
    assert_eq!(t["disp"].shape, shape);
    assert_eq!(got, want);
}
