"""Reads a wksp dataset with the analytics tools users have (pyarrow, DuckDB, pandas) and
checks that it is what meta/info.json says it is, in the stored forms LeRobot's loader accepts
(`tests/interop/lerobot_roundtrip.py` checks the same with LeRobot itself). Exits non-zero with
a message otherwise.

Usage: python3 tests/interop/read_dataset.py DATASET_DIR
"""
import glob
import json
import sys

import duckdb
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq


def fail(msg):
    print(f"interop check failed: {msg}", file=sys.stderr)
    sys.exit(1)


root = sys.argv[1]
info = json.load(open(f"{root}/meta/info.json"))
files = sorted(glob.glob(f"{root}/data/*/*.parquet"))
if not files:
    fail("no data files")

# pyarrow: the stored Arrow schema comes back exactly, with the documented columns.
table = pq.read_table(files)
if table.num_rows != info["total_frames"]:
    fail(f"pyarrow reads {table.num_rows} rows, info.json says {info['total_frames']}")
if list(table.column_names) != list(info["features"]):
    fail(f"columns {table.column_names} != features {list(info['features'])}")
# LeRobot's loader maps a feature to a Hugging Face type by its shape alone (shape [1]: a scalar
# Value; [n]: a sequence of n; [-1]: a variable sequence; [a, b]: Array2D; image: Image), so
# the stored column must have exactly that form, and no list may hold a null element (LeRobot
# turns each value into a tensor).
for name, feature in info["features"].items():
    t = table.schema.field(name).type
    shape = feature["shape"]
    column = table.column(name)
    if feature["dtype"] == "image":
        if not pa.types.is_struct(t) or [f.name for f in t] != ["bytes", "path"]:
            fail(f"{name}: image feature stored as {t}, LeRobot needs struct<bytes, path>")
    elif shape == [1]:
        if pa.types.is_list(t) or pa.types.is_fixed_size_list(t) or pa.types.is_large_list(t):
            fail(f"{name}: shape [1] is a scalar for LeRobot, the file holds {t}")
    elif len(shape) == 1 and shape[0] > 0:
        if getattr(t, "list_size", None) != shape[0]:
            fail(f"{name}: {t} does not have shape {shape}")
    elif shape == [-1]:
        if not (pa.types.is_list(t) or pa.types.is_large_list(t)) or pa.types.is_nested(t.value_type):
            fail(f"{name}: shape [-1] is a flat variable list for LeRobot, the file holds {t}")
        if pc.list_flatten(column).null_count:
            fail(f"{name}: a list holds a null element, which LeRobot cannot turn into a tensor")
    elif len(shape) == 2:
        if getattr(t, "list_size", None) != shape[0] or getattr(t.value_type, "list_size", None) != shape[1]:
            fail(f"{name}: {t} does not have shape {shape}")
    else:
        fail(f"{name}: shape {shape} has no stored form that LeRobot reads")

# DuckDB over the glob, as in LeRobot's docs: totals and the global index agree.
con = duckdb.connect()
frames, episodes, lo, hi = con.execute(
    f"select count(*), count(distinct episode_index), min(index), max(index) from '{root}/data/*/*.parquet'"
).fetchone()
if (frames, episodes) != (info["total_frames"], info["total_episodes"]):
    fail(f"duckdb: {frames} frames, {episodes} episodes; info.json {info['total_frames']}, {info['total_episodes']}")
if (lo, hi) != (0, frames - 1):
    fail(f"index runs {lo}..{hi}, expected 0..{frames - 1}")

# pandas: the episodes table's ranges match the frames, the tasks table is indexed by task.
eps = pd.read_parquet(f"{root}/meta/episodes/chunk-000/file-000.parquet")
counts = con.execute(
    f"select episode_index, count(*), min(index), max(index) + 1 from '{root}/data/*/*.parquet' group by 1 order by 1"
).fetchall()
for row, (ep, n, start, stop) in zip(eps.itertuples(), counts):
    if (row.episode_index, row.length, row.dataset_from_index, row.dataset_to_index) != (ep, n, start, stop):
        fail(f"episode {ep}: table says {row.length} frames at {row.dataset_from_index}..{row.dataset_to_index}, data {n} at {start}..{stop}")
tasks = pd.read_parquet(f"{root}/meta/tasks.parquet")
if tasks.index.name != "task" or len(tasks) != info["total_tasks"]:
    fail(f"tasks table: index {tasks.index.name}, {len(tasks)} rows")

stats = json.load(open(f"{root}/meta/stats.json"))
state = table.column("observation.state").combine_chunks().flatten().to_numpy().reshape(frames, -1)
if abs(state.mean(axis=0) - stats["observation.state"]["mean"]).max() > 1e-6:
    fail("stats.json mean of observation.state disagrees with the data")
print(f"ok: {root}: {frames} frames, {episodes} episodes, {len(info['features'])} columns read by pyarrow, DuckDB and pandas")
