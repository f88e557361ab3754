//! Where an episode's observation rows live while the encoder trains: in memory, or spilled to
//! a file and read back one pass at a time.
//!
//! Patch tokens are most of an image dataset (a five-cube CubeDrop episode is 479 frames of
//! 64 tokens of 64 floats, 7.8 MB), and a training step needs only its batch's episodes. So
//! [`SpillFile`] writes each episode's rows once, as little-endian f32, to an unnamed temporary
//! file (in `TMPDIR`, removed by the OS when the last handle closes), and a step reads its
//! episodes back with positioned reads: resident memory then grows with the number of
//! episodes only by what stays in memory (each step's salient targets and
//! `observation.state`), and the page cache serves the rereads. `TMPDIR` should be on disk:
//! on a tmpfs the spilled tokens take memory that no process's resident size shows.

use std::borrow::Cow;
use std::fmt;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::sync::Arc;

use crate::core::error::{Error, Result};

/// One episode's observation rows, `f32` values in row-major order.
#[derive(Clone)]
pub struct Observations(Place);

#[derive(Clone)]
enum Place {
    Memory(Vec<f32>),
    Spilled { file: Arc<File>, offset: u64, len: usize },
}

impl Observations {
    /// The number of values.
    pub fn len(&self) -> usize {
        match &self.0 {
            Place::Memory(v) => v.len(),
            Place::Spilled { len, .. } => *len,
        }
    }

    /// Whether there are no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Whether the values are held in memory (not spilled).
    pub fn in_memory(&self) -> bool {
        matches!(self.0, Place::Memory(_))
    }

    /// The values, borrowed where they are in memory and read where they are spilled.
    pub fn values(&self) -> Result<Cow<'_, [f32]>> {
        match &self.0 {
            Place::Memory(v) => Ok(Cow::Borrowed(v)),
            Place::Spilled { len, .. } => {
                let mut out = vec![0f32; *len];
                self.read_into(&mut out)?;
                Ok(Cow::Owned(out))
            }
        }
    }

    /// Copies the values into `out`, which must be [`Self::len`] long.
    pub fn read_into(&self, out: &mut [f32]) -> Result<()> {
        if out.len() != self.len() {
            return Err(Error::Internal(format!("reading {} observation values into {}", self.len(), out.len())));
        }
        match &self.0 {
            Place::Memory(v) => out.copy_from_slice(v),
            Place::Spilled { file, offset, len } => {
                let mut bytes = vec![0u8; len * 4];
                file.read_exact_at(&mut bytes, *offset).map_err(|e| Error::io(std::env::temp_dir(), e))?;
                for (value, b) in out.iter_mut().zip(bytes.chunks_exact(4)) {
                    *value = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                }
            }
        }
        Ok(())
    }
}

impl From<Vec<f32>> for Observations {
    fn from(values: Vec<f32>) -> Self {
        Self(Place::Memory(values))
    }
}

impl PartialEq for Observations {
    /// Equal values, wherever they live. Reads spilled values back; one that cannot be read
    /// equals nothing, not even itself.
    fn eq(&self, other: &Self) -> bool {
        self.len() == other.len() && matches!((self.values(), other.values()), (Ok(a), Ok(b)) if a == b)
    }
}

impl fmt::Debug for Observations {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let place = if self.in_memory() { "in memory" } else { "spilled" };
        write!(f, "Observations({} values, {place})", self.len())
    }
}

/// An unnamed temporary file that episodes' observations are spilled to (see the module docs).
pub struct SpillFile {
    file: Arc<File>,
    end: u64,
}

impl SpillFile {
    /// A fresh, empty spill file in the system's temporary directory.
    pub fn new() -> Result<Self> {
        let file = tempfile::tempfile().map_err(|e| Error::io(std::env::temp_dir(), e))?;
        Ok(Self { file: Arc::new(file), end: 0 })
    }

    /// Writes `values` at the end of the file and returns where they are.
    pub fn spill(&mut self, values: &[f32]) -> Result<Observations> {
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.file.write_all_at(&bytes, self.end).map_err(|e| Error::io(std::env::temp_dir(), e))?;
        let offset = self.end;
        self.end += values.len() as u64 * 4;
        Ok(Observations(Place::Spilled { file: self.file.clone(), offset, len: values.len() }))
    }

    /// Moves `episode`'s observations into the file, as [`super::load_episodes`] does with
    /// image episodes.
    pub fn take_observations(&mut self, episode: &mut super::EncoderEpisode) -> Result<()> {
        let spilled = self.spill(&episode.obs.values()?)?;
        episode.obs = spilled;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spilled_values_read_back_as_written() {
        let mut file = SpillFile::new().unwrap();
        let (a, b): (Vec<f32>, Vec<f32>) = ((0..10).map(|i| i as f32 * 0.5 - 2.0).collect(), vec![f32::MIN_POSITIVE, -0.0, 3.25e7]);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let (sa, sb) = (file.spill(&a).unwrap(), file.spill(&b).unwrap());
        assert!(!sa.in_memory() && sa.len() == 10 && sb.len() == 3);
        assert_eq!(bits(&sb.values().unwrap()), bits(&b), "bit for bit, the sign of zero too");
        let mut out = vec![0f32; 10];
        sa.read_into(&mut out).unwrap();
        assert_eq!(out, a);
        assert_eq!(sa, Observations::from(a));
        assert_ne!(sa, Observations::from(b));
        assert!(sa.read_into(&mut [0f32; 3]).is_err(), "a wrong-sized buffer is refused");
    }
}
