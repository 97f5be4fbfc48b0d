"""Load and abuse: each attack against a live server, while a normal client works.

    python -m bench.abuse             # 15 s per attack, 5 s recovery each (~5 min)
    python -m bench.abuse --quick     # 5 s per attack
    python -m bench.abuse --only wide_frame keyless_ws
    python -m bench.abuse --attacker-nice 0   # attackers at the measuring client's priority

The server is `mohe serve` in its own process with its default limits and an API key (so
the keyless attack means something). Three processes more, so that no client's own CPU is
counted as the server's latency through a shared interpreter lock:

* the measuring process: a prober GETs /healthz every 50 ms and a normal client
  (127.0.0.1, with the key) posts a 640x360 frame of the bench camera to /estimate in a loop;
* the attacker process, at ``nice`` 10 by default (``--attacker-nice``): attackers connect
  from other loopback addresses (127.0.x.y), each address a thread; the per-address limits
  are what stop one client, the overall ones what stop many. On a real network an
  attacker's CPU is its own machine's; here it shares the server's cores, and the lower
  priority keeps its own client-side work (building and parsing its requests) from being
  counted as the server's slowness. The attacks themselves are unchanged;
* this one, which starts the others, samples the server's RSS and serves the loopback MJPEG
  cameras the source attacks pull.

For each attack: /healthz p50/p99 and the normal client's /estimate p50 during the attack,
its /estimate p50 from the end of the attack (and its clean-up) + 5 s (``after``), the
attack's outcomes (statuses / close codes), and the server's RSS at the start, the peak
(attack and recovery) and the end of the recovery. Bars (exit status 1 when one is
missed): the server is alive; ``during``: the normal client's /estimate p50 and /healthz
p50 during the attack at most 2x their idle p50 (the ``x idle`` columns); ``after`` p50 at
most 2x the idle p50; RSS growth under 500 MB and back within 100 MB; no frame answered 200
with heights that differ from the untagged frame's (EXIF attack); no 5xx for the camera
management attacks (bad_detector, large_roi, session_churn, put_delete_race).

Pulled sources (``looping_sources``, ``oversize_source``, ``native_source``): cameras PUT
with a ``source`` pulling a loopback MJPEG camera, DELETEd at the attack's end (the RSS
"after" is after the DELETEs): 24 cameras at 2 fps each (MOHE_MAX_SOURCES, 16 by default,
leaves 8 in ``error``), 4 cameras of 16000x9000 frames (over MOHE_MAX_PIXELS), 4 of
7680x4320 frames in native mode (over MOHE_MAX_WORK_MPX). The outcomes are the PUT
statuses and each source's state at the window's end.

Only loopback traffic; every loop ends with its attack window.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import resource
import socket
import struct
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import cv2
import httpx
import numpy as np

from bench._common import REPO, Server, percentiles_ms, print_table, serve, write_json
from bench._frames import bench_profile, encode_jpeg, render_frame

sys.path.insert(0, str(REPO / "tests"))
from mjpeg import MjpegServer  # the tests' loopback MJPEG camera

KEY = "bench-abuse-key-0123456789"
AUTH = {"X-API-Key": KEY}
FRAME_PX = (640, 360)


# --- payloads ------------------------------------------------------------------------------------

def _exif_app1(orientation: int) -> bytes:
    entry = struct.pack("<HHIH2x", 0x0112, 3, 1, orientation)
    tiff = b"II*\x00" + struct.pack("<IH", 8, 1) + entry + b"\x00" * 4
    payload = b"Exif\x00\x00" + tiff
    return b"\xff\xe1" + struct.pack(">H", 2 + len(payload)) + payload


def with_orientation(jpeg: bytes, orientation: int) -> bytes:
    """The JPEG with an EXIF orientation tag (APP1) after its SOI."""
    return jpeg[:2] + _exif_app1(orientation) + jpeg[2:]


def blank_png(width: int, height: int) -> bytes:
    """A real, decodable black PNG: tiny on the wire, ``width`` x ``height`` once decoded."""
    ok, buf = cv2.imencode(".png", np.zeros((height, width, 3), np.uint8))
    assert ok
    return bytes(buf)


def ws_handshake(path: str, key: bool) -> bytes:
    head = (f"GET {path} HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n")
    if key:
        head += f"X-API-Key: {KEY}\r\n"
    return (head + "\r\n").encode()


def ws_frame_header(length: int, opcode: int = 0x2) -> bytes:
    """A client frame header (FIN, masked with a zero key) for a ``length``-byte payload."""
    return bytes([0x80 | opcode, 0x80 | 127]) + struct.pack(">Q", length) + b"\x00" * 4


def ws_message(payload: bytes, opcode: int = 0x2) -> bytes:
    return ws_frame_header(len(payload), opcode) + payload  # zero mask: payload as is


# --- attacks -------------------------------------------------------------------------------------

@dataclass
class Context:
    """What the attackers share: the server, the payloads, the outcome tally."""

    url: str
    host: str
    port: int
    frames: dict[str, bytes]
    #: MJPEG camera URLs the source attacks pull: ``normal``, ``huge``, ``native``.
    cameras: dict[str, str] = field(default_factory=dict)
    outcomes: Counter[str] = field(default_factory=Counter)
    lock: threading.Lock = field(default_factory=threading.Lock)
    heights_changed: int = 0

    def count(self, outcome: str, n: int = 1) -> None:
        with self.lock:
            self.outcomes[outcome] += n

    def connect(self, source: str, timeout_s: float = 10.0) -> socket.socket:
        return socket.create_connection((self.host, self.port), timeout=timeout_s,
                                        source_address=(source, 0))


def _status(sock: socket.socket) -> str:
    """The status code of the first response line read from ``sock`` (or what happened)."""
    try:
        data = sock.recv(4096)
    except (TimeoutError, OSError) as exc:
        return type(exc).__name__
    if not data:
        return "closed"
    parts = data.split(b" ", 2)
    return parts[1].decode() if len(parts) > 1 and data.startswith(b"HTTP/") else "non-http"


def _post_loop(ctx: Context, stop: threading.Event, source: str, path: str, body: bytes,
               content_type: str) -> None:
    transport = httpx.HTTPTransport(local_address=source)
    with httpx.Client(base_url=ctx.url, headers=AUTH, timeout=60, transport=transport) as http:
        while not stop.is_set():
            try:
                ctx.count(str(http.post(path, content=body,
                                        headers={"Content-Type": content_type}).status_code))
            except httpx.HTTPError as exc:
                ctx.count(type(exc).__name__)


def wide_frame(ctx: Context, stop: threading.Event, source: str) -> None:
    """240000x40 and 20000x40 PNGs (9.6 MP, 30 KB): tiles once grew without bound."""
    _post_loop(ctx, stop, source, "/estimate", ctx.frames["wide"], "image/png")


def native_huge(ctx: Context, stop: threading.Event, source: str) -> None:
    """A 9424x5301 frame in native mode: 21 s and 5.5 GB before the work budget."""
    _post_loop(ctx, stop, source, "/estimate?input_mode=native", ctx.frames["huge"], "image/png")


def conf_zero(ctx: Context, stop: threading.Event, source: str) -> None:
    """conf=0 with the annotated JPEG: every anchor a candidate, a 50 KB result header."""
    _post_loop(ctx, stop, source, "/estimate?conf=0&annotate=1", ctx.frames["valid"],
               "image/jpeg")


def exif_rotated(ctx: Context, stop: threading.Event, source: str) -> None:
    """Orientation 2..8 on the valid frame: refused, never measured turned."""
    transport = httpx.HTTPTransport(local_address=source)
    with httpx.Client(base_url=ctx.url, headers=AUTH, timeout=60, transport=transport) as http:
        plain = http.post("/estimate", content=ctx.frames["valid"],
                          headers={"Content-Type": "image/jpeg"}).json()
        heights = [o["height_m"] for o in plain["objects"]]
        k = 0
        while not stop.is_set():
            k = k % 7 + 2
            r = http.post("/estimate", content=with_orientation(ctx.frames["valid"], k),
                          headers={"Content-Type": "image/jpeg"})
            ctx.count(str(r.status_code))
            if r.status_code == 200 and [o["height_m"] for o in r.json()["objects"]] != heights:
                with ctx.lock:
                    ctx.heights_changed += 1


def keyless_ws(ctx: Context, stop: threading.Event, source: str) -> None:
    """WebSockets without the key, each pushing a 19 MB frame right after its handshake."""
    frame = ws_message(b"\x00" * (19 << 20))
    while not stop.is_set():
        try:
            with ctx.connect(source) as sock:
                sock.sendall(ws_handshake("/stream", key=False))
                # Refused and closed while we were still sending: the point.
                with contextlib.suppress(OSError):
                    sock.sendall(frame)
                ctx.count(_status(sock))
        except OSError as exc:
            ctx.count(type(exc).__name__)


def ws_decode_and_leave(ctx: Context, stop: threading.Event, source: str) -> None:
    """A 50 MP frame on a stream, then gone before its decode ends."""
    frame = ws_message(ctx.frames["huge"])
    while not stop.is_set():
        try:
            with ctx.connect(source) as sock:
                sock.sendall(ws_handshake("/stream", key=True))
                ctx.count(_status(sock))
                sock.sendall(frame)
                time.sleep(0.05)
        except OSError as exc:
            ctx.count(type(exc).__name__)


def ws_text_flood(ctx: Context, stop: threading.Event, source: str) -> None:
    """19 MB JSON text messages of options: once parsed on the event loop (8 s /healthz)."""
    text = ws_message(json.dumps({"classes": ["person"] * 2_000_000}).encode()[: 19 << 20],
                      opcode=0x1)
    while not stop.is_set():
        try:
            with ctx.connect(source) as sock:
                sock.sendall(ws_handshake("/stream", key=True))
                ctx.count(_status(sock))
                sock.sendall(text)
                ctx.count("close" if sock.recv(64) else "eof")
        except OSError as exc:
            ctx.count(type(exc).__name__)


def stalled_streams(ctx: Context, stop: threading.Event, source: str) -> None:
    """Streams that start a 19 MB frame, send 1 MB of it and stall (held until the end)."""
    held: list[socket.socket] = []
    try:
        for _ in range(40):  # 40 per address, 8 addresses: the red team's 300+
            if stop.is_set():
                break
            try:
                sock = ctx.connect(source)
                sock.sendall(ws_handshake("/stream", key=True))
                status = _status(sock)
                ctx.count(status)
                if status == "101":
                    sock.sendall(ws_frame_header(19 << 20) + b"\x00" * (1 << 20))
                    held.append(sock)
                else:
                    sock.close()
            except OSError as exc:
                ctx.count(type(exc).__name__)
        stop.wait()
    finally:
        for sock in held:
            sock.close()


def half_open(ctx: Context, stop: threading.Event, source: str) -> None:
    """Requests whose headers never end, 300 at a time per address."""
    pool: list[socket.socket] = []
    try:
        while not stop.is_set():
            try:
                sock = ctx.connect(source, timeout_s=2)
                sock.sendall(b"POST /estimate HTTP/1.1\r\nHost: x\r\n")
                pool.append(sock)
                ctx.count("opened")
            except OSError as exc:
                ctx.count(type(exc).__name__)
            if len(pool) >= 300:
                pool.pop(0).close()
            time.sleep(0.005)
    finally:
        for sock in pool:
            sock.close()


def slow_body(ctx: Context, stop: threading.Event, source: str) -> None:
    """Uploads that declare 5 MB and send a byte a second, 50 at a time."""
    pool = []
    for _ in range(50):
        try:
            sock = ctx.connect(source)
            sock.sendall(b"POST /estimate HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\n"
                         b"X-API-Key: " + KEY.encode() + b"\r\nContent-Length: 5000000\r\n\r\n")
            pool.append(sock)
        except OSError as exc:
            ctx.count(type(exc).__name__)
    try:
        while not stop.wait(1.0):
            for sock in list(pool):
                try:
                    sock.sendall(b"\xff")
                except OSError:
                    pool.remove(sock)
                    ctx.count("closed by server")
    finally:
        for sock in pool:
            sock.close()


def huge_header(ctx: Context, stop: threading.Event, source: str) -> None:
    """A 64 MB header block (and 64 KB URLs): refused past MOHE_MAX_HEADER_KB."""
    chunk = b"X-Pad: " + b"a" * (1 << 20) + b"\r\n"
    while not stop.is_set():
        try:
            with ctx.connect(source) as sock:
                sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
                with contextlib.suppress(OSError):  # refused past the limit
                    for _ in range(64):
                        sock.sendall(chunk)
                ctx.count(_status(sock))
            with ctx.connect(source) as sock:
                sock.sendall(b"GET /" + b"a" * 65_536 + b" HTTP/1.1\r\nHost: x\r\n\r\n")
                ctx.count(_status(sock))
        except OSError as exc:
            ctx.count(type(exc).__name__)


def _patient(http: httpx.Client, method: str, url: str, give_up_s: float = 60.0,
             **kwargs: Any) -> httpx.Response:
    """The request again after each 429's Retry-After, as a management script should (the
    source attacks PUT and DELETE their cameras through MOHE_MANAGE_RATE too)."""
    deadline = time.monotonic() + give_up_s
    while (response := http.request(method, url, **kwargs)).status_code == 429 \
            and time.monotonic() < deadline:
        time.sleep(float(response.headers.get("retry-after", "1")))
    return response


def _pull(ctx: Context, stop: threading.Event, source: str, camera: str, count: int,
          fps: float, input_mode: str | None = None) -> None:
    """PUT ``count`` cameras pulling ``ctx.cameras[camera]`` at ``fps``; DELETE them at the
    window's end, after tallying their sources' states."""
    transport = httpx.HTTPTransport(local_address=source)
    profile = bench_profile().model_dump(mode="json", exclude_none=True)
    ids = [f"pull-{camera}-{k}" for k in range(count)]
    with httpx.Client(base_url=ctx.url, headers=AUTH, timeout=60, transport=transport) as http:
        try:
            for k, camera_id in enumerate(ids):
                body = dict(profile, id=camera_id,
                            source={"url": f"{ctx.cameras[camera]}?k={k}", "fps": fps})
                if input_mode is not None:
                    body["detector"] = {"input_mode": input_mode}
                put = _patient(http, "PUT", f"/cameras/{camera_id}", json=body)
                ctx.count(f"PUT {put.status_code}")
            stop.wait()
            for camera_id in ids:
                status = http.get(f"/cameras/{camera_id}").json().get("source") or {}
                ctx.count(f"source {status.get('state')}")
        finally:
            for camera_id in reversed(ids):  # the waiting ones first: none starts
                with contextlib.suppress(httpx.HTTPError):
                    _patient(http, "DELETE", f"/cameras/{camera_id}")


def looping_sources(ctx: Context, stop: threading.Event, source: str) -> None:
    """24 cameras pulling a 1280x720 MJPEG camera at 2 fps each: /estimate once took 34 s."""
    _pull(ctx, stop, source, "normal", 24, 2.0)


def oversize_source(ctx: Context, stop: threading.Event, source: str) -> None:
    """4 cameras of 16000x9000 MJPEG frames, which /estimate refuses with 413."""
    _pull(ctx, stop, source, "huge", 4, 1.0)


def native_source(ctx: Context, stop: threading.Event, source: str) -> None:
    """4 cameras of 7680x4320 frames in native mode: one detector run once took 85 s."""
    _pull(ctx, stop, source, "native", 4, 1.0, input_mode="native")


# --- camera management: each PUT/DELETE/reload goes through one change at a time ---------------

def _camera_body(**update: Any) -> dict[str, Any]:
    data = bench_profile().model_dump(mode="json", exclude_none=True)
    data.pop("id", None)
    data.pop("source", None)
    return {**data, **update}


def _manage_loop(ctx: Context, stop: threading.Event, source: str,
                 step: Callable[[httpx.Client, int], list[httpx.Response]]) -> None:
    transport = httpx.HTTPTransport(local_address=source)
    with httpx.Client(base_url=ctx.url, headers=AUTH, timeout=120, transport=transport) as http:
        i = 0
        while not stop.is_set():
            try:
                for r in step(http, i):
                    ctx.count(str(r.status_code))
            except httpx.HTTPError as exc:
                ctx.count(type(exc).__name__)
            i += 1


def bad_detector(ctx: Context, stop: threading.Event, source: str) -> None:
    """Profiles naming a file that is no model, or a gigantic input size: 422 before any
    file is written; the camera's DELETE then answers 404 (nothing was left behind)."""
    camera = f"bad-{source.replace('.', '-')}"
    bodies = [_camera_body(detector={"model": "/etc/passwd"}),
              _camera_body(detector={"input_mode": "fixed", "input_size": 1_000_000_000}),
              _camera_body(detector={"input_mode": "fixed", "input_size": 8000})]
    _manage_loop(ctx, stop, source, lambda http, i: [
        http.put(f"/cameras/{camera}", json=bodies[i % len(bodies)]),
        http.delete(f"/cameras/{camera}")])


