"""Deployment files, checked without a Docker engine or a cluster: the Dockerfile's structure,
the build script it runs, docker compose, Prometheus, Grafana and Kubernetes manifests against
each other and against the server's real configuration, metrics and health service."""

from __future__ import annotations

import fnmatch
import json
import re
import shlex
import subprocess
import sys
import tomllib
from dataclasses import fields
from pathlib import Path

import grpc
import pytest
import yaml

from gmflow.v1 import refiner_pb2, refiner_pb2_grpc
from service.config import ServerConfig, config_from
from tests.support import REPO_ROOT, closed_port, make_scenes, refine_request, run_healthprobe, scrape_metrics

DEPLOY = REPO_ROOT / "deploy"
DOCKERFILE = REPO_ROOT / "Dockerfile"
INSTALL_SCRIPT = REPO_ROOT / "scripts" / "install_runtime.sh"
SERVICE_NAME = refiner_pb2.DESCRIPTOR.services_by_name["PoseRefiner"].full_name
CONFIG_ENV_NAMES = {"GMFLOW_" + f.name.upper() for f in fields(ServerConfig)}
# Read by service.config to place the shipped model and objects, not a ServerConfig field.
EXTRA_ENV_NAMES = {"GMFLOW_HOME"}
# Training-side packages that must never reach the serving image.
TRAINING_ONLY = {"torch", "torchvision", "onnx", "onnxsim", "tensorflow", "jax"}
HANG_GUARD_S = 120  # subprocess timeouts: only against hangs, generous for a busy machine


# ----------------------------------------------------------------------------- parsing helpers


def dockerfile_instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) in order, continuation lines joined, comments dropped."""
    logical, pending = [], ""
    for raw in text.splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        logical.append(pending + line)
        pending = ""
    return [(ins.upper(), args.strip()) for ins, _, args in (line.partition(" ") for line in logical)]


def stages(instructions: list[tuple[str, str]]) -> dict[str, list[tuple[str, str]]]:
    """Stage name -> its instructions (the FROM line included)."""
    out: dict[str, list[tuple[str, str]]] = {}
    current = None
    for ins, args in instructions:
        if ins == "FROM":
            parts = args.split()
            current = parts[-1] if len(parts) >= 3 and parts[-2].upper() == "AS" else f"stage{len(out)}"
            out[current] = []
        if current is not None:
            out[current].append((ins, args))
    return out


def exec_form(args: str) -> list[str]:
    """A JSON-array (exec form) instruction argument."""
    return json.loads(args)


def load_yaml_documents(path: Path) -> list[dict]:
    return [doc for doc in yaml.safe_load_all(path.read_text()) if doc]


def dockerignore_excludes(path: str, patterns: list[str]) -> bool:
    """Docker's rule: the last pattern matching the path or one of its parent folders wins."""
    parts = path.split("/")
    candidates = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    excluded = False
    for pattern in patterns:
        negate = pattern.startswith("!")
        pattern = pattern.lstrip("!").rstrip("/")
        if any(fnmatch.fnmatchcase(c, pattern) for c in candidates):
            excluded = not negate
    return excluded


def gmflow_env_names(text: str) -> set[str]:
    """Every GMFLOW_* name a file mentions, commented-out examples included."""
    return set(re.findall(r"\bGMFLOW_[A-Z0-9_]+\b", text))


@pytest.fixture(scope="module")
def dockerfile() -> dict[str, list[tuple[str, str]]]:
    return stages(dockerfile_instructions(DOCKERFILE.read_text()))


@pytest.fixture(scope="module")
def runtime(dockerfile) -> list[tuple[str, str]]:
    return list(dockerfile.values())[-1]


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((REPO_ROOT / "docker-compose.yml").read_text())


@pytest.fixture(scope="module")
def k8s() -> dict[str, dict]:
    docs = [doc for path in sorted((DEPLOY / "k8s").glob("*.yaml")) if path.name != "kustomization.yaml"
            for doc in load_yaml_documents(path)]
    by_kind = {doc["kind"]: doc for doc in docs}
    assert len(by_kind) == len(docs), "one object per kind expected"
    return by_kind


def _env_of(instructions: list[tuple[str, str]]) -> dict[str, str]:
    env: dict[str, str] = {}
    for ins, args in instructions:
        if ins == "ENV":
            env.update(item.split("=", 1) for item in shlex.split(args))
    return env


# ----------------------------------------------------------------------------- Dockerfile


