//! Saving and loading networks and arbitrary named tensors as safetensors.
//!
//! File layout (safetensors, all tensors `F32`, little-endian):
//! - metadata `format = "policies/v1"`, `kind = "policy" | "value"`, `config = <JSON of
//!   PolicyConfig / ValueConfig>`, and for a policy optionally `observation_layout = <what
//!   the observation holds, as the training environment described it>`
//!   ([`Policy::observation_layout`]);
//! - every trainable variable under its name (see the crate docs), plus `obs_norm.mean (n,)`
//!   and `obs_norm.std (n,)`.
//!
//! Writes are atomic ([`write_atomic`]): the bytes go to a temporary file in the same directory
//! which is then renamed over the target, so a reader never sees half a file; temporaries of a
//! killed writer are removed by [`remove_stale_temporaries`].
//!
//! Loading refuses a NaN or infinite entry in any tensor, and (through the configs' `validate`)
//! sizes beyond [`crate::config::MAX_WIDTH`] and the other limits before allocating.
//!
//! A learner can checkpoint extra state (e.g. AdamW moments) with [`save_tensors`] /
//! [`load_tensors`] under its own names and metadata, in a separate file or alongside.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

use crate::arch::Policy;
use crate::config::{PolicyConfig, ValueConfig};
use crate::error::{PolicyError, Result};
use crate::layers::ObsNormalizer;
use crate::policy::{ConditionedPolicy, ValueFunction};
use crate::value::ValueNet;

/// The file format's names, defined once in `ucnc-deploy` (which reads the same files):
/// `FORMAT` (`"policies/v1"`, the `format` metadata value), `OBS_NORM_MEAN`
/// (`"obs_norm.mean"`) and `OBS_NORM_STD` (`"obs_norm.std"`), the saved normalizer.
pub use ::deploy::{FORMAT, OBS_NORM_MEAN, OBS_NORM_STD};

fn p2s(p: &Path) -> String {
    p.display().to_string()
}

/// Writes `tensors` (converted to `F32`) and `metadata` to `path` atomically.
pub fn save_tensors(
    path: impl AsRef<Path>,
    tensors: &[(String, Tensor)],
    metadata: HashMap<String, String>,
) -> Result<()> {
    let path = path.as_ref();
    let f32s: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(n, t)| Ok((n.clone(), t.to_dtype(DType::F32)?)))
        .collect::<Result<_>>()?;
    let data = serialize_tensors(path, &f32s, Some(metadata))?;
    write_atomic(path, &data)
}

/// The safetensors bytes of `tensors` (dtypes `F32`, `F64` and `U8` are kept as they are) with
/// optional `metadata`; `path` only names the file in errors.
pub fn serialize_tensors(
    path: &Path,
    tensors: &[(String, Tensor)],
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>> {
    let fmt = |reason: String| PolicyError::Format {
        path: p2s(path),
        reason,
    };
    let mut raw: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let flat = t.flatten_all()?;
        let (dtype, bytes): (Dtype, Vec<u8>) = match t.dtype() {
            DType::F32 => (Dtype::F32, le_bytes(&flat, f32::to_le_bytes)?),
            DType::F64 => (Dtype::F64, le_bytes(&flat, f64::to_le_bytes)?),
            DType::U8 => (Dtype::U8, flat.to_vec1::<u8>()?),
            other => return Err(fmt(format!("tensor `{name}`: unsupported dtype {other:?}"))),
        };
        raw.push((name.as_str(), dtype, t.dims().to_vec(), bytes));
    }
    let mut views = Vec::with_capacity(raw.len());
    for (name, dtype, shape, bytes) in &raw {
        let view = TensorView::new(*dtype, shape.clone(), bytes).map_err(|e| fmt(e.to_string()))?;
        views.push((*name, view));
    }
    safetensors::serialize(views, &metadata).map_err(|e| fmt(e.to_string()))
}

/// The little-endian bytes of a flat tensor's entries of type `T` (`to_le` of each entry).
fn le_bytes<T: candle_core::WithDType, const N: usize>(
    flat: &Tensor,
    to_le: fn(T) -> [u8; N],
) -> candle_core::Result<Vec<u8>> {
    Ok(flat.to_vec1::<T>()?.into_iter().flat_map(to_le).collect())
}

