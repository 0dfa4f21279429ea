//! Running the `nodrift3r` binary in tests: the tiny bundled model, scratch folders, and the checks of a clean failure.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_nodrift3r"))
}

pub fn repo(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)
}

pub fn tiny_model() -> PathBuf {
    repo("fixtures/da3/anyview")
}

pub fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("nodrift3r-cli-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub fn reconstruct(inputs: &[&Path], model: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut c = bin();
    c.arg("reconstruct");
    for i in inputs {
        c.arg(i);
    }
    c.arg("--model").arg(model).arg("-o").arg(out).args(["--process-res", "98", "--threads", "2"]).args(extra);
    c.output().unwrap()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A failed run: non-zero exit, no panic, one message that contains every `needle`, nothing written.
pub fn assert_clean_failure(o: &Output, out: &Path, needles: &[&str]) {
    let err = stderr(o);
    assert!(!o.status.success(), "expected failure, got success; stderr: {err}");
    assert_eq!(o.status.code(), Some(1), "exit code; stderr: {err}");
    assert!(!err.contains("panicked"), "panic: {err}");
    for n in needles {
        assert!(err.contains(n), "message lacks `{n}`: {err}");
    }
    if out.exists() {
        let left: Vec<_> = std::fs::read_dir(out).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert!(left.is_empty(), "a failed run left files: {left:?}");
    }
}
