"""ONNX Runtime detector: one interface for the embedded NanoDet-m and users' YOLO exports.

Input modes (``input_mode``):

- ``fixed``: the whole frame letterboxed into one model-size input. Letterbox for NanoDet
  too, by measurement: on the 10 KITTI 1242x375 frames in ../shared (13 clean, unoccluded
  objects >= 25 px tall), letterbox found 12/13 and stretching to 416x416 6/13.
- ``native``: the frame at its own resolution, padded right/bottom to a multiple of the
  stride (the paper's "OST" setting). Needs a model with dynamic height/width (the embedded
  NanoDet-m has them, see ``nanodet_export``); a fixed-size model raises ValueError naming
  its size instead of silently resizing.
- ``tiles`` (default): overlapping squares at the model size in native pixels (larger,
  downscaled squares when the frame would need more than two rows), all in one
  ``session.run`` when the batch dim is dynamic; boxes merged by ``tiling.merge_tile_boxes``.
  When the grid has more than one row, one letterboxed whole-frame pass joins the batch so
  objects taller than a tile are seen whole. Measured: without it the astronaut (512x512,
  2x2 tiles) came out as person 0.25 at IoU 0.70, with it 0.73 at IoU 0.99; on the KITTI
  frames (one row of tiles) it found nothing more and added 11 unmatched boxes, so a
  one-row grid skips it.
- ``guided``: one whole-frame pass at the model size plus model-size tiles at native
  resolution over the caller's ``regions`` (frame rectangles). The caller decides where small
  objects can be (``app.pipeline.guided`` from the camera); the detector only runs
  rectangles. Region edges inside the frame count as tile edges for the merge, a
  whole-frame box a tile held in view is dropped, and where both see an object whole the
  tile's (native-resolution) box wins.

``detect`` = ``prepare`` (resize, pad, normalise) + ``infer`` (the session runs alone) +
``finish`` (decode, un-map, merge); the service runs the three on different threads.
Thread-safe: the ONNX Runtime session is, and each prepared frame holds its own buffers
(taken from a pool, given back after its runs).
"""

from __future__ import annotations

import ast
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from app.core.choices import INPUT_MODES
from app.core.digest import sha256_file
from app.core.memory import TRIMMER
from app.core.types import F32, I64, U8
from app.detection.coco import COCO80
from app.detection.decoders import LAYOUTS, Candidates, decode, detect_layout
from app.detection.letterbox import SHRINKS, Placement, boxes_to_frame, place
from app.detection.nms import nms
from app.detection.tiling import (
    TileGrid,
    held_by_a_crossing_box,
    inside_any_tile,
    merge_tile_boxes_indexed,
    tile_grid,
    tile_side_px,
    touches_interior_edge,
)
from app.detection.types import NANODET_MEAN_BGR, NANODET_STD_BGR, Detections

_DEFAULT_DYNAMIC_SIZE_PX = 640
_EDGE_MARGIN_PX = 8.0  # model-input px: a box this close to an interior tile edge is cut
_BUFFER_SHAPES = 8  # input shapes kept in the pool (native mode sees ever new frame sizes)
#: Pixels normalised per ``cv2.split`` (bounds the planes' copy; 256 k px = 0.75 MB).
_SPLIT_PX = 1 << 18
_MAX_POOLED_BYTES = 64 << 20  # canvas (3 B/px) + tensor (12 B/px) of one pooled pair
#: Smallest object height (model-input px) the whole-frame pass finds reliably. Measured on
#: the bench scene (bench._frames, a person ahead of a 1280x720 camera, fixed mode): found
#: at 47, 41, 36, 32 and 28 px (confidence 0.36 at 28), missed at 24 and 20 px.
RELIABLE_HEIGHT_PX = 32
#: Scale (model px per frame px) of guided mode's zoom regions: where the smallest class
#: asked for is under the reliable size even at native resolution (a 20 cm bottle 10 m
#: away is about 20 px), those rows run upscaled (dynamic-size models).
GUIDED_ZOOM = 2.0
#: Candidates kept for NMS and tile merging, best scores first (NanoDet's own nms_pre is
#: 1000 per image). Without it conf=0 sent every anchor of every tile into the merge: on
#: one 1280x720 noise frame (9 tiles) 1.6 s of postprocess, with it 45 ms (timings_ms of
#: Detector.detect, 2 shared cores).
MAX_CANDIDATES = 2000


@dataclass(frozen=True)
class ModelInfo:
    """What a loaded model is. input_size: side px of ``fixed`` mode (model size)."""

    name: str
    path: str
    layout: str
    input_size: int
    sha256: str
    providers: tuple[str, ...]
    dynamic_hw: bool = False
    dynamic_batch: bool = False
    stride: int = 32


@dataclass(frozen=True)
class InputPlan:
    """What one ``detect`` call feeds the session: ``batch`` inputs of height × width px,
    or, when the inputs differ in size (``guided`` on a dynamic-size model: the band at its
    own size and the whole-frame pass), each input's (height, width) px in ``shapes``."""

    mode: str
    batch: int
    height_px: int
    width_px: int
    shapes: tuple[tuple[int, int], ...] = ()
    #: Where ``prepare`` cuts a frame of the planned size (tiles and guided modes), so a
    #: frame prepared with its plan is laid out once; None: laid out by ``prepare``.
    layout: InputLayout | None = field(default=None, compare=False, repr=False)

    @property
    def pixels(self) -> int:
        """Model-input pixels of the whole batch: the work the session does, roughly."""
        if self.shapes:
            return sum(h * w for h, w in self.shapes)
        return self.batch * self.height_px * self.width_px

    def describe(self) -> str:
        """The inputs in words, e.g. ``9 input(s) of 416×416`` or ``2 inputs: 1280×256,
        416×256`` (width × height px)."""
        if self.shapes:
            sizes = ", ".join(f"{w}×{h}" for h, w in self.shapes)
            return f"{len(self.shapes)} inputs: {sizes}"
        return f"{self.batch} input(s) of {self.width_px}×{self.height_px}"


