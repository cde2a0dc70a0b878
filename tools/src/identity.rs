//! Which model computed a descriptor map: its name and the SHA-256 digest of its file, kept
//! with every `.npy` the CLI (and the Python package) writes, so that `match` can refuse two
//! maps of different models (FORMAT.md §3.1).
//!
//! The identity lives in a sidecar `X.npy.json` beside `X.npy`, not in the `.npy` header:
//! NumPy's reader refuses a header dictionary with any key beyond `descr`, `fortran_order` and
//! `shape` ("Header does not contain the correct keys"), and a comment after the dictionary,
//! which NumPy's `literal_eval` skips, is refused by other readers (the `npyz` crate's). The
//! sidecar records the SHA-256 of the `.npy` file it describes, so a sidecar left behind by an
//! older `.npy` is detected, never trusted. The `.npy` is written first and the sidecar second,
//! each atomically: a reader sees the new `.npy` with the new sidecar, or a `.npy` whose sidecar
//! is missing or stale (identity unknown), never a wrong identity.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::atomic::write_bytes_atomic;
use crate::npy::{descriptors_from_bytes, encode_descriptors, AnyDescriptorMap, NpyError};

/// The `format` field of every sidecar.
pub const SIDECAR_FORMAT: &str = "autoscaler-descriptors";
/// The sidecar layout version this crate writes and reads.
pub const SIDECAR_VERSION: u32 = 1;

/// A model's identity: a name for people and a digest for the check.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelIdentity {
    /// The file stem of the model (or the embedded model's name); informative only.
    pub name: String,
    /// `sha256:` and 64 lower-case hex digits of the model's bytes: the `.asq` blob for the
    /// int8 engine; the `.safetensors` weights followed by the `.json` config for the f32
    /// reference. Two maps are of the same model exactly when their digests are equal.
    pub digest: String,
}

impl ModelIdentity {
    /// The identity of a model made of `parts` (hashed one after the other).
    pub fn of_parts(name: &str, parts: &[&[u8]]) -> Self {
        let mut hasher = Sha256::new();
        for part in parts {
            hasher.update(part);
        }
        ModelIdentity {
            name: name.to_string(),
            digest: format!("sha256:{}", hex(&hasher.finalize())),
        }
    }

    /// `name (sha256:0123456789ab)`: the name and the first 12 hex digits, for messages.
    pub fn short(&self) -> String {
        let digits = self.digest.strip_prefix("sha256:").unwrap_or(&self.digest);
        format!("{} (sha256:{})", self.name, &digits[..digits.len().min(12)])
    }
}

impl fmt::Display for ModelIdentity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.short())
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// `sha256:` and the hex SHA-256 of `bytes`.
pub fn sha256(bytes: &[u8]) -> String {
    format!("sha256:{}", hex(&Sha256::digest(bytes)))
}

/// The sidecar `X.npy.json` of a descriptor map `X.npy` (FORMAT.md §3.1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sidecar {
    /// Always [`SIDECAR_FORMAT`].
    pub format: String,
    /// [`SIDECAR_VERSION`].
    pub version: u32,
    /// The model that computed the descriptors.
    pub model: ModelIdentity,
    /// `int8` or `float32`, as in the `.npy`.
    pub dtype: String,
    /// `[H, W, C]`, as in the `.npy`.
    pub shape: [usize; 3],
    /// The real value of one int8 step (`Model::descriptor_scale`) for int8 maps and for float
    /// maps made from them; `None` for the f32 reference's.
    pub descriptor_scale: Option<f32>,
    /// `sha256:` and the hex SHA-256 of the whole `.npy` file this sidecar describes.
    pub npy_sha256: String,
}

/// Where the identity of a map read from a `.npy` stands.
#[derive(Clone, Debug, PartialEq)]
pub enum Provenance {
    /// The sidecar is present and describes this very file.
    Known(Sidecar),
    /// No usable sidecar; `reason` says why (for a warning).
    Unknown {
        /// E.g. `no sidecar a.npy.json`, or that the sidecar describes another file.
        reason: String,
    },
}

