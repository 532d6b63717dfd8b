//! MAVLink 2 signing keys: read from a file (32 raw bytes or 64 hex digits,
//! mode 0600), never printed.

use std::path::Path;

use super::LinkError;

/// The signature link id of the daemon's packets (the SITL signs as 0, its ground stations as 1).
pub const SIGNING_LINK_ID: u8 = 2;

/// A key file's contents that are no key.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("expected 32 raw bytes or 64 hex digits, found {len} bytes that are neither")]
pub struct KeyFormatError {
    /// Bytes found.
    pub len: usize,
}

/// A MAVLink 2 signing secret (32 bytes; never printed).
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; 32]);

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SigningKey(..)")
    }
}

impl SigningKey {
    /// The key with these 32 bytes.
    pub fn from_bytes(bytes: [u8; 32]) -> SigningKey {
        SigningKey(bytes)
    }

    /// Read a key file: exactly 32 raw bytes, or 64 hexadecimal digits
    /// (surrounding whitespace allowed) — the format of propguard-sitl's
    /// `--signing-key`, and pymavlink's `setup_signing` secret. Refused when
    /// the file cannot be read, is not a regular file, holds anything else, or (on Unix) can be read
    /// or written by group or others (`mode & 0o077 != 0`: `chmod 600` it).
    pub fn read(path: &Path) -> Result<SigningKey, LinkError> {
        let bad = |reason: String| LinkError::Key {
            path: path.to_path_buf(),
            reason,
        };
        // Checked before reading: a device or FIFO (`/dev/zero`) would be read forever.
        let meta = std::fs::metadata(path).map_err(|e| bad(format!("cannot read it: {e}")))?;
        if !meta.is_file() {
            return Err(bad("not a regular file".into()));
        }
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = meta.permissions().mode();
            if mode & 0o077 != 0 {
                return Err(bad(format!(
                    "mode {:04o} lets group or others at the secret; `chmod 600 {}`",
                    mode & 0o7777,
                    path.display()
                )));
            }
        }
        let bytes = std::fs::read(path).map_err(|e| bad(format!("cannot read it: {e}")))?;
        SigningKey::parse(&bytes).map_err(|e| bad(e.to_string()))
    }

    /// The key in a key file's contents (see [`SigningKey::read`]).
    pub fn parse(bytes: &[u8]) -> Result<SigningKey, KeyFormatError> {
        let neither = KeyFormatError { len: bytes.len() };
        let text = std::str::from_utf8(bytes).ok().map(str::trim);
        if let Some(hex) = text.filter(|t| t.len() == 64 && t.bytes().all(|b| b.is_ascii_hexdigit())) {
            let mut key = [0u8; 32];
            for (i, k) in key.iter_mut().enumerate() {
                *k = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).map_err(|_| neither.clone())?;
            }
            return Ok(SigningKey(key));
        }
        <[u8; 32]>::try_from(bytes).map(SigningKey).map_err(|_| neither)
    }

    /// The secret.
    pub fn bytes(&self) -> &[u8; 32] {
        &self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn key_file(tag: &str, contents: &[u8], mode: u32) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("propguard-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(tag);
        std::fs::write(&path, contents).unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
        }
        path
    }

    #[test]
    fn key_files_are_read_and_bad_ones_refused_naming_the_file() {
        let hex = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF\n";
        let k = SigningKey::read(&key_file("hex", hex.as_bytes(), 0o600)).unwrap();
        assert_eq!((k.bytes()[1], k.bytes()[31]), (0x11, 0xff));
        assert_eq!(format!("{k:?}"), "SigningKey(..)", "the secret is never printed");
        let raw = SigningKey::read(&key_file("raw", &[9u8; 32], 0o400)).unwrap();
        assert_eq!(raw.bytes(), &[9u8; 32]);
        let refusals = [
            (key_file("short", b"0011", 0o600), "found 4 bytes"),
            (key_file("long", &[0u8; 33], 0o600), "found 33 bytes"),
            (
                std::env::temp_dir().join("propguard-no-such-key"),
                "cannot read it",
            ),
        ];
        for (path, says) in refusals {
            let e = SigningKey::read(&path).unwrap_err().to_string();
            assert!(e.contains(&path.display().to_string()) && e.contains(says), "{e}");
        }
        #[cfg(unix)]
        for mode in [0o640, 0o604, 0o660, 0o610] {
            let path = key_file(&format!("mode{mode:o}"), &[9u8; 32], mode);
            let e = SigningKey::read(&path).unwrap_err().to_string();
            assert!(
                e.contains(&path.display().to_string())
                    && e.contains(&format!("{mode:04o}"))
                    && e.contains("chmod 600"),
                "{e}"
            );
        }
    }
}
