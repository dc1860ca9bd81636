//! Model weights from safetensors files, memory-mapped, through a shape-checked path
//! cursor over diffusers module names (like candle's `VarBuilder`):
//!
//! ```no_run
//! # use dstyle_vk::weights::{WeightFiles, VarBuilder};
//! # fn f(dev: &dstyle_vk::engine::Device) -> Result<(), dstyle_vk::weights::WeightError> {
//! let files = WeightFiles::open_dir("sd15/unet".as_ref())?;
//! let vb = VarBuilder::new(&files, dev, dstyle_vk::engine::DType::F32);
//! let w = vb.pp("down_blocks").pp(0).pp("resnets").pp(0).get("conv1.weight", &[320, 320, 3, 3])?;
//! # Ok(()) }
//! ```
//!
//! F32, F16 and BF16 files are converted to the device dtype (f32, or f16 storage) on the
//! host while uploading. Every error names the tensor, the file and, for shapes, both
//! shapes; nothing here panics on a bad file.
mod error;
mod file;
mod var;

pub use error::WeightError;
pub use file::{SafeFile, TensorMeta, WeightFiles};
pub use var::{Rename, Renamed, VarBuilder};
