"""LeRobot and wksp read each other's datasets, checked with LeRobot's own code.

1. wksp writes: every task (with and without images, images as PNG and as video), then labels, events, points, salient
   sets, patch tokens and workspace tokens are added; `LeRobotDataset(repo_id, root=D)` loads
   each dataset and every feature of a first and a last frame has the shape info.json declares.
2. LeRobot writes (`LeRobotDataset.create`, `add_frame`, `save_episode`, `finalize`): image,
   scalar and vector features, several tasks, once with the camera as PNG images and once as
   AV1 video (LeRobot's default); wksp's verbs (info, tokenize, label, events, render, view,
   train-policy) read both.
3. LeRobot's recorder resumes a dataset wksp has labeled and records more episodes; `wksp label
   --append` labels only the new ones, and the result equals a label run from scratch.

Usage (LeRobot from the pinned requirements, in a virtual environment):
    python3 -m venv V && V/bin/pip install -r bench/requirements.txt
    cargo build && V/bin/python tests/interop/lerobot_roundtrip.py --wksp target/debug/wksp
Prints one line per dataset and exits non-zero at the first failure.
"""
import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset


def fail(msg):
    print(f"FAILED: {msg}", file=sys.stderr)
    sys.exit(1)


def wksp(binary, *args):
    out = subprocess.run([binary, *map(str, args)], capture_output=True, text=True)
    if out.returncode != 0:
        fail(f"wksp {' '.join(map(str, args))}:\n{out.stderr}")
    return out.stdout


def expected_shape(feature):
    """The shape LeRobot gives one frame's value of a feature."""
    shape = tuple(feature["shape"])
    if feature["dtype"] in ("image", "video"):
        h, w, c = shape
        return (c, h, w)
    return () if shape == (1,) else shape


def lerobot_reads(root, name):
    info = json.loads((root / "meta/info.json").read_text())
    # PyAV bundles its own FFmpeg; torchcodec needs a system FFmpeg of its own version.
    ds = LeRobotDataset(f"wksp/{name}", root=root, video_backend="pyav")
    if len(ds) != info["total_frames"] or ds.num_episodes != info["total_episodes"]:
        fail(f"{name}: LeRobot sees {len(ds)} frames, {ds.num_episodes} episodes; info.json {info['total_frames']}, {info['total_episodes']}")
    for i in (0, len(ds) - 1):
        item = ds[i]
        for key, feature in info["features"].items():
            if key not in item:
                fail(f"{name}: frame {i} has no {key}")
            value = item[key]
            if value is None:  # a null (a frame not labeled, not an event): only derived columns
                if key == "action" or key.startswith("observation.") or key in ("index", "episode_index", "frame_index", "timestamp", "task_index"):
                    fail(f"{name}: frame {i} {key} is null")
                continue
            shape = tuple(getattr(value, "shape", ()))
            want = expected_shape(feature)
            if -1 in want:  # variable length: only the fixed dimensions are known
                if len(shape) != len(want) or any(w not in (-1, s) for s, w in zip(shape, want)):
                    fail(f"{name}: frame {i} {key} has shape {shape}, info.json {feature['shape']}")
            elif feature["dtype"] != "string" and shape != want:
                fail(f"{name}: frame {i} {key} has shape {shape}, info.json {feature['shape']} (LeRobot: {want})")
        if "task" not in item:
            fail(f"{name}: frame {i} has no task text")
    print(f"ok: LeRobotDataset reads {name}: {len(ds)} frames, {ds.num_episodes} episodes, {len(info['features'])} features")


