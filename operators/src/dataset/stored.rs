//! How columns are stored so that LeRobot's loader accepts them, and how they read back.
//!
//! LeRobot turns each feature into a Hugging Face `datasets` type from its shape alone: shape
//! `[1]` is a scalar `Value`, `[n]` a sequence, `[a, b]` an `Array2D` (whose dynamic first
//! dimension fails on an empty list). Two in-memory types have no such form, so the writer
//! stores them differently and the reader restores them:
//!
//! - **One-element vectors** (`FixedSizeList<T, 1>`, PointGoal's one-number action) are stored
//!   as their `T` values, shape `[1]`. The reader gives a shape-`[1]` feature as a one-element
//!   list when it is a vector feature ([`is_vector_feature`]: `action`, `observation.*` other
//!   than images) and as `T` otherwise; a one-element vector under another name would read back
//!   as a scalar, so the writer refuses it ([`check_columns`]).
//! - **Lists of n-vectors** (`List<FixedSizeList<T, n>>`, labeled points) are stored flat as
//!   `List<T>`, shape `[-1]`, with the row width in the feature's info ([`ROW_WIDTH`]).
//!
//! Files that hold the in-memory forms (wksp wrote them before) read the same.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, FixedSizeListArray, ListArray, RecordBatch};
use arrow::buffer::{NullBuffer, OffsetBuffer};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};

use crate::core::error::{Error, Location, Result};
use crate::core::schema;

/// Field metadata (and feature info) key of a flat-stored list of vectors: the vectors' width.
pub const ROW_WIDTH: &str = "wksp.row_width";

/// Whether `name` is read as a vector at every width: LeRobot's action and state features.
pub fn is_vector_feature(name: &str) -> bool {
    name == schema::ACTION || (name.starts_with("observation.") && !name.starts_with(schema::OBSERVATION_IMAGES_PREFIX))
}

/// `FixedSizeList<ty, n>` with LeRobot's nullable `item` child.
fn fixed_list(ty: &DataType, n: i32) -> DataType {
    DataType::FixedSizeList(Arc::new(Field::new_list_field(ty.clone(), true)), n)
}

/// `FixedSizeList<ty, 1>`.
pub fn unit_list(ty: &DataType) -> DataType {
    fixed_list(ty, 1)
}

/// `List<FixedSizeList<ty, width>>`.
pub fn vector_list(ty: &DataType, width: i32) -> DataType {
    DataType::List(Arc::new(Field::new_list_field(fixed_list(ty, width), true)))
}

/// The item type of a one-element fixed-size list type.
fn unit_item(ty: &DataType) -> Option<&DataType> {
    match ty {
        DataType::FixedSizeList(item, 1) => Some(item.data_type()),
        _ => None,
    }
}

/// The item type and width of a list of fixed-size vectors.
fn vector_list_item(ty: &DataType) -> Option<(&DataType, i32)> {
    match ty {
        DataType::List(row) => match row.data_type() {
            DataType::FixedSizeList(item, n) => Some((item.data_type(), *n)),
            _ => None,
        },
        _ => None,
    }
}

/// Refuses a one-element vector column that would read back as a scalar.
pub fn check_columns(field: &Field) -> Result<()> {
    if unit_item(field.data_type()).is_some() && !is_vector_feature(field.name()) {
        return Err(Error::schema(
            Location::default().column(field.name()),
            "a one-element vector: LeRobot stores shape [1] as a scalar, and only `action` and `observation.*` read back as vectors; make it a scalar column",
        ));
    }
    Ok(())
}

/// The field as stored.
pub fn stored_field(field: &Field) -> Field {
    if let Some(item) = unit_item(field.data_type()) {
        return field.clone().with_data_type(item.clone());
    }
    if let Some((item, n)) = vector_list_item(field.data_type()) {
        let mut metadata = field.metadata().clone();
        metadata.insert(ROW_WIDTH.to_string(), n.to_string());
        return field.clone().with_data_type(DataType::List(Arc::new(Field::new_list_field(item.clone(), true)))).with_metadata(metadata);
    }
    field.clone()
}

/// The schema as stored.
pub fn stored_schema(schema: &Schema) -> SchemaRef {
    let fields: Vec<Field> = schema.fields().iter().map(|f| stored_field(f)).collect();
    Arc::new(Schema::new_with_metadata(fields, schema.metadata().clone()))
}

