"""An httpx client for mohe, sync and async, with a WebSocket stream helper.

    with MoheClient("http://127.0.0.1:8000") as client:
        result = client.estimate("frame.jpg", camera="mohe-paper-00")
        for obj in result["objects"]:
            print(obj["label"], obj["height_m"])
"""

from __future__ import annotations

import json
import time
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager, contextmanager
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

import httpx
from websockets.asyncio.client import ClientConnection as AsyncConnection
from websockets.asyncio.client import connect as async_connect
from websockets.sync.client import ClientConnection, connect

ImageInput = bytes | str | Path

_SUFFIX_TYPES = {
    ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png",
    ".webp": "image/webp", ".bmp": "image/bmp",
}


class MoheAPIError(Exception):
    """A non-2xx answer: ``status``, ``code`` and ``detail`` from the JSON error body."""

    def __init__(self, status: int, code: str, detail: str) -> None:
        super().__init__(f"{status} {code}: {detail}")
        self.status = status
        self.code = code
        self.detail = detail


def _image(image: ImageInput) -> tuple[bytes, str]:
    if isinstance(image, bytes):
        return image, "application/octet-stream"
    path = Path(image)
    return path.read_bytes(), _SUFFIX_TYPES.get(path.suffix.lower(), "application/octet-stream")


def _params(camera: str | None, options: dict[str, Any]) -> dict[str, Any]:
    params = {k: v for k, v in options.items() if v is not None}
    if "classes" in params and not isinstance(params["classes"], str):
        params["classes"] = ",".join(params["classes"])
    if camera is not None:
        params["camera"] = camera
    return params


def _check(response: httpx.Response) -> httpx.Response:
    if response.is_success:
        return response
    try:
        body = response.json()
        code, detail = str(body.get("error")), str(body.get("detail"))
    except (ValueError, AttributeError):
        code, detail = "http_error", response.text[:200]
    raise MoheAPIError(response.status_code, code, detail)


def _headers(api_key: str | None) -> dict[str, str]:
    return {"X-API-Key": api_key} if api_key else {}


def _ws_url(base_url: str, camera: str | None) -> str:
    url = base_url.rstrip("/").replace("https://", "wss://", 1).replace("http://", "ws://", 1)
    query = urlencode({"camera": camera}) if camera else ""
    return f"{url}/stream" + (f"?{query}" if query else "")


class StreamSession:
    """A /stream connection: ``send(frame)`` binary frames, ``recv()`` JSON results."""

    def __init__(self, connection: ClientConnection) -> None:
        self._ws = connection

    def send(self, frame: bytes, *, seq: int | None = None) -> None:
        if seq is not None:
            self._ws.send(json.dumps({"seq": seq}))
        self._ws.send(frame)

    def recv(self, timeout: float | None = None) -> dict[str, Any]:
        message = self._ws.recv(timeout=timeout)
        result: dict[str, Any] = json.loads(message)
        return result

    def ack(self, seq: int) -> None:
        """Acknowledge a result (streams opened with ``wait_for_ack=True``)."""
        self._ws.send(json.dumps({"ack": seq}))


