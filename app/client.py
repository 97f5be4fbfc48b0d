"""An httpx client for mohe, sync and async from one implementation, with stream helpers.

    with MoheClient("http://127.0.0.1:8000") as client:
        result = client.estimate("frame.jpg", camera="mohe-paper-00")
        for obj in result.objects:
            print(obj.label, obj.height_m)

``AsyncMoheClient`` has the same methods, awaited. Each endpoint is written once, as a
function that builds the request and parses the answer (`Call`); the two clients only
differ in how they send it.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator, Sequence
from contextlib import asynccontextmanager, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, ParamSpec, TypeVar, overload
from urllib.parse import quote, urlencode

import httpx
from websockets.asyncio.client import ClientConnection as AsyncConnection
from websockets.asyncio.client import connect as async_connect
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

from app.schemas import (
    CameraList,
    CameraSummary,
    EstimateResponse,
    MeasureRequest,
    MeasureResponse,
    StreamResult,
)

ImageInput = bytes | str | Path
P = ParamSpec("P")
T = TypeVar("T")

_SUFFIX_TYPES = {
    ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png",
    ".webp": "image/webp", ".bmp": "image/bmp",
}
_READY_POLL_S = 0.1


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


@contextmanager
def _handshake_errors() -> Iterator[None]:
    """A WebSocket refused at its handshake (API key, stream limits) as a MoheAPIError with
    the server's JSON error body."""
    try:
        yield
    except InvalidStatus as exc:
        response = exc.response
        try:
            body = json.loads(bytes(response.body))
            code, detail = str(body.get("error")), str(body.get("detail"))
        except (ValueError, AttributeError):
            code, detail = "http_error", bytes(response.body)[:200].decode("latin-1")
        raise MoheAPIError(response.status_code, code, detail) from exc


def _headers(api_key: str | None) -> dict[str, str]:
    return {"X-API-Key": api_key} if api_key else {}


def _ws_url(base_url: str, camera: str | None) -> str:
    url = base_url.rstrip("/").replace("https://", "wss://", 1).replace("http://", "ws://", 1)
    query = urlencode({"camera": camera}) if camera else ""
    return f"{url}/stream" + (f"?{query}" if query else "")


@dataclass(frozen=True)
class Call(Generic[T]):
    """One request to send and how to read its (successful) answer."""

    method: str
    path: str
    parse: Callable[[httpx.Response], T]
    params: dict[str, Any] = field(default_factory=dict)
    content: bytes | None = None
    headers: dict[str, str] = field(default_factory=dict)
    #: False: ``parse`` reads any answer (a readiness probe), not only a 2xx one.
    check: bool = True

    def read(self, response: httpx.Response) -> T:
        """The parsed answer; MoheAPIError for a non-2xx one (unless ``check`` is off)."""
        return self.parse(_check(response) if self.check else response)


class endpoint(Generic[P, T]):  # noqa: N801 — used like a decorator, as property is
    """An API method written once: ``build(...)`` makes the Call; reading the attribute on
    a MoheClient gives a method returning T, on an AsyncMoheClient one returning an
    awaitable of T."""

    def __init__(self, build: Callable[P, Call[T]]) -> None:
        self.build = build
        self.__doc__ = build.__doc__

    @overload
    def __get__(self, client: None, owner: type) -> endpoint[P, T]: ...

    @overload
    def __get__(self, client: MoheClient, owner: type) -> Callable[P, T]: ...

    @overload
    def __get__(self, client: AsyncMoheClient, owner: type) -> Callable[P, Awaitable[T]]: ...

    def __get__(self, client: Any, owner: type) -> Any:
        if client is None:
            return self

        def method(*args: P.args, **kwargs: P.kwargs) -> Any:
            return client._send(self.build(*args, **kwargs))

        method.__doc__ = self.__doc__
        return method


def _model(model: type[T]) -> Callable[[httpx.Response], T]:
    def parse(response: httpx.Response) -> T:
        return model.model_validate_json(response.content)  # type: ignore[attr-defined, no-any-return]

    return parse