def test_dockerfile_is_multi_stage_on_pinned_slim_bookworm(dockerfile):
    text = DOCKERFILE.read_text()
    base = re.search(r"^ARG PYTHON_IMAGE=(\S+)$", text, re.M)
    assert base and base.group(1) == "python:3.11-slim-bookworm"
    assert list(dockerfile) == ["builder", "runtime"]
    for name, instructions in dockerfile.items():
        assert instructions[0][1].split()[0] == "${PYTHON_IMAGE}", name


def test_runtime_stage_runs_as_non_root_with_grpc_healthcheck(runtime, k8s):
    users = [args for ins, args in runtime if ins == "USER"]
    assert users, "the runtime stage must switch to a non-root user"
    uid = users[-1].split(":")[0]
    assert uid.isdigit() and int(uid) != 0
    pod_security = k8s["Deployment"]["spec"]["template"]["spec"]["securityContext"]
    assert pod_security["runAsNonRoot"] is True and pod_security["runAsUser"] == int(uid)

    (health,) = [args for ins, args in runtime if ins == "HEALTHCHECK"]
    command = exec_form(health.split(" CMD ", 1)[1])
    assert command[:3] == ["python", "-m", "service.healthprobe"]
    assert command[command.index("--service") + 1] == SERVICE_NAME

    (entry,) = [args for ins, args in runtime if ins == "ENTRYPOINT"]
    assert exec_form(entry) == ["gmflow", "serve"]
    exposed = {p for ins, args in runtime if ins == "EXPOSE" for p in args.split()}
    env = _env_of(runtime)
    assert {env["GMFLOW_PORT"], env["GMFLOW_METRICS_PORT"], env["GMFLOW_HEALTH_PORT"]} <= exposed
    assert int(env["GMFLOW_HEALTH_PORT"]) == ServerConfig().health_port  # where the probe looks by default


def test_runtime_stage_installs_no_torch_and_no_build_tools(runtime):
    text = " ".join(args for _, args in runtime).lower()
    for word in (*TRAINING_ONLY, "gcc", "build-essential", "[train", "[dev", "pip install"):
        assert word not in text, f"runtime stage mentions {word!r}"
    runs = [args for ins, args in runtime if ins == "RUN"]
    # Every package installation goes through the tested script; the rest is the user.
    assert all("gmflow-install-runtime" in run or run.startswith("useradd") for run in runs), runs


def test_runtime_dependencies_are_torch_free():
    project = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]
    names = {re.split(r"[<>=!~;\[ ]", dep, maxsplit=1)[0].lower() for dep in project["dependencies"]}
    assert names and not names & TRAINING_ONLY


def test_baked_model_and_objects_are_where_the_config_defaults_look(runtime, monkeypatch):
    env = _env_of(runtime)
    monkeypatch.setenv("GMFLOW_HOME", env["GMFLOW_HOME"])
    defaults = ServerConfig()
    copies = {args.split()[-1]: args.split()[-2] for ins, args in runtime if ins == "COPY" and "--from" not in args}
    assert copies.get(defaults.model) == "models/gmflow-small"
    assert copies.get(defaults.objects) == "objects/demo"


def test_dockerignore_sends_what_the_dockerfile_copies_and_nothing_heavy(dockerfile):
    patterns = [line.strip() for line in (REPO_ROOT / ".dockerignore").read_text().splitlines()
                if line.strip() and not line.startswith("#")]
    sources = [src for instructions in dockerfile.values() for ins, args in instructions
               if ins == "COPY" and "--from" not in args for src in args.split()[:-1] if not src.startswith("--")]
    assert "models/gmflow-small" in sources and "service" in sources
    for src in sources:
        probe = src if src.endswith((".toml", ".md", ".sh")) else f"{src}/some_file"
        assert not dockerignore_excludes(probe, patterns), f"{src} is copied but .dockerignore drops it"
    for served in ("manifest.json", "encoder.onnx", "step.onnx"):  # what service/model.py reads
        assert not dockerignore_excludes(f"models/gmflow-small/{served}", patterns), served
    for heavy in (".venv/bin/python", "data/shard_0.npz", "runs/x/ckpt.pt", "models/gmflow-small/checkpoint.pt",
                  "models/gmflow-small/eval-synth-v1/errors.npz", "models/gmflow-small/training_metrics.csv",
                  "service/__pycache__/server.cpython-311.pyc", "tests/test_deploy.py", ".git/HEAD"):
        assert dockerignore_excludes(heavy, patterns), f"{heavy} would be sent to the Docker daemon"