def large_roi(ctx: Context, stop: threading.Event, source: str) -> None:
    """A 6000-vertex ROI (its self-intersection check is quadratic): 422 at once."""
    n = 6000
    ring = [[640 + 200 * np.cos(2 * np.pi * i / n), 500 + 200 * np.sin(2 * np.pi * i / n)]
            for i in range(n)]
    body = _camera_body(roi=ring)
    camera = f"roi-{source.replace('.', '-')}"
    _manage_loop(ctx, stop, source, lambda http, i: [http.put(f"/cameras/{camera}", json=body)])


def session_churn(ctx: Context, stop: threading.Event, source: str) -> None:
    """A camera PUT with a new fixed input size each time, then deleted: each size is a new
    detector session (409 over MOHE_MAX_SESSIONS); a deleted camera's session is freed."""
    camera = f"size-{source.replace('.', '-')}"

    def step(http: httpx.Client, i: int) -> list[httpx.Response]:
        size = 320 + 32 * (i % 20)
        fixed = {"input_mode": "fixed", "input_size": size}
        return [http.put(f"/cameras/{camera}", json=_camera_body(detector=fixed)),
                http.delete(f"/cameras/{camera}")]

    _manage_loop(ctx, stop, source, step)


def put_delete_race(ctx: Context, stop: threading.Event, source: str) -> None:
    """PUT, DELETE and reload of one camera id from several clients at once: never a 500."""
    body = _camera_body(description="r" * 2000)
    _manage_loop(ctx, stop, source, lambda http, i: [
        http.put("/cameras/race", json=body) if i % 3 == 0 else
        http.delete("/cameras/race") if i % 3 == 1 else http.post("/cameras/reload")])


