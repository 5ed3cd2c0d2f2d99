//! Checkpoints: the learner's variables (and the optimizer's state) in a safetensors file written
//! atomically, with header metadata (a run's progress) that changes in the same write.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Result, Tensor};
use metaview_runtime::atomic::write_atomically;

use super::{Adam, Learner};

/// Writes the learner's variables (and optimizer state, when given) to a safetensors file,
/// atomically.
pub fn save_checkpoint(learner: &Learner, adam: Option<&Adam>, path: &Path) -> Result<()> {
    save_checkpoint_with(learner, adam, None, path)
}

/// [`save_checkpoint`] with `metadata` in the file's header: what must change in the same atomic
/// write as the weights (a run's progress, say) goes there.
pub fn save_checkpoint_with(
    learner: &Learner,
    adam: Option<&Adam>,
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
    let bytes = safetensors::serialize(tensors.iter(), metadata)
        .map_err(|e| candle_core::Error::Msg(format!("{}: cannot encode the checkpoint: {e}", path.display())))?;
    write_atomically(path, &bytes).map_err(|e| candle_core::Error::Msg(format!("{}: {e}", path.display())))?;
    Ok(())
}

/// The header metadata of the checkpoint at `path`, or `None` when there is no such file.
pub fn checkpoint_metadata(path: &Path) -> Result<Option<HashMap<String, String>>> {
    let bytes = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => candle_core::bail!("{}: cannot read: {e}", path.display()),
    };
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| candle_core::Error::Msg(format!("{}: not a readable checkpoint: {e}", path.display())))?;
    Ok(Some(header.metadata().clone().unwrap_or_default()))
}

/// Loads a checkpoint into `learner` (and `adam`, when given). Every variable must be present
/// with its shape.
pub fn load_checkpoint(learner: &Learner, adam: Option<&mut Adam>, path: &Path) -> Result<()> {
    let tensors = candle_core::safetensors::load(path, &Device::Cpu)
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
            .ok_or_else(|| candle_core::Error::Msg(format!("{}: lacks the optimizer state", path.display())))?
            .to_vec1::<u32>()?[0] as usize;
        adam.restore(&tensors, step)?;
    }
    Ok(())
}
