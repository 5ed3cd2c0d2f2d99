//! Checkpoints: the learner's variables (and the optimizer's state) in a safetensors file written
//! atomically, with header metadata (a run's progress) that changes in the same write.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Result, Tensor};
use metaview_runtime::atomic::write_atomically;
use metaview_runtime::limits::{read_limited, ReadError};

use super::{Adam, Learner, WeightAverage};

/// Largest checkpoint read, in bytes: a regular file (a FIFO is refused, not waited on) of at
/// most 8 GiB, twice the weights and Adam moments of the largest configured recurrent core
/// (`model.hidden` = `model.fusion` = 4096) in F32.
pub const MAX_CHECKPOINT_BYTES: u64 = 8 << 30;

/// The bytes of the checkpoint at `path`, or `None` when there is no such file; read bounded
/// ([`MAX_CHECKPOINT_BYTES`]).
fn read_checkpoint(path: &Path) -> Result<Option<Vec<u8>>> {
    match read_limited(path, MAX_CHECKPOINT_BYTES) {
        Ok(bytes) => Ok(Some(bytes)),
        Err(ReadError::Io(e)) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => candle_core::bail!("{}: {e}", path.display()),
    }
}

/// Writes the learner's variables (and optimizer state, when given) to a safetensors file,
/// atomically.
pub fn save_checkpoint(learner: &Learner, adam: Option<&Adam>, path: &Path) -> Result<()> {
    save_checkpoint_with(learner, adam, None, None, path)
}

/// [`save_checkpoint`] with the weight average (when given) and `metadata` in the file's header:
/// what must change in the same atomic write as the weights (a run's progress, say) goes there.
pub fn save_checkpoint_with(
    learner: &Learner,
    adam: Option<&Adam>,
    average: Option<&WeightAverage>,
    metadata: Option<HashMap<String, String>>,
    path: &Path,
) -> Result<()> {
    let mut tensors: HashMap<String, Tensor> =
        learner.named_vars().into_iter().map(|(k, v)| (k, v.as_tensor().clone())).collect();
    if let Some(adam) = adam {
        let (state, step) = adam.state();
        tensors.extend(state);
        tensors.insert("adam.step".into(), Tensor::new(&[step as u32], &Device::Cpu)?);
    }
    if let Some(average) = average {
        tensors.extend(average.state()?);
    }
    let bytes = safetensors::serialize(tensors.iter(), metadata)
        .map_err(|e| candle_core::Error::Msg(format!("{}: cannot encode the checkpoint: {e}", path.display())))?;
    write_atomically(path, &bytes).map_err(|e| candle_core::Error::Msg(format!("{}: {e}", path.display())))?;
    Ok(())
}

/// The header metadata of the checkpoint at `path`, or `None` when there is no such file.
pub fn checkpoint_metadata(path: &Path) -> Result<Option<HashMap<String, String>>> {
    let Some(bytes) = read_checkpoint(path)? else { return Ok(None) };
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| candle_core::Error::Msg(format!("{}: not a readable checkpoint: {e}", path.display())))?;
    Ok(Some(header.metadata().clone().unwrap_or_default()))
}

/// Loads a checkpoint into `learner` (and `adam`, when given). Every variable must be present
/// with its shape.
pub fn load_checkpoint(learner: &Learner, adam: Option<&mut Adam>, path: &Path) -> Result<()> {
    load_checkpoint_with(learner, adam, None, path)
}

/// [`load_checkpoint`], and the weight average, when given, from the same file.
pub fn load_checkpoint_with(
    learner: &Learner,
    adam: Option<&mut Adam>,
    average: Option<&mut WeightAverage>,
    path: &Path,
) -> Result<()> {
    let Some(bytes) = read_checkpoint(path)? else {
        candle_core::bail!("{}: cannot read: no such file", path.display())
    };
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .map_err(|e| candle_core::Error::Msg(format!("{}: not a readable checkpoint: {e}", path.display())))?;
    for (name, var) in learner.named_vars() {
        let t = tensors
            .get(&name)
            .ok_or_else(|| candle_core::Error::Msg(format!("{}: lacks tensor `{name}`", path.display())))?;
        if t.dims() != var.dims() {
            candle_core::bail!("{}: tensor `{name}` has shape {:?}, want {:?}", path.display(), t.dims(), var.dims());
        }
        var.set(t)?;
    }
    if let Some(adam) = adam {
        let step = tensors
            .get("adam.step")
            .ok_or_else(|| candle_core::Error::Msg(format!("{}: lacks the optimizer state", path.display())))?;
        if step.dtype() != DType::U32 || step.dims() != [1] {
            candle_core::bail!(
                "{}: tensor `adam.step` should be U32 [1], is {:?} {:?}",
                path.display(),
                step.dtype(),
                step.dims()
            );
        }
        let step = step.to_vec1::<u32>()?[0] as usize;
        adam.restore(&tensors, step).map_err(|e| candle_core::Error::Msg(format!("{}: {e}", path.display())))?;
    }
    if let Some(average) = average {
        average.restore(&tensors).map_err(|e| candle_core::Error::Msg(format!("{}: {e}", path.display())))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::tiny_learner;

    /// Rewrites the checkpoint at `path` with `adam.step` replaced by `step`.
    fn with_step(path: &Path, step: Tensor) {
        let mut tensors = candle_core::safetensors::load(path, &Device::Cpu).unwrap();
        tensors.insert("adam.step".into(), step);
        candle_core::safetensors::save(&tensors, path).unwrap();
    }

    #[test]
    fn a_malformed_optimizer_step_is_an_error_naming_the_file() {
        let learner = tiny_learner();
        let mut adam = Adam::new(&learner, 1e-3, 0.0).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("latest.safetensors");
        save_checkpoint(&learner, Some(&adam), &path).unwrap();
        load_checkpoint(&learner, Some(&mut adam), &path).unwrap();
        let empty = Tensor::from_vec(Vec::<u32>::new(), 0, &Device::Cpu).unwrap();
        let two = Tensor::new(&[1u32, 2], &Device::Cpu).unwrap();
        let float = Tensor::new(&[1f32], &Device::Cpu).unwrap();
        for bad in [empty, two, float] {
            with_step(&path, bad);
            let e = load_checkpoint(&learner, Some(&mut adam), &path).unwrap_err().to_string();
            assert!(e.contains("latest.safetensors") && e.contains("adam.step"), "{e}");
        }
    }

    #[cfg(unix)]
    #[test]
    fn a_fifo_or_a_folder_is_refused_without_waiting() {
        let learner = tiny_learner();
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("best.safetensors");
        assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
        let e = load_checkpoint(&learner, None, &fifo).unwrap_err().to_string();
        assert!(e.contains("best.safetensors") && e.contains("not a regular file"), "{e}");
        let e = checkpoint_metadata(&fifo).unwrap_err().to_string();
        assert!(e.contains("not a regular file"), "{e}");
        let e = load_checkpoint(&learner, None, dir.path()).unwrap_err().to_string();
        assert!(e.contains("not a regular file"), "{e}");
        assert!(checkpoint_metadata(&dir.path().join("missing")).unwrap().is_none());
    }
}