impl Provenance {
    /// The model, when known.
    pub fn model(&self) -> Option<&ModelIdentity> {
        match self {
            Provenance::Known(sidecar) => Some(&sidecar.model),
            Provenance::Unknown { .. } => None,
        }
    }
}

/// `X.npy` → `X.npy.json`.
pub fn sidecar_path(npy: &Path) -> PathBuf {
    let mut name = npy.as_os_str().to_os_string();
    name.push(".json");
    PathBuf::from(name)
}

/// Writes `map` to `path` as `.npy` and its sidecar beside it, each atomically, the `.npy`
/// first.
///
/// # Errors
/// I/O errors, naming the file.
pub fn write_identified(
    path: &Path,
    map: &AnyDescriptorMap,
    model: &ModelIdentity,
    descriptor_scale: Option<f32>,
) -> Result<(), String> {
    let bytes = encode_descriptors(map).map_err(|e| format!("{}: {e}", path.display()))?;
    let (w, h, c) = map.shape();
    let sidecar = Sidecar {
        format: SIDECAR_FORMAT.to_string(),
        version: SIDECAR_VERSION,
        model: model.clone(),
        dtype: map.dtype_name().to_string(),
        shape: [h, w, c],
        descriptor_scale,
        npy_sha256: sha256(&bytes),
    };
    let mut text = serde_json::to_string_pretty(&sidecar).map_err(|e| e.to_string())?;
    text.push('\n');
    write_bytes_atomic(path, &bytes).map_err(|e| format!("{}: {e}", path.display()))?;
    let side = sidecar_path(path);
    write_bytes_atomic(&side, text.as_bytes()).map_err(|e| format!("{}: {e}", side.display()))
}

/// The provenance of the `.npy` whose bytes are `npy_bytes`, from the sidecar beside `path`.
pub fn provenance_of(path: &Path, npy_bytes: &[u8]) -> Provenance {
    let side = sidecar_path(path);
    let unknown = |reason: String| Provenance::Unknown { reason };
    let text = match std::fs::read_to_string(&side) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return unknown(format!("no sidecar {}", side.display()))
        }
        Err(e) => return unknown(format!("{}: {e}", side.display())),
    };
    let sidecar: Sidecar = match serde_json::from_str(&text) {
        Ok(sidecar) => sidecar,
        Err(e) => return unknown(format!("{}: not a descriptor sidecar: {e}", side.display())),
    };
    if sidecar.format != SIDECAR_FORMAT || sidecar.version != SIDECAR_VERSION {
        return unknown(format!(
            "{}: format {} version {}, expected {SIDECAR_FORMAT} version {SIDECAR_VERSION}",
            side.display(),
            sidecar.format,
            sidecar.version
        ));
    }
    if sidecar.npy_sha256 != sha256(npy_bytes) {
        return unknown(format!(
            "{} describes another version of {} (the .npy changed since)",
            side.display(),
            path.display()
        ));
    }
    Provenance::Known(sidecar)
}

