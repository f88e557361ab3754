//! One Parquet data file of a dataset, written in row groups of exactly [`ROW_GROUP_ROWS`]
//! rows (the last one shorter). A complete row group is then the same bytes however the file
//! goes on, so an append that continues a dataset's last data file copies its complete row
//! groups as bytes ([`DataFileWriter::copy_row_groups`]) and encodes again only the rows of
//! the last one, instead of the whole file.
//!
//! Rows are encoded by the `parquet` crate's Arrow column writers exactly as its `ArrowWriter`
//! with `max_row_group_row_count = ROW_GROUP_ROWS` encodes them (the same split of a batch at a
//! row-group boundary, the same pages, the same footer): a test checks the bytes. Encoding a
//! row group's rows needs the same calls as their first writing (page boundaries follow the
//! batches), which the dataset writer gives: one call per episode, or per episode part where a
//! row group ends inside an episode.

use std::fs::File;
use std::io::Write;
use std::ops::Range;

use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_writer::{ArrowColumnWriter, ArrowRowGroupWriterFactory, compute_leaves};
use parquet::column::writer::ColumnCloseResult;
use parquet::errors::{ParquetError, Result};
use parquet::file::metadata::{PageIndexPolicy, ParquetMetaData, ParquetMetaDataOptions, ParquetMetaDataReader};
use parquet::file::properties::WriterProperties;
use parquet::file::statistics::Statistics;
use parquet::file::writer::SerializedFileWriter;

/// Rows per row group of a data file. Small enough that continuing a file encodes little
/// again; large enough that a row group's footer entry is small beside its data.
pub const ROW_GROUP_ROWS: usize = 1024;

/// Writes one data file; see the module docs.
pub struct DataFileWriter<W: Write + Send> {
    file: SerializedFileWriter<W>,
    factory: ArrowRowGroupWriterFactory,
    schema: SchemaRef,
    /// The row group being filled: its column writers and rows so far.
    open: Option<(Vec<ArrowColumnWriter>, usize)>,
}

impl<W: Write + Send> DataFileWriter<W> {
    /// A writer of rows of `schema` into `out`, with `props` (the `ARROW:schema` footer entry
    /// is added, as `ArrowWriter` adds it).
    pub fn try_new(out: W, schema: SchemaRef, props: WriterProperties) -> Result<Self> {
        let props = props.into_builder().set_max_row_group_row_count(Some(ROW_GROUP_ROWS)).build();
        let (file, factory) = ArrowWriter::try_new(out, schema.clone(), Some(props))?.into_serialized_writer()?;
        Ok(Self { file, factory, schema, open: None })
    }

    /// Encodes `batch`, closing a row group each time it reaches [`ROW_GROUP_ROWS`] rows.
    pub fn write(&mut self, batch: &RecordBatch) -> Result<()> {
        let mut at = 0;
        while at < batch.num_rows() {
            let (writers, rows) = match &mut self.open {
                Some(open) => open,
                none => none.insert((self.factory.create_column_writers(self.file.flushed_row_groups().len())?, 0)),
            };
            let n = (batch.num_rows() - at).min(ROW_GROUP_ROWS - *rows);
            let part = batch.slice(at, n);
            let mut leaves = writers.iter_mut();
            for (field, column) in self.schema.fields().iter().zip(part.columns()) {
                for leaf in compute_leaves(field, column)? {
                    leaves.next().ok_or_else(|| ParquetError::General(format!("no column writer left for {}", field.name())))?.write(&leaf)?;
                }
            }
            *rows += n;
            at += n;
            if *rows == ROW_GROUP_ROWS {
                self.close_row_group()?;
            }
        }
        Ok(())
    }

