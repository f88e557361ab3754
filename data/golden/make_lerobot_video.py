"""A tiny LeRobot v3 dataset with a video camera, written by LeRobot itself (the golden file of
`operators/tests/video_dataset.rs`): 2 episodes of 10 frames at 10 fps, two tasks, a 64x64
camera stored as AV1 (LeRobot's default `libsvtav1`, yuv420p, g=2) beside a scalar and a vector
feature. Each frame is a dark background with a bright square whose column moves with the
frame; `expected.json` lists each frame's mean RGB for the test to compare decoded frames with.

    python3 -m venv V && V/bin/pip install -r bench/requirements.txt
    V/bin/python data/golden/make_lerobot_video.py data/golden/lerobot-video
"""

import json
import shutil
import sys
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset


def frame(episode, t):
    image = np.full((64, 64, 3), 30, dtype=np.uint8)
    x = 4 + 4 * t
    image[16 + 8 * episode : 40 + 8 * episode, x : x + 16] = (220, 180, 40)
    return image


def main():
    root = Path(sys.argv[1])
    if root.exists():
        shutil.rmtree(root)
    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "observation.images.global": {"dtype": "video", "shape": (64, 64, 3), "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": (1,), "names": ["u"]},
    }
    ds = LeRobotDataset.create("wksp/golden-video", fps=10, features=features, root=root, use_videos=True)
    expected = []
    for episode, task in enumerate(["push the square", "follow the square"]):
        means = []
        for t in range(10):
            image = frame(episode, t)
            ds.add_frame({
                "observation.state": np.array([t / 10, episode], dtype=np.float32),
                "observation.images.global": image,
                "action": np.array([t / 10], dtype=np.float32),
                "task": task,
            })
            means.append(image.reshape(-1, 3).mean(axis=0).round(3).tolist())
        ds.save_episode()
        expected.append(means)
    ds.finalize()
    (root / "expected.json").write_text(json.dumps({"mean_rgb": expected}, indent=1) + "\n")
    # LeRobot's own loader reads it back: the decoded frame of episode 1, frame 3.
    # PyAV, which bundles its own FFmpeg (torchcodec needs a system FFmpeg of its own version).
    loaded = LeRobotDataset("wksp/golden-video", root=root, video_backend="pyav")
    item = loaded[13]
    print(f"{root}: {loaded.num_episodes} episodes, {loaded.num_frames} frames; frame 13 image {tuple(item['observation.images.global'].shape)}")


if __name__ == "__main__":
    main()
