"""Post-conversion fix-up of the tf2onnx CenterNet graph, run by the isolated build venv.

The package's ``centernet.json`` (MobileNetV3 CenterNet, COCO-80) takes a ``[1, 512, 512, 3]``
NHWC float input of RGB pixels in 0..255 and already decodes its heatmap: peak picking
(3×3 max-pool equality), top 100 and box gathering, so ``tower_0/detections`` is
``[1, 100, 6]`` x1 y1 x2 y2 score class in input pixels — the end-to-end ``nms`` layout.
This script makes it a model the detector loads like any other:

- a new NCHW input ``images`` in RGB/255 (the YOLO convention the detector feeds
  end-to-end models), scaled back to 0..255 and transposed to NHWC in front of the graph;
- ``tower_0/detections`` as the only output (the raw heatmap and sizes are dropped);
- the input's height and width stay fixed at 512 and the batch at 1: the graph reshapes
  the heatmap with a literal ``[1, -1]`` before its top-k, so other sizes or batches do not
  mean what they would (``native`` mode is refused; tiles run one per ``session.run``);
- Ultralytics-style metadata (``names``, ``imgsz``, ``stride``, ``layout``).

Usage (inside the build venv): ``python centernet_export.py IN.onnx OUT.onnx NAMES.json``.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

try:
    from app.models.nanodet_export import drop_unused, write_metadata
except ImportError:  # run by path in the build venv, where the sibling script is importable
    from nanodet_export import (  # type: ignore[no-redef]
        drop_unused,
        write_metadata,
    )

INPUT_SIZE_PX = 512
STRIDE_PX = 4
DETECTIONS = "tower_0/detections"


def wrap_nchw(model: onnx.ModelProto) -> None:
    """Put ``images`` (1, 3, 512, 512) RGB/255 in front of the NHWC 0..255 input, in place."""
    graph = model.graph
    (old,) = graph.input
    scale = numpy_helper.from_array(np.array(255.0, np.float32), "mohe_255")
    graph.initializer.append(scale)
    scaled, nhwc = "mohe_images_255", old.name
    graph.node.insert(0, helper.make_node("Transpose", [scaled], [nhwc], perm=[0, 2, 3, 1]))
    graph.node.insert(0, helper.make_node("Mul", ["images", scale.name], [scaled]))
    graph.input.remove(old)
    graph.input.append(helper.make_tensor_value_info(
        "images", TensorProto.FLOAT, [1, 3, INPUT_SIZE_PX, INPUT_SIZE_PX]))
    keep = [o for o in graph.output if o.name == DETECTIONS]
    if len(keep) != 1:
        raise ValueError(f"no {DETECTIONS} output in the converted graph")
    del graph.output[:]
    graph.output.extend(keep)
    drop_unused(graph)


def main(argv: Sequence[str] | None = None) -> int:
    """Read IN.onnx, wrap, write OUT.onnx; the class names come from a JSON list file."""
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 3:
        print("usage: centernet_export.py IN.onnx OUT.onnx NAMES.json", file=sys.stderr)
        return 2
    model = onnx.load(args[0])
    wrap_nchw(model)
    with open(args[2], encoding="utf-8") as fh:
        write_metadata(model, json.load(fh), size_px=INPUT_SIZE_PX, stride_px=STRIDE_PX,
                       layout="nms")
    model.producer_name = f"{model.producer_name} + mohe centernet_export"
    onnx.checker.check_model(model)
    onnx.save(model, args[1])
    return 0


if __name__ == "__main__":
    sys.exit(main())
