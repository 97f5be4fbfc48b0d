"""HE-Net: pure camera geometry (numpy in, numpy out; no I/O, no web, no ONNX)."""
