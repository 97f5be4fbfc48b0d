"""The looping video of the demo camera ``calibrations/demo-walk.json`` (made by `make run`).

    python -m bench.demo_video var/demo-walk.mp4

A 1.75 m person walks from 12 m to 6 m in front of the benchmark camera and back, 4 s at
10 fps, rendered from the camera profile itself (bench._frames), H.264 by PyAV's bundled
FFmpeg. Made at build time, never committed.
"""

from __future__ import annotations

import sys
from pathlib import Path

import av
import numpy as np

from bench._frames import bench_profile, render_frame


def write_demo(path: Path, *, fps: int = 10, seconds: float = 4.0) -> Path:
    """Write the demo clip to ``path`` (its folder created); returns ``path``."""
    profile = bench_profile()
    half = np.linspace(12.0, 6.0, int(fps * seconds / 2))
    distances = np.concatenate([half, half[::-1]])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.mp4")
    with av.open(str(tmp), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height = profile.image_size
        stream.pix_fmt = "yuv420p"
        for d in distances:
            frame = render_frame(profile, distance_m=float(d), height_m=1.75)
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="bgr24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    tmp.replace(path)
    return path


if __name__ == "__main__":
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "var/demo-walk.mp4")
    print(f"wrote {write_demo(out)}")
