//! What [`super::DatasetWriter::append`] needs besides the writer itself: the complete
//! episode rows of the dataset it grows (tasks and statistics, which [`super::Dataset`] does
//! not read), the checks that new episodes fit it, hard links that put its files into the
//! staging directory, and the atomic exchange that commits the grown dataset.
//!
//! # Commit
//! The grown dataset is built under `DIR.partial/`: the old data files and videos as hard links
//! (no copy), the new ones beside them, and all the metadata written afresh. The commit swaps
//! `DIR.partial` and `DIR` in one `renameat2(RENAME_EXCHANGE)` (Linux), so a reader opening
//! `DIR` sees either the old dataset or the grown one, both complete; then the old tree, now at
//! `DIR.partial` without a `progress.json`, is removed (a kill before that leaves it behind,
//! and the next writer of `DIR` discards it). Where the exchange is not available, `DIR` is
//! renamed aside first (to `DIR.partial.old-<pid>`): a kill between the two renames leaves no
//! `DIR`, never a wrong one.

use std::path::Path;

use arrow::array::{Array, ArrowPrimitiveType, AsArray, ListArray};
use arrow::datatypes::{DataType, Float64Type, SchemaRef, UInt64Type};

use super::Dataset;
use super::info::EpisodeRecord;
use super::stats::FeatureStats;
use crate::core::error::{Error, Location, Result};

/// The dataset's episode rows with their tasks and statistics (`stats/<feature>/<stat>`
/// columns; LeRobot's nested image statistics flattened), as the writer keeps its own.
pub(super) fn full_episode_records(dataset: &Dataset) -> Result<Vec<EpisodeRecord>> {
    let (table, path) = super::reader::read_episodes_table(dataset.root())?;
    let mut records = dataset.episodes().to_vec();
    if table.num_rows() != records.len() {
        return Err(Error::Internal(format!("{} rows in {} but {} episodes read", table.num_rows(), path.display(), records.len())));
    }
    if let Some(tasks) = table.column_by_name("tasks") {
        let tasks = tasks.as_list_opt::<i32>().ok_or_else(|| Error::schema(Location::file(&path).column("tasks"), "not a list of strings"))?;
        for (r, record) in records.iter_mut().enumerate() {
            let texts = tasks.value(r);
            let texts = texts.as_string_opt::<i32>().ok_or_else(|| Error::schema(Location::file(&path).column("tasks"), "not a list of strings"))?;
            record.tasks = texts.iter().flatten().map(str::to_string).collect();
        }
    }
    // Features with statistics, in the table's column order.
    let mut features: Vec<String> = Vec::new();
    for field in table.schema().fields() {
        if let Some(feature) = field.name().strip_prefix("stats/").and_then(|rest| rest.strip_suffix("/mean")) {
            features.push(feature.to_string());
        }
    }
    for feature in features {
        let column = |stat: &str| table.column_by_name(&format!("stats/{feature}/{stat}")).cloned();
        let (Some(min), Some(max), Some(mean), Some(std), Some(count)) = (column("min"), column("max"), column("mean"), column("std"), column("count")) else {
            continue;
        };
        for (r, record) in records.iter_mut().enumerate() {
            if mean.is_null(r) {
                continue;
            }
            let at = || Location::file(&path).column(format!("stats/{feature}")).episode(record.episode_index);
            let numbers = |a: &dyn Array| flat_numbers(a, r).ok_or_else(|| Error::schema(at(), "statistics must be (nested) lists of numbers"));
            let stats = FeatureStats {
                min: numbers(&min)?,
                max: numbers(&max)?,
                mean: numbers(&mean)?,
                std: numbers(&std)?,
                count: counts(&count, r).ok_or_else(|| Error::schema(at(), "count must be a list of integers"))?,
            };
            record.stats.insert(feature.clone(), stats);
        }
    }
    Ok(records)
}

/// Row `r` of a (nested) list column of floats, flattened.
fn flat_numbers(column: &dyn Array, r: usize) -> Option<Vec<f64>> {
    fn flatten(values: &dyn Array, out: &mut Vec<f64>) -> Option<()> {
        match values.data_type() {
            DataType::Float64 => out.extend(values.as_primitive::<Float64Type>().iter().map(|v| v.unwrap_or(f64::NAN))),
            // LeRobot gives a Boolean feature Boolean min and max (and integer features integers).
            t if t.is_numeric() || *t == DataType::Boolean => {
                let values = arrow::compute::cast(values, &DataType::Float64).ok()?;
                out.extend(values.as_primitive::<Float64Type>().iter().map(|v| v.unwrap_or(f64::NAN)));
            }
            DataType::List(_) => {
                let list = values.as_list::<i32>();
                for i in 0..list.len() {
                    flatten(list.value(i).as_ref(), out)?;
                }
            }
            _ => return None,
        }
        Some(())
    }
    let list = column.as_list_opt::<i32>()?;
    if let Some(row) = flat_row::<Float64Type>(list, r) {
        return Some(row);
    }
    let mut out = Vec::new();
    flatten(list.value(r).as_ref(), &mut out)?;
    Some(out)
}

/// Row `r` of a list of `T` values without nulls, wksp's own form of the statistics: a slice of
/// the values (slicing the list per row costs more than the numbers, over every episode and
/// statistic). None for other forms.
fn flat_row<T: ArrowPrimitiveType>(list: &ListArray, r: usize) -> Option<Vec<T::Native>> {
    let values = list.values().as_primitive_opt::<T>().filter(|v| v.null_count() == 0)?;
    let offsets = list.value_offsets();
    Some(values.values()[offsets[r] as usize..offsets[r + 1] as usize].to_vec())
}

