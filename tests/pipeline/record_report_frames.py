"""Record tests/pipeline/fixtures/report_frames.json: the real detector's boxes and MoveNet's
keypoints of examples/frame.jpg (demo camera) and KITTI object 000000 (KITTI mount), and the
bodies test_report_golden's cases give for them. Run from the repository root only when the
JSON is meant to change:

    PYTHONPATH=$PWD:tests .venv/bin/python tests/pipeline/record_report_frames.py
"""

from __future__ import annotations

import json
import os
from typing import Any

import cv2
import numpy as np
from support import KITTI, REPO
from test_report_golden import FIXTURE, _measured, bodies, profile_of

from app.core.paths import DEFAULT_MODEL_PATH
from app.detection.detector import Detector
from app.detection.pose import PoseEstimator
from app.pipeline.estimate import infer_frame, prepare_frame
from app.pipeline.keypoints import people_to_pose
from app.pipeline.options import EstimateOptions
from app.pipeline.plan import plan_image

POSE = REPO / "models" / "movenet-lightning" / "movenet-lightning.onnx"


def record(camera: str, image_path: str) -> dict[str, Any]:
    read = cv2.imread(image_path)
    assert read is not None, image_path
    image = np.asarray(read, np.uint8)
    detector = Detector.from_path(REPO / DEFAULT_MODEL_PATH)
    profile = profile_of(camera)
    # The boxes before any filter: conf 0.2 keeps the faint ones the cases then drop.
    job = prepare_frame(image, plan_image(image, profile, detector, EstimateOptions(conf=0.2)),
                        detector)
    det = detector.finish(job.prepared, infer_frame(job, detector)).detections
    assert det.top_class_id is not None and det.top_score is not None
    frame: dict[str, Any] = {
        "camera": camera, "image": os.path.relpath(image_path, REPO),
        "size": [image.shape[1], image.shape[0]],
        "class_names": list(det.class_names),
        "detections": {
            "xyxy": det.xyxy.tolist(), "confidence": det.confidence.tolist(),
            "class_id": det.class_id.tolist(), "top_class_id": det.top_class_id.tolist(),
            "top_score": det.top_score.tolist(),
        },
    }
    result = _measured(frame)
    rows = people_to_pose(result)
    pose = PoseEstimator.from_path(POSE)
    frame["pose_rows"] = rows.tolist()
    frame["keypoints"] = pose.keypoints(image, result.detections.xyxy[rows]).tolist()
    frame["bodies"] = bodies(frame)
    return frame


def main() -> None:
    frames = [record("demo", str(REPO / "examples" / "frame.jpg")),
              record("kitti", str(KITTI / "object" / "image_2" / "000000.png"))]
    FIXTURE.write_text(json.dumps(frames) + "\n", encoding="utf-8")
    for f in frames:
        print(f["camera"], len(f["detections"]["class_id"]), "boxes,", len(f["pose_rows"]),
              "posed")


if __name__ == "__main__":
    main()
