//! scripts/gpu_check.sh where there is no GPU (CI, this machine): it says so and exits 3; with a GPU
//! but without the driver's library it names what is missing and exits 3; a bad option exits 2. (The
//! check itself runs only on a GPU machine, from the bundle `--bundle` makes.)

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/gpu_check.sh")
}

fn gpu_check(path: &str, args: &[&str]) -> Output {
    Command::new("bash")
        .arg(script())
        .args(["--bin", env!("CARGO_BIN_EXE_detr-pose")])
        .args(args)
        .env("PATH", path)
        .env_remove("LD_LIBRARY_PATH")
        .output()
        .expect("bash runs")
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).trim().to_string()
}

#[test]
fn without_a_gpu_or_its_libraries_the_check_says_what_is_missing() {
    let system = "/usr/bin:/bin:/usr/sbin:/sbin";
    let has_gpu = ["/usr/bin/nvidia-smi", "/bin/nvidia-smi"]
        .iter()
        .any(|p| Path::new(p).exists());
    if !has_gpu {
        let output = gpu_check(system, &[]);
        assert_eq!(output.status.code(), Some(3), "{output:?}");
        let message = stderr(&output);
        assert_eq!(message.lines().count(), 1, "{message}");
        assert!(message.contains("no NVIDIA GPU here"), "{message}");
    }
    let driverless = std::process::Command::new("sh")
        .args(["-c", "ldconfig -p 2>/dev/null | grep -q libcuda.so"])
        .status()
        .is_ok_and(|s| s.success());
    if !driverless {
        // A GPU that nvidia-smi lists, on a machine without libcuda: named, exit 3, nothing run.
        let dir = tempfile::tempdir().expect("temporary folder");
        let fake = dir.path().join("nvidia-smi");
        std::fs::write(
            &fake,
            "#!/bin/sh\necho 'NVIDIA H100 80GB HBM3, 81559 MiB, 580.65'\n",
        )
        .expect("fake nvidia-smi");
        std::process::Command::new("chmod")
            .args(["+x", fake.to_str().expect("utf-8")])
            .status()
            .expect("chmod");
        let path = format!("{}:{system}", dir.path().display());
        let out = dir.path().join("check");
        let output = gpu_check(&path, &["--out", out.to_str().expect("utf-8")]);
        assert_eq!(output.status.code(), Some(3), "{output:?}");
        let message = stderr(&output);
        assert!(
            message.contains("GPU NVIDIA H100") && message.contains("missing: libcuda.so"),
            "{message}"
        );
        assert!(!out.exists(), "nothing ran");
    }
    let output = gpu_check(system, &["--frobnicate"]);
    assert_eq!(output.status.code(), Some(2));
    assert!(stderr(&output).contains("unknown option --frobnicate"));
}
