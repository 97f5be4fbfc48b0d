"""The MQTT bridge against a real Mosquitto broker started here (installed with apt-get when
it is missing, skipped with the reason only where it cannot be installed)."""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import paho.mqtt.client as mqtt
import pytest
from fastapi import FastAPI
from paho.mqtt.enums import CallbackAPIVersion
from scenes import encode
from support import free_port, live_server, one_at_a_time
from videos import walking_person_frames
from websockets.sync.client import connect

from app.events.mqtt import MqttBridge, topic_for


def _mosquitto_binary() -> str:
    found = shutil.which("mosquitto") or shutil.which("mosquitto", path="/usr/sbin:/sbin")
    if found:
        return found
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        pytest.skip("mosquitto is not installed and apt-get cannot install it here "
                    "(needs root and apt-get): `apt-get install -y mosquitto`")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    install = ["apt-get", "install", "-y", "-q", "--no-install-recommends", "mosquitto"]
    done = subprocess.run(install, env=env, capture_output=True, text=True, timeout=600)
    if done.returncode != 0:  # an empty or stale package list: update it once
        subprocess.run(["apt-get", "update", "-q"], env=env, capture_output=True, timeout=600)
        done = subprocess.run(install, env=env, capture_output=True, text=True, timeout=600)
    found = shutil.which("mosquitto") or shutil.which("mosquitto", path="/usr/sbin:/sbin")
    if not found:
        pytest.skip(f"mosquitto could not be installed with apt-get: {done.stderr[-300:]}")
    return found


def _wait_listening(proc: subprocess.Popen[str], port: int) -> None:
    """Until the broker accepts connections on ``port`` (or exits, saying why)."""
    deadline = time.monotonic() + 20
    while True:
        assert proc.poll() is None, f"mosquitto exited: {proc.stderr.read() if proc.stderr else ''}"
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        assert time.monotonic() < deadline, "mosquitto did not listen"
        time.sleep(0.02)