@dataclass(frozen=True)
class Attack:
    name: str
    run: Callable[[Context, threading.Event, str], None]
    addresses: int  # attacking threads, one loopback address each


ATTACKS = [
    Attack("wide_frame", wide_frame, 2),
    Attack("native_huge", native_huge, 2),
    Attack("conf_zero", conf_zero, 2),
    Attack("exif_rotated", exif_rotated, 2),
    Attack("keyless_ws", keyless_ws, 4),
    Attack("ws_decode_and_leave", ws_decode_and_leave, 3),
    Attack("ws_text_flood", ws_text_flood, 2),
    Attack("stalled_streams", stalled_streams, 8),
    Attack("half_open", half_open, 4),
    Attack("slow_body", slow_body, 2),
    Attack("huge_header", huge_header, 2),
    Attack("looping_sources", looping_sources, 1),
    Attack("oversize_source", oversize_source, 1),
    Attack("native_source", native_source, 1),
    Attack("bad_detector", bad_detector, 2),
    Attack("large_roi", large_roi, 2),
    Attack("session_churn", session_churn, 2),
    Attack("put_delete_race", put_delete_race, 3),
]


MANAGEMENT = ("bad_detector", "large_roi", "session_churn", "put_delete_race")


# --- the measuring process: the normal client and the prober ----------------------------------

