# Camera profiles that seed an empty Redis on the first start (Redis is the store after it:
# change profiles with PUT /cameras/{id}, back them up with `mohe profiles export DIR`).
apiVersion: v1
kind: ConfigMap
metadata:
  name: mohe-profiles
  labels:
    app.kubernetes.io/name: mohe
data:
  demo.json: |
    {
      "description": "A rendered demo camera: 1280x720, f 1000 px, 1.5 m above flat ground, pitched 4 degrees down. People only.",
      "image_size": [1280, 720],
      "intrinsics": {"fx": 1000.0, "fy": 1000.0, "cx": 640.0, "cy": 360.0},
      "distortion": {"model": "none", "coefficients": []},
      "ground": {
        "mount": {"height_m": 1.5, "pitch_deg": 4.0, "roll_deg": 0.0}
      },
      "classes": ["person"],
      "confidence": 0.25,
      "sigma_px": 1.0
    }