    /// Copies row groups `groups` of `source` (whose footer is `metadata`, as [`read_metadata`]
    /// reads it) into this file as they are: their bytes, column statistics and page index.
    /// Between row groups only, and from a file of the same schema (the writer checks each
    /// column's descriptor).
    pub fn copy_row_groups(&mut self, source: &File, metadata: &ParquetMetaData, groups: Range<usize>) -> Result<()> {
        if self.open.is_some() {
            return Err(ParquetError::General("row groups are copied between row groups only".into()));
        }
        let page_index = metadata.page_index();
        for g in groups {
            let group = metadata.row_group(g);
            let mut out = self.file.next_row_group()?;
            for (c, column) in group.columns().iter().enumerate() {
                let metadata = match column.statistics() {
                    Some(stats) => {
                        column.clone().into_builder().set_statistics(as_written(stats.clone(), column.column_descr().sort_order().is_signed())).build()?
                    }
                    None => column.clone(),
                };
                let close = ColumnCloseResult {
                    bytes_written: column.compressed_size() as u64,
                    rows_written: group.num_rows() as u64,
                    metadata,
                    bloom_filter: None, // wksp writes none
                    column_index: page_index.and_then(|p| p.column_index(g, c)).cloned(),
                    offset_index: page_index.and_then(|p| p.offset_index(g, c)).cloned(),
                };
                out.append_column(source, close)?;
            }
            out.close()?;
        }
        Ok(())
    }

    fn close_row_group(&mut self) -> Result<()> {
        let Some((writers, _)) = self.open.take() else { return Ok(()) };
        let mut group = self.file.next_row_group()?;
        for writer in writers {
            writer.close()?.append_to_row_group(&mut group)?;
        }
        group.close()?;
        Ok(())
    }

    /// Bytes written to the file so far (closed row groups).
    pub fn bytes_written(&self) -> usize {
        self.file.bytes_written()
    }

    /// The estimated encoded size of the open row group.
    pub fn in_progress_size(&self) -> usize {
        self.open.as_ref().map_or(0, |(writers, _)| writers.iter().map(ArrowColumnWriter::get_estimated_total_bytes).sum())
    }

    /// Closes the last row group, writes the footer and gives back the output.
    pub fn into_inner(mut self) -> Result<W> {
        self.close_row_group()?;
        self.file.into_inner()
    }
}

/// Column statistics as the column writer makes them, where reading them back loses a flag:
/// a column of signed sort order also fills the deprecated `min` and `max` fields (for older
/// readers).
fn as_written(stats: Statistics, signed: bool) -> Statistics {
    match stats {
        Statistics::Boolean(s) => Statistics::Boolean(s.with_backwards_compatible_min_max(signed)),
        Statistics::Int32(s) => Statistics::Int32(s.with_backwards_compatible_min_max(signed)),
        Statistics::Int64(s) => Statistics::Int64(s.with_backwards_compatible_min_max(signed)),
        Statistics::Int96(s) => Statistics::Int96(s.with_backwards_compatible_min_max(signed)),
        Statistics::Float(s) => Statistics::Float(s.with_backwards_compatible_min_max(signed)),
        Statistics::Double(s) => Statistics::Double(s.with_backwards_compatible_min_max(signed)),
        Statistics::ByteArray(s) => Statistics::ByteArray(s.with_backwards_compatible_min_max(signed)),
        Statistics::FixedLenByteArray(s) => Statistics::FixedLenByteArray(s.with_backwards_compatible_min_max(signed)),
    }
}

/// The footer of the Parquet file `source` with all that [`DataFileWriter::copy_row_groups`]
/// keeps: the page index, and the page encoding statistics as written (not the mask the
/// reader gives by default, which a copy would write without them).
pub fn read_metadata(source: &File) -> Result<ParquetMetaData> {
    ParquetMetaDataReader::new()
        .with_page_index_policy(PageIndexPolicy::Optional)
        .with_metadata_options(Some(ParquetMetaDataOptions::new().with_encoding_stats_as_mask(false)))
        .parse_and_finish(source)
}

