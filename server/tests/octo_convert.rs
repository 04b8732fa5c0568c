//! `a4a-server convert` on the tiny Octo checkpoint: the converted directory loads and predicts
//! exactly what the published (msgpack) layout predicts, through `a4a-server predict`.

use std::path::Path;
use std::process::Command;

use anyhow::{Context, Result, ensure};

fn predict(model: &Path, inputs: &Path, out: &Path) -> Result<Vec<u8>> {
    let status = Command::new(env!("CARGO_BIN_EXE_a4a-server"))
        .args(["predict", "--unnorm-key", "bridge_dataset", "--model"])
        .arg(model)
        .arg("--inputs")
        .arg(inputs)
        .arg("--out")
        .arg(out)
        .status()?;
    ensure!(status.success(), "predict failed on {}", model.display());
    Ok(std::fs::read(out)?)
}

#[test]
fn converted_directory_predicts_the_same() -> Result<()> {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/octo");
    let tiny = fixtures.join("octo_tiny");
    let tmp = std::env::temp_dir().join(format!("a4a-octo-convert-{}", std::process::id()));
    let converted = tmp.join("converted");
    let status = Command::new(env!("CARGO_BIN_EXE_a4a-server"))
        .args(["convert", "--from"])
        .arg(&tiny)
        .arg("--to")
        .arg(&converted)
        .status()?;
    ensure!(status.success(), "convert failed");
    ensure!(converted.join("model.safetensors").is_file() && converted.join("tokenizer.json").is_file());
    let inputs = fixtures.join("cases/lang_batch.inputs.safetensors");
    let a = predict(&tiny, &inputs, &tmp.join("a.safetensors"))?;
    let b = predict(&converted, &inputs, &tmp.join("b.safetensors")).context("converted")?;
    ensure!(a == b, "outputs differ");
    let again = Command::new(env!("CARGO_BIN_EXE_a4a-server"))
        .args(["convert", "--from"])
        .arg(&tiny)
        .arg("--to")
        .arg(&converted)
        .output()?;
    ensure!(!again.status.success(), "overwriting must be refused");
    std::fs::remove_dir_all(&tmp)?;
    Ok(())
}
