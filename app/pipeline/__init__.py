"""The pipeline: bytes -> Frame -> Detector -> filter -> HE-Net -> FrameResult."""