def _estimate(image: ImageInput, *, camera: str | None = None, **options: Any) -> Call[
    EstimateResponse
]:
    """POST /estimate; options: conf, classes, method, input_mode, sigma_px, people."""
    data, content_type = _image(image)
    return Call("POST", "/estimate", _model(EstimateResponse), _params(camera, options), data,
                {"Content-Type": content_type})


def _annotated(response: httpx.Response) -> tuple[bytes, EstimateResponse]:
    return response.content, EstimateResponse.model_validate_json(
        response.headers["X-Mohe-Result"]
    )


def _estimate_annotated(
    image: ImageInput, *, camera: str | None = None, **options: Any
) -> Call[tuple[bytes, EstimateResponse]]:
    """POST /estimate?annotate=1: the annotated JPEG and the result from X-Mohe-Result."""
    data, content_type = _image(image)
    params = {**_params(camera, options), "annotate": 1}
    return Call("POST", "/estimate", _annotated, params, data, {"Content-Type": content_type})


def _measure(
    points: Sequence[tuple[Sequence[float], Sequence[float]]],
    *,
    camera: str | None = None,
    method: str = "auto",
    sigma_px: float | None = None,
    frame_size: tuple[int, int] | None = None,
) -> Call[MeasureResponse]:
    """POST /measure: heights of (head_px, foot_px) pixel pairs, (u, v) each, no image;
    ``frame_size`` (width, height) when the pixels are of a resized frame."""
    body = MeasureRequest.model_validate({
        "points": [{"head_px": head, "foot_px": foot} for head, foot in points],
        "method": method, "sigma_px": sigma_px,
        "frame": None if frame_size is None else {"width": frame_size[0],
                                                  "height": frame_size[1]},
    })
    return Call("POST", "/measure", _model(MeasureResponse), _params(camera, {}),
                body.model_dump_json(exclude_none=True).encode(),
                {"Content-Type": "application/json"})


def _cameras() -> Call[CameraList]:
    """GET /cameras: every camera with its status."""
    return Call("GET", "/cameras", _model(CameraList))


def _camera(camera_id: str) -> Call[CameraSummary]:
    """GET /cameras/{id}: one camera's summary and counters."""
    return Call("GET", f"/cameras/{quote(camera_id, safe='')}", _model(CameraSummary))


def _latest(camera_id: str) -> Call[EstimateResponse]:
    """GET /cameras/{id}/latest: the camera's most recent result."""
    return Call("GET", f"/cameras/{quote(camera_id, safe='')}/latest", _model(EstimateResponse))


def _ready() -> Call[bool]:
    """GET /readyz: whether the service is loaded and warmed up."""
    return Call("GET", "/readyz", lambda response: response.status_code == 200, check=False)


def _stream_result(message: str | bytes) -> StreamResult:
    data: dict[str, Any] = json.loads(message)
    seq, dropped, error = data.pop("seq"), data.pop("dropped"), data.pop("error", None)
    return StreamResult.model_validate(
        {"seq": seq, "dropped": dropped, "error": error, "frame": None if error else data}
    )


def _stream_options(options: dict[str, Any]) -> str | None:
    chosen = {k: v for k, v in options.items() if v is not None}
    return json.dumps(chosen) if chosen else None


class _API:
    """The endpoints, shared by both clients."""

    base_url: str
    api_key: str | None

    estimate = endpoint(_estimate)
    estimate_annotated = endpoint(_estimate_annotated)
    measure = endpoint(_measure)
    cameras = endpoint(_cameras)
    camera = endpoint(_camera)
    latest = endpoint(_latest)
    ready = endpoint(_ready)

    def _deadline(self, timeout: float) -> Callable[[], None]:
        end = time.monotonic() + timeout

        def check() -> None:
            if time.monotonic() > end:
                raise TimeoutError(f"{self.base_url} not ready after {timeout} s")

        return check


