//! The Python package (`python/`): builds it with maturin into a virtual environment under the
//! target folder and runs its tests (`python/tests`, pytest) against this build's `offsafe`
//! binary. Needs Python 3 with venv and PyPI; without `python3` it says it skipped.

use std::path::PathBuf;
use std::process::Command;

fn run(cmd: &mut Command, what: &str) -> String {
    let o = cmd.output().unwrap_or_else(|e| panic!("{what}: {e}"));
    let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{what} failed:\n{text}");
    text
}

#[test]
fn the_python_package_builds_and_its_tests_pass() {
    if Command::new("python3").arg("--version").output().is_err() {
        eprintln!("skipped: no python3 on this machine, so the Python package cannot be built");
        return;
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let venv = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("python-package");
    let python = venv.join("bin").join("python");
    let requirements = root.join("python").join("requirements-test.txt");
    let stamp = venv.join("requirements-test.txt");
    // Reinstall only when the requirements changed since the environment was made.
    if std::fs::read(&stamp).ok() != std::fs::read(&requirements).ok() {
        run(Command::new("python3").args(["-m", "venv", "--clear"]).arg(&venv), "python3 -m venv");
        run(
            Command::new(&python)
                .args(["-m", "pip", "install", "--quiet", "--disable-pip-version-check", "-r"])
                .arg(&requirements),
            "pip install -r python/requirements-test.txt",
        );
        std::fs::copy(&requirements, &stamp).unwrap();
    }
    let path = format!("{}:{}", venv.join("bin").display(), std::env::var("PATH").unwrap_or_default());
    run(
        Command::new(&python)
            .args(["-m", "maturin", "develop", "--release", "--quiet", "-m"])
            .arg(root.join("python").join("Cargo.toml"))
            .env("VIRTUAL_ENV", &venv)
            .env("PATH", &path),
        "maturin develop --release (the Python package's build)",
    );
    let out = run(
        Command::new(&python)
            .args(["-m", "pytest", "-q", "-p", "no:cacheprovider"])
            .arg(root.join("python").join("tests"))
            .env("OFFSAFE_BIN", env!("CARGO_BIN_EXE_offsafe"))
            .env("PATH", &path),
        "pytest python/tests",
    );
    eprintln!("{out}");
    assert!(out.contains(" passed"), "pytest ran no tests:\n{out}");
}
