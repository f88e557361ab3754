"""Reads a `wksp view` recording with Rerun's own Python SDK and checks it against the dataset.

    python3 tests/interop/rerun_view.py E.rrd DATASET EPISODE [--expect ENTITY]...

Rerun's `RrdReader` (rerun-sdk, pinned in tests/interop/requirements-rerun.txt to the Rust
SDK's version) decodes every chunk of the file. The episode's frames are read from the
dataset's Parquet files with pyarrow, and the recording must hold, on its `frame` timeline:
each camera's PNG bytes exactly (a video camera: one decoded PNG per frame); `observation.state` and `action` value for value; one
`vlm/event` scalar per labeled frame with the label's value; a box set per frame on the
salient camera, as many boxes as `salient.patch` has members, each centred on its patch of
the token grid; and, for every `--expect`ed
entity, one row per frame (slot probabilities within [0, 1]). Prints one `ok` line per check
and exits non-zero on the first failure.
"""

import argparse
import glob
import json
import os
import sys
from collections import defaultdict

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from rerun.experimental import RrdReader


def fail(message):
    print(f"FAIL {message}")
    sys.exit(1)


def recording_rows(path):
    """Per entity path: (frame, {component: value}) rows of its temporal chunks, by frame."""
    rows = defaultdict(list)
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.is_static or "frame" not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        data = [f.name for f in batch.schema if (f.metadata or {}).get(b"rerun:kind") == b"data"]
        frames = batch.column("frame").to_pylist()
        columns = {name: batch.column(name).to_pylist() for name in data}
        for r, frame in enumerate(frames):
            rows[chunk.entity_path].append((frame, {name: values[r] for name, values in columns.items()}))
    return {entity: sorted(r, key=lambda row: row[0]) for entity, r in rows.items()}


def component(row, suffix):
    """The value of the row's component whose name ends with `suffix` (e.g. ':scalars')."""
    for name, value in row.items():
        if name.endswith(suffix):
            return value
    fail(f"no component *{suffix} in {sorted(row)}")


def episode_table(dataset, episode):
    files = sorted(glob.glob(os.path.join(dataset, "data", "chunk-*", "file-*.parquet")))
    table = pa.concat_tables([pq.read_table(f) for f in files])
    table = table.filter(pc.equal(table["episode_index"], episode))
    return table.sort_by("frame_index")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("rrd")
    parser.add_argument("dataset")
    parser.add_argument("episode", type=int)
    parser.add_argument("--expect", action="append", default=[])
    args = parser.parse_args()

    rows = recording_rows(args.rrd)
    table = episode_table(args.dataset, args.episode)
    n = table.num_rows
    frames = table["frame_index"].to_pylist()
    print(f"ok {args.rrd}: {len(rows)} temporal entities, episode {args.episode} has {n} frames")

    def entity(path, count=n):
        got = rows.get("/" + path)
        if got is None:
            fail(f"no entity /{path} (entities: {sorted(rows)})")
        if len(got) != count:
            fail(f"/{path}: {len(got)} rows, expected {count}")
        return got

    for name in table.column_names:
        if not name.startswith("observation.images.") or not pa.types.is_struct(table[name].type):
            continue
        got = entity("cameras/" + name[len("observation.images."):])
        expected = [image["bytes"] for image in table[name].to_pylist()]
        if [f for f, _ in got] != frames or [bytes(component(r, ":blob")[0]) for _, r in got] != expected:
            fail(f"{name}: the recording's PNG bytes differ from the dataset's")
        print(f"ok {name}: {n} PNG frames, byte for byte")

    # Video cameras hold no bytes in the data files: one decoded frame per row, as a PNG.
    with open(os.path.join(args.dataset, "meta", "info.json")) as f:
        videos = [k for k, v in json.load(f)["features"].items() if v["dtype"] == "video"]
    for name in videos:
        got = entity("cameras/" + name[len("observation.images."):])
        if not all(bytes(component(r, ":blob")[0]).startswith(b"\x89PNG") for _, r in got):
            fail(f"{name}: a frame that is not a PNG")
        print(f"ok {name} (video): {n} decoded frames")

    for name, path in [("observation.state", "observation/state"), ("action", "action")]:
        if name not in table.column_names:
            continue
        got = entity(path)
        expected = [v if isinstance(v, list) else [v] for v in table[name].to_pylist()]
        if [component(r, ":scalars") for _, r in got] != expected:
            fail(f"{name}: the recording's scalars differ from the dataset's values")
        print(f"ok {name}: {n} rows of {len(expected[0])} series, value for value")

    if "label.event" in table.column_names:
        labels = [(f, v) for f, v in zip(frames, table["label.event"].to_pylist()) if v is not None]
        got = entity("vlm/event", len(labels))
        if [(f, component(r, ":scalars")) for f, r in got] != [(f, [1.0 if v else 0.0]) for f, v in labels]:
            fail("label.event: the recording's answers differ from the dataset's")
        print(f"ok label.event: {len(labels)} labeled frames, answer for answer")

    if "salient.patch" in table.column_names:
        sizes = [len(p or []) for p in table["salient.patch"].to_pylist()]
        boxes = [(k, v) for k, v in rows.items() if k.endswith("/salient")]
        if len(boxes) != 1:
            fail(f"one salient box entity expected, got {[k for k, _ in boxes]}")
        got = entity(boxes[0][0][1:])
        if [f for f, _ in got] != frames or [len(component(r, ":half_sizes") or []) for _, r in got] != sizes:
            fail("salient.patch: box counts differ from the salient sets' sizes")
        # Each box's centre: its patch's centre on the token grid (info.json), in pixels.
        with open(os.path.join(args.dataset, "meta", "info.json")) as f:
            features = json.load(f)["features"]
        grid = features["tokens.global"]["info"]["wksp.token_grid"]
        (grid_rows, cols), (x0, y0, x1, y1) = grid["grid"], grid["view"]
        height, width = features["observation.images.global"]["shape"][:2]
        for (frame, r), patches in zip(got, table["salient.patch"].to_pylist()):
            expected = [[(x0 + (p % cols + 0.5) * (x1 - x0) / cols) * width, (y0 + (p // cols + 0.5) * (y1 - y0) / grid_rows) * height] for p in patches or []]
            centres = component(r, ":centers") or []
            if any(abs(a - b) > 1e-3 for c, e in zip(centres, expected) for a, b in zip(c, e)):
                fail(f"frame {frame}: box centres {centres}, expected the patches' centres {expected}")
        print(f"ok salient.patch: {sum(sizes)} boxes over {n} frames on {boxes[0][0]}, each on its patch")

    for path in args.expect:
        got = entity(path)
        values = [component(r, ":scalars") for _, r in got]
        if [f for f, _ in got] != frames or not all(values):
            fail(f"/{path}: not one non-empty row per frame")
        if path.endswith("slot_probability") and not all(0.0 <= p <= 1.0 for row in values for p in row):
            fail(f"/{path}: a probability outside [0, 1]")
        print(f"ok /{path}: {n} rows of {len(values[0])} series")
    print("all ok")


if __name__ == "__main__":
    main()
