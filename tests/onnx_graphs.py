"""Tiny ONNX models built with onnx.helper that ignore their input and emit fixed tensors in
one detector layout, so each decoder is checked against numbers known in advance."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt


def constant_model(
    path: Path,
    outputs: Sequence[npt.NDArray[np.float32]],
    *,
    input_hw: tuple[int | str, int | str] = (640, 640),
    batch: int | str = 1,
    metadata: Mapping[str, str] | None = None,
) -> Path:
    """Write a model with input ``images`` (batch, 3, H, W) whose outputs are ``outputs``."""
    import onnx  # here: 0.7 s to import, which every pytest-xdist worker would pay collecting
    from onnx import TensorProto, helper, numpy_helper

    nodes, outs = [], []
    for k, value in enumerate(outputs):
        name = f"out{k}"
        tensor = numpy_helper.from_array(value.astype(np.float32), f"{name}_value")
        nodes.append(helper.make_node("Constant", [], [name], value=tensor))
        outs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, list(value.shape)))
    image = helper.make_tensor_value_info("images", TensorProto.FLOAT, [batch, 3, *input_hw])
    graph = helper.make_graph(nodes, "constant_detector", [image], outs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    for key, text in (metadata or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, text
    onnx.save(model, str(path))
    return path
