"""Pulled-source decoders: OpenCV's FFmpeg backend against PyAV, on speed and robustness.

    python -m bench.bench_sources            # 300-frame files, 10 s of MJPEG
    python -m bench.bench_sources --quick    # 60-frame files, 3 s of MJPEG

Both run through the same `Capture` interface the service uses (`app.sources.capture`):

* decode: frames per second reading every frame of a 1280x720 file (H.264 and MPEG-4
  part 2), converting each to BGR (grab + retrieve) and only decoding it (grab, what a
  skipped frame costs);
* MJPEG: frames per second from an HTTP multipart camera on loopback sending as fast as it
  can;
* robustness: seconds from the camera being killed to the reader noticing, seconds from its
  restart to the first frame of a new connection, and what a file corrupted mid-way does.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import av
import numpy as np

from app.sources.capture import BACKENDS, Backend, SourceUnavailable, open_capture
from bench._common import REPO, print_table, write_json
from bench._frames import bench_profile, encode_jpeg, render_frame

sys.path.insert(0, str(REPO / "tests"))
from mjpeg import MjpegServer


def write_clip(path: Path, codec: str, frames: int) -> Path:
    """A 1280x720 25 fps clip of the bench scene with a moving noise patch (so that every
    frame differs and inter-frame codecs have motion to code)."""
    base = render_frame(bench_profile())
    rng = np.random.default_rng(0)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=25)
        stream.width, stream.height, stream.pix_fmt = 1280, 720, "yuv420p"
        for i in range(frames):
            img = base.copy()
            x = 40 + (i * 7) % 1100
            img[500:640, x:x + 120] = rng.integers(0, 255, (140, 120, 3), dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="bgr24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def decode_fps(url: str, backend: Backend, *, convert: bool) -> tuple[float, int]:
    capture = open_capture(url, backend=backend)
    count = 0
    start = time.perf_counter()
    try:
        while capture.grab() is not None:
            if convert:
                capture.retrieve()
            count += 1
    finally:
        capture.release()
    return count / (time.perf_counter() - start), count


def mjpeg_fps(url: str, backend: Backend, seconds: float) -> float:
    capture = open_capture(url, backend=backend)
    count = 0
    start = time.perf_counter()
    try:
        while time.perf_counter() - start < seconds and capture.grab() is not None:
            capture.retrieve()
            count += 1
    finally:
        capture.release()
    return count / (time.perf_counter() - start)


def kill_and_restart(server: MjpegServer, backend: Backend) -> tuple[float, float]:
    """(s until a read fails after the kill, s from the restart to a new connection's frame)."""
    capture = open_capture(server.url, backend=backend, timeout_s=5)
    for _ in range(5):
        capture.grab()
    server.kill()
    killed = time.perf_counter()
    while capture.grab() is not None:
        if time.perf_counter() - killed > 10:
            break
    noticed = time.perf_counter() - killed
    capture.release()
    server.start()
    restarted = time.perf_counter()
    while True:
        try:
            capture = open_capture(server.url, backend=backend, timeout_s=5)
        except SourceUnavailable:
            time.sleep(0.05)
            continue
        if capture.grab() is not None:
            break
        capture.release()
    back = time.perf_counter() - restarted
    capture.release()
    return noticed, back


def corrupted(path: Path, backend: Backend, total: int) -> str:
    """What reading a file with 32 KiB of noise at its middle does: frames decoded, or the
    error (an exception escaping the reader would be a crash of its worker)."""
    bad = path.with_name(f"bad-{path.name}")
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 32768] = np.random.default_rng(1).bytes(32768)
    bad.write_bytes(bytes(data))
    try:
        _, count = decode_fps(str(bad), backend, convert=True)
    except SourceUnavailable as exc:
        return f"refused: {exc}"
    except Exception as exc:
        return f"raised {type(exc).__name__}"
    return f"{count}/{total} frames"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    frames = 60 if args.quick else 300
    seconds = 3.0 if args.quick else 10.0
    rows, robust = [], []
    payload: dict[str, object] = {"frames": frames}
    with tempfile.TemporaryDirectory() as tmp:
        clips = {codec: write_clip(Path(tmp) / f"clip-{codec}.mp4", codec, frames)
                 for codec in ("h264", "mpeg4")}
        jpeg = encode_jpeg(render_frame(bench_profile()))
        with MjpegServer([jpeg], fps=1000) as server:
            for backend in BACKENDS:
                row: list[object] = [backend]
                for codec, clip in clips.items():
                    row.append(decode_fps(str(clip), backend, convert=True)[0])
                    row.append(decode_fps(str(clip), backend, convert=False)[0])
                    payload[f"{backend}_{codec}"] = row[-2:]
                row.append(mjpeg_fps(server.url, backend, seconds))
                rows.append(row)
                noticed, back = kill_and_restart(server, backend)
                robust.append([backend, noticed, back,
                               corrupted(clips["h264"], backend, frames)])
    print_table(
        f"Decode speed, frames/s, 1280x720 ({frames}-frame files, MJPEG over loopback)",
        ["backend", "h264 bgr", "h264 grab", "mpeg4 bgr", "mpeg4 grab", "mjpeg bgr"], rows,
    )
    print_table(
        "Robustness: MJPEG camera killed and restarted; an H.264 file with noise mid-file",
        ["backend", "kill noticed s", "back after restart s", "corrupted file"],
        [[r[0], round(float(r[1]), 3), round(float(r[2]), 3), r[3]] for r in robust],
    )
    payload.update(decode=rows, robustness=robust)
    print(f"\nwritten {write_json('sources', payload)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
