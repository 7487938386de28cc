"""The calibrated score (``service.calibration``): calibrated on held-out training-split samples,
monotone on controlled cases, and its parameters validated when the model loads."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from model_export.calibrate import Labels, RecordingScorer, load_table, write
from model_export.evaluation.calibration import expected_calibration_error, reliability_table
from model_export.evaluation.objects import synthetic_objects
from model_export.evaluation.report import auroc
from model_export.evaluation.templates import BenchmarkTemplates
from service import geometry as geo
from service.calibration import (CALIBRATED_KIND, CALIBRATION_FILE, CONSISTENCY_KIND, CalibratedScorer,
                                 ScoreCalibration, make_scorer)
from service.contour_stage import ContourStage
from service.contour_templates import TEMPLATE_RENDER_PX, mesh_templates, renderer_depth
from service.errors import ModelError
from service.model import OnnxRefinerModel
from service.pipeline import RefinementLoop, RefineTarget, prepare_rendered, score_inputs
from service.readout import make_readout
from service.rendering import FIXED_LIGHTING, Renderer, SceneItem
from service.score_features import FEATURE_NAMES, POSE_FEATURES
from tests.support import ServerProcess, make_scenes

CHECK_DIR = "eval-calibration-check"  # in the model folder: the held-out feature table and a few of its samples
MAX_ECE = 0.05  # the bound, on samples the calibration was not fitted on
MIN_AUROC = 0.75  # below what it measures on them (docs/api.md "Score"): a regression guard


@pytest.fixture(scope="module")
def calibration(shipped_model_dir) -> ScoreCalibration:
    return ScoreCalibration.load(shipped_model_dir / CALIBRATION_FILE)


@pytest.fixture(scope="module")
def held_out(shipped_model_dir) -> dict[str, np.ndarray]:
    return load_table(str(shipped_model_dir / CHECK_DIR / "features.npz"))


@pytest.fixture(scope="module")
def model(shipped_model_dir) -> OnnxRefinerModel:
    return OnnxRefinerModel(shipped_model_dir, intra_op_threads=1)


def test_the_score_is_calibrated_on_samples_it_was_not_fitted_on(calibration, held_out):
    """ECE (10 equal-width bins) of the shipped calibration, computed by the evaluation's own
    function, on training-split samples rendered from seeds the fit never saw."""
    assert not set(held_out["seeds"].tolist()) & set(calibration.record["fitted_on"]["seeds"])
    correct = Labels.of(held_out).correct
    score = CalibratedScorer(calibration).probabilities(held_out["features"])["correct"]
    ece = expected_calibration_error(score, correct)
    rows = reliability_table(score, correct)
    assert ece <= MAX_ECE, f"ECE {ece:.3f} on {len(score)} held-out samples; reliability {rows}"
    assert auroc(score, correct) >= MIN_AUROC
    assert sum(r["count"] for r in rows) == len(score)


def test_the_held_out_table_is_what_the_score_stage_computes(model, held_out, shipped_model_dir):
    """The first rows of the held-out table again, from their stored crops, through the loop."""
    with np.load(shipped_model_dir / CHECK_DIR / "samples.npz") as z:
        samples = {k: z[k] for k in z.files}
    recorder = RecordingScorer()
    loop = RefinementLoop(model, str(held_out["pose_readout"]), scorer=recorder)
    templates = None
    if loop.readout.needs_contour_templates:  # the shapes' meshes, from the generator that made them
        templates = BenchmarkTemplates(synthetic_objects(samples))
    prepared = [prepare_rendered(RefineTarget("0", samples["pose_init"][i].astype(np.float64),
                                              symmetric=bool(samples["symmetric"][i])),
                                 samples["K_crop"][i].astype(np.float64), samples["target"][i], samples["source"][i],
                                 samples["source_depth"][i],
                                 contour_templates=templates.get(int(samples["shape_seed"][i])) if templates else None)
                for i in range(len(samples["pose_init"]))]
    if templates is not None:
        templates.close()
    loop.iterate(prepared, int(held_out["iterations"]))
    rows = [int(np.flatnonzero((held_out["source"] == s) & (held_out["index"] == i))[0])
            for s, i in zip(samples["table_source"], samples["table_index"])]
    # The table was recorded on an AVX2 machine; other CPUs (AVX-512 kernels in onnxruntime, the
    # software rasteriser's JIT) differ in float32's last bits, and the contour stage's Newton
    # steps carry that to ~1e-3 of its features (measured: 2e-3 relative at most, 1e-4 elsewhere).
    # A feature computed from other inputs than the served ones is off by far more.
    np.testing.assert_allclose(np.stack(recorder.features), held_out["features"][rows], rtol=1e-2, atol=1e-3)


@pytest.fixture(scope="module")
def scene_inputs(model, demo_catalog):
    """A demo scene refined from its true pose: the score stage's inputs, and the object's diameter."""
    scene = make_scenes(demo_catalog, 1, seed=11)[0]
    obj = demo_catalog.get(scene.object_ids[0])
    pose = scene.poses_gt[0]
    crop = geo.compute_crop(scene.K, pose, obj.points, model.spec.input_size, scale=model.spec.crop_scale)
    size = model.spec.input_size
    with Renderer(size, size) as renderer:
        rendered = renderer.render([SceneItem(scene.object_ids[0], obj.mesh, pose)], crop.K_crop, size, size,
                                   lighting=FIXED_LIGHTING)
    prepared = prepare_rendered(RefineTarget(scene.object_ids[0], pose), crop.K_crop,
                                geo.warp_to_crop(scene.image, crop), rendered.rgb, rendered.depth)
    recorder = _InputsRecorder(CalibratedScorer(ScoreCalibration.load(model.dir / CALIBRATION_FILE)))
    RefinementLoop(model, scorer=recorder).iterate([prepared], model.spec.default_iterations)
    return recorder.inputs[0], scene.poses_gt[0], obj.info.diameter


class _InputsRecorder(RecordingScorer):
    def __init__(self, scorer: CalibratedScorer) -> None:
        super().__init__()
        self.scorer = scorer
        self.inputs = []

    def assess(self, inputs):
        self.inputs.append(inputs)
        return self.scorer.assess(inputs)


def test_the_true_pose_scores_above_a_pose_20_degrees_off(model, scene_inputs, demo_catalog):
    """The same image, render and network flow, scored for two poses: the truth, and the truth
    turned 20 degrees about the object's origin (head and readout agreeing on it, and for a
    readout with the contour stage, its outline assessed at that pose)."""
    inputs, truth, _ = scene_inputs
    calibration = ScoreCalibration.load(model.dir / CALIBRATION_FILE)
    scorer = CalibratedScorer(calibration)
    turned = geo.make_pose(geo.euler_to_matrix(np.radians([20.0, 0.0, 0.0])) @ truth[:3, :3], truth[:3, 3])
    p = inputs.prepared
    readout = make_readout(calibration.pose_readout)
    templates = None
    if readout.needs_contour_templates:
        mesh = demo_catalog.get(p.target.object_id).mesh
        with Renderer(TEMPLATE_RENDER_PX, TEMPLATE_RENDER_PX) as renderer:
            templates = mesh_templates(mesh, renderer_depth(renderer, ("templates", p.target.object_id), mesh))

    def score(pose):
        contour = ContourStage().assess(p, templates, pose, inputs.confirmed) if templates is not None else None
        return scorer.assess(score_inputs(p, pose, pose, pose, inputs.flow_inter, inputs.confirmed,
                                          contour=contour)).score

    assert score(truth) > 0.5 > score(turned), (score(truth), score(turned))
    assert score(truth) > score(turned) + 0.3


# ----------------------------------------------------------------------------- validation


def test_malformed_calibrations_are_refused_with_the_field(calibration):
    good = calibration.to_dict()
    assert ScoreCalibration.from_dict(json.loads(json.dumps(good))).heads["correct"].features == \
        calibration.heads["correct"].features

    def refused(change, where: str) -> None:
        bad = json.loads(json.dumps(good))
        change(bad)
        with pytest.raises(ModelError) as err:
            ScoreCalibration.from_dict(bad)
        assert where in str(err.value), str(err.value)

    refused(lambda d: d.update(format="v0"), "format")
    refused(lambda d: d.update(score_kind="other"), "score_kind")
    refused(lambda d: d["heads"]["correct"]["features"].append("no_such_feature"), "heads.correct.features")
    refused(lambda d: d["heads"].pop("worse"), "heads")
    refused(lambda d: d["heads"]["correct"]["weights"].pop(), "heads.correct.weights")
    refused(lambda d: d["heads"]["correct"]["scale"].__setitem__(0, 0.0), "heads.correct.scale")
    refused(lambda d: d["heads"]["initial_correct"].update(bias=float("nan")), "heads.initial_correct.bias")
    refused(lambda d: d["heads"]["worse"]["iso_y"].reverse(), "heads.worse")
    refused(lambda d: d.update(never_worse_threshold=1.5), "never_worse_threshold")
    refused(lambda d: d.update(iterations=0), "iterations")


def test_a_calibration_for_another_readout_serves_the_former_score(calibration):
    by_readout = {calibration.pose_readout: calibration}
    assert make_scorer(by_readout, calibration.pose_readout).kind == CALIBRATED_KIND
    assert make_scorer(by_readout, "head").kind == CONSISTENCY_KIND
    assert make_scorer({}, calibration.pose_readout).kind == CONSISTENCY_KIND
    # the score of a returned pose does not look at where the refinement started
    assert set(calibration.heads["correct"].features) <= set(POSE_FEATURES)
    assert set(calibration.heads["worse"].features) <= set(FEATURE_NAMES)


def _model_copy(source: Path, target: Path) -> Path:
    """The model folder with its graphs linked and its JSON files copied (to be changed)."""
    target.mkdir()
    for path in source.iterdir():
        if path.is_file() and path.suffix == ".onnx":
            os.symlink(path, target / path.name)
        elif path.is_file() and path.suffix == ".json":
            (target / path.name).write_bytes(path.read_bytes())
    return target


def _exit_of(model_dir: Path) -> tuple[int, str]:
    code, _, log = ServerProcess(model=model_dir, workers=1).run_until_exit()
    return code, log


def test_a_tampered_calibration_keeps_the_server_from_starting(shipped_model_dir, tmp_path):
    model_dir = _model_copy(shipped_model_dir, tmp_path / "tampered")
    path = model_dir / CALIBRATION_FILE
    data = json.loads(path.read_text())
    data["heads"]["correct"]["bias"] += 1.0  # a plausible file, no longer the one the manifest vouches for
    path.write_text(json.dumps(data))
    code, log = _exit_of(model_dir)
    assert code != 0 and f"{CALIBRATION_FILE} fails its sha256 check" in log, log


def test_a_malformed_calibration_keeps_the_server_from_starting(shipped_model_dir, tmp_path):
    """A file the manifest vouches for (sha256 updated) that does not validate."""
    model_dir = _model_copy(shipped_model_dir, tmp_path / "malformed")
    path = model_dir / CALIBRATION_FILE
    data = json.loads(path.read_text())
    data["heads"]["correct"]["weights"] = data["heads"]["correct"]["weights"][:-1]
    path.write_text(json.dumps(data))
    manifest = json.loads((model_dir / "manifest.json").read_text())
    manifest["sha256"][CALIBRATION_FILE] = hashlib.sha256(path.read_bytes()).hexdigest()
    (model_dir / "manifest.json").write_text(json.dumps(manifest))
    code, log = _exit_of(model_dir)
    assert code != 0 and "heads.correct.weights" in log, log


def test_feature_tables_for_the_contour_readout_build_and_keep_its_templates(shipped_model_dir, tmp_path):
    """``calibrate features --pose-readout flow_pnp_visible_aligned_contour``: the table is for
    that readout, its contour stage ran on each shape's templates, which a later table of the
    same shapes (the decoys) reads back instead of building them again."""
    from model_export.calibrate import extract  # noqa: PLC0415
    from model_export.synth import SynthConfig, write_shard  # noqa: PLC0415

    shards = tmp_path / "train-tiny"
    shards.mkdir()
    size = json.loads((shipped_model_dir / "manifest.json").read_text())["input_size"]
    write_shard((SynthConfig(num_shapes=2, crop_size=size), 63, 0, 3, str(shards), False))
    templates = tmp_path / "templates"
    readout = "flow_pnp_visible_aligned_contour"
    table = extract(str(shipped_model_dir), [str(shards)], progress=False, pose_readout=readout,
                    templates_dir=str(templates))
    assert str(table["pose_readout"]) == readout and len(table["diameter"]) == 3
    assert np.isfinite(table["features"]).all()
    built = sorted(templates.iterdir())
    assert 1 <= len(built) <= 2  # one file per shape the samples drew
    stamps = {p: p.stat().st_mtime_ns for p in built}
    decoys = extract(str(shipped_model_dir), [str(shards)], progress=False, decoys=2, samples=False,
                     pose_readout=readout, templates_dir=str(templates))
    assert decoys["decoy"].all() and len(decoys["decoy"]) == 2
    assert {p: p.stat().st_mtime_ns for p in sorted(templates.iterdir())} == stamps  # read back, not rebuilt


ALIGNED = "flow_pnp_visible_aligned"  # the readout without the contour stage, which the shipped folder also calibrates


def test_each_readout_with_a_calibration_gets_its_own(model):
    """The shipped folder holds a calibration for its readout and one for the aligned readout
    (``score_calibrations``): a loop reading out either serves a calibrated score, fitted for it."""
    assert set(model.score_calibrations) == {model.spec.pose_readout, ALIGNED}
    for readout in (model.spec.pose_readout, ALIGNED):
        loop = RefinementLoop(model, readout)
        assert loop.score_kind == CALIBRATED_KIND and loop.scorer.calibration.pose_readout == readout
    assert RefinementLoop(model, "head").score_kind == CONSISTENCY_KIND


def test_calibrate_writes_another_readouts_calibration_beside_the_manifests(shipped_model_dir, tmp_path):
    model_dir = _model_copy(shipped_model_dir, tmp_path / "model")
    aligned = ScoreCalibration.load(model_dir / f"score_calibration-{ALIGNED}.json")
    write(model_dir, aligned)  # again for the same readout: its entry is replaced, not repeated
    write(model_dir, replace(aligned, pose_readout="flow_pnp_visible"))  # a third readout: added
    manifest = json.loads((model_dir / "manifest.json").read_text())
    assert manifest["score_calibration"]["pose_readout"] == manifest["pose_readout"]  # the manifest's own: untouched
    assert [e["pose_readout"] for e in manifest["score_calibrations"]] == [ALIGNED, "flow_pnp_visible"]
    assert manifest["score_calibrations"][1]["file"] == "score_calibration-flow_pnp_visible.json"
    loaded = OnnxRefinerModel(model_dir, intra_op_threads=1)
    assert set(loaded.score_calibrations) == {manifest["pose_readout"], ALIGNED, "flow_pnp_visible"}


def test_a_listed_calibration_outside_the_sha256_table_is_refused(shipped_model_dir, tmp_path):
    model_dir = _model_copy(shipped_model_dir, tmp_path / "model")
    manifest = json.loads((model_dir / "manifest.json").read_text())
    del manifest["sha256"][f"score_calibration-{ALIGNED}.json"]
    (model_dir / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelError, match=f"score_calibration-{ALIGNED}.json is not in its sha256 table"):
        OnnxRefinerModel(model_dir, intra_op_threads=1)