def wksp_datasets(binary, work):
    """Datasets of every task and of every stage, at tiny sizes."""
    d = lambda n: work / n
    made = []
    wksp(binary, "collect", "--task", "point-goal", "--horizon", "8", "--episodes", "6", "--seed", "1", "--out", d("pg"))
    wksp(binary, "label", d("pg"), "--false-positive-rate", "0.1", "--out", d("pg-labels"))
    wksp(binary, "events", d("pg-labels"), "--rule", "wksp", "--max-events", "1", "--out", d("pg-events"))
    wksp(binary, "salient", d("pg-events"), "--max-size", "4", "--out", d("pg-salient"))
    wksp(binary, "train-encoder", d("pg-salient"), "--preset", "test", "--max-steps", "2", "--out", d("pg-encoder"))
    wksp(binary, "encode", d("pg-salient"), "--run", d("pg-encoder"), "--out", d("pg-encoded"))
    made += ["pg", "pg-labels", "pg-events", "pg-salient", "pg-encoded"]
    for task in ["balance-bar", "drawer-recall", "half-and-half"]:
        wksp(binary, "collect", "--task", task, "--image-size", "32", "--max-steps", "20", "--episodes", "2", "--seed", "1", "--out", d(task))
        made.append(task)
    wksp(binary, "collect", "--task", "cube-drop", "--target", "1", "--image-size", "32", "--wrist-camera", "--episodes", "3", "--seed", "5", "--out", d("cd"))
    wksp(binary, "tokenize", d("cd"), "--out", d("cd-tokens"))
    wksp(binary, "label", d("cd-tokens"), "--labeler", "oracle", "--task", "cube-drop", "--out", d("cd-labels"))
    wksp(binary, "events", d("cd-labels"), "--task", "cube-drop", "--max-events", "1", "--out", d("cd-events"))
    wksp(binary, "point", d("cd-events"), "--pointer", "oracle", "--task", "cube-drop", "--out", d("cd-points"))
    wksp(binary, "salient", d("cd-points"), "--max-size", "2", "--out", d("cd-salient"))
    wksp(binary, "train-encoder", d("cd-salient"), "--tokens", "tokens.global", "--supervision", "patch", "--proprio-dims", "10", "--preset", "test", "--max-steps", "2", "--out", d("cd-encoder"))
    wksp(binary, "encode", d("cd-salient"), "--run", d("cd-encoder"), "--out", d("cd-encoded"))
    made += ["cd", "cd-tokens", "cd-labels", "cd-events", "cd-points", "cd-salient", "cd-encoded"]
    # Cameras stored as video (`--video`: H.264 MP4s in LeRobot's layout), both of them.
    wksp(binary, "collect", "--task", "cube-drop", "--target", "1", "--image-size", "32", "--wrist-camera", "--episodes", "3", "--seed", "5", "--video", "--out", d("cd-video"))
    made.append("cd-video")
    # Recorded rollouts (`wksp eval --record`): the task's frames plus eval.replan, the
    # workspace token, the decoder's slot probabilities and eval.outcome.
    wksp(binary, "train-policy", d("pg-encoded"), "--method", "wksp", "--preset", "test", "--max-steps", "2", "--out", d("pg-policy"))
    wksp(binary, "eval", d("pg-policy"), "--horizon", "8", "--episodes", "3", "--out", d("pg-eval"), "--record", d("pg-rollouts"))
    (work / "cd-task.toml").write_text("target = 1\n[station]\nimage_size = 32\nwrist_camera = true\n")
    wksp(binary, "train-policy", d("cd-encoded"), "--method", "wksp", "--proprio-dims", "10", "--preset", "test", "--max-steps", "2", "--out", d("cd-policy"))
    wksp(binary, "eval", d("cd-policy"), "--task", "cube-drop", "--task-config", d("cd-task.toml"), "--max-steps", "12", "--episodes", "2", "--out", d("cd-eval"), "--record", d("cd-rollouts"))
    made += ["pg-rollouts", "cd-rollouts"]
    return made


