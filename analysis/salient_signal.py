"""How much of a hidden variable the encoder's supervision carries.

The workspace decoder is taught to reconstruct the salient set's members: the patch token of
frame `salient.step` at patch `salient.patch` (`--supervision patch`). An encoder remembers an
episode-constant hidden variable (BalanceBar's `privileged.com_offset`) only as far as
remembering it lowers that loss. This script measures, on a dataset with `tokens.global` and
salient sets (`wksp salient`), per episode's first event member (kind 0):

- the mean squared error (per component, as the set loss) of predicting the member by the mean
  over all episodes, and by the mean of its episode's class: the most a perfect memory of the
  class can take off the member's feature loss;
- the held-out accuracy of a ridge classifier of the class from the member alone (leave one
  episode out), against chance;
- per patch of the member's frame, the share of the token's variance across episodes that is
  between classes (the patches where the hidden variable shows).

    python3 analysis/salient_signal.py DATASET [--target privileged.com_offset] [--tokens tokens.global]

Reads the dataset with pyarrow only; prints a Markdown report.
"""

import argparse
import glob
import os
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def load(dataset, tokens, target):
    files = sorted(glob.glob(os.path.join(dataset, "data", "*", "*.parquet")))
    if not files:
        sys.exit(f"{dataset}: no data/*/*.parquet files")
    columns = ["episode_index", "frame_index", tokens, target, "salient.step", "salient.kind", "salient.patch"]
    tables = []
    for f in files:
        names = pq.read_schema(f).names
        missing = [c for c in columns if c not in names]
        if missing:
            sys.exit(f"{f}: missing column(s) {', '.join(missing)}")
        tables.append(pq.read_table(f, columns=columns))
    return pa.concat_tables(tables)


def ridge_loo_accuracy(x, y, ridge=1.0):
    """Leave-one-out accuracy of a one-vs-rest ridge classifier on standardized features."""
    classes = sorted(set(y))
    x = (x - x.mean(0)) / (x.std(0) + 1e-6)
    hits = 0
    for i in range(len(y)):
        keep = np.arange(len(y)) != i
        a = x[keep]
        onehot = np.stack([(y[keep] == c).astype(float) for c in classes], 1)
        alpha = np.linalg.solve(a @ a.T + ridge * np.eye(len(a)), onehot)
        hits += classes[int(np.argmax(x[i] @ a.T @ alpha))] == y[i]
    return hits / len(y)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dataset")
    parser.add_argument("--target", default="privileged.com_offset")
    parser.add_argument("--tokens", default="tokens.global")
    args = parser.parse_args()
    table = load(args.dataset, args.tokens, args.target)
    episode = table["episode_index"].to_numpy()
    frame = table["frame_index"].to_numpy()
    grid = table[args.tokens].combine_chunks()
    patches = grid.type.list_size
    dim = grid.type.value_type.list_size
    tokens = grid.flatten().flatten().to_numpy().reshape(-1, patches, dim)
    target = table[args.target].to_numpy()
    steps, kinds, where = (table[c].to_pylist() for c in ("salient.step", "salient.kind", "salient.patch"))
    row = {(e, f): i for i, (e, f) in enumerate(zip(episode, frame))}

    member, frame_tokens, label = [], [], []
    for e in sorted(set(episode)):
        rows = np.flatnonzero(episode == e)
        first = next(((s, p) for r in rows for s, k, p in zip(steps[r], kinds[r], where[r]) if k == 0), None)
        if first is None or first[1] is None:
            continue
        i = row[(e, first[0])]
        member.append(tokens[i, first[1]])
        frame_tokens.append(tokens[i])
        label.append(target[i])
    if len(label) < 3:
        sys.exit(f"{args.dataset}: {len(label)} episodes with an event member; need at least 3")
    member, frame_tokens, label = np.array(member), np.array(frame_tokens), np.array(label)
    classes = sorted(set(label))
    counts = [int((label == c).sum()) for c in classes]

    mse_mean = ((member - member.mean(0)) ** 2).mean()
    mse_class = sum(((member[label == c] - member[label == c].mean(0)) ** 2).sum() for c in classes) / member.size
    print(f"# Supervision signal: `{args.target}` in the first event member of `{args.dataset}`\n")
    print(f"{len(label)} episodes; classes {dict(zip(map(str, classes), counts))}; chance {max(counts) / len(label):.2f}.\n")
    print("| measure | value |")
    print("|---|---|")
    print(f"| member MSE, predicted by the mean of all episodes | {mse_mean:.4f} |")
    print(f"| member MSE, predicted by its class's mean | {mse_class:.4f} |")
    print(f"| share of the member's variance between classes | {1 - mse_class / mse_mean:.3f} |")
    print(f"| leave-one-out accuracy from the member | {ridge_loo_accuracy(member, label):.2f} |")
    print(f"| leave-one-out accuracy from its whole frame | {ridge_loo_accuracy(frame_tokens.reshape(len(label), -1), label):.2f} |")

    total = ((frame_tokens - frame_tokens.mean(0)) ** 2).mean(2).mean(0)
    within = sum(((frame_tokens[label == c] - frame_tokens[label == c].mean(0)) ** 2).mean(2).sum(0) for c in classes) / len(label)
    side = int(round(patches ** 0.5))
    shape = (side, side) if side * side == patches else (1, patches)
    print("\nPer patch of the member's frame: variance across episodes / of it between classes (row-major grid).\n")
    for r in range(shape[0]):
        cells = range(r * shape[1], (r + 1) * shape[1])
        print("    " + "  ".join(f"{total[c]:.2f}/{total[c] - within[c]:.2f}" for c in cells))


if __name__ == "__main__":
    main()
