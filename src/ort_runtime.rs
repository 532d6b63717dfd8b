//! ONNX Runtime, loaded once per process (`ort` with `load-dynamic`: the
//! shared library is opened at run time, so one daemon binary runs on any
//! machine that has the library, and none is linked in).
//!
//! Where it is found, first hit wins, and the log says which
//! ([`RuntimeSource`]):
//! 1. `models.ort_lib` (or `--ort-lib`);
//! 2. `ORT_DYLIB_PATH`;
//! 3. next to the daemon's binary (`libonnxruntime.so*`);
//! 4. the installed package's library folder, `../lib/propguard/` from the
//!    binary (`/usr/bin/propguard` → `/usr/lib/propguard/`);
//! 5. the repository's venv (`scripts/python-env.sh`), from a binary in
//!    `target/<profile>/`: `target/pyenv/lib/python3*/site-packages/onnxruntime/capi/`.
//!
//! In a folder, the file whose name is `libonnxruntime.so` followed by the
//! highest version is taken.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::policy::ModelError;

static RUNTIME: OnceLock<Result<(ort::environment::Environment, Found), RuntimeError>> = OnceLock::new();

/// Why ONNX Runtime could not be loaded (kept once per process).
#[derive(Debug, Clone, thiserror::Error)]
pub enum RuntimeError {
    /// The library file is not there.
    #[error("{0} does not exist")]
    Missing(PathBuf),
    /// ONNX Runtime refused it.
    #[error("{0}")]
    Ort(String),
}

/// Where the library came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RuntimeSource {
    /// `models.ort_lib` or `--ort-lib`.
    Configured,
    /// The `ORT_DYLIB_PATH` environment variable.
    Environment,
    /// The daemon binary's folder.
    BesideBinary,
    /// The installed package's library folder.
    Package,
    /// The repository's Python venv.
    RepositoryVenv,
}

impl RuntimeSource {
    /// For logs.
    pub fn as_str(self) -> &'static str {
        match self {
            RuntimeSource::Configured => "models.ort_lib",
            RuntimeSource::Environment => "ORT_DYLIB_PATH",
            RuntimeSource::BesideBinary => "next to the binary",
            RuntimeSource::Package => "the package's library folder",
            RuntimeSource::RepositoryVenv => "the repository's venv (target/pyenv)",
        }
    }
}

/// A library found, and where.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Found {
    /// The file.
    pub path: PathBuf,
    /// Which rule found it.
    pub source: RuntimeSource,
}

/// No library was named and none was found beside the binary.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("no library given (models.ort_lib, ORT_DYLIB_PATH) and none in {looked:?}")]
pub struct NotFound {
    /// The folders searched, in order.
    pub looked: Vec<String>,
}

/// The library to load: `configured`, else `ORT_DYLIB_PATH` (`env`), else
/// the first found beside `exe` (the running binary). `Err` lists where it
/// was looked for.
pub fn locate(
    configured: Option<&Path>,
    env: Option<PathBuf>,
    exe: Option<&Path>,
) -> Result<Found, NotFound> {
    if let Some(p) = configured {
        return Ok(Found {
            path: p.to_path_buf(),
            source: RuntimeSource::Configured,
        });
    }
    if let Some(p) = env.filter(|p| !p.as_os_str().is_empty()) {
        return Ok(Found {
            path: p,
            source: RuntimeSource::Environment,
        });
    }
    let folders = exe.and_then(Path::parent).map(search_folders).unwrap_or_default();
    for (dir, source) in &folders {
        if let Some(path) = newest_library(dir) {
            return Ok(Found {
                path,
                source: *source,
            });
        }
    }
    let looked: Vec<String> = folders.iter().map(|(d, _)| d.display().to_string()).collect();
    Err(NotFound { looked })
}

/// The folders searched beside a binary in `bin_dir`, in order.
fn search_folders(bin_dir: &Path) -> Vec<(PathBuf, RuntimeSource)> {
    let mut folders = vec![
        (bin_dir.to_path_buf(), RuntimeSource::BesideBinary),
        (bin_dir.join("../lib/propguard"), RuntimeSource::Package),
    ];
    // target/<profile>/propguard → target/pyenv/lib/python3.*/site-packages/onnxruntime/capi
    let lib = bin_dir.join("../pyenv/lib");
    let mut pythons: Vec<PathBuf> = std::fs::read_dir(&lib)
        .map(|rd| {
            rd.filter_map(Result::ok)
                .map(|e| e.path())
                .filter(|p| {
                    p.file_name()
                        .is_some_and(|n| n.to_string_lossy().starts_with("python3"))
                })
                .collect()
        })
        .unwrap_or_default();
    pythons.sort();
    folders.extend(pythons.into_iter().rev().map(|p| {
        (
            p.join("site-packages/onnxruntime/capi"),
            RuntimeSource::RepositoryVenv,
        )
    }));
    folders
}

