"""The one place settings are read: environment variables prefixed ``MOHE_``."""

from __future__ import annotations

import ipaddress
import math
import os
import re
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, ValidationInfo, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from app.core.paths import INT8_MODEL_PATH

#: The folder the package was installed from: a source checkout (or the Docker image's
#: /app) holds models/ and calibrations/ beside app/.
_PACKAGE_ROOT = Path(__file__).resolve().parents[2]
#: One MOHE_SOURCE_HOSTS entry: a host name or IPv4 (optionally ``*.`` first), or [IPv6],
#: with an optional port.
_HOST_PATTERN = re.compile(r"(\*\.)?[a-zA-Z0-9_.-]+(:\d{1,5})?|\[[0-9a-fA-F:.]+\](:\d{1,5})?")


def default_home() -> Path:
    """Where models/ and calibrations/ live when MOHE_HOME is not set: the checkout the
    package runs from when it has them, else ~/.local/share/mohe."""
    if (_PACKAGE_ROOT / "pyproject.toml").is_file() or (_PACKAGE_ROOT / "models").is_dir():
        return _PACKAGE_ROOT
    return Path.home() / ".local" / "share" / "mohe"


class Settings(BaseSettings):
    """Service settings; every field maps to ``MOHE_<NAME>`` (e.g. ``MOHE_PORT``)."""

    # hide_input_in_errors: a refused MOHE_API_KEY must not be echoed to logs or the terminal.
    model_config = SettingsConfigDict(env_prefix="MOHE_", extra="ignore", hide_input_in_errors=True)

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    home: Path = Field(
        default_factory=default_home,
        description="folder holding models/ and calibrations/ (default: the checkout)",
    )
    # Relative paths given keep their meaning (the working directory); the defaults come
    # from the home folder, so `mohe` works from any directory.
    calibrations: Path = Field(
        default_factory=lambda data: data["home"] / "calibrations",
        description="profiles folder (default HOME/calibrations)",
    )
    default_camera: str | None = None
    model: Path = Field(
        default_factory=lambda data: data["home"] / INT8_MODEL_PATH,
        description="ONNX model (default HOME/models/nanodet-m/nanodet-m-int8.onnx, the INT8 "
        "copy of the embedded NanoDet-m that `mohe models fetch` makes)",
    )
    api_key: str | None = None
    max_upload_mb: float = Field(20.0, gt=0)
    max_pixels: int = Field(50_000_000, gt=0)
    threads: int | None = Field(
        None, ge=1, description="ONNX Runtime intra-op threads of a frame's run when it runs alone"
    )
    providers: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="ONNX Runtime execution providers, in order"
    )
    inference_workers: int = Field(
        2, ge=1, le=64,
        description="frames in a detector run at once; when more than one is, each runs on "
        "threads / workers threads (a second session of the model)",
    )
    log_level: Literal["debug", "info", "warning", "error", "critical"] = "info"
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    strict: bool = False
    environment: Literal["development", "production"] = "development"
    sigma_px: float = Field(1.0, gt=0)
    stream_max_message_mb: float = Field(20.0, gt=0)
    # Limits: what one client may cost (README "Limits and security").
    max_streams: int = Field(16, ge=1, description="open /stream connections, all clients")
    max_streams_per_client: int = Field(4, ge=1, description="open /stream per client address")
    stream_idle_timeout_s: float = Field(60.0, gt=0, description="close a silent stream")
    max_event_consumers: int = Field(
        64, ge=1, description="open /events connections, all clients (apart from /stream)"
    )
    ws_ping_interval_s: float = Field(
        20.0, gt=0, le=3600, description="seconds between the server's WebSocket pings"
    )
    ws_ping_timeout_s: float = Field(
        20.0, gt=0, le=3600, description="close a WebSocket whose pong is this late, s"
    )
    stream_max_text_kb: float = Field(16.0, gt=0, description="largest /stream text message")
    max_connections: int = Field(512, ge=1, description="open TCP connections")
    max_connections_per_client: int = Field(
        64, ge=1, description="open TCP connections per client address"
    )
    header_timeout_s: float = Field(10.0, gt=0, description="time to send request headers")
    body_timeout_s: float = Field(60.0, gt=0, description="time to send a request body")
    max_header_kb: int = Field(16, ge=1, le=1024, description="request line + headers")
    refusal_rate: float = Field(
        10.0, ge=0, le=100_000, description="refused requests (4xx) per second one client "
        "address may have answered in full, beyond its burst; over it every request of that "
        "address gets 429 at once until the budget refills (0: no limit)",
    )
    refusal_burst: int = Field(50, ge=1, le=1_000_000, description="refused requests in a row")
    manage_rate: float = Field(
        2.0, ge=0, le=100_000, description="camera management writes (POST, PUT, PATCH, "
        "DELETE under /cameras) per second per client address beyond its burst; over it 429 "
        "(0: no limit)",
    )
    manage_burst: int = Field(
        30, ge=1, le=1_000_000, description="camera management writes in a row, per address"
    )
    trusted_proxies: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="addresses or networks (CIDR) of reverse proxies "
        "whose X-Forwarded-For names the client the per-address budgets count",
    )
    max_work_mpx: float = Field(
        4.0, gt=0, description="detector input megapixels per frame (tiles × tile pixels)"
    )
    max_objects: int = Field(100, ge=1, description="objects returned per frame")
    max_result_header_kb: float = Field(8.0, gt=0, description="largest X-Mohe-Result header")
    exif_orientation: Literal["refuse", "sensor"] = "refuse"
    malloc_trim: bool = True
    background_nice: int = Field(
        10, ge=0, le=19, description="nice steps below the service's priority of the threads "
        "doing work no client waits for (pulled sources: reading, decoding and measuring "
        "their frames), so that a client's frame gets the CPU first (0: the same priority)",
    )
    source_backend: Literal["opencv", "pyav"] = "opencv"
    source_timeout_s: float = Field(5.0, gt=0, le=120, description="source open/read timeout")
    source_retry_max_s: float = Field(30.0, gt=0, description="longest reconnect backoff")
    max_sources: int = Field(
        16, ge=0, le=1024, description="pulled sources running at once; cameras beyond wait "
        "with their source in state error (0: no pulled sources)"
    )
    source_dirs: Annotated[list[Path], NoDecode] = Field(
        default_factory=list,
        description="folders file sources may be read from, separated by ':' (default "
        "CALIBRATIONS/media and HOME/var)",
    )
    source_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="hosts network sources may reach, comma-separated (host, host:port or "
        "*.domain); empty: any host first, redirects and playlists only to the same host",
    )
    events_queue: int = Field(256, ge=1, description="events a consumer may fall behind by")
    track_history: int = Field(200, ge=1, description="ended tracks kept per camera")
    mqtt_url: str | None = Field(None, description="mqtt://[user:password@]host[:port]")
    mqtt_topic_prefix: str = Field("mohe", min_length=1)
    max_sessions: int = Field(
        4, ge=1, le=64, description="distinct detector sessions (model, input size) loaded at once"
    )
    profile_history: int = Field(
        5, ge=0, le=100, description="earlier versions of a profile file kept (.bak, .bak.1, …)"
    )
    # Fleet mode (app.fleet): set MOHE_REDIS_URL to share cameras and profiles among replicas.
    redis_url: str | None = Field(None, description="redis://[user:password@]host[:port][/db]")
    lease_ttl_s: float = Field(
        10.0, ge=3.0, le=300.0,
        description="camera lease TTL; a holder stops measuring 2 s before it lapses unrenewed",
    )
    max_cameras: int | None = Field(None, ge=1, description="cameras one replica may own")
    replica_id: str | None = Field(
        None, min_length=1, max_length=128, description="default: hostname plus a boot nonce"
    )

    @field_validator("cors_origins", "providers", "trusted_proxies", mode="before")
    @classmethod
    def _split_origins(cls, value: object) -> object:
        if isinstance(value, str):
            return [o.strip() for o in value.split(",") if o.strip()]
        return value

    @field_validator("source_dirs", mode="before")
    @classmethod
    def _split_dirs(cls, value: object) -> object:
        if isinstance(value, str):
            return [d.strip() for d in value.split(os.pathsep) if d.strip()]
        return value

    @field_validator("source_hosts", mode="before")
    @classmethod
    def _split_hosts(cls, value: object) -> object:
        if isinstance(value, str):
            return [h.strip() for h in value.split(",") if h.strip()]
        return value

    @field_validator("source_hosts")
    @classmethod
    def _check_hosts(cls, value: list[str]) -> list[str]:
        for host in value:
            if not _HOST_PATTERN.fullmatch(host):
                raise ValueError(f"MOHE_SOURCE_HOSTS: {host!r} is not host, host:port, "
                                 "[ipv6]:port or *.domain (no scheme, no path)")
        return [h.lower() for h in value]

    @field_validator("trusted_proxies")
    @classmethod
    def _proxy_networks(cls, value: list[str]) -> list[str]:
        for item in value:
            try:
                ipaddress.ip_network(item, strict=False)
            except ValueError:
                raise ValueError(f"MOHE_TRUSTED_PROXIES: {item[:60]!r} is not an IP "
                                 "address or network (e.g. 10.0.0.0/8)") from None
        return value

    @field_validator("refusal_rate", "manage_rate", mode="before")
    @classmethod
    def _finite_rate(cls, value: object, info: ValidationInfo) -> object:
        name = f"MOHE_{(info.field_name or '').upper()}"
        try:
            rate = float(value)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a number of requests per second, got "
                             f"{str(value)[:40]!r} (0 turns the limit off)") from None
        if not math.isfinite(rate) or rate < 0:
            raise ValueError(f"{name} must be a finite number of requests per second, at "
                             f"least 0 (0 turns the limit off), got {str(value)[:40]!r}")
        return rate

    @field_validator("background_nice", mode="before")
    @classmethod
    def _nice_steps(cls, value: object) -> object:
        try:
            steps = int(str(value).strip())
        except ValueError:
            raise ValueError(f"MOHE_BACKGROUND_NICE must be a whole number of nice steps "
                             f"from 0 to 19, got {str(value)[:40]!r}") from None
        if not 0 <= steps <= 19:
            raise ValueError(f"MOHE_BACKGROUND_NICE must be from 0 (the service's own "
                             f"priority) to 19 (the lowest), got {steps}")
        return steps

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower_level(cls, value: object) -> object:
        return value.lower() if isinstance(value, str) else value

    @field_validator("api_key")
    @classmethod
    def _key_not_blank(cls, value: str | None) -> str | None:
        if value is not None and len(value) < 8:
            raise ValueError("MOHE_API_KEY must be at least 8 characters (or unset)")
        return value

    @field_validator("redis_url")
    @classmethod
    def _redis_url_scheme(cls, value: str | None) -> str | None:
        if value is None or not value.strip():
            return None
        value = value.strip()
        scheme, sep, rest = value.partition("://")
        if not sep or scheme not in ("redis", "rediss", "unix") or not rest:
            raise ValueError(
                f"MOHE_REDIS_URL must look like redis://host:port/db (or rediss://, unix://), "
                f"got scheme {scheme!r}"
            )
        return value

    @field_validator("replica_id")
    @classmethod
    def _replica_id_chars(cls, value: str | None) -> str | None:
        if value is not None and not all(c.isalnum() or c in "-_.:" for c in value):
            raise ValueError(
                "MOHE_REPLICA_ID may hold only letters, digits and - _ . : "
                f"(got {value!r})"
            )
        return value

    @model_validator(mode="after")
    def _safe_outside_development(self) -> Settings:
        if self.environment == "production":
            if self.api_key is None:
                raise ValueError("MOHE_ENVIRONMENT=production requires MOHE_API_KEY")
            if "*" in self.cors_origins:
                raise ValueError("MOHE_CORS_ORIGINS='*' is refused in production")
        return self

    @property
    def source_folders(self) -> list[Path]:
        """The folders file sources may be read from (MOHE_SOURCE_DIRS, or the defaults)."""
        return self.source_dirs or [self.calibrations / "media", self.home / "var"]

    @property
    def max_work_px(self) -> int:
        """The per-frame detector work budget in model-input pixels."""
        return int(self.max_work_mpx * 1_000_000)

    @property
    def max_upload_bytes(self) -> int:
        """The upload limit in bytes."""
        return int(self.max_upload_mb * 1024 * 1024)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """Settings read once from the environment."""
    return Settings()
