"""Reads a wksp dataset with the analytics tools users have (pyarrow, DuckDB, pandas) and
checks that it is what meta/info.json says it is. Exits non-zero with a message otherwise.

Usage: python3 tests/interop/read_dataset.py DATASET_DIR
"""
import glob
import json
import sys

import duckdb
import pandas as pd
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
for name, feature in info["features"].items():
    t = table.schema.field(name).type
    shape = feature["shape"]
    if shape[0] > 1 and getattr(t, "list_size", None) != shape[0]:
        fail(f"{name}: {t} does not have shape {shape}")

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