class MoheClient:
    """Synchronous client. Every method raises MoheAPIError on a non-2xx answer."""

    def __init__(self, base_url: str, *, api_key: str | None = None, timeout: float = 30.0,
                 transport: httpx.BaseTransport | None = None) -> None:
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self._http = httpx.Client(
            base_url=self.base_url, headers=_headers(api_key), timeout=timeout, transport=transport
        )

    def __enter__(self) -> MoheClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def estimate(self, image: ImageInput, *, camera: str | None = None,
                 **options: Any) -> dict[str, Any]:
        """POST /estimate; options: conf, classes, method, input_mode. The JSON result."""
        data, content_type = _image(image)
        response = self._http.post(
            "/estimate", content=data, params=_params(camera, options),
            headers={"Content-Type": content_type},
        )
        result: dict[str, Any] = _check(response).json()
        return result

    def estimate_annotated(self, image: ImageInput, *, camera: str | None = None,
                           **options: Any) -> tuple[bytes, dict[str, Any]]:
        """POST /estimate?annotate=1: the annotated JPEG and the JSON from X-Mohe-Result."""
        data, content_type = _image(image)
        response = _check(self._http.post(
            "/estimate", content=data, params={**_params(camera, options), "annotate": 1},
            headers={"Content-Type": content_type},
        ))
        return response.content, json.loads(response.headers["X-Mohe-Result"])

    def cameras(self) -> dict[str, Any]:
        result: dict[str, Any] = _check(self._http.get("/cameras")).json()
        return result

    def camera(self, camera_id: str) -> dict[str, Any]:
        result: dict[str, Any] = _check(self._http.get(f"/cameras/{camera_id}")).json()
        return result

    def latest(self, camera_id: str) -> dict[str, Any]:
        result: dict[str, Any] = _check(self._http.get(f"/cameras/{camera_id}/latest")).json()
        return result

    def wait_ready(self, timeout: float = 60.0) -> None:
        """Poll /readyz until 200; TimeoutError after ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                if self._http.get("/readyz").status_code == 200:
                    return
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.base_url} not ready after {timeout} s")
            time.sleep(0.1)

    @contextmanager
    def stream(self, *, camera: str | None = None, **options: Any) -> Iterator[StreamSession]:
        """A /stream session; options (conf, classes, method, input_mode, sigma_px,
        wait_for_ack) go first, as JSON."""
        headers = _headers(self.api_key)
        with connect(_ws_url(self.base_url, camera), additional_headers=headers,
                     max_size=None) as ws:
            chosen = {k: v for k, v in options.items() if v is not None}
            if chosen:
                ws.send(json.dumps(chosen))
            yield StreamSession(ws)


class AsyncStreamSession:
    """The async twin of StreamSession."""

    def __init__(self, connection: AsyncConnection) -> None:
        self._ws = connection

    async def send(self, frame: bytes, *, seq: int | None = None) -> None:
        if seq is not None:
            await self._ws.send(json.dumps({"seq": seq}))
        await self._ws.send(frame)

    async def recv(self) -> dict[str, Any]:
        result: dict[str, Any] = json.loads(await self._ws.recv())
        return result

    async def ack(self, seq: int) -> None:
        """Acknowledge a result (streams opened with ``wait_for_ack=True``)."""
        await self._ws.send(json.dumps({"ack": seq}))


class AsyncMoheClient:
    """Asynchronous client with the same methods as MoheClient."""

    def __init__(self, base_url: str, *, api_key: str | None = None, timeout: float = 30.0) -> None:
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self._http = httpx.AsyncClient(
            base_url=self.base_url, headers=_headers(api_key), timeout=timeout
        )

    async def __aenter__(self) -> AsyncMoheClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def estimate(self, image: ImageInput, *, camera: str | None = None,
                       **options: Any) -> dict[str, Any]:
        data, content_type = _image(image)
        response = await self._http.post(
            "/estimate", content=data, params=_params(camera, options),
            headers={"Content-Type": content_type},
        )
        result: dict[str, Any] = _check(response).json()
        return result

    async def cameras(self) -> dict[str, Any]:
        result: dict[str, Any] = _check(await self._http.get("/cameras")).json()
        return result

    @asynccontextmanager
    async def stream(self, *, camera: str | None = None,
                     **options: Any) -> AsyncIterator[AsyncStreamSession]:
        headers = _headers(self.api_key)
        async with async_connect(_ws_url(self.base_url, camera), additional_headers=headers,
                                 max_size=None) as ws:
            chosen = {k: v for k, v in options.items() if v is not None}
            if chosen:
                await ws.send(json.dumps(chosen))
            yield AsyncStreamSession(ws)
