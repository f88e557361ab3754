//! Record batches of frames: helpers for the one-episode-per-batch contract, and [`Frames`],
//! the batch as it travels between timely workers.
//!
//! Every batch in a wksp stream holds frames of exactly one episode, in frame order. That is
//! what lets batches be routed by `episode_index` and lets a stage know when an episode ends.

use std::sync::{Arc, OnceLock};

use arrow::array::{Array, AsArray, Int64Array, RecordBatch};
use arrow::datatypes::{Int64Type, SchemaRef};
use arrow::ipc::reader::StreamReader;
use arrow::ipc::writer::StreamWriter;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::core::error::{Error, Location, Result};
use crate::core::schema::{EPISODE_INDEX, FRAME_INDEX};

/// The `Int64` column `name` of `batch`, or a schema error naming it.
pub fn i64_column<'a>(batch: &'a RecordBatch, name: &str) -> Result<&'a Int64Array> {
    batch
        .column_by_name(name)
        .and_then(|c| c.as_primitive_opt::<Int64Type>())
        .ok_or_else(|| Error::schema(Location::default().column(name), "missing or not Int64"))
}

/// The episode of a one-episode batch; an error if the batch is empty or mixes episodes.
pub fn episode_of(batch: &RecordBatch) -> Result<i64> {
    let episodes = i64_column(batch, EPISODE_INDEX)?;
    let first = (!episodes.is_empty()).then(|| episodes.value(0)).ok_or_else(|| Error::Internal("empty batch in a frame stream".into()))?;
    if episodes.values().iter().any(|&e| e != first) {
        return Err(Error::Internal(format!("batch mixes episode {first} with others")));
    }
    Ok(first)
}

/// Splits `batch` into runs of equal `episode_index` (zero-copy slices), in order.
pub fn split_by_episode(batch: &RecordBatch) -> Result<Vec<(i64, RecordBatch)>> {
    let episodes = i64_column(batch, EPISODE_INDEX)?.values();
    let mut runs = Vec::new();
    let mut start = 0;
    for i in 1..=episodes.len() {
        if i == episodes.len() || episodes[i] != episodes[start] {
            runs.push((episodes[start], batch.slice(start, i - start)));
            start = i;
        }
    }
    Ok(runs)
}

/// The rows of a `FixedSizeList<Float32, n>` column, row-major, and n; a schema error naming
/// the column otherwise.
pub fn f32_vector_rows(batch: &RecordBatch, name: &str) -> Result<(Vec<f32>, usize)> {
    let loc = Location::default().column(name);
    let list = batch
        .column_by_name(name)
        .and_then(|c| c.as_fixed_size_list_opt())
        .ok_or_else(|| Error::schema(loc.clone(), "missing or not a fixed-size float vector"))?;
    let dim = list.value_length() as usize;
    let values = list.values().as_primitive_opt::<arrow::datatypes::Float32Type>().ok_or_else(|| Error::schema(loc, "must hold float32"))?;
    let start = list.offset() * dim;
    Ok((values.values()[start..start + list.len() * dim].to_vec(), dim))
}

/// Concatenates batches of one schema (an empty batch for none).
pub fn concat(schema: &SchemaRef, batches: &[RecordBatch]) -> Result<RecordBatch> {
    Ok(arrow::compute::concat_batches(schema, batches)?)
}

/// Holds the batches of episodes that are still open, for stages that need a whole episode
/// (a segment's median, a causal pass over all frames).
#[derive(Debug, Default)]
pub struct EpisodeBuffer {
    open: std::collections::HashMap<i64, Vec<RecordBatch>>,
}

impl EpisodeBuffer {
    /// Keeps a one-episode batch until its episode ends.
    pub fn push(&mut self, frames: RecordBatch) -> Result<()> {
        let episode = episode_of(&frames)?;
        self.open.entry(episode).or_default().push(frames);
        Ok(())
    }
    /// The whole episode as one batch of `schema`, or None if nothing was held for it.
    pub fn take(&mut self, episode: i64, schema: &SchemaRef) -> Result<Option<RecordBatch>> {
        self.open.remove(&episode).map(|held| concat(schema, &held)).transpose()
    }
}

