"""Post-conversion fix-up of the tf2onnx NanoDet graph, run by the isolated build venv.

tf2onnx writes the input as a fixed [1, 3, 416, 416] and each of the six head outputs as a
``Reshape(x, [1, C, -1])`` followed by ``Transpose(perm=[0, 2, 1])``. The convolutions,
``Resize`` (by scale) and the explicit ``Pad`` values are valid for any height and width that
is a multiple of 32 (every stride-2 stage then sees an even size, as at 416), but the literal
1 in the reshape folds a batch of B images into one garbled image. This script:

- gives the input symbolic dims ``batch``, ``height``, ``width``;
- rewrites those six reshapes to ``[0, 0, -1]`` (0 copies batch and channels), so a batch of
  tiles goes through one ``session.run``;
- drops the now unused shape-computing nodes;
- writes Ultralytics-style metadata (``names``, ``imgsz``, ``stride``) so the detector reads the
  class names and the native size from the file like any other export.

Usage (inside the build venv, which has ``onnx`` as a tf2onnx dependency):
``python nanodet_export.py IN.onnx OUT.onnx NAMES.json``. The provisioning code then checks the
result with ONNX Runtime (shapes for batch 1 and 2, batch-1 equality).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence

import numpy as np
import onnx
from onnx import numpy_helper

NATIVE_SIZE_PX = 416
STRIDE_PX = 32


def make_dynamic(model: onnx.ModelProto) -> int:
    """Patch ``model`` in place as described above; returns the number of reshapes rewritten."""
    graph = model.graph
    dims = graph.input[0].type.tensor_type.shape.dim
    for dim, name in zip(dims, ("batch", None, "height", "width"), strict=True):
        if name is not None:
            dim.Clear()
            dim.dim_param = name
    # Shapes that tf2onnx inferred for a fixed 1x416x416 input would contradict other sizes.
    del graph.value_info[:]

    output_names = {o.name for o in graph.output}
    producers = {out: node for node in graph.node for out in node.output}
    keep_shape = numpy_helper.from_array(np.array([0, 0, -1], np.int64), "mohe_reshape_b_c_rest")
    rewritten = 0
    for node in graph.node:
        if node.op_type != "Transpose" or node.output[0] not in output_names:
            continue
        reshape = producers.get(node.input[0])
        if reshape is None or reshape.op_type != "Reshape":
            continue
        reshape.input[1] = keep_shape.name
        rewritten += 1
    graph.initializer.append(keep_shape)
    drop_unused(graph)
    return rewritten


def drop_unused(graph: onnx.GraphProto) -> None:
    """Remove nodes and initializers nothing reads any more (here the old reshape-shape
    chains; in ``centernet_export`` the dropped heads' tails)."""
    while True:
        used = {name for node in graph.node for name in node.input} | {o.name for o in graph.output}
        dead = [node for node in graph.node if not any(out in used for out in node.output)]
        if not dead:
            break
        for node in dead:
            graph.node.remove(node)
    used = {name for node in graph.node for name in node.input}
    for init in [i for i in graph.initializer if i.name not in used]:
        graph.initializer.remove(init)


def write_metadata(
    model: onnx.ModelProto,
    names: Sequence[str],
    *,
    size_px: int = NATIVE_SIZE_PX,
    stride_px: int = STRIDE_PX,
    layout: str = "nanodet",
) -> None:
    """Store class names, model size and stride the way Ultralytics exports do, and the
    output layout mohe decodes (``nanodet``; ``nms`` for CenterNet)."""
    values = {
        "names": repr(dict(enumerate(names))),
        "imgsz": repr([size_px, size_px]),
        "stride": str(stride_px),
        "layout": layout,
    }
    del model.metadata_props[:]
    for key, value in values.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value


def main(argv: Sequence[str] | None = None) -> int:
    """Read IN.onnx, patch, write OUT.onnx; the class names come from a JSON list file."""
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 3:
        print("usage: nanodet_export.py IN.onnx OUT.onnx NAMES.json", file=sys.stderr)
        return 2
    model = onnx.load(args[0])
    rewritten = make_dynamic(model)
    if rewritten != 6:
        print(f"expected 6 head reshapes in {args[0]}, found {rewritten}", file=sys.stderr)
        return 1
    with open(args[2], encoding="utf-8") as fh:
        write_metadata(model, json.load(fh))
    model.producer_name = f"{model.producer_name} + mohe nanodet_export"
    onnx.checker.check_model(model)
    onnx.save(model, args[1])
    return 0


if __name__ == "__main__":
    sys.exit(main())
