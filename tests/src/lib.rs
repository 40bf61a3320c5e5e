//! Integration tests live in tests/tests/. This library holds what several of them share: the
//! way to the Python MCAP clients (tools/setup-python.sh installs them).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The repository root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The Python that has the pinned MCAP clients: `$LDVNAV_PYTHON`, else `<repo>/.venv/bin/python`.
/// Panics, failing the test, when neither exists: the clients are part of the test suite, not
/// an optional extra.
pub fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("LDVNAV_PYTHON") {
        let p = PathBuf::from(p);
        assert!(
            p.exists(),
            "LDVNAV_PYTHON={} does not exist; unset it or run tools/setup-python.sh",
            p.display()
        );
        return p;
    }
    let venv = repo_root().join(".venv/bin/python");
    assert!(
        venv.exists(),
        "no Python MCAP clients: {} is missing and LDVNAV_PYTHON is unset. \
         Run tools/setup-python.sh (or tools/test.sh, which runs it first).",
        venv.display()
    );
    venv
}

/// Runs tests/python/mcap_clients.py with `args`.
pub fn mcap_clients(args: &[&str]) -> Output {
    let script = repo_root().join("tests/python/mcap_clients.py");
    Command::new(python())
        .arg(script)
        .args(args)
        .output()
        .expect("cannot start the Python MCAP clients")
}

/// Every message of `file` as Python's `mcap` + `mcap-ros2-support` decode it (see the
/// script's documentation for the JSON shape).
pub fn python_decode(file: &Path) -> serde_json::Value {
    let path = file.to_str().expect("UTF-8 path");
    let out = mcap_clients(&["decode", path]);
    assert!(
        out.status.success(),
        "python decode of {path} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the decode script prints one JSON object")
}

/// `pymcap-cli ARGS`: exit code and combined output.
pub fn pymcap(args: &[&str]) -> (i32, String) {
    let mut all = vec!["pymcap"];
    all.extend_from_slice(args);
    let out = mcap_clients(&all);
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.code().unwrap_or(-1), text)
}

/// The decoded messages of one topic (empty when the topic is absent).
pub fn messages<'a>(decoded: &'a serde_json::Value, topic: &str) -> &'a [serde_json::Value] {
    decoded["channels"][topic]["messages"]
        .as_array()
        .map(Vec::as_slice)
        .unwrap_or(&[])
}

/// A file under the repository's config/ directory, e.g. `config_path("scenarios", "smoke.toml")`.
pub fn config_path(dir: &str, name: &str) -> PathBuf {
    repo_root().join("config").join(dir).join(name)
}