/// Row `r` of a list column of counts (u64 as wksp writes them, i64 as LeRobot's pandas does).
fn counts(column: &dyn Array, r: usize) -> Option<Vec<u64>> {
    let list = column.as_list_opt::<i32>()?;
    if let Some(row) = flat_row::<UInt64Type>(list, r) {
        return Some(row);
    }
    let values = list.value(r);
    match values.data_type() {
        DataType::UInt64 => Some(values.as_primitive::<UInt64Type>().iter().map(|v| v.unwrap_or(0)).collect()),
        DataType::Int64 => Some(values.as_primitive::<arrow::datatypes::Int64Type>().iter().map(|v| v.unwrap_or(0).max(0) as u64).collect()),
        _ => None,
    }
}

/// Checks that episodes of `schema` at `fps` with `tasks` can be appended to `dataset`: the
/// same columns of the same types (in any order), the same rate, the dataset's tasks first (so
/// that `task_index` means the same in old and new episodes), and frames stored alike. Returns
/// where each of the dataset's columns is in `schema`.
pub(super) fn check_appendable(dataset: &Dataset, schema: &SchemaRef, fps: u32, tasks: &[String], video: bool) -> Result<Vec<usize>> {
    let at = Location::file(dataset.root());
    let old = dataset.schema();
    let names = |s: &SchemaRef| s.fields().iter().map(|f| f.name().as_str()).collect::<Vec<_>>().join(", ");
    let order: Option<Vec<usize>> = old.fields().iter().map(|f| schema.index_of(f.name()).ok()).collect();
    let order = match order {
        Some(order) if old.fields().len() == schema.fields().len() => order,
        _ => return Err(Error::schema(at, format!("cannot append: the dataset's columns are [{}], the new episodes' [{}]", names(old), names(schema)))),
    };
    for (a, &i) in old.fields().iter().zip(&order) {
        if a.data_type() != schema.field(i).data_type() {
            return Err(Error::schema(
                at.column(a.name()),
                format!("cannot append: the dataset holds {}, the new episodes {}", a.data_type(), schema.field(i).data_type()),
            ));
        }
    }
    if dataset.info().fps != fps {
        return Err(Error::data(at, format!("cannot append episodes at {fps} fps to a dataset at {} fps", dataset.info().fps)));
    }
    if !tasks.starts_with(dataset.tasks()) {
        return Err(Error::data(
            at.column(crate::core::schema::TASK_INDEX),
            format!("cannot append: the dataset's tasks {:?} must come first among the new episodes' {tasks:?}", dataset.tasks()),
        ));
    }
    let has_frames = schema.fields().iter().any(|f| crate::core::schema::image_shape(f).is_some());
    let has_videos = !dataset.info().video_keys().is_empty();
    if has_frames && has_videos != video {
        let (has, asked) = if has_videos { ("videos", "as PNG") } else { ("PNG frames", "as video") };
        return Err(Error::Config(format!("{}: cannot append frames {asked} to a dataset that stores {has}", dataset.root().display())));
    }
    Ok(order)
}

/// Puts `from` at `to` as a hard link (the same bytes, no copy), or a copy where the file
/// system has no links.
pub(super) fn link_or_copy(from: &Path, to: &Path) -> Result<()> {
    if let Some(dir) = to.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    if to.exists() {
        return Ok(());
    }
    std::fs::hard_link(from, to).or_else(|_| std::fs::copy(from, to).map(|_| ())).map_err(|e| Error::io(to, e))
}

/// Replaces the directory `target` by `staging` (see the module docs); the old tree is removed
/// once the new one is in place, as well as it can be (the commit has happened by then).
pub(super) fn replace_dir(staging: &Path, target: &Path) -> Result<()> {
    match exchange(staging, target) {
        Ok(()) => {
            let _ = std::fs::remove_dir_all(staging);
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::Unsupported => {
            // Without the exchange: the old tree aside (a name no one else uses), the new one in.
            let mut name = staging.as_os_str().to_os_string();
            name.push(format!(".old-{}", std::process::id()));
            let aside = std::path::PathBuf::from(name);
            std::fs::rename(target, &aside).map_err(|e| Error::io(target, e))?;
            std::fs::rename(staging, target).map_err(|e| Error::io(target, e))?;
            let _ = std::fs::remove_dir_all(&aside);
            Ok(())
        }
        Err(e) => Err(Error::io(target, e)),
    }
}

/// Swaps two paths atomically; `Unsupported` where the filesystem or kernel cannot.
#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    use rustix::fs::{CWD, RenameFlags, renameat_with};
    use rustix::io::Errno;
    renameat_with(CWD, a, CWD, b, RenameFlags::EXCHANGE).map_err(|e| match e {
        Errno::INVAL | Errno::NOSYS | Errno::OPNOTSUPP => std::io::Error::from(std::io::ErrorKind::Unsupported),
        other => std::io::Error::from(other),
    })
}

#[cfg(not(target_os = "linux"))]
fn exchange(_: &Path, _: &Path) -> std::io::Result<()> {
    Err(std::io::Error::from(std::io::ErrorKind::Unsupported))
}
