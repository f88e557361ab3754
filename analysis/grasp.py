"""Where the first grasp closes: the control half of a BalanceBar episode.

For every episode of a dataset (expert demos, or rollouts recorded by `wksp eval --record`),
finds the first frame whose commanded gripper opening (`action[9]`) falls below half its
largest value, and prints there the TCP height (`observation.state[2]`, m), the commanded
height (`action[2]`), and the TCP's offset from the bar's middle (`privileged.bar_position`,
x across the bar, y along it, m); then the grasps of the episode (`privileged.attempt`), the
highest TCP while the first one held, and the rollout's outcome where it was recorded
(`eval.outcome`). The expert closes at the bar's centre height (0.015 m) over its middle; a
policy that closes high or beside the bar misses the grasp.

    python3 analysis/grasp.py DATASET [--episodes 10]

Reads the dataset with pyarrow only; prints a Markdown table and the medians.
"""

import argparse
import glob
import os

import numpy as np
import pyarrow.parquet as pq


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--episodes", type=int, default=10, help="episodes to list (all count in the medians)")
    args = ap.parse_args()
    files = sorted(glob.glob(os.path.join(args.dataset, "data", "**", "*.parquet"), recursive=True))
    dataset = pq.ParquetDataset(files)
    columns = ["episode_index", "frame_index", "observation.state", "action", "privileged.bar_position", "privileged.attempt"]
    if "eval.outcome" in dataset.schema.names:
        columns.append("eval.outcome")
    table = dataset.read(columns=columns).to_pandas()
    rows = []
    for episode, frames in table.groupby("episode_index"):
        frames = frames.sort_values("frame_index")
        state = np.stack(frames["observation.state"].to_numpy())
        action = np.stack(frames["action"].to_numpy())
        bar = np.stack(frames["privileged.bar_position"].to_numpy())
        attempt = frames["privileged.attempt"].to_numpy()
        first_held = state[attempt == 1, 2].max() if (attempt == 1).any() else np.nan
        outcome = frames["eval.outcome"].iloc[-1] if "eval.outcome" in frames else "-"
        extra = (int(attempt.max()), first_held, outcome)
        closing = np.nonzero(action[:, 9] < 0.5 * action[:, 9].max())[0]
        if len(closing) == 0:
            rows.append((episode, None, np.nan, np.nan, np.nan, np.nan) + extra)
            continue
        t = closing[0]
        dx, dy = state[t, :2] - bar[t, :2]
        rows.append((episode, t, state[t, 2], action[t, 2], dx, dy) + extra)
    print("| episode | closes at | TCP z | commanded z | dx (across) | dy (along) | grasps | highest while first held | outcome |")
    print("|---|---|---|---|---|---|---|---|---|")
    for e, t, z, cz, dx, dy, grasps, held, outcome in rows[: args.episodes]:
        print(f"| {e} | {t} | {z:.4f} | {cz:.4f} | {dx:+.4f} | {dy:+.4f} | {grasps} | {held:.3f} | {outcome} |")
    a = np.array([r[2:6] for r in rows if r[1] is not None])
    never = sum(r[1] is None for r in rows)
    if len(a):
        med = np.median(a, axis=0)
        spread = np.median(np.abs(a[:, 2:]), axis=0)
        print(f"\n{len(rows)} episodes ({never} never close): median TCP z {med[0]:.4f}, commanded z {med[1]:.4f}, "
              f"median |dx| {spread[0]:.4f}, |dy| {spread[1]:.4f}")


if __name__ == "__main__":
    main()
