//! Column names and Arrow types, defined once for every stage.
//!
//! Frame columns use LeRobot's names where LeRobot has one. Derived columns added by stages live
//! in dotted namespaces (`label.*`, `event.*`); simulator ground truth lives under
//! `privileged.*` and is read only by the oracle labeler and by failure analysis, never by a
//! policy.
//!
//! | column | Arrow type | written by |
//! |---|---|---|
//! | `index` | Int64 | the dataset writer: global frame index, 0.. in dataset order |
//! | `episode_index` | Int64 | the source |
//! | `frame_index` | Int64 | the source, 0.. within an episode |
//! | `timestamp` | Float32 | the source, `frame_index / fps` seconds |
//! | `task_index` | Int64 | the source, row of `meta/tasks.parquet` |
//! | `observation.state` | FixedSizeList<Float32, n> | the source |
//! | `action` | FixedSizeList<Float32, n> | the source |
//! | `privileged.event` | Boolean | the source: ground truth of the task's event question |
//! | `label.event` | Boolean, null where not sampled | the labeler |
//! | `event.index` | Int32, null where not an event | post-processing: ordinal of the event |
//! | `event.memory` | `List<Int64>` | post-processing: event frames remembered at this frame |
//! | `observation.images.<camera>` | Struct<bytes: Binary, path: Utf8> | the simulator: PNG bytes (LeRobot's image feature) |

use std::sync::Arc;

use arrow::datatypes::{DataType, Field, Schema, SchemaRef};

use crate::core::error::{Error, Location, Result};

/// Global frame index within the dataset.
pub const INDEX: &str = "index";
/// Episode index.
pub const EPISODE_INDEX: &str = "episode_index";
/// Frame index within its episode.
pub const FRAME_INDEX: &str = "frame_index";
/// Seconds since the episode started.
pub const TIMESTAMP: &str = "timestamp";
/// Row of `meta/tasks.parquet`.
pub const TASK_INDEX: &str = "task_index";
/// Proprioceptive / low-dimensional observation.
pub const OBSERVATION_STATE: &str = "observation.state";
/// The commanded action.
pub const ACTION: &str = "action";
/// Prefix of simulator ground truth columns.
pub const PRIVILEGED_PREFIX: &str = "privileged.";
/// Ground truth of the task's event question ("is the goal shown in this frame?").
pub const PRIVILEGED_EVENT: &str = "privileged.event";
/// Event answer of a labeler; null where the frame was not sampled.
pub const LABEL_EVENT: &str = "label.event";
/// Ordinal of the event at this frame (0 for the first event); null on other frames.
pub const EVENT_INDEX: &str = "event.index";
/// Frame indices of the events remembered at this frame (those at or before it).
pub const EVENT_MEMORY: &str = "event.memory";
/// `workspace.token`: the workspace token w_t of each frame (the encode stage).
pub const WORKSPACE_TOKEN: &str = "workspace.token";

/// Prefix of camera image columns (`observation.images.global`, `observation.images.wrist`).
pub const OBSERVATION_IMAGES_PREFIX: &str = "observation.images.";
/// The fixed global camera.
pub const IMAGE_GLOBAL: &str = "observation.images.global";
/// The optional wrist camera.
pub const IMAGE_WRIST: &str = "observation.images.wrist";
/// `label.point.event`: points of the event-point prompt on event frames.
pub const LABEL_POINT_EVENT: &str = "label.point.event";
/// `label.point.transient`: points of the transient-point prompt on tracked frames.
pub const LABEL_POINT_TRANSIENT: &str = "label.point.transient";
/// `privileged.point.event`: where the event-point prompt's object truly is.
pub const PRIVILEGED_POINT_EVENT: &str = "privileged.point.event";
/// `privileged.point.transient`: where the transient-point prompt's object truly is.
pub const PRIVILEGED_POINT_TRANSIENT: &str = "privileged.point.transient";

/// The largest image side accepted from a file (a PNG header, an info.json shape): far above any
/// camera here (224 px), far below a size whose buffers would not fit in memory.
pub const MAX_IMAGE_SIDE: usize = 8192;

/// Field metadata key holding an image column's `[height, width, channels]` as JSON.
pub const IMAGE_SHAPE_METADATA: &str = "wksp.image_shape";

/// The columns every frame row carries, in order.
pub const FRAME_KEY_COLUMNS: [&str; 5] = [INDEX, EPISODE_INDEX, FRAME_INDEX, TIMESTAMP, TASK_INDEX];

/// Float vector type `FixedSizeList<Float32, n>` with LeRobot's nullable `item` child.
pub fn f32_vector(n: usize) -> DataType {
    DataType::FixedSizeList(Arc::new(Field::new_list_field(DataType::Float32, true)), n as i32)
}

/// A `[rows, cols]` float tensor per frame: `FixedSizeList<FixedSizeList<Float32, cols>, rows>`
/// (DuckDB reads it as `FLOAT[cols][rows]`, pandas as arrays of arrays).
pub fn tensor_type(rows: usize, cols: usize) -> DataType {
    DataType::FixedSizeList(Arc::new(Field::new_list_field(f32_vector(cols), true)), rows as i32)
}

