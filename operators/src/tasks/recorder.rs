//! Frame recording: a task's frames collected one step at a time and turned into one episode
//! batch (a stateful helper with push / finish and no I/O). The experts' demonstrations and
//! recorded rollouts (`wksp eval --record`) both go through it, so a rollout has exactly the
//! demonstrations' schema, plus whatever columns the caller appends.
//!
//! # Schema
//! In: per step, one [`FrameValue`] for every column of the schema after the key columns
//! ([`schema::frame_key_fields`]), in schema order.
//! Out: one batch of the schema; the key columns are filled here: `index` 0 (the dataset
//! writer numbers frames), `episode_index` the episode, `frame_index` 0.., `timestamp`
//! `frame_index / fps`, `task_index` 0.

use std::sync::Arc;

use arrow::array::{
    ArrayRef, BinaryBuilder, BooleanArray, FixedSizeListArray, Float32Array, Int64Array, Int64Builder, ListBuilder, RecordBatch, StringArray, StructArray,
};
use arrow::datatypes::{DataType, Field, SchemaRef};

use crate::core::error::{Error, Result};
use crate::core::schema;

/// One value of one frame's column.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameValue {
    /// Boolean.
    Bool(bool),
    /// Int64.
    Int(i64),
    /// One f32 (a scalar column: LeRobot stores shape `[1]` as a scalar).
    Float(f32),
    /// f32 x n (NaN where not visible / not defined).
    Floats(Vec<f32>),
    /// A list of Int64 (`event.memory`).
    Ints(Vec<i64>),
    /// Text.
    Text(String),
    /// An encoded image (PNG bytes) for an image column.
    Image(Vec<u8>),
}

/// One column being filled.
enum Column {
    Bool(Vec<bool>),
    Int(Vec<i64>),
    Float(Vec<f32>),
    Floats(usize, Vec<f32>),
    Ints(ListBuilder<Int64Builder>),
    Text(Vec<String>),
    Image(BinaryBuilder),
}

/// Collects the frames of one episode of `schema`.
pub struct FrameRecorder {
    schema: SchemaRef,
    /// Key columns at the schema's start, filled by [`FrameRecorder::finish`].
    keys: usize,
    fps: u32,
    columns: Vec<Column>,
    frames: usize,
}

