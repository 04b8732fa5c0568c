//! `--device cuda:0` on a binary that cannot use it ends the process with one line, even with
//! backtraces enabled. (tests/cuda_build.sh checks the same for the CUDA build on a machine
//! without a GPU.)

use std::process::Command;

#[cfg(not(feature = "cuda"))]
#[test]
fn cuda_device_in_a_cpu_build_fails_in_one_line() {
    let output = Command::new(env!("CARGO_BIN_EXE_a4a-server"))
        .args(["serve", "--no-metrics", "--addr", "127.0.0.1:0", "--device", "cuda:0"])
        .env("RUST_BACKTRACE", "1")
        .env("RUST_LOG", "off")
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(1), "{output:?}");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    assert!(stderr.starts_with("Error: device \"cuda:0\": this a4a-server was built without cuda support"), "{stderr}");
    assert!(output.stdout.is_empty());
}

#[test]
fn unknown_device_is_named() {
    let output = Command::new(env!("CARGO_BIN_EXE_a4a-server"))
        .args(["serve", "--no-metrics", "--addr", "127.0.0.1:0", "--device", "tpu:0"])
        .env("RUST_BACKTRACE", "1")
        .env("RUST_LOG", "off")
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(1), "{output:?}");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(stderr.trim_end(), "Error: device \"tpu:0\": expected cpu or cuda:N", "{stderr}");
}
