"""scripts/image.sh and scripts/image_check.py without buildah: the commands a dry run prints
(the stand-in base's recipe, the build, the container test), argument handling, and the report
written from what a test run gathers.  The real build and run is ``make image-test``."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from scripts import image_check, run_record
from tests.support import REPO_ROOT

IMAGE_SCRIPT = REPO_ROOT / "scripts" / "image.sh"
HANG_GUARD_S = 60
BASE = "localhost/gmflow-python-standin:3.11-slim-bookworm"


def image_script(*args: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(IMAGE_SCRIPT), *args], capture_output=True, text=True, timeout=HANG_GUARD_S,
                          env={**os.environ, **env})


def commands(*args: str, **env: str) -> list[str]:
    """The commands a dry run prints, without their "+ " prefix."""
    result = image_script("--dry-run", *args, **env)
    assert result.returncode == 0, result.stderr
    return [line[2:] for line in result.stdout.splitlines() if line.startswith("+ ")]


def only(lines: list[str], word: str) -> str:
    (line,) = [line for line in lines if word in line]
    return line


@pytest.fixture()
def cache(tmp_path) -> str:
    return str(tmp_path / "cache")


# ----------------------------------------------------------------------------- image.sh


def test_script_parses_and_refuses_bad_usage():
    assert subprocess.run(["bash", "-n", str(IMAGE_SCRIPT)], timeout=HANG_GUARD_S).returncode == 0
    assert image_script().returncode == 64
    assert image_script("--dry-run", "no-such-verb").returncode == 64
    assert image_script("--no-such-flag", "base").returncode == 64
    # A bad verb anywhere is refused before anything runs.
    refused = image_script("--dry-run", "base", "nonsense")
    assert refused.returncode == 64 and "+ " not in refused.stdout


def test_base_recipe_is_debian_minbase_with_debians_python(cache):
    lines = commands("base", GMFLOW_IMAGE_CACHE=cache)
    debootstrap = only(lines, "debootstrap")
    assert "--variant=minbase" in debootstrap and " bookworm " in debootstrap
    included = debootstrap.split("--include=")[1].split()[0].split(",")
    assert {"python3.11", "python3-pip", "python3-venv", "ca-certificates"} <= set(included)
    assert debootstrap.split()[-1] == f"{cache}/base-rootfs"  # no mirror given: debootstrap's default
    mirrored = only(commands("base", GMFLOW_IMAGE_CACHE=cache, DEBIAN_MIRROR="http://mirror.invalid/debian"),
                    "debootstrap")
    assert mirrored.split()[-1] == "http://mirror.invalid/debian"


def test_base_is_laid_out_like_the_official_python_image(cache):
    """Where the Dockerfile relies on python:3.11-slim-bookworm: python/python3/pip/pip3 in
    /usr/local/bin, that first on PATH, pip free to install, a docker-format image."""
    lines = commands("base", GMFLOW_IMAGE_CACHE=cache)
    rootfs = f"{cache}/base-rootfs"
    for name, target in (("python", "/usr/bin/python3.11"), ("python3", "/usr/bin/python3.11"),
                         ("pip", "/usr/bin/pip3"), ("pip3", "/usr/bin/pip3")):
        assert f"ln -sf {target} {rootfs}/usr/local/bin/{name}" in lines
    assert f"rm -f {rootfs}/usr/lib/python3.11/EXTERNALLY-MANAGED" in lines
    config = only(lines, " config ")
    path = config.split("--env PATH=")[1].split()[0].split(":")
    assert path[0] == "/usr/local/bin" and path.index("/usr/local/bin") < path.index("/usr/bin")
    assert "--env LANG=C.UTF-8" in config and "--env PYTHON_VERSION=" in config and "--cmd python3" in config
    commit = only(lines, " commit ")
    assert "--format docker" in commit and commit.endswith(BASE)
    # Nothing of the host's package lists or caches comes along.
    assert any("var/lib/apt/lists" in line and "-delete" in line for line in lines)


def test_every_buildah_call_uses_the_cache_storage_and_vfs(cache):
    lines = commands("base", "build", "test", GMFLOW_IMAGE_CACHE=cache)
    calls = [line for line in lines if line.startswith("buildah ")]
    assert len(calls) >= 10
    for call in calls:
        assert f"--root {cache}/storage" in call and "--storage-driver vfs" in call, call


def test_build_runs_the_dockerfile_in_docker_format_on_the_local_base(cache):
    lines = commands("build", GMFLOW_IMAGE_CACHE=cache, CA_BUNDLE="")
    bud = only(lines, " bud ")
    # The OCI format has no HEALTHCHECK: docker format keeps it.
    # --no-cache: buildah 1.28 reuses a stale `RUN --mount=...,from=builder` layer otherwise.
    for flag in ("--format docker", "--isolation chroot", "--layers", "--no-cache", "--pull=never",
                 f"--build-arg PYTHON_IMAGE={BASE}",
                 f"--file {REPO_ROOT}/Dockerfile", "--tag gmflow-refiner:0.1.0"):
        assert flag in bud, flag
    assert bud.endswith(str(REPO_ROOT)) and "--volume" not in bud
    assert lines.index(only(lines, "debootstrap")) < lines.index(bud)  # the base first, when missing
    assert "--force-rm" in bud and lines.index(only(lines, " rmi --prune")) > lines.index(bud)
    with_ca = only(commands("build", GMFLOW_IMAGE_CACHE=cache, CA_BUNDLE="/tmp/ca.pem"), " bud ")
    assert "--volume /tmp/ca.pem:/etc/ssl/certs/ca-certificates.crt:ro" in with_ca


def test_one_run_builds_the_base_once(cache):
    lines = commands("base", "build", GMFLOW_IMAGE_CACHE=cache)
    assert sum("debootstrap" in line for line in lines) == 1


def test_container_test_runs_the_image_as_written_then_stops_it_with_sigterm(cache, tmp_path):
    report = tmp_path / "image_build.md"
    lines = commands("test", GMFLOW_IMAGE_CACHE=cache, REPORT=str(report))
    steps = ["from --pull=never", "run --isolation chroot gmflow-image-test -- <Entrypoint> <Cmd>",
             "-- <Healthcheck.Test>", "scripts.image_check probe", "vfs mount gmflow-image-test",
             "find_spec(\"torch\")", "GMFLOW_TEMPLATE_CACHE", "kill -TERM", "push", "scripts.image_check report"]
    positions = [lines.index(only(lines, step)) for step in steps]
    assert positions == sorted(positions), lines
    assert f"--output {report}" in only(lines, "scripts.image_check report")


# ----------------------------------------------------------------------------- image_check


def test_layer_steps_name_the_final_stages_copy_and_run_lines():
    steps = image_check.layer_steps((REPO_ROOT / "Dockerfile").read_text(), 7)
    assert steps[0] == "base image"
    assert steps[1].startswith("COPY --chmod=0755 scripts/install_runtime.sh")
    assert steps[2] == "RUN gmflow-install-runtime --clean-apt system-libs"
    assert steps[-1].startswith("RUN useradd --system --uid 10001")
    assert all(len(step) <= 100 for step in steps)


def test_lifecycle_log_reads_json_and_plain_lines():
    log = "\n".join([json.dumps({"msg": "ready: model m, 6 objects"}), "warning: unrelated",
                     json.dumps({"msg": "signal SIGTERM: draining (grace 10.0 s)"}), "stopped"])
    assert image_check.lifecycle_log(log) == ["ready: model m, 6 objects", "signal SIGTERM: draining (grace 10.0 s)",
                                              "stopped"]


GOOD_FACTS = {"healthcheck_command": "python -m service.healthprobe", "healthcheck_passed_after_s": "4",
              "serve_uid": "10001", "compilers": "", "torch_files": "", "torch_importable": "None",
              "sigterm_exit_code": "0", "sigterm_exit_after_s": "1.5", "template_files": "6", "demo_objects": "6"}


def test_contents_checks_pass_and_fail_on_what_they_should():
    config = {"User": "10001:10001"}
    assert all(c["passed"] for c in image_check.contents_checks(GOOD_FACTS, config, 10.0).values())
    bad = {**GOOD_FACTS, "serve_uid": "0", "compilers": "/usr/bin/gcc", "torch_importable": "ModuleSpec(torch)",
           "sigterm_exit_code": "1", "template_files": "0"}
    failed = {name for name, c in image_check.contents_checks(bad, config, 10.0).items() if not c["passed"]}
    assert failed == {"non_root", "no_compiler", "no_torch", "sigterm_drains", "template_cache"}
    no_objects = {**GOOD_FACTS, "template_files": "0", "demo_objects": "0"}  # nothing to build: nothing shown
    assert not image_check.contents_checks(no_objects, config, 10.0)["template_cache"]["passed"]
    slow = {**GOOD_FACTS, "sigterm_exit_after_s": "30"}
    assert not image_check.contents_checks(slow, config, 10.0)["sigterm_drains"]["passed"]
    unhealthy = {k: v for k, v in GOOD_FACTS.items() if k != "healthcheck_passed_after_s"}
    assert not image_check.contents_checks(unhealthy, config, 10.0)["healthcheck"]["passed"]
    assert not image_check.contents_checks(GOOD_FACTS, {"User": "0:0"}, 10.0)["non_root"]["passed"]


def fake_test_run(work: Path, storage: Path, probe_passed: bool = True) -> None:
    """What image.sh leaves in its work folder, for a two-layer image."""
    work.mkdir()
    digests = ["sha256:aa", "sha256:bb"]
    inspect = {"FromImageID": "0123456789abcdef",
               "Docker": {"config": {"User": "10001:10001", "Entrypoint": ["gmflow", "serve"],
                                     "ExposedPorts": {"50051/tcp": {}}, "Env": ["GMFLOW_PORT=50051"],
                                     "Healthcheck": {"Test": ["CMD", "python", "-m", "service.healthprobe"]}},
                          "rootfs": {"diff_ids": digests}, "history": []}}
    (work / "inspect.json").write_text(json.dumps(inspect))
    (work / "facts.env").write_text("".join(f"{k}={v}\n" for k, v in GOOD_FACTS.items()))
    (work / "probe.json").write_text(json.dumps({"list_objects": {"passed": probe_passed, "object_ids": ["1"]}}))
    (work / "pushed").mkdir()
    (work / "pushed" / "manifest.json").write_text(json.dumps({"layers": [{"size": 80_000_000}, {"size": 5_000}]}))
    (work / "serve.log").write_text(json.dumps({"msg": "stopped"}) + "\n")
    (storage / "vfs-layers").mkdir(parents=True)
    (storage / "vfs-layers" / "layers.json").write_text(json.dumps(
        [{"diff-digest": "sha256:aa", "diff-size": 200_000_000}, {"diff-digest": "sha256:bb", "diff-size": 10_000}]))


def test_report_gives_size_layers_checks_and_the_run(tmp_path):
    work, storage = tmp_path / "work", tmp_path / "storage"
    fake_test_run(work, storage)
    dockerfile = tmp_path / "Dockerfile"
    dockerfile.write_text("FROM base AS runtime\nRUN useradd \\\n  gmflow\nUSER 10001\n")
    output = tmp_path / "results" / "image_build.md"
    code = image_check.main(["report", "--work", str(work), "--image", "gmflow-refiner:0.1.0", "--base", BASE,
                             "--storage", str(storage), "--dockerfile", str(dockerfile), "--command", "make image-test",
                             "--output", str(output)])
    assert code == 0
    data = json.loads(output.with_suffix(".json").read_text())
    assert data["size_bytes"] == 200_010_000 and data["compressed_bytes"] == 80_005_000
    assert [layer["step"] for layer in data["layers"]] == ["base image", "RUN useradd gmflow"]
    assert data["run"]["command"] == "make image-test" and data["run"]["machine"]["cores"] >= 1
    assert data["server_log"] == ["stopped"]
    text = output.read_text()
    assert "200 MB uncompressed, 80 MB compressed" in text and "| non_root | pass |" in text
    assert "`make image-test`" in text and "**FAIL**" not in text


def test_report_exits_1_and_says_which_check_failed(tmp_path, capsys):
    work, storage = tmp_path / "work", tmp_path / "storage"
    fake_test_run(work, storage, probe_passed=False)
    output = tmp_path / "image_build.md"
    code = image_check.main(["report", "--work", str(work), "--image", "i", "--base", "b", "--storage", str(storage),
                             "--output", str(output)])
    assert code == 1 and "list_objects" in capsys.readouterr().out
    assert "| list_objects | **FAIL** |" in output.read_text()


# ----------------------------------------------------------------------------- run_record


def test_run_record_header_and_files(tmp_path):
    run = run_record.record("make reliability")
    assert set(run) == {"date", "commit", "machine", "command"} and run["date"].endswith("UTC")
    assert run["commit"] == "unknown" or len(run["commit"].split("+")[0]) == 12
    header = "\n".join(run_record.header_markdown("Title", run))
    assert header.startswith("# Title") and "`make reliability`" in header and f"{run['machine']['cores']} cores" in header
    json_path = run_record.write_result(tmp_path / "deep" / "r.md", "# r", {"a": 1})
    assert (tmp_path / "deep" / "r.md").read_text() == "# r\n" and json.loads(json_path.read_text()) == {"a": 1}
