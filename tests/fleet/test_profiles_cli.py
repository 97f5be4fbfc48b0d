"""`mohe profiles export/import` against a real Redis: a round trip keeps every profile, a
broken file imports nothing, ``--replace`` removes what the folder lacks."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import redis
from scenes import scene_profile
from support import REPO, service_env

from app.camera.store import profile_json


def _mohe(*args: str, url: str | None) -> subprocess.CompletedProcess[str]:
    env = service_env()
    if url is not None:
        env["MOHE_REDIS_URL"] = url
    return subprocess.run([sys.executable, "-m", "app", "profiles", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=60)


def _folder(path: Path, ids: list[str]) -> Path:
    path.mkdir()
    for camera in ids:
        (path / f"{camera}.json").write_text(profile_json(scene_profile(), camera))
    return path


def test_export_and_import_round_trip_the_store(redis_url: str, tmp_path: Path) -> None:
    backup = _folder(tmp_path / "backup", ["gate", "porch"])
    done = _mohe("import", str(backup), url=redis_url)
    assert done.returncode == 0, done.stderr
    assert "the store has 2" in done.stdout
    out = tmp_path / "out"
    done = _mohe("export", str(out), url=redis_url)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.glob("*.json")) == ["gate.json", "porch.json"]
    for name in ("gate.json", "porch.json"):
        assert (out / name).read_text().strip() == (backup / name).read_text().strip()

    # a broken file: nothing imported, the file and the field named
    bad = _folder(tmp_path / "bad", ["yard"])
    (bad / "gate.json").write_text('{"id": "gate", "image_size": [0, 5]}')
    done = _mohe("import", str(bad), url=redis_url)
    assert done.returncode == 2 and "gate.json" in done.stderr and "nothing imported" in done.stderr
    client = redis.Redis.from_url(redis_url, decode_responses=True)
    assert sorted(client.hkeys("mohe:profiles")) == ["gate", "porch"]

    # --replace: the store becomes the folder, the removed profile kept as the previous one
    only = _folder(tmp_path / "only", ["yard"])
    done = _mohe("import", str(only), "--replace", url=redis_url)
    assert done.returncode == 0, done.stderr
    assert sorted(client.hkeys("mohe:profiles")) == ["yard"]
    assert client.hget("mohe:profiles:prev", "gate") is not None
    client.close()


def test_profiles_without_a_store_say_what_to_set(tmp_path: Path) -> None:
    done = _mohe("export", str(tmp_path / "x"), url=None)
    assert done.returncode == 2 and "MOHE_REDIS_URL" in done.stderr