@dataclass(frozen=True, eq=False)
class InputLayout:
    """The cut of one frame size: for ``tiles`` its grid and whether the whole-frame pass
    joins it; for ``guided`` the (R, 4) frame px rectangles the regions run as, at
    ``scale`` (model px per frame px; ``side_px`` frame px per model-size tile), and the
    (Z, 5) zoom regions (x0 y0 x1 y1 frame px and zoom factor)."""

    width: int
    height: int
    grid: TileGrid | None = None
    whole_pass: bool = False
    scale: float = 1.0
    side_px: int = 0
    rects: I64 | None = None
    zoom: I64 | None = None


@dataclass(frozen=True)
class DetectorOutput:
    """Detections of one frame and where the time went.

    timings_ms: "preprocess" (resize, pad, normalise), "inference" (the session.run calls
    alone), "postprocess" (decode, un-map, NMS, tile merge), all in milliseconds.
    """

    detections: Detections
    timings_ms: dict[str, float] = field(default_factory=dict)
    #: (T, 4) int64 frame px of the high-resolution inputs that ran (tiles, guided regions);
    #: None for a single whole-frame input (fixed, native).
    tiles_px: I64 | None = None


@dataclass(frozen=True)
class _Normalise:
    """tensor = (pixel[channel order] - mean) * inv_scale, NCHW float32."""

    to_rgb: bool
    mean: F32
    inv_scale: F32


# NanoDet: BGR, the ImageNet statistics in BGR order (measured: RGB/255 is clearly worse).
_NANODET_NORM = _Normalise(
    False, np.array(NANODET_MEAN_BGR, np.float32), 1.0 / np.array(NANODET_STD_BGR, np.float32)
)
_YOLO_NORM = _Normalise(True, np.zeros(3, np.float32), np.full(3, 1 / 255, np.float32))


def parse_names(text: str) -> tuple[str, ...]:
    """Class names from ONNX metadata: Ultralytics' dict literal ``{0: 'person', ...}`` or a
    list literal. Raises ValueError for anything else."""
    value = ast.literal_eval(text)
    if isinstance(value, dict):
        keys = sorted(value)
        if keys != list(range(len(keys))):
            raise ValueError(f"names metadata keys must be 0..N-1, got {keys[:5]}...")
        return tuple(str(value[k]) for k in keys)
    if isinstance(value, list | tuple):
        return tuple(str(v) for v in value)
    raise ValueError(f"names metadata must be a dict or list literal, got {type(value).__name__}")


def load_labels(path: str | Path) -> tuple[str, ...]:
    """A labels file: one class name per line, blank lines ignored."""
    lines = Path(path).read_text(encoding="utf-8").splitlines()
    return tuple(line.strip() for line in lines if line.strip())