@dataclass
class Timeline:
    """(time, latency s or None when it failed) of every probe and every normal request.
    Times are ``time.monotonic()``, one clock for every process of the machine."""

    health: list[tuple[float, float | None]] = field(default_factory=list)
    estimate: list[tuple[float, float | None]] = field(default_factory=list)

    def window(self, series: str, start: float, end: float) -> list[float]:
        points = self.health if series == "health" else self.estimate
        return [v for t, v in points if start <= t < end and v is not None]

    def failures(self, series: str, start: float, end: float) -> int:
        points = self.health if series == "health" else self.estimate
        return sum(1 for t, v in points if start <= t < end and v is None)


def watch(
    url: str, frame: bytes, timeline: Timeline, stop: threading.Event
) -> list[threading.Thread]:
    """Start the prober and the normal client (both from 127.0.0.1) as threads."""

    def prober() -> None:
        with httpx.Client(base_url=url, timeout=30) as http:
            while not stop.wait(0.05):
                start = time.perf_counter()
                try:
                    ok = http.get("/healthz").status_code == 200
                except httpx.HTTPError:
                    ok = False
                timeline.health.append((time.monotonic(), time.perf_counter() - start if ok
                                        else None))

    def client() -> None:
        with httpx.Client(base_url=url, headers=AUTH, timeout=60) as http:
            while not stop.is_set():
                start = time.perf_counter()
                try:
                    ok = http.post("/estimate", content=frame,
                                   headers={"Content-Type": "image/jpeg"}).status_code == 200
                except httpx.HTTPError:
                    ok = False
                timeline.estimate.append((time.monotonic(), time.perf_counter() - start if ok
                                          else None))

    threads = [threading.Thread(target=prober, daemon=True),
               threading.Thread(target=client, daemon=True)]
    for t in threads:
        t.start()
    return threads