/// The in-memory field of a stored one (of a feature read from info.json): a flat list with a
/// row width becomes a list of vectors, without the width key.
pub fn memory_field(field: Field) -> Field {
    let width = field.metadata().get(ROW_WIDTH).and_then(|w| w.parse::<i32>().ok()).filter(|&w| w > 0);
    match (width, field.data_type()) {
        (Some(n), DataType::List(item)) if item.data_type().is_primitive() => {
            let ty = vector_list(item.data_type(), n);
            let metadata: HashMap<String, String> =
                field.metadata().iter().filter(|(k, _)| k.as_str() != ROW_WIDTH).map(|(k, v)| (k.clone(), v.clone())).collect();
            field.with_data_type(ty).with_metadata(metadata)
        }
        _ => field,
    }
}

/// `batch` as stored (of [`stored_schema`]).
pub fn to_stored(batch: &RecordBatch, stored: &SchemaRef) -> Result<RecordBatch> {
    let columns = batch
        .schema()
        .fields()
        .iter()
        .zip(batch.columns())
        .map(|(f, c)| {
            if unit_item(c.data_type()).is_some() {
                return unwrap_unit(c);
            }
            if vector_list_item(c.data_type()).is_some() {
                return flatten_rows(c, f.name());
            }
            Ok(c.clone())
        })
        .collect::<Result<Vec<ArrayRef>>>()?;
    Ok(RecordBatch::try_new(stored.clone(), columns)?)
}

/// Whether a stored column type `found` holds the in-memory type `expected` in its stored form.
pub fn is_stored_form(expected: &DataType, found: &DataType) -> bool {
    if let Some(item) = unit_item(expected) {
        return schema::types_compatible(item, found);
    }
    if let Some(item) = unit_item(found) {
        return schema::types_compatible(expected, item);
    }
    match (vector_list_item(expected), found) {
        (Some((item, _)), DataType::List(f) | DataType::LargeList(f)) => schema::types_compatible(item, f.data_type()),
        _ => false,
    }
}

/// A stored column in the in-memory form of `expected`; `column` names it in errors.
pub fn to_memory(array: &ArrayRef, expected: &DataType, column: &str) -> Result<ArrayRef> {
    if let (Some(item), None) = (unit_item(expected), unit_item(array.data_type())) {
        let values = arrow::compute::cast(array, item)?;
        return Ok(Arc::new(FixedSizeListArray::try_new(Arc::new(Field::new_list_field(item.clone(), true)), 1, values, array.nulls().cloned())?));
    }
    if let (None, Some(_)) = (unit_item(expected), unit_item(array.data_type())) {
        return unwrap_unit(array);
    }
    if let Some((item, n)) = vector_list_item(expected)
        && vector_list_item(array.data_type()).is_none()
        && matches!(array.data_type(), DataType::List(_) | DataType::LargeList(_))
    {
        let flat = arrow::compute::cast(array, &DataType::List(Arc::new(Field::new_list_field(item.clone(), true))))?;
        let flat = flat.as_list::<i32>();
        let n = n as usize;
        let offsets = flat.value_offsets();
        if let Some(r) = (0..flat.len()).find(|&r| !((offsets[r + 1] - offsets[r]) as usize).is_multiple_of(n)) {
            return Err(Error::data(
                Location::default().column(column),
                format!("row {r} holds {} numbers, not whole {n}-vectors", offsets[r + 1] - offsets[r]),
            ));
        }
        let first = offsets[0] as usize;
        let values = flat.values().slice(first, offsets[flat.len()] as usize - first);
        let rows = FixedSizeListArray::try_new(Arc::new(Field::new_list_field(item.clone(), true)), n as i32, values, None)?;
        let offsets = OffsetBuffer::new(offsets.iter().map(|&o| (o - offsets[0]) / n as i32).collect::<Vec<_>>().into());
        return Ok(Arc::new(ListArray::try_new(
            Arc::new(Field::new_list_field(rows.data_type().clone(), true)),
            offsets,
            Arc::new(rows),
            flat.nulls().cloned(),
        )?));
    }
    Ok(array.clone())
}

/// A one-element list column as its values, null where the list or its item is null.
fn unwrap_unit(array: &ArrayRef) -> Result<ArrayRef> {
    let list = array.as_fixed_size_list();
    let values = list.values().slice(list.offset(), list.len());
    let nulls = NullBuffer::union(list.nulls(), values.nulls());
    Ok(arrow::array::make_array(values.to_data().into_builder().nulls(nulls).build()?))
}

