"""Settings from MOHE_* variables: defaults, parsing, and refusals with the key named."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from app.core.config import Settings


def test_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    for key in ("MOHE_HOST", "MOHE_PORT", "MOHE_API_KEY", "MOHE_CORS_ORIGINS"):
        monkeypatch.delenv(key, raising=False)
    s = Settings()
    assert (s.host, s.port, s.api_key, s.cors_origins) == ("127.0.0.1", 8000, None, [])
    assert s.max_upload_bytes == 20 * 1024 * 1024 and s.max_pixels == 50_000_000
    # The shipped folders are found from the checkout, whatever the working directory.
    repo = Path(__file__).resolve().parents[2]
    assert s.home == repo
    assert s.calibrations == repo / "calibrations"
    # The INT8 copy `mohe models fetch` makes beside the fp32 model is what is served.
    assert s.model == repo / "models" / "nanodet-m" / "nanodet-m-int8.onnx"


def test_home_moves_the_defaults_but_not_explicit_paths(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("MOHE_HOME", str(tmp_path))
    s = Settings()
    assert s.calibrations == tmp_path / "calibrations"
    assert s.model == tmp_path / "models" / "nanodet-m" / "nanodet-m-int8.onnx"
    monkeypatch.setenv("MOHE_CALIBRATIONS", "elsewhere")
    assert Settings().calibrations == Path("elsewhere")


def test_a_short_key_is_refused_without_printing_it(monkeypatch: pytest.MonkeyPatch) -> None:
    from app.core.errors import validation_detail

    monkeypatch.setenv("MOHE_API_KEY", "hunter2")
    with pytest.raises(ValidationError) as caught:
        Settings()
    message = validation_detail(caught.value)
    assert "api_key" in message and "hunter2" not in message


def test_environment_is_read(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MOHE_PORT", "9001")
    monkeypatch.setenv("MOHE_CORS_ORIGINS", "https://a.example, https://b.example")
    monkeypatch.setenv("MOHE_MAX_UPLOAD_MB", "1.5")
    monkeypatch.setenv("MOHE_LOG_LEVEL", "WARNING")
    monkeypatch.setenv("MOHE_PROVIDERS", "CUDAExecutionProvider,CPUExecutionProvider")
    s = Settings()
    assert s.providers == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    assert s.port == 9001 and s.log_level == "warning"
    assert s.cors_origins == ["https://a.example", "https://b.example"]
    assert s.max_upload_bytes == int(1.5 * 1024 * 1024)


@pytest.mark.parametrize(
    "key,value,field",
    [("MOHE_PORT", "0", "port"), ("MOHE_PORT", "http", "port"),
     ("MOHE_MAX_UPLOAD_MB", "-1", "max_upload_mb"), ("MOHE_API_KEY", "short", "api_key"),
     ("MOHE_LOG_LEVEL", "loud", "log_level")],
)
def test_bad_values_name_the_field(monkeypatch: pytest.MonkeyPatch, key: str, value: str,
                                   field: str) -> None:
    monkeypatch.setenv(key, value)
    with pytest.raises(ValidationError, match=field):
        Settings()


def test_production_refuses_unsafe_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MOHE_ENVIRONMENT", "production")
    monkeypatch.delenv("MOHE_API_KEY", raising=False)
    with pytest.raises(ValidationError, match="MOHE_API_KEY"):
        Settings()
    monkeypatch.setenv("MOHE_API_KEY", "a-long-enough-key")
    monkeypatch.setenv("MOHE_CORS_ORIGINS", "*")
    with pytest.raises(ValidationError, match="CORS"):
        Settings()