# ----------------------------------------------------------------------------- build script


def _script(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(INSTALL_SCRIPT), *args], capture_output=True, text=True, timeout=HANG_GUARD_S)


def _dockerfile_script_calls(dockerfile) -> list[list[str]]:
    """The install-script invocations of the Dockerfile's RUN lines, as argument lists."""
    calls = []
    for instructions in dockerfile.values():
        for ins, args in instructions:
            if ins != "RUN":
                continue
            for command in re.split(r"\s*&&\s*", re.sub(r"^--mount=\S+\s+", "", args)):
                words = shlex.split(command)
                if words and words[0] in ("gmflow-install-runtime", "scripts/install_runtime.sh"):
                    calls.append(words[1:])
    return calls


def test_install_script_parses_and_refuses_bad_usage():
    assert subprocess.run(["bash", "-n", str(INSTALL_SCRIPT)], timeout=HANG_GUARD_S).returncode == 0
    assert _script("no-such-step").returncode == 64
    assert _script("install", "only-one-argument").returncode == 64


def test_every_dockerfile_step_is_a_valid_script_call(dockerfile):
    calls = _dockerfile_script_calls(dockerfile)
    steps = {next(word for word in call if not word.startswith("--")) for call in calls}
    assert steps == {"wheels", "system-libs", "install", "verify"}
    for call in calls:
        result = _script("--dry-run", *call)
        assert result.returncode == 0, (call, result.stderr)
        assert result.stdout.startswith("+ "), call


def test_install_script_steps_are_offline_torch_free_and_install_the_gl_libs():
    wheels = _script("--dry-run", "wheels", "/src", "/wheels").stdout
    assert "pip wheel" in wheels and "/src" in wheels and "[" not in wheels  # no extras
    libs = _script("--dry-run", "--clean-apt", "system-libs").stdout
    for package in ("libosmesa6", "libgl1", "libegl1", "libegl-mesa0", "libgl1-mesa-dri", "libxrender1"):
        assert package in libs
    assert "--no-install-recommends" in libs and "rm -rf /var/lib/apt/lists" in libs
    assert "rm -rf" not in _script("--dry-run", "system-libs").stdout  # a developer machine keeps its lists
    install = _script("--dry-run", "install", "/wheels", "/opt/venv").stdout
    assert "--no-index" in install and "--without-pip" in install and "torch" not in install


# ----------------------------------------------------------------------------- configuration names


def test_deploy_files_only_use_real_config_variables():
    files = [DOCKERFILE, REPO_ROOT / "docker-compose.yml", *sorted((DEPLOY / "k8s").glob("*.yaml"))]
    for path in files:
        unknown = gmflow_env_names(path.read_text()) - CONFIG_ENV_NAMES - EXTRA_ENV_NAMES
        assert not unknown, f"{path.name}: {sorted(unknown)} are not ServerConfig fields"


def test_compose_and_k8s_environments_parse_as_server_config(compose, k8s):
    (container,) = k8s["Deployment"]["spec"]["template"]["spec"]["containers"]
    for env in (compose["services"]["refiner"]["environment"], {e["name"]: e["value"] for e in container["env"]}):
        cfg = config_from(environ=env)
        assert cfg.workers == int(env["GMFLOW_WORKERS"]) and cfg.ort_threads == int(env["GMFLOW_ORT_THREADS"])


# ----------------------------------------------------------------------------- compose


def _duration_s(text: str) -> float:
    return float(text.rstrip("s"))


def test_compose_runs_replicas_behind_envoy(compose):
    services = compose["services"]
    refiner = services["refiner"]
    assert refiner["deploy"]["replicas"] >= 2
    assert "ports" not in refiner and "container_name" not in refiner, "replicas cannot share host ports or names"
    assert refiner["healthcheck"]["test"][1:4] == ["python", "-m", "service.healthprobe"]
    grace = float(refiner["environment"]["GMFLOW_GRACE_S"])
    assert _duration_s(refiner["stop_grace_period"]) > grace

    for name, service in services.items():
        image = service.get("image", "")
        assert ":" in image and not image.endswith(":latest"), f"{name}: image {image!r} is not pinned"

    render = services["envoy-config"]["command"]
    assert render[:2] == ["python", "/deploy/render_envoy.py"]
    options = dict(arg.lstrip("-").split("=", 1) for arg in render[2:])
    assert options["discovery"] == "STRICT_DNS"
    assert options["upstream"] == f"refiner:{ServerConfig().port}"
    envoy = services["envoy"]
    assert envoy["depends_on"]["envoy-config"]["condition"] == "service_completed_successfully"
    config_path = envoy["command"][envoy["command"].index("-c") + 1]
    (mount,) = [v for v in envoy["volumes"] if v.startswith("envoy-config:")]
    assert config_path.startswith(mount.split(":")[1])
    assert Path(options["output"]).name == Path(config_path).name
    listen_port = options["listen"].rsplit(":", 1)[1]
    assert f"{listen_port}:{listen_port}" in envoy["ports"]