/// Suffix of the temporary files of [`write_atomic`]: `.<file name>.tmp.<pid>`.
const TMP_MARK: &str = ".tmp.";

/// The temporary file [`write_atomic`] uses for `path` in this process:
/// `<dir>/.<file name>.tmp.<pid>` (hidden, in the same folder so the rename is atomic).
pub fn temp_path_for(path: &Path) -> PathBuf {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let file_name = path
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_else(|| "file".into());
    dir.join(format!(".{file_name}{TMP_MARK}{}", std::process::id()))
}

/// Writes `data` to `path` atomically: the bytes go to [`temp_path_for`]`(path)`, are flushed
/// to disk, and the temporary file is renamed over `path`, so a reader (or a process killed
/// mid-write) never sees half a file. On failure the temporary file is removed; one left by a
/// killed process is removed by [`remove_stale_temporaries`].
///
/// This is the workspace's one atomic write (policy files, checkpoints, run-folder configs).
pub fn write_atomic(path: impl AsRef<Path>, data: &[u8]) -> Result<()> {
    use std::io::Write;
    let path = path.as_ref();
    let tmp = temp_path_for(path);
    let io = |e| PolicyError::Io {
        path: p2s(path),
        source: e,
    };
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(data)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    written.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io(e)
    })
}

/// Whether process `pid` is alive (Linux: `/proc/<pid>` exists; elsewhere: assumed dead unless
/// it is this process, so only call this on a folder the caller has locked).
fn process_alive(pid: u32) -> bool {
    if pid == std::process::id() {
        return true;
    }
    if cfg!(target_os = "linux") {
        Path::new("/proc").join(pid.to_string()).exists()
    } else {
        false
    }
}

/// Removes the temporaries [`write_atomic`] left in `dir` when its process was killed mid-write
/// (`.<name>.tmp.<pid>` of a process that is no longer alive); returns the removed paths. Files
/// of other names are never touched.
pub fn remove_stale_temporaries(dir: impl AsRef<Path>) -> Result<Vec<PathBuf>> {
    let dir = dir.as_ref();
    let io = |e| PolicyError::Io {
        path: p2s(dir),
        source: e,
    };
    let mut removed = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let entry = entry.map_err(io)?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(rest) = name.strip_prefix('.') else {
            continue;
        };
        let Some((_, pid)) = rest.rsplit_once(TMP_MARK) else {
            continue;
        };
        let Ok(pid) = pid.parse::<u32>() else {
            continue;
        };
        if !process_alive(pid) && entry.file_type().map_err(io)?.is_file() {
            std::fs::remove_file(entry.path()).map_err(io)?;
            removed.push(entry.path());
        }
    }
    Ok(removed)
}

/// A loaded file: its tensors (in file order) and metadata.
#[derive(Debug, Clone)]
pub struct TensorFile {
    /// Name -> tensor (CPU, `F32`).
    pub tensors: HashMap<String, Tensor>,
    /// The metadata map (empty if the file has none).
    pub metadata: HashMap<String, String>,
}

/// Reads every tensor and the metadata of a safetensors file. Errors on I/O failure, a
/// truncated or otherwise invalid file, a tensor that is not `F32`, or a NaN / infinite entry
/// ([`PolicyError::NonFinite`], naming the tensor: a network with such a weight computes NaN
/// actions, which would look like an ordinary crash).
pub fn load_tensors(path: impl AsRef<Path>) -> Result<TensorFile> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| PolicyError::Io {
        path: p2s(path),
        source: e,
    })?;
    load_tensors_from_bytes(&bytes, path)
}