/// Frame indices of a batch.
pub fn frame_indices(batch: &RecordBatch) -> Result<&[i64]> {
    Ok(i64_column(batch, FRAME_INDEX)?.values())
}

/// A one-episode record batch as a timely record.
///
/// Threads of one process pass it by pointer. Between processes it is serialized as an Arrow
/// IPC stream; timely asks for the size before the bytes, so the encoding is computed once and
/// cached.
#[derive(Clone, Debug)]
pub struct Frames {
    batch: RecordBatch,
    encoded: Arc<OnceLock<Vec<u8>>>,
}

impl Frames {
    /// Wraps a batch.
    pub fn new(batch: RecordBatch) -> Self {
        Self { batch, encoded: Arc::new(OnceLock::new()) }
    }
    /// The batch.
    pub fn batch(&self) -> &RecordBatch {
        &self.batch
    }
    /// Unwraps the batch.
    pub fn into_batch(self) -> RecordBatch {
        self.batch
    }
    /// The episode of the batch (its first row's; batches hold one episode).
    pub fn episode(&self) -> i64 {
        i64_column(&self.batch, EPISODE_INDEX).map(|c| c.value(0)).unwrap_or(0)
    }
    fn ipc_bytes(&self) -> Result<&[u8]> {
        if let Some(bytes) = self.encoded.get() {
            return Ok(bytes);
        }
        let mut bytes = Vec::new();
        let mut writer = StreamWriter::try_new(&mut bytes, &self.batch.schema())?;
        writer.write(&self.batch)?;
        writer.finish()?;
        drop(writer);
        Ok(self.encoded.get_or_init(|| bytes))
    }
}

impl Serialize for Frames {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let bytes = self.ipc_bytes().map_err(serde::ser::Error::custom)?;
        serializer.serialize_bytes(bytes)
    }
}

impl<'de> Deserialize<'de> for Frames {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let bytes: Vec<u8> = serde_bytes_vec(deserializer)?;
        let mut reader = StreamReader::try_new(std::io::Cursor::new(&bytes), None).map_err(serde::de::Error::custom)?;
        let batch = reader.next().ok_or_else(|| serde::de::Error::custom("empty Arrow IPC stream"))?.map_err(serde::de::Error::custom)?;
        Ok(Self { batch, encoded: Arc::new(OnceLock::from(bytes)) })
    }
}

/// Reads a byte buffer that was written with `serialize_bytes`.
fn serde_bytes_vec<'de, D: Deserializer<'de>>(deserializer: D) -> Result<Vec<u8>, D::Error> {
    struct Visitor;
    impl<'de> serde::de::Visitor<'de> for Visitor {
        type Value = Vec<u8>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("Arrow IPC bytes")
        }
        fn visit_bytes<E: serde::de::Error>(self, v: &[u8]) -> Result<Vec<u8>, E> {
            Ok(v.to_vec())
        }
        fn visit_byte_buf<E: serde::de::Error>(self, v: Vec<u8>) -> Result<Vec<u8>, E> {
            Ok(v)
        }
        fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<u8>, A::Error> {
            let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0));
            while let Some(b) = seq.next_element()? {
                out.push(b);
            }
            Ok(out)
        }
    }
    deserializer.deserialize_byte_buf(Visitor)
}

/// A [`crate::core::schema::points_type`] column from per-row point lists (`None`: a null row).
pub fn points_array(rows: &[Option<Vec<[f32; 2]>>]) -> arrow::array::ListArray {
    use arrow::array::{FixedSizeListBuilder, Float32Builder, ListBuilder};
    let mut builder = ListBuilder::new(FixedSizeListBuilder::new(Float32Builder::new(), 2));
    for row in rows {
        match row {
            None => builder.append_null(),
            Some(points) => {
                for p in points {
                    builder.values().values().append_slice(p);
                    builder.values().append(true);
                }
                builder.append(true);
            }
        }
    }
    builder.finish()
}

