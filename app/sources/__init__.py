"""Cameras the service pulls frames from: RTSP, HTTP(S) MJPEG or video, video files.

`url` (kinds and masking, no dependencies), `capture` (decoders), `worker` (one reader
thread per source), `manager` (the sources of the service's cameras).
"""
