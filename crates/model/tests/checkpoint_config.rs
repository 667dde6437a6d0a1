//! `with_config`, which `detr-pose calibrate` writes a threshold with: on the shipped checkpoint the
//! tensors' bytes stay the same to the byte, the new config reads back, and a config of another
//! network or a file that is not one of ours is refused.

use std::path::{Path, PathBuf};

use detr_pose_model::error::ModelError;
use detr_pose_model::io::checkpoint::{read_checkpoint_bytes, with_config};

fn shipped() -> (PathBuf, Vec<u8>) {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/lite/detr-pose-lite.safetensors");
    let bytes = std::fs::read(&path).expect("the shipped checkpoint");
    (path, bytes)
}

/// The data section of a safetensors file (after the 8-byte length and the JSON header).
fn data_section(bytes: &[u8]) -> &[u8] {
    let length = u64::from_le_bytes(bytes[..8].try_into().expect("eight bytes")) as usize;
    &bytes[8 + length..]
}

#[test]
fn the_threshold_changes_and_the_tensors_do_not() {
    let (path, bytes) = shipped();
    let (_, config) = read_checkpoint_bytes(&bytes, &path).expect("ours");
    let own = config
        .score_threshold
        .expect("the shipped model records the threshold calibrate chose");
    assert!(own > 0.0 && own < 1.0, "{own}");
    let mut calibrated = config.clone();
    calibrated.score_threshold = Some(0.4625);
    let written = with_config(&bytes, &path, &calibrated).expect("rewritten");
    assert_eq!(data_section(&written), data_section(&bytes));
    assert_ne!(written, bytes);
    let (source, back) = read_checkpoint_bytes(&written, &path).expect("reads back");
    assert_eq!(back, calibrated);
    let (original, _) = read_checkpoint_bytes(&bytes, &path).expect("ours");
    assert_eq!(
        source.tensors.len(),
        original.tensors.len(),
        "every tensor is still there"
    );
    // The same config again gives the same bytes (the header is canonical), and removing the
    // threshold gives a file whose config equals the original.
    assert_eq!(
        with_config(&written, &path, &calibrated).expect("again"),
        written
    );
    let removed = with_config(&written, &path, &config).expect("removed");
    assert_eq!(
        read_checkpoint_bytes(&removed, &path).expect("reads").1,
        config
    );
}

#[test]
fn another_network_or_a_foreign_file_is_refused() {
    let (path, bytes) = shipped();
    let (_, config) = read_checkpoint_bytes(&bytes, &path).expect("ours");
    let mut other = config.clone();
    other.queries += 1;
    match with_config(&bytes, &path, &other) {
        Err(ModelError::Architecture {
            path: named,
            reason,
        }) => {
            assert_eq!(named, path);
            assert!(reason.contains("score threshold"), "{reason}");
        }
        other => panic!("a config of another network was accepted: {other:?}"),
    }
    let foreign = safetensors::serialize(
        [(
            "w",
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![1], &[0u8; 4])
                .expect("view"),
        )],
        None,
    )
    .expect("serialise");
    let foreign_path = Path::new("foreign.safetensors");
    match with_config(&foreign, foreign_path, &config) {
        Err(ModelError::NotACheckpoint { path: named, .. }) => assert_eq!(named, foreign_path),
        other => panic!("a foreign file was accepted: {other:?}"),
    }
}