/// How many leading row groups of a file are complete ([`ROW_GROUP_ROWS`] rows each).
pub fn complete_row_groups(metadata: &ParquetMetaData) -> usize {
    metadata.row_groups().iter().take_while(|g| g.num_rows() == ROW_GROUP_ROWS as i64).count()
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use arrow::array::{Float32Array, Int64Array, ListArray, StringArray};
    use arrow::datatypes::{DataType, Field, Float32Type, Schema};
    use parquet::basic::Compression;

    use super::*;

    fn schema() -> SchemaRef {
        Arc::new(Schema::new(vec![
            Field::new("index", DataType::Int64, false),
            Field::new("label", DataType::Utf8, true),
            Field::new("state", DataType::List(Arc::new(Field::new("item", DataType::Float32, true))), false),
            Field::new("reward", DataType::Float32, false),
        ]))
    }

    /// An "episode" of `n` rows from `from`, with values that do not compress to nothing.
    fn episode(from: usize, n: usize) -> RecordBatch {
        let rows = from..from + n;
        let label = StringArray::from_iter(rows.clone().map(|i| (i % 3 != 0).then(|| format!("frame {}", i * 7 % 11))));
        let state =
            ListArray::from_iter_primitive::<Float32Type, _, _>(rows.clone().map(|i| Some((0..(i % 4 + 1)).map(move |k| Some((i * 31 + k) as f32 * 0.37)))));
        let reward = Float32Array::from_iter_values(rows.clone().map(|i| (i as f32).sin()));
        RecordBatch::try_new(schema(), vec![Arc::new(Int64Array::from_iter_values(rows.map(|i| i as i64))), Arc::new(label), Arc::new(state), Arc::new(reward)])
            .unwrap()
    }

    fn props() -> WriterProperties {
        WriterProperties::builder().set_compression(Compression::SNAPPY).build()
    }

    /// Episode lengths that put row-group boundaries inside episodes and at their ends.
    const LENGTHS: [usize; 9] = [300, 724, 1500, 1, 1023, 2048, 77, 1024, 5];

    fn written(lengths: &[usize]) -> Vec<u8> {
        let mut w = DataFileWriter::try_new(Vec::new(), schema(), props()).unwrap();
        let mut from = 0;
        for &n in lengths {
            w.write(&episode(from, n)).unwrap();
            from += n;
        }
        w.into_inner().unwrap()
    }

    #[test]
    fn the_bytes_are_those_of_arrow_writer_with_the_same_row_group_bound() {
        let mut arrow =
            ArrowWriter::try_new(Vec::new(), schema(), Some(props().into_builder().set_max_row_group_row_count(Some(ROW_GROUP_ROWS)).build())).unwrap();
        let mut from = 0;
        for n in LENGTHS {
            arrow.write(&episode(from, n)).unwrap();
            from += n;
        }
        assert_eq!(written(&LENGTHS), arrow.into_inner().unwrap());
    }

    #[test]
    fn a_file_continued_from_its_complete_row_groups_is_the_file_written_at_once() {
        let whole = written(&LENGTHS);
        // The first 5 episodes (3548 rows: 3 complete row groups and 476 rows) as a file...
        let first = written(&LENGTHS[..5]);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("first.parquet");
        std::fs::write(&path, &first).unwrap();
        let source = File::open(&path).unwrap();
        let metadata = read_metadata(&source).unwrap();
        assert!(metadata.page_index().is_some());
        let complete = complete_row_groups(&metadata);
        assert_eq!((complete, metadata.num_row_groups()), (3, 4));
        // ...continued: its complete row groups copied, the rest of episode 4 and the later
        // episodes encoded.
        let mut w = DataFileWriter::try_new(Vec::new(), schema(), props()).unwrap();
        w.copy_row_groups(&source, &metadata, 0..complete).unwrap();
        let copied = complete * ROW_GROUP_ROWS;
        let mut from = 0;
        for n in LENGTHS {
            let start = from.max(copied);
            if from + n > copied {
                w.write(&episode(start, from + n - start)).unwrap();
            }
            from += n;
        }
        let continued = w.into_inner().unwrap();
        let first_difference = continued.iter().zip(&whole).position(|(a, b)| a != b);
        assert!(continued == whole, "{} vs {} bytes, first difference at {first_difference:?}", continued.len(), whole.len());
    }

    #[test]
    fn copying_inside_a_row_group_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.parquet");
        std::fs::write(&path, written(&[2048])).unwrap();
        let source = File::open(&path).unwrap();
        let metadata = read_metadata(&source).unwrap();
        let mut w = DataFileWriter::try_new(Vec::new(), schema(), props()).unwrap();
        w.write(&episode(0, 10)).unwrap();
        assert!(w.copy_row_groups(&source, &metadata, 0..1).is_err());
    }
}
