"""A Mosquitto broker on a free loopback port and a subscriber that keeps every message, for
the fleet tests (skipped, saying so, when mosquitto is not installed)."""

from __future__ import annotations

import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

import paho.mqtt.client as mqtt
import pytest
from paho.mqtt.enums import CallbackAPIVersion
from support import free_port


class Broker:
    """``mosquitto -c conf`` listening on 127.0.0.1 only, without persistence."""

    def __init__(self, folder: Path) -> None:
        exe = shutil.which("mosquitto") or shutil.which("mosquitto", path="/usr/sbin:/sbin")
        if exe is None:
            pytest.skip("mosquitto is not installed (apt-get install mosquitto)")
        self.port = free_port()
        config = folder / "mosquitto.conf"
        config.write_text(f"listener {self.port} 127.0.0.1\nallow_anonymous true\n"
                          "persistence false\n")
        self.proc = subprocess.Popen([exe, "-c", str(config)], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 20
        while True:
            assert self.proc.poll() is None, "mosquitto exited"
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    break
            assert time.monotonic() < deadline, "mosquitto did not listen"
            time.sleep(0.05)

    @property
    def url(self) -> str:
        return f"mqtt://127.0.0.1:{self.port}"

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=10)


class Subscriber:
    """Subscribed to ``<prefix>/#`` at QoS 1; keeps (monotonic time, topic, payload)."""

    def __init__(self, broker: Broker, prefix: str = "mohe") -> None:
        self.messages: list[tuple[float, str, bytes]] = []
        self._lock = threading.Lock()
        subscribed = threading.Event()
        self.client = mqtt.Client(CallbackAPIVersion.VERSION2)
        self.client.on_message = self._on_message
        self.client.on_subscribe = lambda *a: subscribed.set()
        self.client.on_connect = lambda c, *a: c.subscribe(f"{prefix}/#", qos=1)
        self.client.connect("127.0.0.1", broker.port)
        self.client.loop_start()
        assert subscribed.wait(10), "could not subscribe"

    def _on_message(self, client: object, userdata: object, msg: mqtt.MQTTMessage) -> None:
        with self._lock:
            self.messages.append((time.monotonic(), msg.topic, bytes(msg.payload)))

    def since(self, t0: float) -> list[tuple[str, bytes]]:
        """(topic, payload) of every message received after the monotonic time ``t0``."""
        with self._lock:
            return [(topic, payload) for t, topic, payload in self.messages if t >= t0]

    def last(self, topic: str) -> bytes | None:
        """The newest payload on ``topic``."""
        with self._lock:
            found = [payload for _, t, payload in self.messages if t == topic]
        return found[-1] if found else None

    def wait_last(self, topic: str, payload: bytes, timeout_s: float) -> None:
        wait_for(lambda: self.last(topic) == payload, timeout_s,
                 f"{topic} = {payload!r} (last: {self.last(topic)!r})")

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def wait_for(test: Callable[[], object], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not test():
        assert time.monotonic() < deadline, f"not within {timeout_s} s: {what}"
        time.sleep(0.05)
