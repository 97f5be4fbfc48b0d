"""The fleet's deployment files: Kubernetes manifests against the Kubernetes schemas, the
compose file's services, and the nginx configuration checked and run by a real nginx in
front of three loopback backends."""

from __future__ import annotations

import http.client
import shutil
import socket
import subprocess
import threading
import time
from collections import Counter
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import kubernetes_validate
import pytest
import yaml

from app.camera.store import load_profile

REPO = Path(__file__).resolve().parents[1]
K8S = REPO / "deploy" / "k8s"
FLEET = REPO / "deploy" / "fleet"
K8S_VERSION = "1.30"


def _manifests() -> list[tuple[Path, dict[str, Any]]]:
    out = []
    for path in sorted(K8S.rglob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            if doc:
                out.append((path, doc))
    return out


def _one(kind: str, folder: Path = K8S, name: str | None = None) -> dict[str, Any]:
    found = [
        d for p, d in _manifests()
        if d["kind"] == kind and p.parent == folder
        and (name is None or d["metadata"]["name"] == name)
    ]
    assert len(found) == 1, f"expected one {kind} in {folder}, found {len(found)}"
    return found[0]


def _is_crd(doc: dict[str, Any]) -> bool:
    return str(doc["apiVersion"]).split("/")[0].endswith("keda.sh")


@pytest.mark.parametrize(
    "path,doc",
    [pytest.param(p, d, id=f"{p.relative_to(K8S)}:{d['kind']}") for p, d in _manifests()],
)
def test_every_manifest_validates_against_the_kubernetes_schemas(
    path: Path, doc: dict[str, Any]
) -> None:
    if _is_crd(doc):
        pytest.skip("a KEDA custom resource: its fields are checked by the KEDA test below")
    kubernetes_validate.validate(doc, K8S_VERSION, strict=True)


def test_the_folder_holds_what_a_fleet_needs() -> None:
    kinds = Counter(d["kind"] for p, d in _manifests() if p.parent == K8S)
    for kind in ("Deployment", "Service", "PodDisruptionBudget", "ScaledObject",
                 "StatefulSet", "ConfigMap"):
        assert kinds[kind] >= 1, f"deploy/k8s has no {kind}"
    assert kinds["HorizontalPodAutoscaler"] == 0, "beside KEDA an HPA would fight it"
    _one("HorizontalPodAutoscaler", K8S / "without-keda")


def test_the_deployment_rolls_one_at_a_time_and_has_time_to_release_its_leases() -> None:
    dep = _one("Deployment")
    spec = dep["spec"]
    assert spec["strategy"]["rollingUpdate"] == {"maxSurge": 1, "maxUnavailable": 0}
    pod = spec["template"]["spec"]
    assert spec["selector"]["matchLabels"].items() <= spec["template"]["metadata"]["labels"].items()
    (container,) = pod["containers"]
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    pre_stop = container["lifecycle"]["preStop"]["exec"]["command"]
    assert pre_stop[0] == "sleep"
    # the preStop pause, the lease release and the request drain all fit in the grace period
    assert pod["terminationGracePeriodSeconds"] >= int(pre_stop[1]) + 15
    env = {e["name"]: e for e in container["env"]}
    assert env["MOHE_REDIS_URL"]["value"].startswith("redis://mohe-redis:")
    assert "MOHE_REPLICA_ID" not in env, "the default (hostname + boot nonce) must be kept"
    assert env["MOHE_CALIBRATIONS"]["value"] == container["volumeMounts"][0]["mountPath"]
    assert pod["volumes"][0]["configMap"]["name"] == _one("ConfigMap")["metadata"]["name"]
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    service = _one("Service", name="mohe")
    assert service["spec"]["ports"][0]["targetPort"] in ports
    assert service["spec"]["selector"].items() <= spec["template"]["metadata"]["labels"].items()
    redis_host = env["MOHE_REDIS_URL"]["value"].split("//")[1].split(":")[0]
    redis_svc = _one("Service", name=redis_host)
    assert redis_svc["spec"]["selector"].items() <= (
        _one("StatefulSet")["spec"]["template"]["metadata"]["labels"].items()
    )
    pdb = _one("PodDisruptionBudget")
    assert pdb["spec"]["selector"]["matchLabels"] == spec["selector"]["matchLabels"]


def test_the_configmap_profiles_load_as_camera_profiles(tmp_path: Path) -> None:
    data = _one("ConfigMap")["data"]
    assert data, "the ConfigMap seeds no profile"
    for name, text in data.items():
        assert name.endswith(".json")
        (tmp_path / name).write_text(text)
        profile = load_profile(tmp_path / name)
        assert profile.id == Path(name).stem


def test_keda_scales_on_target_fps_with_a_long_scale_down() -> None:
    so = _one("ScaledObject")
    assert so["apiVersion"] == "keda.sh/v1alpha1"
    spec = so["spec"]
    dep = _one("Deployment")
    assert spec["scaleTargetRef"]["name"] == dep["metadata"]["name"]
    assert spec["scaleTargetRef"].get("kind", "Deployment") == "Deployment"
    assert 1 <= spec["minReplicaCount"] <= spec["maxReplicaCount"]
    assert spec["fallback"]["replicas"] >= spec["minReplicaCount"]
    behavior = spec["advanced"]["horizontalPodAutoscalerConfig"]["behavior"]
    assert behavior["scaleDown"]["stabilizationWindowSeconds"] >= 600
    (trigger,) = [t for t in spec["triggers"] if t["type"] == "prometheus"]
    meta = trigger["metadata"]
    assert meta["serverAddress"].startswith("http")
    assert "mohe_source_target_fps" in meta["query"]
    assert float(meta["threshold"]) > 0
    assert set(so) <= {"apiVersion", "kind", "metadata", "spec"}
    known = {"scaleTargetRef", "minReplicaCount", "maxReplicaCount", "pollingInterval",
             "cooldownPeriod", "idleReplicaCount", "fallback", "advanced", "triggers"}
    assert set(spec) <= known, f"unknown ScaledObject fields: {set(spec) - known}"
    # The HPA embedded by KEDA validates as an HPA's behavior would.
    hpa = _one("HorizontalPodAutoscaler", K8S / "without-keda")
    embedded = {**hpa, "spec": {**hpa["spec"], "behavior": behavior}}
    kubernetes_validate.validate(embedded, K8S_VERSION, strict=True)


# -- compose --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    data: dict[str, Any] = yaml.safe_load((FLEET / "docker-compose.yml").read_text())
    return data


def test_the_compose_fleet_has_redis_with_aof_three_replicas_mosquitto_and_nginx(
    compose: dict[str, Any],
) -> None:
    services = compose["services"]
    redis = services["redis"]
    assert str(redis["image"]).startswith("redis:7")
    command = redis["command"]
    assert command[command.index("--appendonly") + 1] == "yes"
    replicas = {n: s for n, s in services.items() if n.startswith("mohe-")}
    assert sorted(replicas) == ["mohe-1", "mohe-2", "mohe-3"]
    ids = set()
    for svc in replicas.values():
        env = svc["environment"]
        assert env["MOHE_REDIS_URL"] == "redis://redis:6379/0"
        assert env["MOHE_MQTT_URL"].startswith("mqtt://mosquitto")
        ids.add(env["MOHE_REPLICA_ID"])
        assert (FLEET / svc["build"]["context"] / "Dockerfile").is_file()
        assert "redis" in svc["depends_on"]
    assert len(ids) == 3
    assert str(services["mosquitto"]["image"]).startswith("eclipse-mosquitto:2")
    assert str(services["nginx"]["image"]).startswith("nginx")
    for svc in services.values():
        for volume in svc.get("volumes", []):
            source = volume.split(":")[0]
            if source.startswith("."):
                assert (FLEET / source).exists(), f"compose mounts a missing {source}"


def test_nginx_balances_over_the_compose_replicas(compose: dict[str, Any]) -> None:
    text = (FLEET / "nginx.conf").read_text()
    upstreams = [
        line.split()[1] for line in text.splitlines()
        if line.strip().startswith("server ") and line.strip().endswith(";")
    ]
    assert upstreams == [f"{n}:8000" for n in sorted(compose["services"]) if n.startswith("mohe-")]
    assert "least_conn;" in text


# -- nginx, for real ------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Backend(BaseHTTPRequestHandler):
    """Answers like a replica: X-Mohe-Replica, and the upgrade headers nginx passed on."""

    protocol_version = "HTTP/1.1"

    def do_GET(self) -> None:
        if getattr(self.server, "dead", False):  # like a killed process: drop, answer nothing
            self.close_connection = True
            return
        body = f"{self.headers.get('Upgrade')}|{self.headers.get('Connection')}".encode()
        self.send_response(200)
        self.send_header("X-Mohe-Replica", str(getattr(self.server, "server_port", "")))
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture
def backends() -> Iterator[list[ThreadingHTTPServer]]:
    servers = [ThreadingHTTPServer(("127.0.0.1", 0), _Backend) for _ in range(3)]
    for server in servers:
        threading.Thread(target=server.serve_forever, daemon=True).start()
    yield servers
    for server in servers:
        server.shutdown()
        server.server_close()


def _test_conf(tmp_path: Path, ports: list[int], listen: int) -> Path:
    """The fleet's nginx.conf with loopback upstreams and a loopback listener."""
    text = (FLEET / "nginx.conf").read_text()
    for i, port in enumerate(ports, start=1):
        text = text.replace(f"server mohe-{i}:8000", f"server 127.0.0.1:{port}")
    text = text.replace("listen 80;", f"listen 127.0.0.1:{listen};")
    text = text.replace("worker_processes auto;", "worker_processes 1;")
    conf = tmp_path / "nginx.conf"
    conf.write_text(text)
    (tmp_path / "logs").mkdir(exist_ok=True)
    return conf


def _nginx() -> str:
    exe = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
    if exe is None:
        pytest.skip("nginx is not installed (apt-get install nginx)")
    return exe


def _get(port: int, path: str, headers: dict[str, str] | None = None) -> tuple[int, str, str]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        conn.request("GET", path, headers=headers or {})
        resp = conn.getresponse()
        return resp.status, resp.getheader("X-Mohe-Replica") or "", resp.read().decode()
    finally:
        conn.close()


def test_nginx_accepts_the_fleet_configuration(tmp_path: Path) -> None:
    exe = _nginx()
    conf = _test_conf(tmp_path, [_free_port() for _ in range(3)], _free_port())
    globals_ = f"pid {tmp_path}/nginx.pid;"
    result = subprocess.run(
        [exe, "-t", "-p", str(tmp_path), "-c", str(conf), "-g", globals_],
        capture_output=True, text=True, timeout=30,
    )
    assert result.returncode == 0, result.stderr


def test_nginx_spreads_requests_passes_websocket_upgrades_and_skips_a_dead_replica(
    tmp_path: Path, backends: list[ThreadingHTTPServer]
) -> None:
    exe = _nginx()
    ports = [int(s.server_address[1]) for s in backends]
    listen = _free_port()
    conf = _test_conf(tmp_path, ports, listen)
    proc = subprocess.Popen(
        [exe, "-p", str(tmp_path), "-c", str(conf),
         "-g", f"daemon off; pid {tmp_path}/nginx.pid;"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 10
        while True:
            try:
                with socket.create_connection(("127.0.0.1", listen), timeout=0.2):
                    break
            except OSError:
                assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
                assert time.monotonic() < deadline, "nginx did not listen"
                time.sleep(0.05)
        seen = Counter(_get(listen, "/estimate")[1] for _ in range(30))
        assert set(seen) == {str(p) for p in ports}, f"not every replica was reached: {seen}"
        # A plain request keeps no Connection: upgrade; a WebSocket handshake gets both.
        assert _get(listen, "/cameras")[2] == "None|None"
        status, _, echoed = _get(
            listen, "/stream", {"Upgrade": "websocket", "Connection": "Upgrade"}
        )
        assert status == 200 and echoed == "websocket|upgrade"
        # One replica dies (its open keep-alive connections drop, new ones are refused):
        # nginx sends the GETs to the others, no client sees an error.
        dead = backends[0]
        dead.dead = True  # type: ignore[attr-defined]
        dead.shutdown()
        dead.server_close()
        answers = [_get(listen, "/cameras") for _ in range(12)]
        assert all(code == 200 for code, _, _ in answers)
        assert str(ports[0]) not in {who for _, who, _ in answers}
    finally:
        proc.terminate()
        proc.wait(timeout=10)