class Refusals(logging.Handler):
    """The bridges' "refused the connection" warnings, as they are logged."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.urls: list[str] = []
        self.seen = threading.Event()

    def emit(self, record: logging.LogRecord) -> None:
        if "refused the connection" in record.getMessage():
            args = record.args if isinstance(record.args, tuple) else ()
            self.urls.append(str(args[0]) if args else "")
            self.seen.set()


@pytest.fixture(scope="module")
def broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A Mosquitto on a free loopback port; yields its mqtt:// URL."""
    with one_at_a_time("apt"):
        binary = _mosquitto_binary()
    port = free_port()
    folder = tmp_path_factory.mktemp("mosquitto")
    config = folder / "mosquitto.conf"
    config.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
    proc = subprocess.Popen([binary, "-c", str(config)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    _wait_listening(proc, port)
    try:
        yield f"mqtt://127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


class Subscriber:
    """A paho client subscribed to ``mohe/#``, collecting (topic, payload, retained)."""

    def __init__(self, url: str) -> None:
        self.messages: list[tuple[str, bytes, bool]] = []
        self._lock = threading.Lock()
        self._subscribed = threading.Event()
        host, port = url.removeprefix("mqtt://").split(":")
        self.client = mqtt.Client(CallbackAPIVersion.VERSION2)
        self.client.on_message = self._on_message
        self.client.on_subscribe = lambda *a: self._subscribed.set()
        self.client.on_connect = lambda c, *a: c.subscribe("mohe/#", qos=1)
        self.client.connect(host, int(port))
        self.client.loop_start()
        assert self._subscribed.wait(10), "could not subscribe"

    def _on_message(self, client: object, userdata: object, msg: mqtt.MQTTMessage) -> None:
        with self._lock:
            self.messages.append((msg.topic, msg.payload, bool(msg.retain)))

    def wait_for(self, test: Callable[[str, bytes], bool],
                 timeout_s: float = 30) -> tuple[str, bytes]:
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                for topic, payload, _ in self.messages:
                    if test(topic, payload):
                        return topic, payload
            assert time.monotonic() < deadline, f"no such message in {self.topics()}"
            time.sleep(0.05)

    def topics(self) -> list[str]:
        with self._lock:
            return [t for t, _, _ in self.messages]

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def test_events_reach_the_broker_under_camera_topics(
    broker: str, app_for: Callable[..., FastAPI]
) -> None:
    sub = Subscriber(broker)
    try:
        with live_server(app_for(mqtt_url=broker)) as url:
            sub.wait_for(lambda t, p: t == "mohe/status" and p == b"online")
            frames = [encode(f) for f in walking_person_frames(8)]
            with connect(url.replace("http://", "ws://") + "/stream?camera=scene",
                         max_size=None, open_timeout=10) as stream:
                for jpeg in frames:
                    stream.send(jpeg)
                    json.loads(stream.recv(timeout=60))
            _, frame = sub.wait_for(lambda t, p: t == "mohe/scene/frame")
            _, settled = sub.wait_for(lambda t, p: t == "mohe/scene/track/settled")
            sub.wait_for(lambda t, p: t == "mohe/scene/track/ended")
            assert httpx.get(f"{url}/healthz").status_code == 200
        sub.wait_for(lambda t, p: t == "mohe/status" and p == b"offline")
    finally:
        sub.close()
    summary = json.loads(frame)
    assert summary["type"] == "frame" and summary["camera"] == "scene"
    assert summary["counts"]["person"] >= 1
    event = json.loads(settled)
    assert event["event"] == "settled" and event["label"] == "person"
    assert 1.6 < event["height_m"] < 1.9


def test_a_broker_that_is_away_never_blocks_the_service() -> None:
    bridge = MqttBridge(f"mqtt://127.0.0.1:{free_port()}", max_queued=10)
    try:
        start = time.monotonic()
        for seq in range(500):
            bridge({"type": "frame", "camera": "a", "seq": seq})
            bridge({"type": "track", "event": "started", "camera": "a", "track_id": seq})
        assert time.monotonic() - start < 2.0
        assert bridge.dropped >= 1000 - 10
    finally:
        bridge.close()


def test_topics_and_urls() -> None:
    assert topic_for("mohe", {"type": "frame", "camera": "gate"}) == "mohe/gate/frame"
    assert topic_for("site", {"type": "track", "event": "ended", "camera": "a/b#"}) == (
        "site/a_b_/track/ended")
    with pytest.raises(ValueError, match=r"mqtt://host.*'http://u:\*\*\*@h'"):
        MqttBridge("http://u:pw@h")


def test_credentials_in_the_url_reach_the_broker(tmp_path: Path) -> None:
    binary = _mosquitto_binary()
    passwd = shutil.which("mosquitto_passwd") or shutil.which(
        "mosquitto_passwd", path="/usr/bin:/usr/sbin")
    if passwd is None:
        pytest.skip("mosquitto_passwd is not installed")
    users = tmp_path / "passwd"
    subprocess.run([passwd, "-c", "-b", str(users), "mohe", "s3cret pw"], check=True,
                   capture_output=True)
    port = free_port()
    config = tmp_path / "auth.conf"
    # Started as root, mosquitto drops to its own user, which cannot read pytest's folders.
    user = "user root\n" if os.geteuid() == 0 else ""
    config.write_text(f"{user}listener {port} 127.0.0.1\nallow_anonymous false\n"
                      f"password_file {users}\npersistence false\n")
    proc = subprocess.Popen([binary, "-c", str(config)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, text=True)
    refusals = Refusals()
    logger = logging.getLogger("mohe.events")
    level = logger.level
    logger.setLevel(logging.WARNING)
    logger.addHandler(refusals)
    try:
        _wait_listening(proc, port)
        good = MqttBridge(f"mqtt://mohe:s3cret%20pw@127.0.0.1:{port}")
        bad = MqttBridge(f"mqtt://mohe:wrong@127.0.0.1:{port}")
        deadline = time.monotonic() + 10
        while not good.connected:
            assert time.monotonic() < deadline, "the right password was refused"
            time.sleep(0.02)
        # The broker's answer to the wrong password, not a pause, decides.
        assert refusals.seen.wait(10), "the wrong password got no answer"
        assert not bad.connected
        # (paho retries: the same bridge may be refused more than once by now)
        assert set(refusals.urls) == {f"mqtt://mohe:***@127.0.0.1:{port}"}
        assert "s3cret" not in good.url and good.url == f"mqtt://mohe:***@127.0.0.1:{port}"
        good.close()
        bad.close()
    finally:
        logger.removeHandler(refusals)
        logger.setLevel(level)
        proc.terminate()
        proc.wait(timeout=10)


def test_fleet_replicas_each_have_a_status_and_the_last_one_takes_the_service_offline(
    broker: str,
) -> None:
    sub = Subscriber(broker)
    first = MqttBridge(broker, replica_id="r1")
    second = MqttBridge(broker, replica_id="r2")
    try:
        for topic in ("mohe/replicas/r1/status", "mohe/replicas/r2/status"):
            sub.wait_for(lambda t, p: t == topic and p == b"online")  # noqa: B023 (called at once)
        sub.wait_for(lambda t, p: t == "mohe/status" and p == b"online")
        second.stamp = lambda event: {**event, "owner": "r2", "epoch": 7}
        second({"type": "frame", "camera": "gate", "seq": 1})
        _, payload = sub.wait_for(lambda t, p: t == "mohe/gate/frame")
        assert json.loads(payload) == {"type": "frame", "camera": "gate", "seq": 1,
                                       "owner": "r2", "epoch": 7}
        first.close()  # one replica leaves: only its own status says so
        sub.wait_for(lambda t, p: t == "mohe/replicas/r1/status" and p == b"offline")
        assert [p for t, p, _ in sub.messages if t == "mohe/status"][-1] == b"online"
        second.last_replica = True  # the last one: the service is offline too
        second.close()
        sub.wait_for(lambda t, p: t == "mohe/replicas/r2/status" and p == b"offline")
        sub.wait_for(lambda t, p: t == "mohe/status" and p == b"offline")
    finally:
        first.close()
        second.close()
        sub.close()
