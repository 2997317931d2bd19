//! Named f32 tensors out of `model.safetensors`, each checked against the shape the network
//! expects before it is copied into a contiguous buffer.

use crate::error::{PolicyError, Result};
use safetensors::{Dtype, SafeTensors};
use std::path::{Path, PathBuf};

/// The bytes of one `model.safetensors`, parsed on demand by [`Weights::take`].
pub struct Weights {
    path: PathBuf,
    bytes: Vec<u8>,
}

impl Weights {
    /// Reads the file and checks that its header parses and covers its data.
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| PolicyError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let w = Self {
            path: path.to_path_buf(),
            bytes,
        };
        w.parsed()?;
        Ok(w)
    }

    /// Weights received as bytes (a learner's update, say); `label` names them in errors.
    pub fn from_bytes(label: &str, bytes: Vec<u8>) -> Result<Self> {
        let w = Self {
            path: PathBuf::from(label),
            bytes,
        };
        w.parsed()?;
        Ok(w)
    }

    fn parsed(&self) -> Result<SafeTensors<'_>> {
        SafeTensors::deserialize(&self.bytes).map_err(|e| PolicyError::Weights {
            path: self.path.clone(),
            msg: e.to_string(),
        })
    }

    /// The tensor `name` as row-major f32, if it is F32 of exactly `shape`.
    pub fn take(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let st = self.parsed()?;
        let view = st.tensor(name).map_err(|_| PolicyError::MissingTensor {
            path: self.path.clone(),
            name: name.to_string(),
        })?;
        if view.dtype() != Dtype::F32 || view.shape() != shape {
            return Err(PolicyError::Shape {
                path: self.path.clone(),
                name: name.to_string(),
                got: view.shape().to_vec(),
                dtype: format!("{:?}", view.dtype()),
                want: shape.to_vec(),
            });
        }
        // safetensors stores little-endian and does not promise alignment: decode bytewise.
        Ok(view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect())
    }
}
