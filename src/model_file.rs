//! The identified residual model's file: read at start, written (atomically:
//! a temporary file renamed over it) each time the daemon's in-flight
//! identification puts a new model in use, so a killed daemon loses at most
//! the data since the last solve.

use std::path::{Path, PathBuf};

use propguard_core::detect::{Identified, ResidualModel};

use propguard_core::identification::{SavedModel, SavedModelError, SAVED_MODEL_FORMAT};

/// Where one vehicle's identified model lives.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelFile {
    /// The file.
    pub path: PathBuf,
    /// The airframe's name (written into the file, for people).
    pub airframe: String,
    /// The nominal model the identification starts from (a file identified
    /// around another is not used).
    pub nominal: ResidualModel,
}

/// Why a model file was not read.
#[derive(Debug, thiserror::Error)]
pub enum ModelFileError {
    /// It could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// It is not a usable model.
    #[error("{}: {source}", path.display())]
    Model {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        source: SavedModelError,
    },
}

impl ModelFile {
    /// The saved identification, `Ok(None)` when there is no file yet.
    pub fn load(&self) -> Result<Option<Identified>, ModelFileError> {
        let text = match std::fs::read_to_string(&self.path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(source) => {
                return Err(ModelFileError::Io {
                    path: self.path.clone(),
                    source,
                })
            }
        };
        SavedModel::parse(&text, &self.nominal)
            .map(|s| Some(s.identified))
            .map_err(|source| ModelFileError::Model {
                path: self.path.clone(),
                source,
            })
    }

    /// Write `identified` (to a temporary file beside it, then renamed over it).
    pub fn save(&self, identified: &Identified) -> std::io::Result<()> {
        let saved = SavedModel {
            format: SAVED_MODEL_FORMAT.into(),
            airframe: self.airframe.clone(),
            nominal: self.nominal.clone(),
            identified: identified.clone(),
        };
        let tmp = temporary(&self.path);
        std::fs::write(&tmp, saved.to_json() + "\n")?;
        std::fs::rename(&tmp, &self.path)
    }
}

fn temporary(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp");
    path.with_file_name(name)
}