/// LeRobot's image type, `Struct<bytes: Binary, path: Utf8>`: encoded image bytes (PNG here)
/// and a path that is null when the bytes are inline.
pub fn image_type() -> DataType {
    DataType::Struct(vec![Field::new("bytes", DataType::Binary, true), Field::new("path", DataType::Utf8, true)].into())
}

/// An image column of `height x width` RGB frames, its shape in the field metadata.
pub fn image_field(name: &str, height: usize, width: usize) -> Field {
    let shape = format!("[{height}, {width}, 3]");
    Field::new(name, image_type(), false).with_metadata(std::collections::HashMap::from([(IMAGE_SHAPE_METADATA.to_string(), shape)]))
}

/// An image column of PNG-encoded frames (`path` null), of [`image_type`].
pub fn image_array(pngs: &[Vec<u8>]) -> Result<arrow::array::ArrayRef> {
    use arrow::array::{BinaryArray, StringArray, StructArray};
    let DataType::Struct(fields) = image_type() else { return Err(Error::Internal("image_type is a struct".into())) };
    let bytes = BinaryArray::from_iter_values(pngs.iter().map(Vec::as_slice));
    Ok(Arc::new(StructArray::try_new(fields, vec![Arc::new(bytes), Arc::new(StringArray::new_null(pngs.len()))], None)?))
}

/// `[height, width, channels]` of an image field, if it is one.
pub fn image_shape(field: &Field) -> Option<[usize; 3]> {
    if !types_compatible(&image_type(), field.data_type()) {
        return None;
    }
    let shape: Vec<usize> = serde_json::from_str(field.metadata().get(IMAGE_SHAPE_METADATA)?).ok()?;
    shape.try_into().ok()
}

/// Normalized 2D points per frame: `List<FixedSizeList<Float32, 2>>` (`[x, y]` in [0, 1], x
/// right, y down; an empty list: nothing found).
pub fn points_type() -> DataType {
    DataType::List(Arc::new(Field::new_list_field(f32_vector(2), true)))
}

/// Variable-length `List<Int64>`.
pub fn i64_list() -> DataType {
    DataType::List(Arc::new(Field::new_list_field(DataType::Int64, true)))
}

/// The key fields (`index` .. `task_index`), non-nullable.
pub fn frame_key_fields() -> Vec<Field> {
    vec![
        Field::new(INDEX, DataType::Int64, false),
        Field::new(EPISODE_INDEX, DataType::Int64, false),
        Field::new(FRAME_INDEX, DataType::Int64, false),
        Field::new(TIMESTAMP, DataType::Float32, false),
        Field::new(TASK_INDEX, DataType::Int64, false),
    ]
}

/// `schema` with `fields` appended; an existing column of the same name is an error, since a
/// stage never overwrites its input.
pub fn with_appended(schema: &Schema, fields: Vec<Field>, stage: &str) -> Result<SchemaRef> {
    let mut all: Vec<Field> = schema.fields().iter().map(|f| f.as_ref().clone()).collect();
    for f in fields {
        if schema.field_with_name(f.name()).is_ok() {
            return Err(Error::schema(
                Location::default().column(f.name()),
                format!("stage '{stage}' adds this column but its input already has it (label the raw dataset, not a labeled one)"),
            ));
        }
        all.push(f);
    }
    Ok(Arc::new(Schema::new_with_metadata(all, schema.metadata().clone())))
}

/// Checks that `schema` has `column` with a type accepted by `accept`, naming the stage that
/// needs it in the error.
pub fn require(schema: &Schema, column: &str, stage: &str, expected: &str, accept: impl Fn(&DataType) -> bool) -> Result<usize> {
    let loc = Location::default().column(column);
    let (i, field) = schema.column_with_name(column).ok_or_else(|| Error::schema(loc.clone(), format!("missing; stage '{stage}' needs it ({expected})")))?;
    if !accept(field.data_type()) {
        return Err(Error::schema(loc, format!("stage '{stage}' needs {expected}, found {}", field.data_type())));
    }
    Ok(i)
}

/// Whether two types match the way analytics tools round-trip them: list kinds, child names
/// and nullability are ignored (DuckDB reads fixed-size lists back as lists, pyarrow names list
/// children `element`), element types and fixed lengths are not.
pub fn types_compatible(expected: &DataType, found: &DataType) -> bool {
    use DataType::*;
    match (expected, found) {
        (FixedSizeList(a, n), FixedSizeList(b, m)) => n == m && types_compatible(a.data_type(), b.data_type()),
        (FixedSizeList(a, _), List(b) | LargeList(b)) => types_compatible(a.data_type(), b.data_type()),
        (List(a), List(b) | LargeList(b)) => types_compatible(a.data_type(), b.data_type()),
        (Utf8, Utf8 | LargeUtf8 | Utf8View) => true,
        (Binary, Binary | LargeBinary | BinaryView) => true,
        (Struct(a), Struct(b)) => {
            a.len() == b.len() && a.iter().zip(b.iter()).all(|(x, y)| x.name() == y.name() && types_compatible(x.data_type(), y.data_type()))
        }
        (a, b) => a == b,
    }
}
