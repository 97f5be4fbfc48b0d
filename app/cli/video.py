"""`mohe estimate VIDEO|URL`: a video file or a live source measured frame by frame, tracked.

A file is read from start to end (every frame decoded, ``--fps`` picks frames by their time
in the video, so a run gives the same frames on any machine), with a progress bar on a
terminal. A URL (rtsp://, http(s)://) is pulled as the service pulls a camera: newest frame
wins, at most ``--fps`` frames a second, until ``--max-frames`` or Ctrl-C.
"""

from __future__ import annotations

import asyncio
import json
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt

from app.core.errors import MoheError
from app.core.urls import mask_url, source_kind
from app.events.tracks import TrackLog, TrackRecord, tracks_csv
from app.pipeline.camera_registry import CameraEntry
from app.pipeline.frame_service import TrackerLike
from app.pipeline.plan import FrameOptions
from app.pipeline.service import MeasureService
from app.sources.capture import SourceUnavailable, open_capture
from app.sources.manager import pull
from app.sources.worker import SourceFrame, SourceWorker

IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".webp", ".bmp"})

def is_video(target: str) -> bool:
    """A URL, or a file whose name is not an image's."""
    try:
        kind = source_kind(target)
    except ValueError:
        return True  # an unknown scheme: the video path names the problem
    return kind != "file" or Path(target).suffix.lower() not in IMAGE_SUFFIXES


@dataclass
class VideoJob:
    """What to measure a video with, and what to write.

    fps: most frames per second measured (None: every frame); max_frames: stop after this
    many measured frames; tracks_csv: where to write one row per track. ``options``: the
    camera's settled options (`MeasureService.check`), every frame measured with them.
    """

    service: MeasureService
    entry: CameraEntry
    options: FrameOptions
    fps: float | None = None
    max_frames: int | None = None
    as_json: bool = False
    tracks_csv: Path | None = None


def file_frames(
    target: str, fps: float | None, progress: bool
) -> Iterator[tuple[int, float, npt.NDArray[np.uint8]]]:
    """(frame index, time in the video s, BGR (H, W, 3)) of the frames ``fps`` picks."""
    from tqdm import tqdm

    capture = open_capture(target)
    interval = 1.0 / fps if fps else 0.0
    next_time = -1.0
    bar = tqdm(total=capture.frame_count, unit="frame", desc=Path(target).name,
               disable=not progress, file=sys.stderr, leave=False)
    try:
        index = 0
        while (media_time := capture.grab()) is not None:
            index += 1
            bar.update(1)
            if media_time + 1e-6 < next_time:
                continue
            next_time = (media_time if next_time < 0 else next_time) + interval
            yield index, media_time, capture.retrieve()
    finally:
        bar.close()
        capture.release()


def _print_frame(seq: int, time_s: float, body: dict[str, Any], out: IO[str]) -> None:
    parts = []
    for obj in body["objects"]:
        track = f"#{obj['track_id']}" if obj["track_id"] is not None else ""
        height = obj["track_height_m"] if obj["track_height_m"] is not None else obj["height_m"]
        parts.append(f"{obj['label']}{track} {'-' if height is None else f'{height:.2f} m'}")
    print(f"frame {seq:>6}  t={time_s:8.2f} s  {len(parts)} objects  " + ", ".join(parts),
          file=out)


class _Run:
    """Measures frames one by one and keeps the tracks' lifecycle."""

    def __init__(self, job: VideoJob, out: IO[str]) -> None:
        self.job = job
        self.out = out
        self.tracker: TrackerLike = job.service.new_tracker(job.entry)
        # Tracks end when the tracker forgets them: one track id, one row.
        self.log = TrackLog.for_tracker(job.entry.id, "cli", self.tracker)
        self.ended: list[TrackRecord] = []
        self.measured = 0

    def measure(self, seq: int, time_s: float, bgr: npt.NDArray[np.uint8]) -> None:
        job = self.job
        measured = job.service.run(bgr, job.entry, job.options, tracker=self.tracker)
        _, ended = self.log.update(measured.result, time_s)
        self.ended.extend(ended)
        body = {"seq": seq, "time_s": round(time_s, 3), **measured.body}
        if job.as_json:
            print(json.dumps(body), file=self.out, flush=True)
        else:
            _print_frame(seq, time_s, body, self.out)
        self.measured += 1

    @property
    def done(self) -> bool:
        return self.job.max_frames is not None and self.measured >= self.job.max_frames

    def finish(self, time_s: float) -> None:
        _, ended = self.log.close(time_s)
        self.ended.extend(ended)
        if self.job.tracks_csv is not None:
            write_tracks_csv(self.job.tracks_csv, self.ended)


def write_tracks_csv(path: Path, records: list[TrackRecord]) -> None:
    """One row per track (`TRACK_COLUMNS`), by track id."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [r.as_dict() for r in sorted(records, key=lambda r: r.track_id)]
    path.write_text(tracks_csv(rows), encoding="utf-8", newline="")


def measure_video(target: str, job: VideoJob, out: IO[str] | None = None) -> int:
    """Measure a video file or a live URL; the exit code (0, or 1 when it cannot be read)."""
    run = _Run(job, out or sys.stdout)
    try:
        if source_kind(target) == "file":
            last = 0.0
            for seq, media_time, bgr in file_frames(target, job.fps, progress=sys.stderr.isatty()):
                run.measure(seq, media_time, bgr)
                last = media_time
                if run.done:
                    break
            run.finish(last)
        else:
            _pull_live(target, run)
    except (SourceUnavailable, ValueError) as exc:
        print(f"mohe: {exc}", file=sys.stderr)
        return 1
    except MoheError as exc:
        print(f"mohe: {mask_url(target)}: frame {run.measured + 1}: {exc.detail}",
              file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        run.finish(0.0)
    if run.measured == 0:
        print(f"mohe: no frame could be read from {mask_url(target)}", file=sys.stderr)
        return 1
    return 0


def _pull_live(url: str, run: _Run) -> None:
    worker = SourceWorker(run.job.entry.id, url, fps=run.job.fps, max_failures=3).start()

    failed: list[Exception] = []

    async def measure(frame: SourceFrame) -> None:
        try:
            await asyncio.to_thread(run.measure, frame.index, frame.time_s, frame.bgr)
        except Exception as exc:  # the CLI stops at the first failed frame
            failed.append(exc)
        if run.done or failed:
            await asyncio.to_thread(worker.stop)

    last = 0.0
    try:
        asyncio.run(pull(worker, measure, run.job.fps))
        if failed:
            raise failed[0]
    finally:
        worker.stop()
        if worker.status.last_frame_time is not None:
            last = worker.status.last_frame_time
        if worker.status.state == "error" and run.measured == 0:
            raise SourceUnavailable(f"{worker.status.url}: "
                                    f"{worker.status.reason or 'the source failed'}")
        run.finish(last)
