"""``gmflow refine`` and ``gmflow demo`` end to end, as a user runs them (subprocesses)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from gmflow.v1 import refiner_pb2 as pb
from gmflow.v1 import refiner_pb2_grpc as pb_grpc
from service.client import pose_array
from tests.support import DEMO_OBJECTS, REPO_ROOT, encode_image, make_scenes, refine_request

SERVER_WORKERS = 1  # the conftest server fixture: one worker, calls run one at a time

CLI_TIMEOUT_S = 180
REFINED_COLOUR_RGB = (60, 255, 60)  # service.cli draws the refined outline in this colour


def gmflow(*args: str, timeout_s: float = CLI_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=timeout_s)


def parse_json_output(result: subprocess.CompletedProcess) -> dict:
    assert result.returncode == 0, f"exit {result.returncode}\n{result.stdout}\n{result.stderr[-3000:]}"
    return json.loads(result.stdout)


def read_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None, f"{path} is not a readable image"
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def has_colour(image: np.ndarray, rgb: tuple[int, int, int], tolerance: int = 10) -> bool:
    return bool((np.abs(image.astype(int) - np.array(rgb)).max(axis=-1) <= tolerance).any())


@pytest.fixture(scope="module")
def scene(demo_catalog):
    return make_scenes(demo_catalog, 1, seed=31)[0]


@pytest.fixture()
def scene_files(tmp_path, scene) -> tuple[Path, Path]:
    image_path, pose_path = tmp_path / "scene.png", tmp_path / "pose.json"
    image_path.write_bytes(encode_image(scene.image, ".png"))
    pose0 = scene.poses_init[0]
    pose_path.write_text(json.dumps({"rotation": pose0[:3, :3].reshape(-1).tolist(), "translation": pose0[:3, 3].tolist()}))
    return image_path, pose_path


def intrinsics_flags(K: np.ndarray) -> list[str]:
    return ["--fx", str(K[0, 0]), "--fy", str(K[1, 1]), "--cx", str(K[0, 2]), "--cy", str(K[1, 2])]


def test_refine_prints_the_refined_pose_and_writes_an_overlay(server, scene, scene_files, tmp_path):
    image_path, pose_path = scene_files
    overlay = tmp_path / "overlay.png"
    out = parse_json_output(gmflow(
        "refine", "--target", server.target, "--image", str(image_path), "--object", scene.object_ids[0],
        "--pose", f"@{pose_path}", *intrinsics_flags(scene.K), "--iterations", "3", "--trace",
        "--overlay", str(overlay), "--objects", str(DEMO_OBJECTS)))
    assert out["object_id"] == scene.object_ids[0]
    assert out["iterations"] == 3 and len(out["trace"]) == 3
    assert 0.0 <= out["score"] <= 1.0
    assert out["timings_ms"]["total_ms"] > 0 and out["request_id"]
    pose = np.eye(4)
    pose[:3, :3] = np.reshape(out["pose"]["rotation"], (3, 3))
    pose[:3, 3] = out["pose"]["translation"]

    # The CLI's answer is the server's answer for the same file and pose.
    with server.channel() as channel:
        direct = pb_grpc.PoseRefinerStub(channel).RefinePose(
            refine_request(scene, image=pb.Image(encoded=image_path.read_bytes()), iterations=3), timeout=30)
    np.testing.assert_allclose(pose, pose_array(direct.pose), atol=1e-9)

    drawn = read_rgb(overlay)
    assert drawn.shape == scene.image.shape
    assert (drawn != scene.image).any(axis=-1).sum() > 100  # outlines were drawn
    assert has_colour(drawn, REFINED_COLOUR_RGB)


def test_refine_accepts_an_inline_4x4_pose(server, scene, scene_files):
    image_path, pose_path = scene_files
    from_file = parse_json_output(gmflow(
        "refine", "--target", server.target, "--image", str(image_path), "--object", scene.object_ids[0],
        "--pose", f"@{pose_path}", *intrinsics_flags(scene.K)))
    inline = parse_json_output(gmflow(
        "refine", "--target", server.target, "--image", str(image_path), "--object", scene.object_ids[0],
        "--pose", json.dumps(scene.poses_init[0].tolist()), *intrinsics_flags(scene.K)))
    np.testing.assert_allclose(inline["pose"]["rotation"], from_file["pose"]["rotation"], atol=1e-9)
    np.testing.assert_allclose(inline["pose"]["translation"], from_file["pose"]["translation"], atol=1e-9)


def test_refine_passes_the_polish_flag_through(server, scene, scene_files):
    image_path, pose_path = scene_files
    args = ("refine", "--target", server.target, "--image", str(image_path), "--object", scene.object_ids[0],
            "--pose", f"@{pose_path}", *intrinsics_flags(scene.K))
    plain = parse_json_output(gmflow(*args))
    polished = parse_json_output(gmflow(*args, "--polish-iterations", "1"))
    assert plain["polish_updates"] == 0 and plain["timings_ms"]["polish_ms"] == 0
    assert polished["polish_updates"] in (0, 1) and polished["timings_ms"]["polish_ms"] > 0


def test_refine_fails_with_the_status_for_an_unknown_object(server, scene, scene_files):
    image_path, pose_path = scene_files
    result = gmflow("refine", "--target", server.target, "--image", str(image_path), "--object", "4040",
                    "--pose", f"@{pose_path}", *intrinsics_flags(scene.K))
    assert result.returncode != 0
    assert "NOT_FOUND" in result.stderr and "4040" in result.stderr


def _check_demo_report(report: dict, overlay: Path) -> None:
    for key in ("before", "after"):
        errors = report[key]
        assert np.isfinite([errors["add_mm"], errors["rotation_deg"], errors["translation_mm"]]).all()
    assert report["before"]["add_mm"] > 0  # the demo really perturbed the pose
    assert report["iterations"] > 0 and 0.0 <= report["score"] <= 1.0
    image = read_rgb(overlay)
    assert image.shape == (480, 640, 3)
    assert has_colour(image, REFINED_COLOUR_RGB)


def test_demo_against_a_running_server(server, tmp_path):
    overlay = tmp_path / "demo.png"
    report = parse_json_output(gmflow("demo", "--target", server.target, "--seed", "4", "--object", "3",
                                      "--overlay", str(overlay)))
    assert report["object_id"] == "3"
    _check_demo_report(report, overlay)


def test_demo_starts_its_own_server(shipped_model_dir, tmp_path):
    overlay = tmp_path / "demo.png"
    report = parse_json_output(gmflow("demo", "--start-server", "--model", str(shipped_model_dir), "--seed", "2",
                                      "--overlay", str(overlay)))
    _check_demo_report(report, overlay)


def test_bench_service_measures_a_server_it_starts(tmp_path: Path) -> None:
    """``gmflow bench service`` starts ``gmflow serve`` with the flags it is given (here the
    head readout), measures latency and a one-level sweep through gRPC, and reports the stage
    breakdown from the server's metrics; a smoke run, so what it measures is checked, not how
    fast."""
    out = tmp_path / "service.json"
    result = gmflow("bench", "service", "--pose-readout", "head", "--scenes", "2", "--latency-iterations", "2",
                    "--latency-requests", "3", "--concurrency-levels", "1", "--sweep-iterations", "2",
                    "--sweep-duration", "1", "--warmup", "1", "--json", str(out), timeout_s=300)
    assert result.returncode == 0, f"{result.stdout}\n{result.stderr[-3000:]}"
    report = json.loads(out.read_text())
    assert "pose readout head" in report["server_config"] and "pose readout head" in result.stdout
    (latency,) = report["latency"]
    assert latency["iterations"] == 2 and latency["count"] == latency["ok"] == 3 and latency["errors"] == 0
    stages = latency["stages"]
    assert stages["step"]["mean_ms"] > 0 and stages["server_total[RefinePose]"]["count"] >= 3
    assert stages.get("align", {"mean_ms": 0.0})["mean_ms"] == 0.0  # the head readout: no alignment
    (sweep,) = report["sweep"]
    assert sweep["concurrency"] == 1 and sweep["ok"] >= 1 and sweep["errors"] == 0
    assert report["server_memory"]["hwm_mib"] > 0


def test_bench_pipeline_reports_every_stage_for_both_runtimes(tmp_path: Path, shipped_model_dir: Path) -> None:
    """``gmflow bench pipeline`` runs on the shipped model and writes every row it prints;
    a smoke run (2 repeats): what it measures is checked, not how fast."""
    out = tmp_path / "bench.json"
    result = gmflow("bench", "pipeline", "--repeats", "2", "--warmup", "1", "--iterations", "1", "2",
                    "--passes", "2", "--polish", "1", "--readouts", "head", "flow_pnp_visible_aligned",
                    "--json", str(out), timeout_s=300)
    assert result.returncode == 0, f"{result.stdout}\n{result.stderr[-3000:]}"
    report = json.loads(out.read_text())
    stages = report["stages"]
    # Every row is timed over the requested repeats.  How the times compare (N = 2 against
    # N = 1, ORT against eager) is the benchmark's business: 2 repeats are too few to order them
    # reliably on a busy machine (22.4 ms for N = 2 against 24.2 for N = 1 was seen in CI).
    for shared in ("decode", "decode_jpeg", "crop", "render"):
        assert stages[shared]["shared"]["median_ms"] > 0 and stages[shared]["shared"]["runs"] == 2
    for stage in ("encode", "step", "projection", "end_to_end_N1", "end_to_end_N2"):
        for runtime in ("onnxruntime", "pytorch"):
            row = stages[stage][runtime]
            assert row["median_ms"] > 0 and row["p90_ms"] >= row["median_ms"] and row["runs"] == 2
    assert report["compute"]["encoder"]["gflop"] > report["compute"]["step"]["gflop"] > 0
    assert report["matmul_peak_gflops"] > 0
    # the shipped checkpoint is the one the model was exported from; the only warning is that the
    # eager twin reports the head's pose while the service path reads out the manifest's
    assert report["pose_readout"] == json.loads((shipped_model_dir / "manifest.json").read_text())["pose_readout"]
    assert len(report["warnings"]) == 1 and "eager twin" in report["warnings"][0], report["warnings"]
    assert "end-to-end N=2" in result.stdout and "decode JPEG" in result.stdout
    passes = stages["end_to_end_N1_passes2"]  # the service's two-pass mode: ORT only
    assert set(passes) == {"onnxruntime"} and passes["onnxruntime"]["runs"] == 2
    assert "end-to-end N=1, passes 2" in result.stdout
    for key in ("end_to_end_N1_polish1", "end_to_end_N1_passes2_polish1"):  # the polish after 1 and 2 passes
        assert set(stages[key]) == {"onnxruntime"} and stages[key]["onnxruntime"]["runs"] == 2
    assert "end-to-end N=1, passes 2, polish 1" in result.stdout
    # the readouts' end-to-end rows, at the first --iterations
    assert list(report["readouts"]) == ["head", "flow_pnp_visible_aligned"] and report["readout_iterations"] == 1
    assert all(row["runs"] == 2 and row["median_ms"] > 0 for row in report["readouts"].values())
    assert "End-to-end N=1 by pose readout" in result.stdout and "flow_pnp_visible_aligned" in result.stdout
