"""Whether a feature column tells where an object is: present-time perception, beside memory.

A policy on workspace tokens sees the scene only through them (and its own pose), so the tokens
must say where the object to grasp lies now, not only what the episode showed earlier. This
script fits, at one frame index of every episode, a ridge regression of a privileged position
(`privileged.bar_position` on BalanceBar: the bar's middle, world metres) from each feature
column, held out by episode (5 folds), and prints the root-mean-square error per coordinate
beside the coordinate's spread across episodes (the error of predicting its mean). A feature
that knows nothing scores the spread; one that locates the object scores far below it.

    python3 analysis/locate.py DATASET [--target privileged.bar_position] [--coords 2]
        [--features workspace.token,tokens.global,observation.state] [--frames 0,1,10] [--ridge 10]

Image token columns (`[patches, dim]` per frame) are flattened. Reads the dataset with pyarrow
only; prints a Markdown table.
"""

import argparse
import glob
import os
import sys

import numpy as np
import pyarrow.parquet as pq


def rows(column):
    """One float vector per frame, nested lists flattened."""
    out = []
    for v in column.to_pylist():
        a = np.asarray(v, dtype=np.float64)
        out.append(a.ravel())
    return np.stack(out)


def ridge_rmse(x, y, lam, folds=5):
    """Held-out RMSE per target coordinate, folds by row order (one row per episode)."""
    n = len(x)
    fold = np.arange(n) % folds
    sq = np.zeros(y.shape[1])
    for k in range(folds):
        test, train = fold == k, fold != k
        mu, sd = x[train].mean(0), x[train].std(0) + 1e-6
        a, b = (x[train] - mu) / sd, (x[test] - mu) / sd
        y_mean = y[train].mean(0)
        w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ (y[train] - y_mean))
        sq += (((b @ w + y_mean) - y[test]) ** 2).sum(0)
    return np.sqrt(sq / n)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset")
    p.add_argument("--target", default="privileged.bar_position")
    p.add_argument("--coords", type=int, default=2, help="leading coordinates of the target to predict")
    p.add_argument("--features", default="workspace.token,tokens.global,observation.state")
    p.add_argument("--frames", default="0,1,10")
    p.add_argument("--ridge", type=float, default=10.0)
    args = p.parse_args()
    files = sorted(glob.glob(os.path.join(args.dataset, "data", "*", "*.parquet")))
    if not files:
        sys.exit(f"{args.dataset}: no data files under data/")
    names = pq.read_schema(files[0]).names
    features = [f for f in args.features.split(",") if f in names]
    missing = [f for f in args.features.split(",") if f not in names]
    if args.target not in names:
        sys.exit(f"{args.dataset}: no column '{args.target}'")
    table = pq.read_table(files, columns=["episode_index", "frame_index", args.target] + features)
    episodes = table.column("episode_index").to_numpy()
    frames = table.column("frame_index").to_numpy()
    print(f"# Where `{args.target}` is, from each feature ({args.dataset})\n")
    print(f"Ridge {args.ridge}, 5 folds by episode; RMSE per coordinate in the target's units; 'spread' is its standard deviation across episodes.")
    if missing:
        print(f"Not in the dataset: {', '.join(missing)}.")
    print()
    print("| frame | episodes | spread | " + " | ".join(features) + " |")
    print("|---|---|---|" + "---|" * len(features))
    for frame in [int(f) for f in args.frames.split(",")]:
        keep = np.nonzero(frames == frame)[0]
        keep = keep[np.argsort(episodes[keep], kind="stable")]
        if len(keep) < 10:
            print(f"| {frame} | {len(keep)} | too few episodes |" + " |" * len(features))
            continue
        sub = table.take(keep)
        y = rows(sub.column(args.target))[:, : args.coords]
        fmt = lambda v: " / ".join(f"{x:.4f}" for x in v)
        cells = [fmt(ridge_rmse(rows(sub.column(f)), y, args.ridge)) for f in features]
        print(f"| {frame} | {len(keep)} | {fmt(y.std(0))} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