/// Reads a descriptor `.npy` ([`crate::npy::read_descriptors`]) and its provenance.
///
/// # Errors
/// As [`crate::npy::read_descriptors`]; a missing or stale sidecar is not an error but
/// [`Provenance::Unknown`].
pub fn read_identified(path: &Path) -> Result<(AnyDescriptorMap, Provenance), NpyError> {
    let bytes = std::fs::read(path).map_err(|source| NpyError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let map = descriptors_from_bytes(&bytes, path)?;
    Ok((map, provenance_of(path, &bytes)))
}

/// The rule `match` applies to two maps: different models are an error; one known and one
/// unknown is a warning (returned); two unknown (plain arrays, files from elsewhere) pass.
/// `label_a` and `label_b` name the maps in the messages.
///
/// # Errors
/// The message naming both models, when both are known and their digests differ.
pub fn check_same_model(
    a: Option<&ModelIdentity>,
    b: Option<&ModelIdentity>,
    label_a: &str,
    label_b: &str,
) -> Result<Option<String>, String> {
    match (a, b) {
        (Some(a), Some(b)) if a.digest != b.digest => Err(format!(
            "{label_a} was described by model {a} but {label_b} by model {b}: descriptors of \
             different models cannot be matched"
        )),
        (Some(_), Some(_)) | (None, None) => Ok(None),
        (Some(known), None) | (None, Some(known)) => {
            let (unknown_label, known_label) = if a.is_some() {
                (label_b, label_a)
            } else {
                (label_a, label_b)
            };
            Ok(Some(format!(
                "warning: {unknown_label} carries no model identity, so it cannot be checked \
                 against {known_label}'s model {known}"
            )))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matching::DescriptorMap;

    fn map() -> AnyDescriptorMap {
        AnyDescriptorMap::Int8(DescriptorMap::new(2, 1, 3, vec![1, -2, 3, 4, 5, -6]).unwrap())
    }

    #[test]
    fn digest_is_sha256_of_the_parts() {
        // SHA-256("abc"), FIPS 180-2 appendix B.1.
        let id = ModelIdentity::of_parts("m", &[b"a", b"bc"]);
        assert_eq!(
            id.digest,
            "sha256:ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        assert_eq!(id.short(), "m (sha256:ba7816bf8f01)");
    }

    #[test]
    fn sidecar_round_trip_and_staleness() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.npy");
        let id = ModelIdentity::of_parts("m", &[b"blob"]);
        write_identified(&path, &map(), &id, Some(0.5)).unwrap();
        assert_eq!(
            std::fs::read(&path).unwrap(),
            encode_descriptors(&map()).unwrap()
        );
        let (read, provenance) = read_identified(&path).unwrap();
        assert_eq!(read, map());
        let Provenance::Known(sidecar) = &provenance else {
            panic!("{provenance:?}")
        };
        assert_eq!(sidecar.model, id);
        assert_eq!(sidecar.shape, [1, 2, 3]);
        assert_eq!(sidecar.dtype, "int8");
        assert_eq!(sidecar.descriptor_scale, Some(0.5));

        // Another .npy written over the file without its sidecar: the old sidecar is stale.
        crate::npy::write_descriptors(
            &path,
            &AnyDescriptorMap::Int8(DescriptorMap::new(1, 1, 1, vec![9]).unwrap()),
        )
        .unwrap();
        let (_, provenance) = read_identified(&path).unwrap();
        assert!(
            matches!(&provenance, Provenance::Unknown { reason } if reason.contains("changed")),
            "{provenance:?}"
        );
        std::fs::write(sidecar_path(&path), "{").unwrap();
        let (_, provenance) = read_identified(&path).unwrap();
        assert!(matches!(provenance, Provenance::Unknown { .. }));
        std::fs::remove_file(sidecar_path(&path)).unwrap();
        let (_, provenance) = read_identified(&path).unwrap();
        assert!(
            matches!(&provenance, Provenance::Unknown { reason } if reason.contains("no sidecar")),
            "{provenance:?}"
        );
    }

    #[test]
    fn same_model_rule() {
        let a = ModelIdentity::of_parts("a", &[b"1"]);
        let a2 = ModelIdentity::of_parts("renamed", &[b"1"]);
        let b = ModelIdentity::of_parts("b", &[b"2"]);
        assert_eq!(check_same_model(Some(&a), Some(&a2), "A", "B"), Ok(None));
        assert_eq!(check_same_model(None, None, "A", "B"), Ok(None));
        let error = check_same_model(Some(&a), Some(&b), "A", "B").unwrap_err();
        assert!(
            error.contains("A was described by model a (sha256:") && error.contains("by model b"),
            "{error}"
        );
        let warning = check_same_model(None, Some(&b), "A", "B").unwrap().unwrap();
        assert!(
            warning.contains("A carries no model identity") && warning.contains("B's model b"),
            "{warning}"
        );
    }
}