/// The points of every row of a points column (`None` where null).
pub fn points_rows(batch: &RecordBatch, name: &str) -> Result<Vec<Option<Vec<[f32; 2]>>>> {
    let loc = Location::default().column(name);
    let bad = || Error::schema(loc.clone(), "missing or not a list of [x, y] float32 points");
    let list = batch.column_by_name(name).and_then(|c| c.as_list_opt::<i32>()).ok_or_else(bad)?;
    (0..list.len())
        .map(|r| {
            if list.is_null(r) {
                return Ok(None);
            }
            let row = list.value(r);
            let points = row.as_fixed_size_list_opt().filter(|p| p.value_length() == 2).ok_or_else(bad)?;
            let values = points.values().as_primitive_opt::<arrow::datatypes::Float32Type>().ok_or_else(bad)?;
            let start = points.offset() * 2;
            Ok(Some(values.values()[start..start + points.len() * 2].chunks_exact(2).map(|c| [c[0], c[1]]).collect()))
        })
        .collect()
}

/// Why a frame has no PNG: LeRobot images stored by path, or a null row.
pub const NO_IMAGE_BYTES: &str = "no image bytes (images stored by path are not supported)";

/// The encoded frames of image column `name` (LeRobot's struct<bytes, path>), one per row,
/// `None` where the row or its bytes are null; a schema error naming the column otherwise.
pub fn png_rows<'a>(batch: &'a RecordBatch, name: &str) -> Result<Vec<Option<&'a [u8]>>> {
    let column = batch
        .column_by_name(name)
        .and_then(|c| c.as_struct_opt())
        .ok_or_else(|| Error::schema(Location::default().column(name), "missing or not an image column (struct<bytes, path>)"))?;
    let bytes = column
        .column_by_name("bytes")
        .and_then(|c| c.as_binary_opt::<i32>())
        .ok_or_else(|| Error::schema(Location::default().column(name), "image struct without binary 'bytes'"))?;
    Ok((0..batch.num_rows()).map(|r| (column.is_valid(r) && bytes.is_valid(r)).then(|| bytes.value(r))).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::Float32Array;
    use arrow::datatypes::{DataType, Field, Schema};

    fn batch(episodes: &[i64]) -> RecordBatch {
        let schema = Arc::new(Schema::new(vec![Field::new(EPISODE_INDEX, DataType::Int64, false), Field::new("x", DataType::Float32, false)]));
        let xs: Vec<f32> = (0..episodes.len()).map(|i| i as f32).collect();
        RecordBatch::try_new(schema, vec![Arc::new(Int64Array::from(episodes.to_vec())), Arc::new(Float32Array::from(xs))]).unwrap()
    }

    #[test]
    fn split_by_episode_keeps_runs_in_order() {
        let runs = split_by_episode(&batch(&[3, 3, 4, 7, 7, 7])).unwrap();
        let shape: Vec<(i64, usize)> = runs.iter().map(|(e, b)| (*e, b.num_rows())).collect();
        assert_eq!(shape, vec![(3, 2), (4, 1), (7, 3)]);
    }

    #[test]
    fn frames_round_trip_through_bincode() {
        let frames = Frames::new(batch(&[5, 5, 5]));
        let bytes = bincode_like_roundtrip(&frames);
        assert_eq!(bytes.batch(), frames.batch());
        assert_eq!(bytes.episode(), 5);
    }

    fn bincode_like_roundtrip(frames: &Frames) -> Frames {
        // serde_json stores bytes as a sequence, which exercises `visit_seq`.
        let json = serde_json::to_vec(frames).unwrap();
        serde_json::from_slice(&json).unwrap()
    }

    #[test]
    fn mixed_episodes_are_a_bug() {
        assert!(matches!(episode_of(&batch(&[1, 2])), Err(Error::Internal(_))));
    }
}