def test_the_template_cache_is_writable_where_the_root_filesystem_is_not(runtime, k8s):
    """The image's GMFLOW_TEMPLATE_CACHE is made for its user, and the pod, whose root
    filesystem is read-only, mounts a volume there: the one folder the server writes."""
    folder = _env_of(runtime)["GMFLOW_TEMPLATE_CACHE"]
    uid = [args for ins, args in runtime if ins == "USER"][-1].split(":")[0]
    assert any(ins == "RUN" and f"install -d -o {uid} -g {uid} {folder}" in args for ins, args in runtime)
    pod = k8s["Deployment"]["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    assert container["securityContext"]["readOnlyRootFilesystem"] is True
    (mount,) = [m for m in container["volumeMounts"] if m["mountPath"] == folder]
    assert not mount.get("readOnly", False)
    assert mount["name"] in {v["name"] for v in pod["volumes"]}


def test_compose_mounts_exist_and_user_data_is_documented(compose):
    for name, service in compose["services"].items():
        for volume in service.get("volumes", []):
            source = volume.split(":")[0]
            if source.startswith("./"):
                assert (REPO_ROOT / source).exists(), f"{name} mounts missing {source}"
    text = (REPO_ROOT / "docker-compose.yml").read_text()
    assert re.search(r"^\s*# - \./[\w-]+:/data/objects:ro$", text, re.M)
    assert re.search(r"^\s*# - \./[\w-]+:/data/model:ro$", text, re.M)
    assert "# GMFLOW_OBJECTS: /data/objects" in text and "# GMFLOW_MODEL: /data/model" in text


def test_prometheus_scrapes_every_replica_and_envoy(compose):
    prometheus = yaml.safe_load((DEPLOY / "prometheus.yml").read_text())
    jobs = {job["job_name"]: job for job in prometheus["scrape_configs"]}
    (dns_sd,) = jobs["gmflow-refiner"]["dns_sd_configs"]
    assert dns_sd["names"] == ["refiner"] and dns_sd["type"] == "A"
    assert dns_sd["port"] == ServerConfig().metrics_port
    admin = dict(a.lstrip("-").split("=", 1) for a in compose["services"]["envoy-config"]["command"][2:])["admin"]
    assert jobs["envoy"]["static_configs"][0]["targets"] == [f"envoy:{admin.rsplit(':', 1)[1]}"]
    assert jobs["envoy"]["metrics_path"] == "/stats/prometheus"


# ----------------------------------------------------------------------------- Kubernetes


def test_k8s_deployment_probes_are_native_grpc_on_the_health_port(k8s):
    pod = k8s["Deployment"]["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    defaults = ServerConfig()
    assert ports == {"grpc": defaults.port, "metrics": defaults.metrics_port, "health": defaults.health_port}
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert container[probe]["grpc"]["port"] == ports["health"], probe
    assert container["readinessProbe"]["grpc"]["service"] == SERVICE_NAME
    assert container["startupProbe"]["grpc"]["service"] == SERVICE_NAME
    env = {e["name"]: e["value"] for e in container["env"]}
    assert pod["terminationGracePeriodSeconds"] > float(env["GMFLOW_GRACE_S"])


def _mebibytes(quantity: str) -> float:
    units = {"Mi": 1, "Gi": 1024}
    return float(quantity[:-2]) * units[quantity[-2:]]


def test_k8s_resources_service_hpa_and_pdb_fit_together(k8s):
    deployment = k8s["Deployment"]
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    (container,) = deployment["spec"]["template"]["spec"]["containers"]
    resources = container["resources"]
    assert float(resources["requests"]["cpu"]) >= 1
    assert _mebibytes(resources["limits"]["memory"]) >= _mebibytes(resources["requests"]["memory"]) >= 512

    service = k8s["Service"]
    assert service["spec"]["clusterIP"] == "None", "headless: per-request balancing in the client or Envoy"
    assert service["spec"]["selector"].items() <= labels.items()
    # Every port but health, which only the kubelet asks, on the pod itself.
    assert {p["targetPort"] for p in service["spec"]["ports"]} == {p["name"] for p in container["ports"]} - {"health"}

    hpa = k8s["HorizontalPodAutoscaler"]["spec"]
    assert hpa["scaleTargetRef"]["name"] == deployment["metadata"]["name"]
    assert 2 <= hpa["minReplicas"] < hpa["maxReplicas"]
    assert k8s["PodDisruptionBudget"]["spec"]["selector"]["matchLabels"].items() <= labels.items()

    kustomization = yaml.safe_load((DEPLOY / "k8s" / "kustomization.yaml").read_text())
    on_disk = {p.name for p in (DEPLOY / "k8s").glob("*.yaml")} - {"kustomization.yaml"}
    assert set(kustomization["resources"]) == on_disk


# ----------------------------------------------------------------------------- Grafana


def dashboard_exprs() -> list[str]:
    dashboard = json.loads((DEPLOY / "grafana" / "dashboards" / "gmflow.json").read_text())
    return [target["expr"] for panel in dashboard["panels"] for target in panel["targets"]]


def metric_names(expr: str) -> set[str]:
    """Metric names in a PromQL expression (label matchers and by/without lists removed)."""
    bare = re.sub(r"\{[^}]*\}", "", expr)
    bare = re.sub(r"\b(by|without)\s*\([^)]*\)", "", bare)
    return set(re.findall(r"\b(?:gmflow|grpc|envoy)_[a-z0-9_]+\b", bare))


def test_grafana_provisioning_points_at_the_dashboard_and_datasource(compose):
    datasource = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yaml").read_text())
    (source,) = datasource["datasources"]
    provider = yaml.safe_load((DEPLOY / "grafana/provisioning/dashboards/gmflow.yaml").read_text())["providers"][0]
    mounts = dict(v.split(":")[:2] for v in compose["services"]["grafana"]["volumes"])
    assert mounts["./deploy/grafana/dashboards"] == provider["options"]["path"]
    assert source["url"] == "http://prometheus:9090"
    dashboard = json.loads((DEPLOY / "grafana" / "dashboards" / "gmflow.json").read_text())
    assert {panel["datasource"]["uid"] for panel in dashboard["panels"]} == {source["uid"]}
    assert len(dashboard_exprs()) >= 8


def test_dashboard_queries_name_metrics_the_server_exports(server, demo_catalog):
    """Every gmflow_/grpc_ metric the dashboard plots exists on a live server's endpoint
    (the envoy_ ones are checked against a live Envoy in tests/test_envoy.py)."""
    (scene,) = make_scenes(demo_catalog, 1, seed=3)
    with grpc.insecure_channel(server.target) as channel:
        refiner_pb2_grpc.PoseRefinerStub(channel).RefinePose(refine_request(scene, iterations=1), timeout=60)
    exported = scrape_metrics(server.metrics_url).names()
    wanted = {name for expr in dashboard_exprs() for name in metric_names(expr) if not name.startswith("envoy_")}
    assert wanted, "the dashboard plots no server metric"
    assert not wanted - exported, f"dashboard queries metrics the server does not export: {sorted(wanted - exported)}"


# ----------------------------------------------------------------------------- health probe


def test_healthprobe_exits_zero_on_a_serving_server(server):
    for service in (SERVICE_NAME, ""):
        result = run_healthprobe("--target", server.target, "--service", service)
        assert result.returncode == 0, result.stderr
        assert "SERVING" in result.stdout


def test_healthprobe_fails_on_unknown_service_and_closed_port(server):
    unknown = run_healthprobe("--target", server.target, "--service", "no.such.Service")
    assert unknown.returncode == 1 and "NOT_FOUND" in unknown.stderr
    closed = run_healthprobe("--target", f"127.0.0.1:{closed_port()}", "--timeout", "2")
    assert closed.returncode == 1 and "UNAVAILABLE" in closed.stderr


def test_healthprobe_stays_light():
    """The probe runs every few seconds in every container: grpc only, no numpy/torch/ORT."""
    code = ("import sys, service.healthprobe; "
            "print(sorted(m for m in ('numpy', 'torch', 'onnxruntime', 'cv2') if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=HANG_GUARD_S,
                            cwd=REPO_ROOT)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"