impl FrameRecorder {
    /// A recorder of `schema` at `fps`; every column after the key columns must have a type it
    /// can fill (Boolean, Int64, Float32, FixedSizeList<Float32>, List<Int64>, Utf8, image).
    pub fn new(schema: SchemaRef, fps: u32) -> Result<Self> {
        let keys = schema::frame_key_fields();
        let names: Vec<&str> = schema.fields().iter().take(keys.len()).map(|f| f.name().as_str()).collect();
        if names != keys.iter().map(|f| f.name().as_str()).collect::<Vec<_>>() {
            return Err(Error::Internal(format!("a recorded schema starts with the key columns, not {names:?}")));
        }
        let columns = schema
            .fields()
            .iter()
            .skip(keys.len())
            .map(|field| {
                Ok(match field.data_type() {
                    DataType::Boolean => Column::Bool(Vec::new()),
                    DataType::Int64 => Column::Int(Vec::new()),
                    DataType::Float32 => Column::Float(Vec::new()),
                    DataType::FixedSizeList(item, w) if item.data_type() == &DataType::Float32 => Column::Floats(*w as usize, Vec::new()),
                    DataType::List(item) if item.data_type() == &DataType::Int64 => Column::Ints(ListBuilder::new(Int64Builder::new())),
                    DataType::Utf8 => Column::Text(Vec::new()),
                    t if t == &schema::image_type() => Column::Image(BinaryBuilder::new()),
                    other => return Err(Error::Internal(format!("column '{}': the frame recorder cannot fill {other}", field.name()))),
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { schema, keys: keys.len(), fps, columns, frames: 0 })
    }

    /// The schema recorded.
    pub fn schema(&self) -> &SchemaRef {
        &self.schema
    }

    /// Frames pushed so far.
    pub fn len(&self) -> usize {
        self.frames
    }

    /// Whether no frame was pushed.
    pub fn is_empty(&self) -> bool {
        self.frames == 0
    }

    /// Appends one frame: a value for every column after the key columns, in schema order.
    pub fn push(&mut self, values: Vec<FrameValue>) -> Result<()> {
        let fields = &self.schema.fields()[self.keys..];
        if values.len() != self.columns.len() {
            let names: Vec<&str> = fields.iter().map(|f| f.name().as_str()).collect();
            return Err(Error::Internal(format!("frame {}: {} values for the {} recorded columns {names:?}", self.frames, values.len(), self.columns.len())));
        }
        for ((column, value), field) in self.columns.iter_mut().zip(values).zip(fields) {
            match (column, value) {
                (Column::Bool(v), FrameValue::Bool(b)) => v.push(b),
                (Column::Int(v), FrameValue::Int(i)) => v.push(i),
                (Column::Float(v), FrameValue::Float(f)) => v.push(f),
                (Column::Floats(w, v), FrameValue::Floats(f)) if f.len() == *w => v.extend(f),
                (Column::Ints(b), FrameValue::Ints(list)) => b.append_value(list.into_iter().map(Some)),
                (Column::Text(v), FrameValue::Text(s)) => v.push(s),
                (Column::Image(b), FrameValue::Image(png)) => b.append_value(png),
                (_, value) => return Err(Error::Internal(format!("frame {}: column '{}' ({}) got {value:?}", self.frames, field.name(), field.data_type()))),
            }
        }
        self.frames += 1;
        Ok(())
    }

    /// The frames pushed, as episode `episode`.
    pub fn finish(self, episode: i64) -> Result<RecordBatch> {
        let n = self.frames;
        let mut columns: Vec<ArrayRef> = vec![
            Arc::new(Int64Array::from(vec![0; n])),
            Arc::new(Int64Array::from(vec![episode; n])),
            Arc::new(Int64Array::from((0..n as i64).collect::<Vec<_>>())),
            Arc::new(Float32Array::from((0..n).map(|t| t as f32 / self.fps as f32).collect::<Vec<_>>())),
            Arc::new(Int64Array::from(vec![0; n])),
        ];
        for column in self.columns {
            columns.push(match column {
                Column::Bool(v) => Arc::new(BooleanArray::from(v)),
                Column::Int(v) => Arc::new(Int64Array::from(v)),
                Column::Float(v) => Arc::new(Float32Array::from(v)),
                Column::Floats(w, v) => Arc::new(FixedSizeListArray::try_new(
                    Arc::new(Field::new_list_field(DataType::Float32, true)),
                    w as i32,
                    Arc::new(Float32Array::from(v)),
                    None,
                )?),
                Column::Ints(mut b) => Arc::new(b.finish()),
                Column::Text(v) => Arc::new(StringArray::from(v)),
                Column::Image(mut b) => {
                    let DataType::Struct(fields) = schema::image_type() else { return Err(Error::Internal("image_type is a struct".into())) };
                    Arc::new(StructArray::try_new(fields, vec![Arc::new(b.finish()), Arc::new(StringArray::new_null(n))], None)?)
                }
            });
        }
        Ok(RecordBatch::try_new(self.schema, columns)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Array, ListArray};
    use arrow::datatypes::Schema;

    fn test_schema() -> SchemaRef {
        let mut fields = schema::frame_key_fields();
        fields.extend([
            Field::new("a", DataType::Boolean, false),
            Field::new("b", schema::f32_vector(2), false),
            Field::new("c", schema::i64_list(), false),
            schema::image_field("d", 2, 2),
        ]);
        Arc::new(Schema::new(fields))
    }

    #[test]
    fn frames_become_one_episode_batch() {
        let mut r = FrameRecorder::new(test_schema(), 20).unwrap();
        for t in 0..3 {
            r.push(vec![
                FrameValue::Bool(t == 1),
                FrameValue::Floats(vec![t as f32, -1.0]),
                FrameValue::Ints((0..t).collect()),
                FrameValue::Image(vec![t as u8]),
            ])
            .unwrap();
        }
        let batch = r.finish(7).unwrap();
        assert_eq!(batch.num_rows(), 3);
        let col = |name: &str| batch.column_by_name(name).unwrap().clone();
        assert_eq!(col("episode_index").as_any().downcast_ref::<Int64Array>().unwrap().values(), &[7, 7, 7]);
        assert_eq!(col("timestamp").as_any().downcast_ref::<Float32Array>().unwrap().values(), &[0.0, 0.05, 0.1]);
        let lists = col("c");
        let lists = lists.as_any().downcast_ref::<ListArray>().unwrap();
        assert_eq!(lists.value(2).as_any().downcast_ref::<Int64Array>().unwrap().values(), &[0, 1]);
        assert_eq!(lists.value(0).len(), 0);
    }

    #[test]
    fn a_value_of_the_wrong_kind_or_width_names_the_column_and_frame() {
        let mut r = FrameRecorder::new(test_schema(), 20).unwrap();
        let e = r.push(vec![FrameValue::Bool(true), FrameValue::Floats(vec![1.0]), FrameValue::Ints(vec![]), FrameValue::Image(vec![])]).unwrap_err();
        assert!(e.to_string().contains("frame 0: column 'b'"), "{e}");
        let e = r.push(vec![FrameValue::Bool(true)]).unwrap_err();
        assert!(e.to_string().contains("1 values for the 4"), "{e}");
    }
}