def measuring_process(conn: Connection, url: str, frame: bytes) -> None:
    """The measuring process: prober and normal client until told ``stop``; each ``get``
    is answered with the timeline so far."""
    timeline = Timeline()
    stop = threading.Event()
    threads = watch(url, frame, timeline, stop)
    while (command := conn.recv()) != "stop":
        assert command == "get"
        conn.send((list(timeline.health), list(timeline.estimate)))
    stop.set()
    for t in threads:
        t.join(timeout=60)
    conn.send((list(timeline.health), list(timeline.estimate)))


# --- the attacker process ------------------------------------------------------------------------

@dataclass(frozen=True)
class Order:
    """One attack for the attacker process to run."""

    attack: str
    url: str
    frames: dict[str, bytes]
    cameras: dict[str, str]
    seconds: float
    first_address: int  # the attack's addresses are 127.0.<first_address>.1, .2, …


def attacker_process(conn: Connection, nice: int) -> None:
    """The attacker process (at ``nice``): runs each `Order` it receives and answers with
    (outcomes, heights changed, start, end of the window, end of the clean-up)."""
    if nice:
        os.nice(nice)
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))  # the attackers hold sockets
    attacks = {a.name: a for a in ATTACKS}
    while (order := conn.recv()) is not None:
        attack = attacks[order.attack]
        port = int(order.url.rsplit(":", 1)[1])
        ctx = Context(order.url, "127.0.0.1", port, order.frames, order.cameras)
        stop = threading.Event()
        threads = [threading.Thread(target=attack.run, daemon=True,
                                    args=(ctx, stop, f"127.0.{order.first_address}.{k + 1}"))
                   for k in range(attack.addresses)]
        start = time.monotonic()
        for t in threads:
            t.start()
        time.sleep(order.seconds)
        stop.set()
        end = time.monotonic()
        for t in threads:
            t.join(timeout=30)
        conn.send((dict(ctx.outcomes), ctx.heights_changed, start, end, time.monotonic()))