class Detector:
    """A loaded ONNX detector. Build with ``Detector.from_path``; call ``detect``."""

    def __init__(
        self,
        session: Any,
        *,
        info: ModelInfo,
        class_names: tuple[str, ...],
        input_mode: str,
        conf: float,
        iou: float,
        max_det: int,
        fixed_hw: tuple[int, int],
        shrink: str = "fast",
        shared_session: Any = None,
    ) -> None:
        if shrink not in SHRINKS:
            raise ValueError(f"shrink must be one of {SHRINKS}, got {shrink!r}")
        self._session = session
        #: A second session of the same model on fewer threads, for a run that shares the
        #: CPU with another frame's (``infer(shared=True)``); None: every run uses one.
        self._shared_session = shared_session
        self._input_name: str = session.get_inputs()[0].name
        self.info = info
        self.class_names = class_names
        self.input_mode = _check_mode(input_mode, info)
        self.conf = conf
        self.iou = iou
        self.max_det = max_det
        self._fixed_hw = fixed_hw
        self.shrink = shrink
        self._norm = _NANODET_NORM if info.layout == "nanodet" else _YOLO_NORM
        self._pool = BufferPool()
        #: Plans by frame size, mode and regions (`plan`): a camera's frames share one.
        self._plans: dict[tuple[Any, ...], InputPlan] = {}
        self._plans_lock = threading.Lock()
        #: Sessions whose next run hands their arena's unused memory back (after a peak).
        self._shrink_next: set[int] = set()
        TRIMMER.on_trim(self.give_back_memory)

    def give_back_memory(self) -> None:
        """After a peak (larger or more frames at once than usual): empty the buffer pool,
        and hand back what each session's memory arena grew by for the peak (the arena
        keeps its largest run's memory otherwise; measured, 1280x720 frames on two
        sessions kept ~110 MB after the frames stopped). A model with a dynamic input
        size shrinks at once, by a run on the smallest input; a fixed-size one at its next
        frame's run."""
        self._pool.clear()
        for session in (self._session, self._shared_session):
            if session is None:
                continue
            if not self.info.dynamic_hw:
                self._shrink_next.add(id(session))
                continue
            side = self.info.stride
            batch = 1 if self.info.dynamic_batch else int(session.get_inputs()[0].shape[0])
            tiny = np.zeros((batch, 3, side, side), np.float32)
            try:
                session.run(None, {self._input_name: tiny}, _shrink_options())
            except Exception:  # a model that refuses so small an input: at its next frame
                self._shrink_next.add(id(session))

    @classmethod
    def from_path(
        cls,
        path: str | Path,
        *,
        layout: str = "auto",
        input_mode: str = "tiles",
        input_size: int | None = None,
        conf: float = 0.25,
        iou: float = 0.45,
        max_det: int = 300,
        providers: Sequence[str] | None = None,
        intra_op_threads: int | None = None,
        shared_threads: int | None = None,
        labels: Sequence[str] | None = None,
        shrink: str = "fast",
    ) -> Detector:
        """Load an ONNX model and work out its layout, size and class names.

        shared_threads: also open the model with this many intra-op threads, for runs that
        share the CPU with another frame's run (``infer(shared=True)``): two frames on
        one thread each do more per second on two cores than one after the other on two
        threads, while a lone frame keeps the ``intra_op_threads`` session and its latency.
        None, or the same count as ``intra_op_threads``: one session.

        layout: auto|nanodet|yolov5|yolov8|nms (auto: from the output shapes).
        input_size: side px for ``fixed`` mode and tiles; only for models with dynamic
        height/width (default: metadata ``imgsz``, else the model's fixed size, else 640).
        labels: class names; default: metadata ``names``, else ``<model>.names`` or
        ``<model>.txt`` beside the model, else COCO-80 for 80 classes, else "0", "1", ...
        shrink: how regions are shrunk into model inputs (``letterbox.SHRINKS``).
        Raises FileNotFoundError or ValueError naming the bad argument and what is allowed.
        """
        import onnxruntime as ort

        model_path = Path(path)
        if not model_path.is_file():
            raise FileNotFoundError(
                f"no model at {model_path} (the embedded one is provisioned by "
                "`mohe models fetch`)"
            )
        if layout != "auto" and layout not in LAYOUTS:
            raise ValueError(f"layout must be 'auto' or one of {LAYOUTS}, got {layout!r}")
        options = ort.SessionOptions()
        if intra_op_threads is not None:
            options.intra_op_num_threads = intra_op_threads
        chosen = list(providers) if providers else ["CPUExecutionProvider"]
        session = ort.InferenceSession(str(model_path), options, providers=chosen)
        shared_session = None
        if shared_threads is not None and shared_threads != intra_op_threads:
            shared_options = ort.SessionOptions()
            shared_options.intra_op_num_threads = shared_threads
            shared_session = ort.InferenceSession(str(model_path), shared_options,
                                                  providers=chosen)
        meta = session.get_modelmeta().custom_metadata_map

        (inp,) = session.get_inputs()
        if len(inp.shape) != 4:
            raise ValueError(f"{model_path}: input {inp.name} must be NCHW, has {inp.shape}")
        batch_dim, _, h_dim, w_dim = inp.shape
        dynamic_hw = not (isinstance(h_dim, int) and isinstance(w_dim, int))
        dynamic_batch = not isinstance(batch_dim, int)
        stride = int(meta.get("stride", 32))
        fixed_hw = _fixed_mode_hw(
            model_path.name, input_size, None if dynamic_hw else (int(h_dim), int(w_dim)),
            stride, _metadata_size(meta) or _DEFAULT_DYNAMIC_SIZE_PX)

        # One warm-up run at the model size gives concrete output shapes (exports often
        # leave them symbolic) and takes the first-call cost out of the first frame.
        zeros = np.zeros((1, 3, *fixed_hw), np.float32)
        shapes = [o.shape for o in session.run(None, {inp.name: zeros})]
        if shared_session is not None:
            shared_session.run(None, {inp.name: zeros})
        names = _class_names(labels, meta, model_path)
        chosen_layout = detect_layout(shapes, len(names) or None) if layout == "auto" else layout
        num_classes = _num_classes(chosen_layout, shapes, len(names) or None)
        if not names:
            names = COCO80 if num_classes in (80, None) else tuple(map(str, range(num_classes)))
        elif num_classes is not None and num_classes != len(names):
            raise ValueError(
                f"{model_path.name} predicts {num_classes} classes but {len(names)} class "
                "names were given"
            )
        info = ModelInfo(
            name=model_path.stem,
            path=str(model_path),
            layout=chosen_layout,
            input_size=max(fixed_hw),
            sha256=sha256_file(model_path),
            providers=tuple(session.get_providers()),
            dynamic_hw=dynamic_hw,
            dynamic_batch=dynamic_batch,
            stride=stride,
        )
        return cls(session, info=info, class_names=names, input_mode=input_mode, conf=conf,
                   iou=iou, max_det=max_det, fixed_hw=fixed_hw, shrink=shrink,
                   shared_session=shared_session)

    def resized(self, input_size: int) -> Detector:
        """This model at another fixed-mode input size, on the same ONNX Runtime sessions: a
        model with a dynamic height and width runs any size on one session, so a camera
        asking for another ``detector.input_size`` costs no session load (0.7-1.7 s of CPU
        on two cores), no session memory and no threads, and no warm-up run (the sessions
        are warm; a new size's first frame plans its shapes). Raises ValueError for a size
        that is not a multiple of the stride, or another size than a fixed-size model's
        own."""
        fixed_hw = _fixed_mode_hw(Path(self.info.path).name, input_size,
                                  None if self.info.dynamic_hw else self._fixed_hw,
                                  self.info.stride, input_size)
        if not self.info.dynamic_hw:
            return self
        return type(self)(
            self._session, info=replace(self.info, input_size=input_size),
            class_names=self.class_names, input_mode=self.input_mode, conf=self.conf,
            iou=self.iou, max_det=self.max_det, fixed_hw=fixed_hw,
            shrink=self.shrink, shared_session=self._shared_session,
        )

    @property
    def has_shared_session(self) -> bool:
        """Whether ``infer(shared=True)`` runs on a session of its own (fewer threads)."""
        return self._shared_session is not None

    @property
    def input_description(self) -> str:
        """One line: input name, shape, normalisation (for `mohe models info`)."""
        inp = self._session.get_inputs()[0]
        order = "RGB" if self._norm.to_rgb else "BGR"
        h, w = self._fixed_hw
        return (
            f"{inp.name} {inp.shape} float32 NCHW {order}, model size {w}x{h}, "
            f"stride {self.info.stride}, dynamic height/width: {self.info.dynamic_hw}, "
            f"dynamic batch: {self.info.dynamic_batch}"
        )

    @property
    def output_descriptions(self) -> list[str]:
        """One line per output: name and shape as declared in the model."""
        return [f"{o.name} {o.shape}" for o in self._session.get_outputs()]

    def detect(
        self,
        image_bgr: U8,
        *,
        input_mode: str | None = None,
        conf: float | None = None,
        regions: npt.ArrayLike | None = None,
        zoom_regions: npt.ArrayLike | None = None,
    ) -> DetectorOutput:
        """Detect objects in one frame: ``prepare``, ``infer`` and ``finish`` in a row.

        image_bgr: (H, W, 3) uint8 BGR, as ``cv2.imdecode`` gives.
        regions: (R, 4) x0 y0 x1 y1 frame px run at native resolution in ``guided`` mode
            (None or empty: the whole-frame pass alone); ignored by the other modes.
        zoom_regions: (Z, 4) frame px run at GUIDED_ZOOM, or (Z, 5) with each one's whole
            zoom factor, in ``guided`` mode on a dynamic-size model (ignored otherwise):
            where small objects are.
        Returns Detections in frame px, timings_ms (preprocess, inference, postprocess) and
        the frame rectangles of the high-resolution inputs.
        """
        job = self.prepare(image_bgr, input_mode=input_mode, conf=conf, regions=regions,
                           zoom_regions=zoom_regions)
        return self.finish(job, self.infer(job))

    def prepare(
        self,
        image_bgr: U8,
        *,
        input_mode: str | None = None,
        conf: float | None = None,
        regions: npt.ArrayLike | None = None,
        zoom_regions: npt.ArrayLike | None = None,
        plan: InputPlan | None = None,
    ) -> PreparedFrame:
        """Resize, pad and normalise the frame into the model inputs of its mode.

        plan: the frame's ``plan`` (its mode and layout; ``input_mode``, ``regions`` and
        ``zoom_regions`` are then not looked at), so the frame is laid out once. A plan of
        ``fixed`` mode serves a frame of any size (a reduced decode).
        The inputs live in buffers taken from the detector's pool; ``infer`` gives them back,
        so the next frame of the same shapes reuses them instead of allocating.
        """
        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
            raise ValueError(
                f"image_bgr must be (H, W, 3) uint8, got {image_bgr.shape} {image_bgr.dtype}"
            )
        height, width = image_bgr.shape[:2]
        mode = plan.mode if plan is not None else _check_mode(input_mode or self.input_mode,
                                                              self.info)
        threshold = self.conf if conf is None else conf
        t0 = time.perf_counter()
        layout = None
        if mode in ("tiles", "guided"):
            layout = plan.layout if plan is not None else None
            if layout is None:
                layout = self._layout(mode, width, height, regions, zoom_regions)
            elif (layout.width, layout.height) != (width, height):
                raise ValueError(f"the plan is for a {layout.width}x{layout.height} frame, "
                                 f"not this {width}x{height} one")
        grid: TileGrid | None = None
        job = PreparedFrame(mode, width, height, threshold)
        if mode == "fixed":
            canvas, tensor = job.take(self._pool, 1, *self._fixed_hw)
            job.inputs.append(_Input(tensor, [place(image_bgr, canvas[0], shrink=self.shrink)]))
            self._normalise(canvas, tensor)
        elif mode == "native":
            self._own_size_input(image_bgr, job)
        elif mode == "tiles":
            assert layout is not None
            grid = self._tile_inputs(image_bgr, job, layout)
        else:
            assert layout is not None
            grid = self._guided_inputs(image_bgr, layout, job)
        job.grid = grid
        job.preprocess_ms = (time.perf_counter() - t0) * 1e3
        return job

    def infer(self, job: PreparedFrame, *, shared: bool = False) -> InferenceOutputs:
        """The session runs of a prepared frame, and nothing else; gives its buffers back.

        shared: another frame is in a session run at the same time, so run on the
        fewer-threads session when there is one (same model, same outputs)."""
        t0 = time.perf_counter()
        session = self._shared_session if shared and self._shared_session else self._session
        try:
            outs = [self._run(item.tensor, session) for item in job.inputs]
        finally:
            job.release(self._pool)
        return InferenceOutputs(outs, (time.perf_counter() - t0) * 1e3)

    def finish(self, job: PreparedFrame, outputs: InferenceOutputs) -> DetectorOutput:
        """Decode, un-map to frame px, suppress and merge: the frame's Detections."""
        t0 = time.perf_counter()
        parts, placements, offset = [], [], 0
        for item, out in zip(job.inputs, outputs.outs, strict=True):
            part = decode(self.info.layout, out, item.hw, job.threshold, len(self.class_names))
            parts.append(replace(part, batch=part.batch + offset))
            placements.extend(item.placements)
            offset += len(item.placements)
        cand = parts[0] if len(parts) == 1 else _concat(parts)
        detections = self._postprocess(cand, placements, job.grid, job.width, job.height,
                                       guided=job.mode == "guided", zoom_count=job.zoom_count)
        timings = {
            "preprocess": job.preprocess_ms,
            "inference": outputs.inference_ms,
            "postprocess": (time.perf_counter() - t0) * 1e3,
        }
        return DetectorOutput(detections, timings, None if job.grid is None else job.grid.xyxy_px)

    def _zoom_rects(
        self, zoom_regions: npt.ArrayLike | None, width: int, height: int
    ) -> I64:
        """The zoom regions guided mode runs, (Z, 5): x0 y0 x1 y1 frame px and each one's
        zoom (model px per frame px; GUIDED_ZOOM where ``zoom_regions`` has 4 columns).
        None on a fixed-size model (its inputs are model-size tiles at native resolution
        or coarser)."""
        rects = _zoom_array(zoom_regions, width, height)
        return rects if self.info.dynamic_hw else rects[:0]

    def _layout(
        self, mode: str, width: int, height: int, regions: npt.ArrayLike | None,
        zoom_regions: npt.ArrayLike | None,
    ) -> InputLayout:
        """How a width x height frame is cut in ``tiles`` or ``guided`` mode."""
        if mode == "tiles":
            grid, whole_pass = self._tile_plan(width, height)
            return InputLayout(width, height, grid=grid, whole_pass=whole_pass)
        scale, side_px, rects = self._band_layout(width, height,
                                                  _regions_array(regions, width, height))
        return InputLayout(width, height, scale=scale, side_px=side_px, rects=rects,
                           zoom=self._zoom_rects(zoom_regions, width, height))

    def _guided_inputs(
        self, image: U8, layout: InputLayout, job: PreparedFrame
    ) -> TileGrid | None:
        """The regions (first, for the merge) and the whole frame shrunk to the model size.

        With dynamic height/width each region is one input of its own size, padded only to
        the stride (a 1280 x 251 band runs as 1280 x 256: no tile overlap and no cut inside
        the band), and the whole frame is its own input, the model size on its long side
        (416 x 256 for 16:9, not a letterboxed 416 x 416). A fixed-size model runs
        model-size tiles over the regions and the whole frame, one batch. The regions run
        at native resolution unless that would cost more than tiles mode (``_band_layout``).
        The layout's zoom regions (dynamic-size models) run after them, each at its zoom.
        """
        height, width = image.shape[:2]
        scale, side_px = layout.scale, layout.side_px
        rects = layout.rects if layout.rects is not None else np.zeros((0, 4), np.int64)
        zoom = layout.zoom
        if self.info.dynamic_hw:
            for x0, y0, x1, y1 in rects.tolist():
                self._own_size_input(image[y0:y1, x0:x1], job, scale=scale, origin_px=(x0, y0))
            zoomed = np.zeros((0, 5), np.int64) if zoom is None else zoom
            for x0, y0, x1, y1, factor in zoomed.tolist():
                self._own_size_input(image[y0:y1, x0:x1], job, scale=float(factor),
                                     origin_px=(x0, y0))
            if len(zoomed):
                if not len(rects):
                    side_px = round(min(self._fixed_hw) / float(zoomed[:, 4].max()))
                rects = np.concatenate([rects, zoomed[:, :4]]).astype(np.int64)
                job.zoom_count = len(zoomed)
            # The long side at the model size; the short side padded only to the stride.
            self._own_size_input(image, job, scale=self._whole_scale(width, height))
        else:
            canvas, tensor = job.take(self._pool, len(rects) + 1, *self._fixed_hw)
            placements = [
                place(image[y0:y1, x0:x1], canvas[k], center=False, max_scale=scale,
                      origin_px=(float(x0), float(y0)), shrink=self.shrink)
                for k, (x0, y0, x1, y1) in enumerate(rects.tolist())
            ]
            placements.append(place(image, canvas[len(rects)], shrink=self.shrink))
            self._normalise(canvas, tensor)
            job.inputs.append(_Input(tensor, placements))
        if not len(rects):
            return None
        interior = np.stack(
            [rects[:, 0] > 0, rects[:, 1] > 0, rects[:, 2] < width, rects[:, 3] < height], axis=1
        )
        return TileGrid(rects.astype(np.int64), interior, side_px)

    def _band_layout(
        self, width: int, height: int, regions: I64
    ) -> tuple[float, int, I64]:
        """How ``guided`` runs its regions on a width x height frame: (scale, side_px, rects).

        scale: model px per frame px of the regions, 1.0 (native resolution) unless that
        would feed the session more pixels than ``tiles`` mode does for the same frame; then
        the largest scale that does not, and never coarser than the tiles' own. For the
        demo camera native costs 0.56 M px at 1280x720 and 1.15 M at 1920x1080 (tiles: 1.56
        M), but 4.2 M at 3840x2160, where the band then runs at 0.59 of native. So
        ``guided`` never costs more than ``tiles``, and a large frame's work stays bounded
        by its tile count instead of growing with its area.
        side_px: frame px one model-size tile (or ``_EDGE_MARGIN_PX`` scaled to frame px)
        spans at that scale, for the merge's edge margins.
        rects: (R, 4) int64 frame px the inputs cover: the regions themselves (dynamic-size
        models), or the model-size tiles over them (fixed-size models).
        """
        model_px = min(self._fixed_hw)
        rects = regions.astype(np.int64).reshape(-1, 4)
        tiles_side = tile_side_px(width, height, model_px)
        floor = model_px / tiles_side  # the scale tiles mode runs at
        budget = self.plan(width, height, "tiles").pixels
        if self.info.dynamic_hw:
            sizes = [(y1 - y0, x1 - x0) for x0, y0, x1, y1 in rects.tolist()]
            whole = math.prod(self._own_size_hw(height, width, self._whole_scale(width, height)))

            def cost(scale: float) -> int:
                return whole + sum(math.prod(self._own_size_hw(h, w, scale)) for h, w in sizes)

            scale, native = 1.0, cost(1.0) - whole
            if native and whole + native > budget:
                scale = max(floor, math.sqrt(max(budget - whole, 0) / native))
                while scale > floor and cost(scale) > budget:
                    scale = max(floor, scale * 0.99)
            return scale, round(model_px / scale), rects
        side = model_px
        while True:
            tiles = [tile_grid(x1 - x0, y1 - y0, side).xyxy_px + np.array([x0, y0, x0, y0])
                     for x0, y0, x1, y1 in rects.tolist()]
            count = sum(len(t) for t in tiles)
            if side >= tiles_side or (count + 1) * model_px * model_px <= budget:
                break
            side = min(tiles_side, math.ceil(side * 1.05))
        grid = np.concatenate([np.zeros((0, 4), np.int64), *tiles]).astype(np.int64)
        return model_px / side, side, grid

    def _own_size_input(
        self,
        region: U8,
        job: PreparedFrame,
        *,
        scale: float = 1.0,
        origin_px: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        """``region`` (h, w, 3) at ``scale`` as one input of its own size, padded only to
        the stride (dynamic-size models): native mode, each guided region, the guided
        whole-frame pass. ``origin_px``: the region's top-left in the frame."""
        h, w = region.shape[:2]
        canvas, tensor = job.take(self._pool, 1, *self._own_size_hw(h, w, scale))
        placement = place(region, canvas[0], center=False, max_scale=scale,
                          origin_px=(float(origin_px[0]), float(origin_px[1])),
                          shrink=self.shrink)
        self._normalise(canvas, tensor)
        job.inputs.append(_Input(tensor, [placement]))

    def _whole_scale(self, width: int, height: int) -> float:
        """Scale of guided mode's whole-frame pass on a dynamic-size model: the frame's long
        side at the model size."""
        return min(self._fixed_hw) / max(width, height)

    def _own_size_hw(self, h: int, w: int, scale: float) -> tuple[int, int]:
        """(height, width) px of an h x w region's own-size input at ``scale``: padded only
        to the stride."""
        s = self.info.stride
        return stride_padded(h, scale, s), stride_padded(w, scale, s)

    def plan(
        self,
        width: int,
        height: int,
        input_mode: str | None = None,
        regions: npt.ArrayLike | None = None,
        zoom_regions: npt.ArrayLike | None = None,
    ) -> InputPlan:
        """The session input a width × height frame would get, computed from the size alone
        (no pixel touched), so a frame can be refused before it is decoded. Raises
        ValueError for a mode this model cannot run.

        regions: for ``guided``, the (R, 4) frame px rectangles ``prepare`` will be given
        (the camera's band); the plan is then exactly what runs. Without them it is the
        bound ``guided`` never exceeds: what ``tiles`` runs for the frame. zoom_regions: the
        (Z, 4) or (Z, 5) rectangles ``prepare`` will run upscaled, on top of that.
        Plans are kept by their arguments (at most ``_PLANS_KEPT``): every frame of a
        camera is planned once, not laid out anew.
        """
        mode = _check_mode(input_mode or self.input_mode, self.info)
        key = (width, height, mode, _rects_key(regions), _rects_key(zoom_regions))
        planned = self._plans.get(key)
        if planned is None:
            planned = self._plan(width, height, mode, regions, zoom_regions)
            _freeze(planned.layout)
            with self._plans_lock:
                if len(self._plans) >= _PLANS_KEPT:
                    self._plans.pop(next(iter(self._plans)))
                self._plans[key] = planned
        return planned

    def _plan(
        self, width: int, height: int, mode: str, regions: npt.ArrayLike | None,
        zoom_regions: npt.ArrayLike | None,
    ) -> InputPlan:
        """`plan`, computed."""
        if mode == "fixed":
            return InputPlan(mode, 1, *self._fixed_hw)
        if mode == "native":
            return InputPlan(mode, 1, *self._own_size_hw(height, width, 1.0))
        if mode == "guided" and regions is None and zoom_regions is None:
            return InputPlan(mode, self.tile_batch(width, height), *self._fixed_hw)
        layout = self._layout(mode, width, height, regions, zoom_regions)
        if mode == "tiles":
            assert layout.grid is not None
            return InputPlan(mode, len(layout.grid) + layout.whole_pass, *self._fixed_hw,
                             layout=layout)
        assert layout.rects is not None and layout.zoom is not None
        if not self.info.dynamic_hw:
            return InputPlan(mode, len(layout.rects) + 1, *self._fixed_hw, layout=layout)
        shapes = [self._own_size_hw(y1 - y0, x1 - x0, layout.scale)
                  for x0, y0, x1, y1 in layout.rects.tolist()]
        shapes += [self._own_size_hw(y1 - y0, x1 - x0, float(factor))
                   for x0, y0, x1, y1, factor in layout.zoom.tolist()]
        whole = self._own_size_hw(height, width, self._whole_scale(width, height))
        shapes.append(whole)
        return InputPlan(mode, len(shapes), *whole, shapes=tuple(shapes), layout=layout)

    def tile_batch(self, width: int, height: int) -> int:
        """How many model inputs ``tiles`` mode runs for a width x height frame."""
        grid, whole_pass = self._tile_plan(width, height)
        return len(grid) + whole_pass

    def _tile_plan(self, width: int, height: int) -> tuple[TileGrid, bool]:
        """The tile grid of a frame, and whether a whole-frame pass joins it (> 1 row)."""
        grid = tile_grid(width, height, tile_side_px(width, height, min(self._fixed_hw)))
        return grid, bool(grid.interior[:, 1].any())

    def _tile_inputs(self, image: U8, job: PreparedFrame, layout: InputLayout) -> TileGrid:
        """Tiles (plus the whole-frame pass when there is more than one row) into one batch."""
        model_px = min(self._fixed_hw)
        grid, whole_pass = layout.grid, layout.whole_pass
        assert grid is not None
        canvas, tensor = job.take(self._pool, len(grid) + whole_pass, *self._fixed_hw)
        placements = []
        for k, (x0, y0, x1, y1) in enumerate(grid.xyxy_px.tolist()):
            placements.append(
                place(image[y0:y1, x0:x1], canvas[k], center=False,
                      max_scale=model_px / grid.side_px, origin_px=(float(x0), float(y0)),
                      shrink=self.shrink)
            )
        if whole_pass:
            placements.append(place(image, canvas[len(grid)], shrink=self.shrink))
        self._normalise(canvas, tensor)
        job.inputs.append(_Input(tensor, placements))
        return grid

    def _normalise(self, canvas: U8, tensor: F32) -> None:
        """canvas (B, H, W, 3) uint8 -> tensor (B, 3, H, W) float32, in place.

        Rows are split into contiguous channel planes (``cv2.split``) a band of about
        ``_SPLIT_PX`` pixels at a time: the arithmetic then runs on contiguous memory
        instead of numpy's strided transpose (0.9 instead of 1.3 ms for a 1280x352 band,
        the same float32 operations), and the planes never hold more than one band, so a
        50 MP frame's native-resolution input costs no second copy of itself.
        """
        order = (2, 1, 0) if self._norm.to_rgb else (0, 1, 2)
        mean, inv_scale = self._norm.mean, self._norm.inv_scale
        height, width = canvas.shape[1:3]
        step = max(1, _SPLIT_PX // width)
        for b in range(canvas.shape[0]):
            for y0 in range(0, height, step):
                planes = cv2.split(canvas[b, y0 : y0 + step])
                for c, source in enumerate(order):
                    out = tensor[b, c, y0 : y0 + step]
                    np.subtract(planes[source], mean[c], out=out, dtype=np.float32)
                    np.multiply(out, inv_scale[c], out=out)

    def _run(self, tensor: F32, session: Any = None) -> list[F32]:
        """One session.run for the whole batch, or one per image for a fixed batch of 1."""
        session = self._session if session is None else session
        options = None
        if id(session) in self._shrink_next:
            self._shrink_next.discard(id(session))
            options = _shrink_options()
        if tensor.shape[0] == 1 or self.info.dynamic_batch:
            outs: list[F32] = session.run(None, {self._input_name: tensor}, options)
            return outs
        runs = [session.run(None, {self._input_name: tensor[k : k + 1]}, options)
                for k in range(tensor.shape[0])]
        return [np.concatenate(parts) for parts in zip(*runs, strict=True)]

    def _postprocess(
        self,
        cand: Candidates,
        placements: Sequence[Placement],
        grid: TileGrid | None,
        width: int,
        height: int,
        *,
        guided: bool = False,
        zoom_count: int = 0,
    ) -> Detections:
        """Candidates (input px, per batch item) -> merged Detections in frame px; the last
        ``zoom_count`` rectangles of ``grid`` are guided zoom regions."""
        if len(cand) > MAX_CANDIDATES:
            cand = cand.take(np.argpartition(-cand.score, MAX_CANDIDATES - 1)[:MAX_CANDIDATES])
        b = cand.batch
        xyxy = boxes_to_frame(cand.xyxy, placements, b)
        xyxy = np.clip(xyxy, 0, np.array([width, height, width, height], np.float32))
        if grid is None:
            keep = nms(xyxy, cand.score, cand.class_id, iou=self.iou, max_det=self.max_det)
            return self._detections(xyxy[keep], cand.take(keep))
        tile_index = np.where(b < len(grid), b, -1)
        margin_px = _EDGE_MARGIN_PX * grid.side_px / min(self._fixed_hw)
        score, class_id = cand.score, cand.class_id
        source = np.arange(len(cand), dtype=np.int64)
        prefer: npt.NDArray[np.bool_] | None = None
        if guided:
            # The whole-frame pass is there for what the tiles cannot hold. A box of it lying
            # inside a tile was in view of that tile at native resolution, so it is a
            # second, coarser look: on the scene camera at 640x360 it added a 0.29 "person"
            # on the upper half of the person the tile found whole (0.80).
            looks = grid if not zoom_count else TileGrid(
                grid.xyxy_px[:-zoom_count], grid.interior[:-zoom_count], grid.side_px)
            needed = (tile_index >= 0) | ~inside_any_tile(xyxy, looks, margin_px)
            xyxy, score, class_id, tile_index, source = (
                xyxy[needed], score[needed], class_id[needed], tile_index[needed],
                source[needed])
            # Where both see an object whole, the native-resolution box is the more precise.
            prefer = tile_index >= 0
        cut = touches_interior_edge(xyxy, tile_index, grid, margin_px)
        if guided:
            cut |= held_by_a_crossing_box(xyxy, class_id, tile_index, grid, margin_px)
        boxes, _, _, merged = merge_tile_boxes_indexed(
            xyxy, score, class_id, cut, iou=self.iou, max_det=self.max_det, prefer=prefer
        )
        return self._detections(boxes, cand.take(source[merged]))

    def _detections(self, xyxy: F32, cand: Candidates) -> Detections:
        """Frame-px boxes (K, 4) and the candidates they came from as Detections, each with
        its top classes."""
        return Detections(xyxy, cand.score, cand.class_id, self.class_names,
                          cand.top_class, cand.top_score)


@dataclass(frozen=True)
class _Input:
    """One session.run's input: the (B, 3, H, W) tensor and where each item came from."""

    tensor: F32
    placements: list[Placement]

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.tensor.shape[2]), int(self.tensor.shape[3])


_Pair = tuple[U8, F32]
#: Plans a detector keeps (`Detector.plan`): frame sizes and regions of many cameras.
_PLANS_KEPT = 64


def _freeze(layout: InputLayout | None) -> None:
    """Make a kept plan's arrays read-only: every frame of the camera reads them."""
    if layout is None:
        return
    arrays: list[npt.NDArray[Any] | None] = [layout.rects, layout.zoom]
    if layout.grid is not None:
        arrays += [layout.grid.xyxy_px, layout.grid.interior]
    for array in arrays:
        if array is not None:
            array.setflags(write=False)


def _rects_key(rects: npt.ArrayLike | None) -> tuple[Any, ...] | None:
    """Rectangles as a hashable key (their shape and values), None for none."""
    if rects is None:
        return None
    array = np.asarray(rects)
    return (array.shape, str(array.dtype), array.tobytes())


def _shrink_options() -> Any:
    """Run options under which a session run ends by freeing its arena's unused regions."""
    import onnxruntime as ort

    options = ort.RunOptions()
    options.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
    return options


class BufferPool:
    """Preallocated (B, H, W, 3) uint8 canvases and (B, 3, H, W) float32 tensors by shape.

    A frame takes what it needs in ``prepare`` and gives it back after its session runs, so
    frames prepared on one thread and run on another never share a buffer, and a steady
    stream of one frame size allocates nothing after its first frames.
    """

    def __init__(self, *, shapes: int = _BUFFER_SHAPES, per_shape: int = 4) -> None:
        self._free: dict[tuple[int, int, int], list[_Pair]] = {}
        self._lock = threading.Lock()
        self._shapes = shapes
        self._per_shape = per_shape

    def clear(self) -> None:
        """Drop every pooled buffer (after a peak: the next frames allocate their own)."""
        with self._lock:
            self._free.clear()

    def take(self, batch: int, height: int, width: int) -> _Pair:
        """A free pair of this shape, or a new one."""
        with self._lock:
            free = self._free.get((batch, height, width))
            if free:
                return free.pop()
        return (np.empty((batch, height, width, 3), np.uint8),
                np.empty((batch, 3, height, width), np.float32))

    def give(self, pairs: Sequence[_Pair]) -> None:
        """Return pairs for reuse; beyond the bounds they are left to the collector."""
        with self._lock:
            for canvas, tensor in pairs:
                if canvas.nbytes + tensor.nbytes > _MAX_POOLED_BYTES:
                    continue  # a large native frame: freed (and trimmed) now, not kept for ever
                key = (canvas.shape[0], canvas.shape[1], canvas.shape[2])
                if key not in self._free and len(self._free) >= self._shapes:
                    self._free.pop(next(iter(self._free)))  # native mode on ever new sizes
                free = self._free.setdefault(key, [])
                if len(free) < self._per_shape:
                    free.append((canvas, tensor))


@dataclass
class PreparedFrame:
    """A frame turned into model inputs, between ``prepare`` and ``finish``.

    width, height: the frame's px; threshold: the confidence c0; inputs: one entry per
    session.run; grid: the tiles (tiles and guided modes), None for one whole-frame input.
    """

    mode: str
    width: int
    height: int
    threshold: float
    inputs: list[_Input] = field(default_factory=list)
    grid: TileGrid | None = None
    preprocess_ms: float = 0.0
    #: How many of the grid's last rectangles are guided zoom regions: extra looks, so the
    #: whole-frame pass's boxes inside them are kept (a 40 px ball upscaled 2x can turn
    #: into a "kite"; the whole-frame pass saw it as a ball).
    zoom_count: int = 0
    _held: list[_Pair] = field(default_factory=list, repr=False)

    def take(self, pool: BufferPool, batch: int, height: int, width: int) -> _Pair:
        """Buffers for one input, held until ``release``."""
        pair = pool.take(batch, height, width)
        self._held.append(pair)
        return pair

    def release(self, pool: BufferPool) -> None:
        """Give the buffers back (after the session runs: the outputs are fresh arrays)."""
        pool.give(self._held)
        self._held = []

    def from_reduced(self, scale: float, width: int, height: int) -> None:
        """This job was prepared from the frame decoded at ``scale`` (reduced px per frame
        px, JPEG DCT scaling): from now on its placements map the model input to the full
        ``width`` x ``height`` frame, and so do the detections ``finish`` returns.
        ``fixed`` mode only (the other modes run native-resolution inputs)."""
        if self.mode != "fixed":
            raise ValueError(f"a reduced decode serves fixed mode only, not {self.mode!r}")
        for item in self.inputs:
            item.placements[:] = [
                Placement((p.origin_px[0] / scale, p.origin_px[1] / scale),
                          (p.scale[0] * scale, p.scale[1] * scale), p.pad_px)
                for p in item.placements
            ]
        self.width, self.height = width, height


@dataclass(frozen=True)
class InferenceOutputs:
    """The raw outputs of each session.run of a prepared frame, and their time in ms."""

    outs: list[list[F32]]
    inference_ms: float


def _concat(parts: Sequence[Candidates]) -> Candidates:
    """Candidates of several session runs as one (batch indices already made distinct)."""
    tops = [p.top_class for p in parts]
    scores = [p.top_score for p in parts]
    width = min((t.shape[1] for t in tops if t is not None), default=0)
    whole = width > 0 and all(t is not None for t in tops)
    return Candidates(
        np.concatenate([p.batch for p in parts]),
        np.concatenate([p.xyxy for p in parts]),
        np.concatenate([p.score for p in parts]),
        np.concatenate([p.class_id for p in parts]),
        np.concatenate([t[:, :width] for t in tops if t is not None]) if whole else None,
        np.concatenate([t[:, :width] for t in scores if t is not None]) if whole else None,
    )


def _regions_array(regions: npt.ArrayLike | None, width: int, height: int) -> I64:
    """(R, 4) int64 regions, each checked to be a non-empty rectangle inside the frame."""
    if regions is None:
        return np.zeros((0, 4), np.int64)
    rects = np.asarray(regions)
    if rects.size == 0:
        return np.zeros((0, 4), np.int64)
    if rects.ndim != 2 or rects.shape[1] != 4:
        raise ValueError(f"regions must have shape (R, 4), got {rects.shape}")
    rects = np.round(rects).astype(np.int64)
    bad = ((rects[:, :2] < 0).any(axis=1) | (rects[:, 2] > width) | (rects[:, 3] > height)
           | (rects[:, 2] <= rects[:, 0]) | (rects[:, 3] <= rects[:, 1]))
    if bad.any():
        raise ValueError(
            f"regions must be non-empty x0 y0 x1 y1 rectangles inside the {width}x{height} "
            f"frame, got {rects[bad][0].tolist()}"
        )
    return rects


def stride_padded(side_px: int, scale: float, stride: int) -> int:
    """Model px of a ``side_px`` frame px side of an own-size input at ``scale`` (model px
    per frame px), padded up to the model's ``stride``."""
    return -(-round(side_px * scale) // stride) * stride


def _fixed_mode_hw(name: str, input_size: int | None, model_hw: tuple[int, int] | None,
                   stride: int, default: int) -> tuple[int, int]:
    """The (H, W) px a model's fixed-mode input runs at: a fixed-size model's own
    ``model_hw`` (another ``input_size`` refused), else ``input_size`` (``default`` when
    unset) square. ValueError naming input_size for a size the model cannot take."""
    if model_hw is not None:
        if input_size is not None and (input_size, input_size) != model_hw:
            h, w = model_hw
            raise ValueError(f"input_size={input_size}, but {name} has a fixed {w}x{h} input; "
                             "leave input_size unset or re-export it")
        return model_hw
    size = input_size or default
    if size <= 0 or size % stride:
        raise ValueError(f"input_size must be a multiple of {stride}, got {size}")
    return (size, size)


def _zoom_array(regions: npt.ArrayLike | None, width: int, height: int) -> I64:
    """(Z, 5) int64 zoom regions: x0 y0 x1 y1 (checked as by `_regions_array`) and each
    one's whole zoom factor >= 1; a (Z, 4) array runs every region at GUIDED_ZOOM."""
    if regions is None or np.asarray(regions).size == 0:
        return np.zeros((0, 5), np.int64)
    rects = np.round(np.asarray(regions)).astype(np.int64)
    if rects.ndim == 2 and rects.shape[1] == 4:
        factor = np.full((len(rects), 1), round(GUIDED_ZOOM), np.int64)
        rects = np.concatenate([rects, factor], axis=1)
    if rects.ndim != 2 or rects.shape[1] != 5:
        raise ValueError(f"zoom regions must have shape (Z, 4) or (Z, 5), got {rects.shape}")
    if (rects[:, 4] < 1).any():
        raise ValueError(f"zoom factors must be whole numbers >= 1, got {rects[:, 4].tolist()}")
    _regions_array(rects[:, :4], width, height)
    return rects


def _check_mode(mode: str, info: ModelInfo) -> str:
    if mode not in INPUT_MODES:
        raise ValueError(f"input_mode must be one of {INPUT_MODES}, got {mode!r}")
    if mode == "native" and not info.dynamic_hw:
        raise ValueError(
            f"input_mode 'native' needs a model with dynamic height/width; {info.name} has a "
            f"fixed {info.input_size} px input: use 'tiles' or 'fixed', or re-export the "
            "model with dynamic axes"
        )
    return mode


def _metadata_size(meta: dict[str, str]) -> int | None:
    """Square model size from Ultralytics' ``imgsz`` metadata ("[640, 640]"), if present."""
    if "imgsz" not in meta:
        return None
    value = ast.literal_eval(meta["imgsz"])
    sizes = [int(v) for v in (value if isinstance(value, list | tuple) else [value])]
    return max(sizes)


def _class_names(
    labels: Sequence[str] | None, meta: dict[str, str], model_path: Path
) -> tuple[str, ...]:
    if labels is not None:
        return tuple(labels)
    if "names" in meta:
        return parse_names(meta["names"])
    for suffix in (".names", ".txt"):
        candidate = model_path.with_suffix(suffix)
        if candidate.is_file():
            return load_labels(candidate)
    return ()


def _num_classes(layout: str, shapes: Sequence[Sequence[Any]], known: int | None) -> int | None:
    """Class count implied by the concrete output shapes (None for ``nms``: not in a shape)."""
    if layout == "yolov5":
        return int(shapes[0][2]) - 5
    if layout == "yolov8":
        return int(shapes[0][1]) - 4
    if layout == "nanodet":
        last = {int(s[2]) for s in shapes}
        if known is not None and known in last:
            return known
        others = sorted(last - {44, 32})
        return others[0] if len(others) == 1 else None
    return None