/// [`load_tensors`] on a file's bytes already in memory (e.g. embedded with `include_bytes!`);
/// `path` only names the file in errors.
pub fn load_tensors_from_bytes(bytes: &[u8], path: impl AsRef<Path>) -> Result<TensorFile> {
    let path = path.as_ref();
    let fmt = |e: safetensors::SafeTensorError| PolicyError::Format {
        path: p2s(path),
        reason: e.to_string(),
    };
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(fmt)?;
    let st = SafeTensors::deserialize(bytes).map_err(fmt)?;
    let mut tensors = HashMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(PolicyError::TensorShape {
                path: p2s(path),
                name,
                expected: view.shape().to_vec(),
                found: view.shape().to_vec(),
                dtype: format!("{:?}", view.dtype()),
            });
        }
        let data: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if let Some((index, value)) = data.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            return Err(PolicyError::NonFinite {
                path: p2s(path),
                name,
                index,
                value: *value,
            });
        }
        let t = Tensor::from_vec(data, view.shape(), &Device::Cpu)?;
        tensors.insert(name, t);
    }
    Ok(TensorFile {
        tensors,
        metadata: meta.metadata().clone().unwrap_or_default(),
    })
}

/// A config the file's metadata describes but [`PolicyConfig::validate`] refuses (e.g. a width
/// beyond [`crate::config::MAX_WIDTH`]) as a metadata error naming the file.
fn in_file(e: PolicyError, path: &Path) -> PolicyError {
    match e {
        PolicyError::InvalidConfig(reason) => PolicyError::Metadata {
            path: p2s(path),
            key: "config",
            reason,
        },
        other => other,
    }
}

fn meta_get<'a>(f: &'a TensorFile, path: &Path, key: &'static str) -> Result<&'a str> {
    f.metadata
        .get(key)
        .map(|s| s.as_str())
        .ok_or_else(|| PolicyError::Metadata {
            path: p2s(path),
            key,
            reason: "missing".into(),
        })
}

fn check_header(f: &TensorFile, path: &Path, kind: &str) -> Result<String> {
    let format = meta_get(f, path, "format")?;
    if format != FORMAT {
        return Err(PolicyError::Metadata {
            path: p2s(path),
            key: "format",
            reason: format!("`{format}`, expected `{FORMAT}`"),
        });
    }
    let found = meta_get(f, path, "kind")?;
    if found != kind {
        return Err(PolicyError::WrongKind {
            path: p2s(path),
            expected: kind.into(),
            found: found.into(),
        });
    }
    Ok(meta_get(f, path, "config")?.to_string())
}

/// Copies the file's tensors into `vars` (every var must be present with its shape, and the
/// file may hold nothing else besides the normalizer) and returns the normalizer.
fn restore(
    f: &TensorFile,
    path: &Path,
    vars: &[(String, candle_core::Var)],
    obs_dim: usize,
) -> Result<ObsNormalizer> {
    let get = |name: &str, shape: &[usize]| -> Result<&Tensor> {
        let t = f
            .tensors
            .get(name)
            .ok_or_else(|| PolicyError::MissingTensor {
                path: p2s(path),
                name: name.into(),
            })?;
        if t.dims() != shape {
            return Err(PolicyError::TensorShape {
                path: p2s(path),
                name: name.into(),
                expected: shape.to_vec(),
                found: t.dims().to_vec(),
                dtype: "F32".into(),
            });
        }
        Ok(t)
    };
    for (name, var) in vars {
        var.set(get(name, var.dims())?)?;
    }
    let mean = get(OBS_NORM_MEAN, &[obs_dim])?.to_vec1::<f32>()?;
    let std = get(OBS_NORM_STD, &[obs_dim])?.to_vec1::<f32>()?;
    let mut names: Vec<&String> = f.tensors.keys().collect();
    names.sort();
    for name in names {
        if name != OBS_NORM_MEAN && name != OBS_NORM_STD && !vars.iter().any(|(n, _)| n == name) {
            return Err(PolicyError::UnexpectedTensor {
                path: p2s(path),
                name: name.clone(),
            });
        }
    }
    ObsNormalizer::new(obs_dim, &mean, &std)
}

fn with_norm(
    vars: Vec<(String, candle_core::Var)>,
    norm: &ObsNormalizer,
) -> Result<Vec<(String, Tensor)>> {
    let mut t: Vec<(String, Tensor)> = vars
        .into_iter()
        .map(|(n, v)| (n, v.as_tensor().clone()))
        .collect();
    let n = norm.mean().len();
    t.push((
        OBS_NORM_MEAN.into(),
        Tensor::from_slice(norm.mean(), n, &Device::Cpu)?,
    ));
    t.push((
        OBS_NORM_STD.into(),
        Tensor::from_slice(norm.std(), n, &Device::Cpu)?,
    ));
    Ok(t)
}

