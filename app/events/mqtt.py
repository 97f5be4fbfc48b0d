"""The events on an MQTT broker (``MOHE_MQTT_URL``), with paho-mqtt's network thread.

Topics, under ``MOHE_MQTT_TOPIC_PREFIX`` (``mohe``):

* ``mohe/<camera>/frame`` — frame summaries, QoS 0 (a newer one follows soon);
* ``mohe/<camera>/track/started|settled|ended`` — track events, QoS 1;
* ``mohe/status`` — ``online`` once connected, ``offline`` at shutdown or, as the broker's
  last will, when the service vanishes; retained.

A fleet replica (``replica_id`` given) connects with the replica id as its MQTT client id and
has its own ``mohe/replicas/<replica id>/status``, online once connected and offline at
shutdown or, as its last will, when the replica vanishes; retained. So one dead replica does
not mark the service offline: ``mohe/status`` is ``online`` while any replica is connected
(each says so when it connects) and ``offline`` only when the last replica stops (the fleet
tells the bridge, `last_replica`). Each replica publishes only the events it measured,
stamped with ``owner`` and the lease ``epoch`` (`stamp`), so each event reaches the broker
once.

Payloads are the same JSON objects ``WS /events`` sends. Publishing never blocks the
service: paho queues at most ``max_queued`` messages while the broker is slow or away, and
what does not fit is dropped and counted (`dropped`). paho reconnects by itself.
"""

from __future__ import annotations

import contextlib
import logging
import re
from collections.abc import Callable
from typing import Any
from urllib.parse import unquote, urlsplit

import orjson

from app.core.urls import mask_url
from app.events.hub import Event

log = logging.getLogger("mohe.events")

_TOPIC_UNSAFE = re.compile(r"[+#/\s]")


def topic_level(name: str) -> str:
    """``name`` as one topic level: MQTT wildcards, slashes and spaces become ``_``."""
    return _TOPIC_UNSAFE.sub("_", name)


def topic_for(prefix: str, event: Event) -> str:
    """``<prefix>/<camera>/frame`` or ``<prefix>/<camera>/track/<event>``; a camera id's
    MQTT wildcards, slashes and spaces become ``_``."""
    camera = topic_level(str(event.get("camera", "unknown")))
    if event.get("type") == "track":
        return f"{prefix}/{camera}/track/{event.get('event')}"
    return f"{prefix}/{camera}/{event.get('type', 'event')}"


class MqttBridge:
    """Publishes every event it is called with to the broker at ``url``.

    url: ``mqtt://[user:password@]host[:port]`` (1883) or ``mqtts://…`` (TLS, 8883);
    prefix: the topics' first level; max_queued: messages held while the broker is away;
    replica_id: a fleet replica's id (its client id and its own status topic and last will).
    """

    #: Each event before it is published (a fleet stamps ``owner`` and ``epoch``).
    stamp: Callable[[Event], Event] | None = None
    #: A fleet replica sets this at shutdown when no other replica is live: it then says
    #: the service is ``offline`` too.
    last_replica: bool = False

    def __init__(
        self, url: str, *, prefix: str = "mohe", max_queued: int = 1000,
        client_id: str = "", replica_id: str | None = None,
    ) -> None:
        import paho.mqtt.client as mqtt
        from paho.mqtt.enums import CallbackAPIVersion

        parts = urlsplit(url)
        if parts.scheme not in ("mqtt", "mqtts") or not parts.hostname:
            raise ValueError(f"MOHE_MQTT_URL must be mqtt://host[:port] or mqtts://…, got "
                             f"{mask_url(url)!r}")
        self.url = mask_url(url)
        self.prefix = prefix.rstrip("/")
        self.dropped = 0
        self.published = 0
        self.connected = False
        self.service_topic = f"{self.prefix}/status"
        self.replica_id = replica_id
        #: The topic of this process's own status and last will.
        self.status_topic = self.service_topic
        if replica_id:
            self.status_topic = f"{self.prefix}/replicas/{topic_level(replica_id)}/status"
            client_id = client_id or replica_id
        client = mqtt.Client(CallbackAPIVersion.VERSION2, client_id=client_id)
        if parts.username:
            client.username_pw_set(unquote(parts.username),
                                   unquote(parts.password) if parts.password else None)
        if parts.scheme == "mqtts":
            client.tls_set()
        client.will_set(self.status_topic, "offline", qos=1, retain=True)
        client.max_queued_messages_set(max_queued)
        client.reconnect_delay_set(min_delay=1, max_delay=30)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        self._client = client
        self._queue_full = mqtt.MQTT_ERR_QUEUE_SIZE
        port = parts.port or (8883 if parts.scheme == "mqtts" else 1883)
        client.connect_async(parts.hostname, port, keepalive=30)
        client.loop_start()

    def _on_connect(self, client: Any, userdata: Any, flags: Any, reason: Any,
                    properties: Any) -> None:
        if reason.is_failure:
            log.warning("MQTT broker %s refused the connection: %s", self.url, reason)
            return
        self.connected = True
        client.publish(self.status_topic, "online", qos=1, retain=True)
        if self.status_topic != self.service_topic:
            client.publish(self.service_topic, "online", qos=1, retain=True)
        log.info("MQTT connected to %s, publishing under %s/", self.url, self.prefix)

    def _on_disconnect(self, client: Any, userdata: Any, flags: Any, reason: Any,
                       properties: Any) -> None:
        if self.connected:
            log.warning("MQTT broker %s lost (%s); reconnecting", self.url, reason)
        self.connected = False

    def __call__(self, event: Event) -> None:
        """Publish one event (an `EventHub` sink); never blocks."""
        qos = 1 if event.get("type") == "track" else 0
        if self.stamp is not None:
            event = self.stamp(event)
        info = self._client.publish(topic_for(self.prefix, event), orjson.dumps(event), qos=qos)
        if info.rc == 0:
            self.published += 1
        else:
            self.dropped += 1

    def close(self, timeout_s: float = 2.0) -> None:
        """Say ``offline`` (a fleet replica: its own status, and the service's when it is the
        last replica), disconnect and stop paho's thread."""
        if self.connected:
            topics = [self.status_topic]
            if self.last_replica and self.status_topic != self.service_topic:
                topics.append(self.service_topic)
            for topic in topics:
                info = self._client.publish(topic, "offline", qos=1, retain=True)
                # Not connected any more (RuntimeError, ValueError): the last will says it.
                with contextlib.suppress(RuntimeError, ValueError):
                    info.wait_for_publish(timeout_s)
        self._client.disconnect()
        self._client.loop_stop()