/// A list of fixed-size vectors as a flat list of their components.
fn flatten_rows(array: &ArrayRef, column: &str) -> Result<ArrayRef> {
    let list = array.as_list::<i32>();
    let rows = list.values().as_fixed_size_list();
    if rows.null_count() > 0 {
        return Err(Error::data(Location::default().column(column), "a null vector inside a list: it has no flat stored form"));
    }
    let n = rows.value_length();
    let offsets = list.value_offsets();
    let first = offsets[0] as usize;
    let values = rows.values().slice((rows.offset() + first) * n as usize, (offsets[list.len()] as usize - first) * n as usize);
    let offsets = OffsetBuffer::new(offsets.iter().map(|&o| (o - offsets[0]) * n).collect::<Vec<_>>().into());
    let item = Arc::new(Field::new_list_field(values.data_type().clone(), true));
    Ok(Arc::new(ListArray::try_new(item, offsets, values, list.nulls().cloned())?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Float32Array, Int64Array};

    fn unit_column(values: Vec<Option<f32>>) -> ArrayRef {
        let values = Arc::new(Float32Array::from(values));
        Arc::new(FixedSizeListArray::try_new(Arc::new(Field::new_list_field(DataType::Float32, true)), 1, values, None).unwrap())
    }

    #[test]
    fn a_unit_vector_is_stored_as_a_scalar_and_read_back_as_a_vector() {
        let schema = Arc::new(Schema::new(vec![Field::new("action", unit_list(&DataType::Float32), true), Field::new("index", DataType::Int64, false)]));
        let action = unit_column(vec![Some(0.5), None, Some(-1.0)]);
        let batch = RecordBatch::try_new(schema.clone(), vec![action.clone(), Arc::new(Int64Array::from(vec![0, 1, 2]))]).unwrap();
        // Slices keep their parent's values: take only the slice's window.
        let batch = batch.slice(1, 2);
        let stored = stored_schema(&schema);
        assert_eq!(stored.field(0).data_type(), &DataType::Float32);
        let on_disk = to_stored(&batch, &stored).unwrap();
        let scalars = on_disk.column(0).as_primitive::<arrow::datatypes::Float32Type>();
        assert_eq!((scalars.is_null(0), scalars.value(1)), (true, -1.0));
        let back = to_memory(on_disk.column(0), schema.field(0).data_type(), "action").unwrap();
        assert_eq!(back.data_type(), schema.field(0).data_type());
        let back = back.as_fixed_size_list();
        assert!(back.is_null(0));
        assert_eq!(back.value(1).as_primitive::<arrow::datatypes::Float32Type>().value(0), -1.0);
        // And an old one-element list read as a scalar.
        let scalar = to_memory(&action, &DataType::Float32, "x").unwrap();
        assert_eq!(scalar.as_primitive::<arrow::datatypes::Float32Type>().value(2), -1.0);
    }

    #[test]
    fn a_list_of_points_is_stored_flat_and_read_back_whole() {
        let points = crate::core::batch::points_array(&[Some(vec![[0.1, 0.2], [0.3, 0.4]]), None, Some(vec![]), Some(vec![[0.5, 0.6]])]);
        let field = Field::new("label.point.event", points.data_type().clone(), true);
        let schema = Arc::new(Schema::new(vec![field.clone()]));
        let batch = RecordBatch::try_new(schema.clone(), vec![Arc::new(points)]).unwrap().slice(1, 3);
        let stored = stored_schema(&schema);
        assert_eq!(stored.field(0).metadata().get(ROW_WIDTH).map(String::as_str), Some("2"));
        let on_disk = to_stored(&batch, &stored).unwrap();
        let flat = on_disk.column(0).as_list::<i32>();
        assert_eq!((flat.is_null(0), flat.value(1).len(), flat.value(2).len()), (true, 0, 2));
        assert_eq!(memory_field(stored.field(0).clone()), field);
        let back = to_memory(on_disk.column(0), field.data_type(), "label.point.event").unwrap();
        assert_eq!(back.as_ref(), batch.column(0).as_ref());
        let odd =
            Arc::new(ListArray::from_iter_primitive::<arrow::datatypes::Float32Type, _, _>(vec![Some(vec![Some(0.1), Some(0.2), Some(0.3)])])) as ArrayRef;
        let err = to_memory(&odd, field.data_type(), "label.point.event").unwrap_err().to_string();
        assert!(err.contains("label.point.event") && err.contains("3 numbers"), "{err}");
    }

    #[test]
    fn only_action_and_state_features_may_be_unit_vectors() {
        assert!(check_columns(&Field::new("observation.state", unit_list(&DataType::Float32), false)).is_ok());
        assert!(check_columns(&Field::new("action", unit_list(&DataType::Float32), false)).is_ok());
        let err = check_columns(&Field::new("privileged.tilt", unit_list(&DataType::Float32), false)).unwrap_err().to_string();
        assert!(err.contains("privileged.tilt") && err.contains("scalar"), "{err}");
        assert!(!is_vector_feature("observation.images.global"));
    }
}