/// The metadata key of a policy's recorded observation layout ([`Policy::observation_layout`]).
pub const OBSERVATION_LAYOUT: &str = "observation_layout";

fn metadata(kind: &str, config: String) -> HashMap<String, String> {
    HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        ("kind".to_string(), kind.to_string()),
        ("config".to_string(), config),
    ])
}

impl Policy {
    /// Saves weights, normalizer and config (in the metadata) to `path`, atomically.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let cfg = serde_json::to_string(self.config())
            .map_err(|e| PolicyError::InvalidConfig(e.to_string()))?;
        let tensors = with_norm(self.named_vars(), self.core().normalizer())?;
        let mut meta = metadata("policy", cfg);
        if let Some(l) = self.observation_layout() {
            meta.insert(OBSERVATION_LAYOUT.to_string(), l.to_string());
        }
        save_tensors(path, &tensors, meta)
    }

    /// Loads a policy saved by [`Policy::save`]; the architecture and sizes come from the file.
    ///
    /// Errors (never panics) on a missing/truncated/invalid file, a value-network file, bad
    /// metadata, and a missing, extra or misshapen tensor.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        Self::from_tensor_file(load_tensors(path)?, path)
    }

    /// [`Policy::load`] on a policy file's bytes already in memory (e.g. embedded in a binary
    /// with `include_bytes!`); `name` only names the file in errors.
    pub fn from_bytes(bytes: &[u8], name: impl AsRef<Path>) -> Result<Self> {
        let name = name.as_ref();
        Self::from_tensor_file(load_tensors_from_bytes(bytes, name)?, name)
    }

    fn from_tensor_file(f: TensorFile, path: &Path) -> Result<Self> {
        let cfg_s = check_header(&f, path, "policy")?;
        let cfg: PolicyConfig =
            serde_json::from_str(&cfg_s).map_err(|e| PolicyError::Metadata {
                path: p2s(path),
                key: "config",
                reason: e.to_string(),
            })?;
        let mut p = Policy::new(&cfg, 0).map_err(|e| in_file(e, path))?;
        let norm = restore(&f, path, &p.named_vars(), cfg.obs_dim)?;
        p.set_obs_normalizer(norm.mean(), norm.std())?;
        p.set_observation_layout(f.metadata.get(OBSERVATION_LAYOUT).cloned());
        Ok(p)
    }

    /// [`Policy::load`], then errors with [`PolicyError::ConfigMismatch`] unless the file's
    /// config equals `expected` (architecture, sizes, conditioning, activation, ...).
    pub fn load_expecting(path: impl AsRef<Path>, expected: &PolicyConfig) -> Result<Self> {
        let path = path.as_ref();
        let p = Self::load(path)?;
        if p.config() != expected {
            return Err(PolicyError::ConfigMismatch {
                path: p2s(path),
                expected: serde_json::to_string(expected).unwrap_or_default(),
                found: serde_json::to_string(p.config()).unwrap_or_default(),
            });
        }
        Ok(p)
    }
}

impl ValueNet {
    /// Saves weights, normalizer and config to `path`, atomically.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let cfg = serde_json::to_string(self.config())
            .map_err(|e| PolicyError::InvalidConfig(e.to_string()))?;
        let tensors = with_norm(self.named_vars(), self.normalizer())?;
        save_tensors(path, &tensors, metadata("value", cfg))
    }

    /// Loads a value network saved by [`ValueNet::save`] (errors as [`Policy::load`]).
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let f = load_tensors(path)?;
        let cfg_s = check_header(&f, path, "value")?;
        let cfg: ValueConfig = serde_json::from_str(&cfg_s).map_err(|e| PolicyError::Metadata {
            path: p2s(path),
            key: "config",
            reason: e.to_string(),
        })?;
        let mut v = ValueNet::new(&cfg, 0).map_err(|e| in_file(e, path))?;
        let norm = restore(&f, path, &v.var_store().vars(), cfg.obs_dim)?;
        v.set_normalizer(norm);
        Ok(v)
    }
}