def lerobot_writes(root, videos=False):
    """A dataset as LeRobot's recorder writes one: images (or, with `videos`, AV1 video at
    64x64, the smallest SVT-AV1 encodes), scalar and vector features, two tasks."""
    side = 64 if videos else 32
    features = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        "observation.images.global": {"dtype": "video" if videos else "image", "shape": (side, side, 3), "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": (1,), "names": ["u"]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "privileged.event": {"dtype": "bool", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create("user/recorded", fps=20, features=features, root=root, use_videos=videos)
    rng = np.random.default_rng(0)
    for episode, task in enumerate(["pick the cube", "open the drawer", "pick the cube"]):
        record_episode(ds, rng, side, task, event_at=4 + episode)
    ds.finalize()
    return ds


def record_episode(ds, rng, side, task, event_at):
    """One 12-frame episode through the recorder's `add_frame` and `save_episode`."""
    for t in range(12):
        ds.add_frame({
            "observation.state": rng.normal(size=3).astype(np.float32),
            "observation.images.global": rng.integers(0, 255, (side, side, 3), dtype=np.uint8),
            "action": np.array([t / 12], dtype=np.float32),
            "next.reward": np.array([float(t == 11)], dtype=np.float32),
            "privileged.event": np.array([t == event_at], dtype=bool),
            "task": task,
        })
    ds.save_episode()


def lerobot_resumes(root, episodes):
    """LeRobot's recorder resuming a dataset (`lerobot-record --resume=true` opens it with
    `LeRobotDataset(repo_id, root=...)`) and recording `episodes` more."""
    ds = LeRobotDataset("user/recorded", root=root)
    side = ds.meta.features["observation.images.global"]["shape"][0]
    rng = np.random.default_rng(1)
    start = ds.meta.total_episodes
    for episode in range(start, start + episodes):
        record_episode(ds, rng, side, "pick the cube", event_at=episode % 7)
    ds.finalize()


def data_files(root):
    info = json.loads((root / "meta/info.json").read_text())
    return {path: (root / path).read_bytes() for path in info["wksp_data_sha256"]}


def wksp_follows(binary, root, work):
    """A dataset LeRobot's recorder grows: `--append` labels only its new episodes, and the
    labels equal a run from scratch, file for file."""
    labels, scratch = work / f"{root.name}-labels", work / f"{root.name}-labels-scratch"
    wksp(binary, "label", root, "--labeler", "oracle", "--out", labels)
    lerobot_resumes(root, 2)
    lerobot_reads(root, root.name)
    out = wksp(binary, "label", root, "--labeler", "oracle", "--out", labels, "--append")
    if "appended 2 episodes to 3" not in out:
        fail(f"wksp label --append over the grown {root.name}:\n{out}")
    wksp(binary, "label", root, "--labeler", "oracle", "--out", scratch)
    if data_files(labels) != data_files(scratch):
        fail(f"{root.name}: the appended labels are not the labels of a run from scratch")
    lerobot_reads(labels, labels.name)
    print(f"ok: LeRobot's recorder grew {root.name} to 5 episodes; wksp label --append labeled the 2 new ones, as a run from scratch would")


def wksp_reads(binary, root, work):
    info = wksp(binary, "info", root)
    if "36" not in info or "3 episodes" not in info:
        fail(f"wksp info on LeRobot's dataset:\n{info}")
    out = work / f"{root.name}-out"
    wksp(binary, "tokenize", root, "--out", out / "tokens")
    wksp(binary, "label", root, "--labeler", "oracle", "--out", out / "labels")
    wksp(binary, "events", out / "labels", "--rule", "wksp", "--max-events", "1", "--out", out / "events")
    wksp(binary, "render", root, "--episode", "1", "--out", out / "film.png")
    wksp(binary, "view", root, "--episode", "1", "--out", out / "episode1.rrd")
    if not (out / "episode1.rrd").stat().st_size:
        fail(f"wksp view on LeRobot's {root.name}: an empty recording")
    wksp(binary, "train-policy", root, "--method", "vanilla-dp", "--preset", "test", "--max-steps", "2", "--out", out / "policy")
    print(f"ok: wksp reads LeRobot's {root.name}: info, tokenize, label, events, render, view, train-policy")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--wksp", required=True, help="the wksp binary")
    parser.add_argument("--work", help="working directory (default: a temporary one)")
    args = parser.parse_args()
    work = Path(args.work or tempfile.mkdtemp(prefix="wksp-lerobot-"))
    work.mkdir(parents=True, exist_ok=True)
    for name in wksp_datasets(args.wksp, work):
        lerobot_reads(work / name, name)
    for name, videos in [("lerobot-recorded", False), ("lerobot-recorded-video", True)]:
        lerobot_writes(work / name, videos=videos)
        lerobot_reads(work / name, name)
        wksp_reads(args.wksp, work / name, work)
    lerobot_writes(work / "lerobot-growing")
    wksp_follows(args.wksp, work / "lerobot-growing", work)
    print(f"all ok ({work})")


if __name__ == "__main__":
    main()