# --- the run -------------------------------------------------------------------------------------

@dataclass
class Helpers:
    """The two helper processes' ends of their pipes."""

    measuring: Connection
    attacker: Connection

    def timeline(self) -> Timeline:
        self.measuring.send("get")
        health, estimate = self.measuring.recv()
        return Timeline(health, estimate)


def _ratio(value: float, idle: float) -> float:
    return value / idle if idle > 0 else float("nan")


def run_attack(server: Server, helpers: Helpers, order: Order, recovery_s: float,
               idle: dict[str, float]) -> dict[str, Any]:
    """One attack window, then the recovery; its row of the table."""
    rss_before = server.rss.now_mib()
    server.rss.reset_peak()
    helpers.attacker.send(order)
    outcomes, heights_changed, start, end, cleaned = helpers.attacker.recv()
    # Recovery counts from the attack's end or, when it cleans up (DELETEs), from then.
    after = max(end, cleaned) + 5.0
    time.sleep(max(0.0, after + recovery_s - time.monotonic()))
    alive = server.process.is_running() and server.process.status() != "zombie"
    rss_after = server.rss.now_mib() if alive else float("nan")
    timeline = helpers.timeline()
    during_h = percentiles_ms(timeline.window("health", start, end), (50, 99))
    during_e = percentiles_ms(timeline.window("estimate", start, end), (50,))
    after_e = percentiles_ms(timeline.window("estimate", after, after + recovery_s), (50,))
    estimate_x = _ratio(during_e["p50"], idle["estimate_p50"])
    healthz_x = _ratio(during_h["p50"], idle["healthz_p50"])
    counted = Counter(outcomes)
    return {
        "attack": order.attack, "alive": alive,
        "healthz_p50_ms": during_h["p50"], "healthz_p99_ms": during_h["p99"],
        "healthz_failed": timeline.failures("health", start, end),
        "estimate_p50_ms": during_e["p50"], "estimate_after_p50_ms": after_e["p50"],
        "estimate_failed": timeline.failures("estimate", start, end),
        "estimate_x_idle": estimate_x, "healthz_x_idle": healthz_x,
        "rss_before_mib": rss_before, "rss_peak_mib": server.rss.peak_mib,
        "rss_after_mib": rss_after,
        "outcomes": dict(counted.most_common(4)),
        "server_errors": sum(n for k, n in counted.items() if k.startswith("5")),
        "heights_changed": heights_changed,
        "during_ok": bool(estimate_x <= 2.0 and healthz_x <= 2.0),
        "recovered": bool(after_e["p50"] <= 2 * idle["estimate_p50"]),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.abuse",
                                     description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--quick", action="store_true", help="5 s per attack")
    parser.add_argument("--seconds", type=float, default=None, help="per attack (15)")
    parser.add_argument("--recovery", type=float, default=5.0,
                        help="window after attack end + 5 s in which recovery is measured")
    parser.add_argument("--only", nargs="+", choices=[a.name for a in ATTACKS], metavar="NAME")
    parser.add_argument("--attacker-nice", type=int, default=10, metavar="N",
                        help="nice value of the attacker process (10; 0: the same priority "
                        "as the measuring client and the server)")
    args = parser.parse_args(argv)
    seconds = args.seconds or (5.0 if args.quick else 15.0)
    attacks = [a for a in ATTACKS if args.only is None or a.name in args.only]

    profile = bench_profile()
    valid = encode_jpeg(np.ascontiguousarray(
        cv2.resize(render_frame(profile), FRAME_PX, interpolation=cv2.INTER_AREA)))
    frames = {"valid": valid, "wide": blank_png(240_000, 40), "huge": blank_png(9424, 5301)}

    source_frames = {"normal": encode_jpeg(render_frame(profile)),
                     "huge": encode_jpeg(np.zeros((9000, 16000, 3), np.uint8)),
                     "native": encode_jpeg(np.zeros((4320, 7680, 3), np.uint8))}
    with contextlib.ExitStack() as stack:
        cameras = {name: stack.enter_context(MjpegServer([jpeg], fps=2.0)).url
                   for name, jpeg in source_frames.items()}
        rows = _run(profile, frames, cameras, attacks, seconds, args.recovery,
                    args.attacker_nice)
    return _report(rows, seconds, args.attacker_nice)


_IDLE: dict[str, Any] = {}


def _run(profile: Any, frames: dict[str, bytes], cameras: dict[str, str],
         attacks: list[Attack], seconds: float, recovery_s: float,
         attacker_nice: int) -> list[dict[str, Any]]:
    """Start the server and the two helper processes, run each attack; the table's rows."""
    from bench import abuse  # by its package name: the helpers' entry points pickle by it

    spawn = multiprocessing.get_context("spawn")
    rows: list[dict[str, Any]] = []
    with serve(profile, threads=None, workers=None, extra_env={"MOHE_API_KEY": KEY}) as server:
        url = server.url
        measuring, measuring_end = spawn.Pipe()
        attacker, attacker_end = spawn.Pipe()
        processes = [
            spawn.Process(target=abuse.measuring_process, args=(measuring_end, url,
                                                                frames["valid"])),
            spawn.Process(target=abuse.attacker_process, args=(attacker_end, attacker_nice)),
        ]
        for process in processes:
            process.start()
        helpers = Helpers(measuring, attacker)
        try:
            time.sleep(seconds)  # idle baseline
            now = time.monotonic()
            timeline = helpers.timeline()
            idle_h = percentiles_ms(timeline.window("health", now - seconds, now), (50, 99))
            idle = {"healthz_p50": idle_h["p50"], "estimate_p50": percentiles_ms(
                timeline.window("estimate", now - seconds, now), (50,))["p50"]}
            idle_rss = server.rss.now_mib()
            for attack in attacks:
                print(f"  {attack.name} ...", flush=True)
                order = Order(attack.name, url, frames, cameras, seconds,
                              ATTACKS.index(attack) + 1)
                rows.append(run_attack(server, helpers, order, recovery_s, idle))
                if not rows[-1]["alive"]:
                    break
        finally:
            attacker.send(None)
            measuring.send("stop")
            with contextlib.suppress(EOFError):
                measuring.recv()
            for process in processes:
                process.join(timeout=60)
                if process.is_alive():
                    process.kill()
    _IDLE.update(healthz=idle_h, estimate_p50=idle["estimate_p50"], rss=idle_rss)
    return rows


def _report(rows: list[dict[str, Any]], seconds: float, attacker_nice: int) -> int:
    """Print the tables, write the JSON; 1 when a bar is missed."""
    idle_h, idle_p50, idle_rss = _IDLE["healthz"], _IDLE["estimate_p50"], _IDLE["rss"]
    print_table(
        f"Idle: /healthz p50 {idle_h['p50']:.1f} ms, p99 {idle_h['p99']:.1f} ms; /estimate "
        f"p50 {idle_p50:.1f} ms; RSS {idle_rss:.0f} MiB ({seconds:g} s per attack; attackers "
        f"at nice {attacker_nice}, measuring client at the server's priority; during bar: "
        "both p50 at most 2x idle)",
        ["attack", "healthz p50", "p99", "x idle", "estimate p50", "x idle", "after +5 s",
         "RSS before", "peak", "after", "ok"],
        [[r["attack"], r["healthz_p50_ms"], r["healthz_p99_ms"], r["healthz_x_idle"],
          r["estimate_p50_ms"], r["estimate_x_idle"], r["estimate_after_p50_ms"],
          r["rss_before_mib"], r["rss_peak_mib"], r["rss_after_mib"], _verdict(r)]
         for r in rows],
    )
    print_table("What the attackers got (most common outcomes)", ["attack", "outcomes"],
                [[r["attack"], ", ".join(f"{k}×{v}" for k, v in r["outcomes"].items())]
                 for r in rows])
    write_json("abuse", {"seconds_per_attack": seconds, "attacker_nice": attacker_nice,
                         "idle_healthz_ms": idle_h, "idle_estimate_p50_ms": idle_p50,
                         "idle_rss_mib": idle_rss, "attacks": rows})
    failed = [r["attack"] for r in rows if _verdict(r) != "yes"]
    if failed:
        print(f"bars missed: {', '.join(failed)}")
    return 1 if failed else 0


def _verdict(row: dict[str, Any]) -> str:
    """'yes' when every bar holds for this attack, else what failed."""
    problems = []
    if not row["alive"]:
        problems.append("died")
    if not row["during_ok"]:
        problems.append("slow during")
    if not row["recovered"]:
        problems.append("slow after")
    if row["rss_peak_mib"] - row["rss_before_mib"] > 500:
        problems.append("RSS +500")
    if row["rss_after_mib"] - row["rss_before_mib"] > 100:
        problems.append("RSS kept")
    if row["heights_changed"]:
        problems.append("heights changed")
    if row["attack"] in MANAGEMENT and row["server_errors"]:
        problems.append("5xx")
    return ", ".join(problems) or "yes"


if __name__ == "__main__":
    raise SystemExit(main())