/// The `libonnxruntime.so*` of `dir` with the highest version, if any.
fn newest_library(dir: &Path) -> Option<PathBuf> {
    let version = |name: &str| -> Option<Vec<u32>> {
        let rest = name.strip_prefix("libonnxruntime.so")?;
        if rest.is_empty() {
            return Some(Vec::new());
        }
        rest.strip_prefix('.')?
            .split('.')
            .map(|p| p.parse().ok())
            .collect()
    };
    std::fs::read_dir(dir)
        .ok()?
        .filter_map(Result::ok)
        .filter_map(|e| {
            let v = version(&e.file_name().to_string_lossy())?;
            e.path().is_file().then(|| (v, e.path()))
        })
        .max()
        .map(|(_, p)| p.canonicalize().unwrap_or(p))
}

/// The library this process loaded, if it has.
pub fn loaded() -> Option<Found> {
    match RUNTIME.get() {
        Some(Ok((_, found))) => Some(found.clone()),
        _ => None,
    }
}

/// Load ONNX Runtime once per process from `lib`, or as [`locate`] finds it.
pub fn init_runtime(lib: Option<&Path>) -> Result<ort::environment::Environment, ModelError> {
    if let Some(Ok((env, _))) = RUNTIME.get() {
        return Ok(env.clone());
    }
    let exe = std::env::current_exe().ok();
    let found = locate(
        lib,
        std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from),
        exe.as_deref(),
    )
    .map_err(|e| ModelError::Runtime {
        path: PathBuf::new(),
        reason: e.to_string(),
    })?;
    let result = RUNTIME.get_or_init(|| {
        if !found.path.is_file() {
            return Err(RuntimeError::Missing(found.path.clone()));
        }
        let builder = ort::init_from(&found.path).map_err(|e| RuntimeError::Ort(e.to_string()))?;
        let env = builder
            .with_name("propguard")
            .build()
            .map_err(|e| RuntimeError::Ort(e.to_string()))?;
        tracing::info!(path = %found.path.display(), from = found.source.as_str(), "ONNX Runtime loaded");
        Ok((env, found.clone()))
    });
    match result {
        Ok((env, _)) => Ok(env.clone()),
        Err(e) => Err(ModelError::Runtime {
            path: found.path,
            reason: e.to_string(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("propguard-ort-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_named_library_wins_then_the_environment_then_the_folders_in_order() {
        let root = dir("order");
        let bin = root.join("bin");
        let pkg = root.join("lib/propguard");
        std::fs::create_dir_all(&bin).unwrap();
        std::fs::create_dir_all(&pkg).unwrap();
        let exe = bin.join("propguard");
        let named = Path::new("/somewhere/libonnxruntime.so");
        let f = locate(Some(named), Some("/env/lib.so".into()), Some(&exe)).unwrap();
        assert_eq!((f.path.as_path(), f.source), (named, RuntimeSource::Configured));
        let f = locate(None, Some("/env/lib.so".into()), Some(&exe)).unwrap();
        assert_eq!(f.source, RuntimeSource::Environment);
        let e = locate(None, None, Some(&exe)).unwrap_err().to_string();
        assert!(
            e.contains("no library given") && e.contains("lib/propguard"),
            "{e}"
        );
        for v in [
            "libonnxruntime.so.1.9.0",
            "libonnxruntime.so.1.32.0",
            "libonnxruntime.so.1.32.0.txt",
        ] {
            std::fs::write(pkg.join(v), b"").unwrap();
        }
        let f = locate(None, Some("".into()), Some(&exe)).unwrap();
        assert_eq!(f.source, RuntimeSource::Package);
        assert_eq!(
            f.path.file_name().unwrap(),
            "libonnxruntime.so.1.32.0",
            "the highest version"
        );
        std::fs::write(bin.join("libonnxruntime.so"), b"").unwrap();
        assert_eq!(
            locate(None, None, Some(&exe)).unwrap().source,
            RuntimeSource::BesideBinary
        );
        let _ = std::fs::remove_dir_all(root);
    }

    #[test]
    fn a_binary_in_target_finds_the_repositorys_venv() {
        let root = dir("venv");
        let bin = root.join("target/release");
        let capi = root.join("target/pyenv/lib/python3.11/site-packages/onnxruntime/capi");
        std::fs::create_dir_all(&bin).unwrap();
        std::fs::create_dir_all(&capi).unwrap();
        std::fs::write(capi.join("libonnxruntime.so.1.32.0"), b"").unwrap();
        let f = locate(None, None, Some(&bin.join("propguard"))).unwrap();
        assert_eq!(f.source, RuntimeSource::RepositoryVenv);
        assert!(
            f.path.ends_with("capi/libonnxruntime.so.1.32.0"),
            "{}",
            f.path.display()
        );
        let _ = std::fs::remove_dir_all(root);
    }
}