class StreamSession:
    """A /stream connection: ``send(frame)`` binary frames, ``recv()`` results."""

    def __init__(self, connection: ClientConnection) -> None:
        self._ws = connection

    def send(self, frame: bytes, *, seq: int | None = None) -> None:
        if seq is not None:
            self._ws.send(json.dumps({"seq": seq}))
        self._ws.send(frame)

    def recv(self, timeout: float | None = None) -> StreamResult:
        return _stream_result(self._ws.recv(timeout=timeout))

    def ack(self, seq: int) -> None:
        """Acknowledge a result (streams opened with ``wait_for_ack=True``)."""
        self._ws.send(json.dumps({"ack": seq}))


class AsyncStreamSession:
    """The async form of StreamSession."""

    def __init__(self, connection: AsyncConnection) -> None:
        self._ws = connection

    async def send(self, frame: bytes, *, seq: int | None = None) -> None:
        if seq is not None:
            await self._ws.send(json.dumps({"seq": seq}))
        await self._ws.send(frame)

    async def recv(self, timeout: float | None = None) -> StreamResult:
        return _stream_result(await asyncio.wait_for(self._ws.recv(), timeout))

    async def ack(self, seq: int) -> None:
        """Acknowledge a result (streams opened with ``wait_for_ack=True``)."""
        await self._ws.send(json.dumps({"ack": seq}))


class MoheClient(_API):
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

    def _send(self, call: Call[T]) -> T:
        response = self._http.request(call.method, call.path, params=call.params,
                                      content=call.content, headers=call.headers)
        return call.read(response)

    def wait_ready(self, timeout: float = 60.0) -> None:
        """Poll /readyz until 200; TimeoutError after ``timeout`` seconds."""
        expired = self._deadline(timeout)
        while True:
            try:
                if self.ready():
                    return
            except httpx.TransportError:
                pass
            expired()
            time.sleep(_READY_POLL_S)

    @contextmanager
    def stream(self, *, camera: str | None = None, **options: Any) -> Iterator[StreamSession]:
        """A /stream session; options (conf, classes, method, input_mode, sigma_px, people,
        wait_for_ack) go first, as JSON."""
        with (
            _handshake_errors(),
            connect(_ws_url(self.base_url, camera), additional_headers=_headers(self.api_key),
                    max_size=None) as ws,
        ):
            if (first := _stream_options(options)) is not None:
                ws.send(first)
            yield StreamSession(ws)


class AsyncMoheClient(_API):
    """Asynchronous client with the same methods as MoheClient, awaited."""

    def __init__(self, base_url: str, *, api_key: str | None = None, timeout: float = 30.0,
                 transport: httpx.AsyncBaseTransport | None = None) -> None:
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self._http = httpx.AsyncClient(
            base_url=self.base_url, headers=_headers(api_key), timeout=timeout, transport=transport
        )

    async def __aenter__(self) -> AsyncMoheClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _send(self, call: Call[T]) -> T:
        response = await self._http.request(call.method, call.path, params=call.params,
                                            content=call.content, headers=call.headers)
        return call.read(response)

    async def wait_ready(self, timeout: float = 60.0) -> None:
        """Poll /readyz until 200; TimeoutError after ``timeout`` seconds."""
        expired = self._deadline(timeout)
        while True:
            try:
                if await self.ready():
                    return
            except httpx.TransportError:
                pass
            expired()
            await asyncio.sleep(_READY_POLL_S)

    @asynccontextmanager
    async def stream(self, *, camera: str | None = None,
                     **options: Any) -> AsyncIterator[AsyncStreamSession]:
        """A /stream session; options go first, as JSON (see MoheClient.stream)."""
        with _handshake_errors():
            async with async_connect(_ws_url(self.base_url, camera),
                                     additional_headers=_headers(self.api_key),
                                     max_size=None) as ws:
                if (first := _stream_options(options)) is not None:
                    await ws.send(first)
                yield AsyncStreamSession(ws)
