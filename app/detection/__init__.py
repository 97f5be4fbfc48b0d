"""OD-Net: ONNX Runtime detectors and model layouts. Knows nothing of heights."""
