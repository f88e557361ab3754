"""FFmpeg's own prober reads the MP4s wksp writes.

    python3 tests/interop/ffprobe_videos.py DATASET            # a `--video` dataset
    python3 tests/interop/ffprobe_videos.py --mp4 FILE FRAMES   # `render --mp4`, `eval --videos`

For a dataset, every `videos/<camera>/chunk-*/file-*.mp4` must be one H.264 stream in yuv420p
at info.json's fps and frame size, and each camera's files must hold info.json's total_frames
frames between them (ffprobe counts them by decoding, `-count_frames`). For one file, the same
codec and pixel format and FRAMES frames. Prints one `ok` line per file and exits non-zero on
the first failure.
"""

import glob
import json
import os
import subprocess
import sys
from fractions import Fraction


def probe(path):
    out = subprocess.run(
        [
            "ffprobe", "-v", "error", "-select_streams", "v", "-count_frames",
            "-show_entries", "stream=codec_name,pix_fmt,width,height,avg_frame_rate,nb_read_frames",
            "-of", "json", path,
        ],
        check=True, capture_output=True, text=True,
    ).stdout
    streams = json.loads(out)["streams"]
    if len(streams) != 1:
        fail(f"{path}: {len(streams)} video streams, expected 1")
    return streams[0]


def fail(message):
    print(f"FAIL {message}")
    sys.exit(1)


def check(path, stream, frames=None, fps=None, size=None):
    if (stream["codec_name"], stream["pix_fmt"]) != ("h264", "yuv420p"):
        fail(f"{path}: {stream['codec_name']} {stream['pix_fmt']}, expected h264 yuv420p")
    if frames is not None and int(stream["nb_read_frames"]) != frames:
        fail(f"{path}: {stream['nb_read_frames']} frames, expected {frames}")
    if fps is not None and Fraction(stream["avg_frame_rate"]) != fps:
        fail(f"{path}: {stream['avg_frame_rate']} fps, expected {fps}")
    if size is not None and (stream["height"], stream["width"]) != size:
        fail(f"{path}: {stream['width']}x{stream['height']}, expected {size[1]}x{size[0]}")
    print(f"ok {path}: h264 yuv420p {stream['width']}x{stream['height']} at {stream['avg_frame_rate']} fps, {stream['nb_read_frames']} frames")


def main():
    if sys.argv[1] == "--mp4":
        path, frames = sys.argv[2], int(sys.argv[3])
        check(path, probe(path), frames=frames)
        print("all ok")
        return
    root = sys.argv[1]
    with open(os.path.join(root, "meta", "info.json")) as f:
        info = json.load(f)
    cameras = [name for name, feature in info["features"].items() if feature["dtype"] == "video"]
    if not cameras:
        fail(f"{root}: no dtype video feature in info.json")
    for camera in cameras:
        height, width = info["features"][camera]["shape"][:2]
        files = sorted(glob.glob(os.path.join(root, "videos", camera, "chunk-*", "file-*.mp4")))
        if not files:
            fail(f"{root}: no videos for {camera}")
        total = 0
        for path in files:
            stream = probe(path)
            check(path, stream, fps=Fraction(info["fps"]), size=(height, width))
            total += int(stream["nb_read_frames"])
        if total != info["total_frames"]:
            fail(f"{camera}: {total} frames in {len(files)} files, info.json says {info['total_frames']}")
        print(f"ok {camera}: {len(files)} files, {total} frames, as info.json says")
    print("all ok")


if __name__ == "__main__":
    main()
