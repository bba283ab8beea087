"""What a recorded video costs: each way of writing MP4s, on the frames of one Atari game and one CartPole episode.

    python benchmark/video_codecs.py            # needs PyAV for its rows: pip install av==18.1.1

For each writer it prints the encoding time per frame (the frames made beforehand, so that only the writing is
timed), the file's size, and whether OpenCV decodes it back: mp4v (MPEG-4 part 2, which browsers and W&B do not
play), OpenCV's VP9 in MP4, and PyAV's H.264 (libx264) and VP9, which stream the frames to the file as they come.
"""

import argparse
import os
import tempfile
import time

import ale_py
import cv2
import gymnasium as gym
import numpy as np
from machine import machine

gym.register_envs(ale_py)


def frames_of(env_id: str, limit: int, **make) -> list:
    env = gym.make(env_id, render_mode="rgb_array", **make)
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    frames = [env.render()]
    while len(frames) < limit:
        _, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        frames.append(env.render())
        if terminated or truncated:
            env.reset()
    env.close()
    return frames


def opencv(path: str, frames: list, fps: int, fourcc: str):
    height, width = frames[0].shape[:2]
    video = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*fourcc), fps, (width, height))
    for frame in frames:
        video.write(frame[..., ::-1])
    video.release()


def pyav(path: str, frames: list, fps: int, codec: str):
    import av

    height, width = frames[0].shape[:2]
    with av.open(path, "w") as container:
        stream = container.add_stream(codec, rate=fps)
        stream.width = width + width % 2  # yuv420p takes even sizes
        stream.height = height + height % 2
        stream.pix_fmt = "yuv420p"
        for frame in frames:
            padded = np.pad(frame, ((0, height % 2), (0, width % 2), (0, 0)))
            container.mux(stream.encode(av.VideoFrame.from_ndarray(padded, format="rgb24")))
        container.mux(stream.encode())


def decoded_frames(path: str) -> int:
    capture = cv2.VideoCapture(path)
    count = 0
    while capture.read()[0]:
        count += 1
    return count


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=2000, help="frames of each environment (default 2000)")
    opts = parser.parse_args()
    print(f"# {machine()}; opencv {cv2.__version__}")
    writers = [("opencv mp4v", opencv, "mp4v"), ("opencv vp09", opencv, "vp09")]
    try:
        import av

        print(f"# PyAV {av.__version__}")
        writers += [("pyav libx264", pyav, "libx264"), ("pyav libvpx-vp9", pyav, "libvpx-vp9")]
    except ImportError:
        print("# PyAV is not installed: its rows are left out")
    for env_id, make, fps in (("BreakoutNoFrameskip-v4", {}, 60), ("CartPole-v1", {}, 50)):
        frames = frames_of(env_id, opts.frames, **make)
        height, width = frames[0].shape[:2]
        print(f"\n{env_id}: {len(frames)} frames of {width}x{height}")
        for name, write, codec in writers:
            with tempfile.TemporaryDirectory() as folder:
                path = os.path.join(folder, "episode.mp4")
                start = time.perf_counter()
                write(path, frames, fps, codec)
                seconds = time.perf_counter() - start
                size = os.path.getsize(path)
                decoded = decoded_frames(path)
            per_frame = 1000 * seconds / len(frames)
            print(f"  {name:16} {per_frame:6.2f} ms a frame  {size / 1e3:8.1f} kB  decoded {decoded} frames")


if __name__ == "__main__":
    main()
