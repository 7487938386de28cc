"""The paper's sweeps and figures (model_export.sweeps, model_export.figures) on a tiny set:
binning, balancing, caching, the JSON/markdown/PNG writers and the results tables agree with
a direct computation of the same recalls."""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from model_export import figures, sweeps
from model_export.evaluation.objects import ProceduralObjects
from model_export.evaluation.shards import load_benchmark
from model_export.evaluation.templates import BenchmarkTemplates
from model_export.shapes import make_shape
from model_export.synth import write_shard
from service import geometry as geo
from service import metrics
from service.model import OnnxRefinerModel
from service.overlay import silhouette
from service.pipeline import RefinementPipeline, RefineTarget, prepare_rendered
from tests.support import model_dir

RESULTS_TEMPLATE = Path(__file__).resolve().parents[1] / "docs" / "results.md"
SEED = 77


def write_set(folder: Path, cfg, seed: int, shard_sizes: tuple[int, ...]) -> Path:
    """A shard set written in this process (``generate_shards`` would start spawn workers),
    with the config.json ``generate_shards`` writes."""
    folder.mkdir(parents=True)
    for index, size in enumerate(shard_sizes):
        write_shard((cfg, seed, index, size, str(folder), True))
    (folder / "config.json").write_text(json.dumps({"synth": json.loads(json.dumps(asdict(cfg))), "seed": seed,
                                                    "num_samples": sum(shard_sizes), "shard_size": shard_sizes[0],
                                                    "full_image": True}))
    return folder


@pytest.fixture(scope="module")
def crop_size() -> int:
    return int(json.loads((model_dir() / "manifest.json").read_text())["input_size"])


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory, crop_size) -> Path:
    """Six held-out-shape samples with occluders, in two shards."""
    cfg = replace(sweeps.occlusion_set_config(crop_size), num_shapes=3)
    return write_set(tmp_path_factory.mktemp("sets") / "tiny", cfg, SEED, (3, 3))


@pytest.fixture(scope="module")
def noise_sets(tmp_path_factory, crop_size) -> list[Path]:
    root = tmp_path_factory.mktemp("noise")
    return [write_set(root / f"noise-{s}", replace(sweeps.noise_set_config(s, crop_size), num_shapes=3), SEED, (3,))
            for s in (5, 30)]


def load(folder: Path) -> dict[str, np.ndarray]:
    return load_benchmark(folder)


def direct_add(data: dict[str, np.ndarray], poses: np.ndarray) -> np.ndarray:
    return np.array([metrics.add(poses[i].astype(np.float64), data["pose_gt"][i].astype(np.float64),
                                 data["points"][i].astype(np.float64)) for i in range(len(poses))])


def direct_recall(add: np.ndarray, diameter: np.ndarray, threshold: float = 0.1) -> float:
    return round(100.0 * float(np.mean(add < threshold * diameter)), 2)


# ----------------------------------------------------------------------------- binning and sets


def test_occlusion_bins_are_centred_on_tenths_and_drop_the_ends() -> None:
    ratios = np.array([0.0, 0.049, 0.05, 0.1, 0.1499, 0.15, 0.5, 0.9, 0.9499, 0.95, 1.0])
    np.testing.assert_array_equal(sweeps.occlusion_bin(ratios), [-1, -1, 0, 0, 0, 1, 4, 8, 8, -1, -1])
    # float32 visible fractions, as the shards store them
    np.testing.assert_array_equal(sweeps.occlusion_bin(1.0 - np.float32([0.8, 0.35, 0.02])), [1, 5, -1])


def test_balanced_selection_takes_the_first_of_each_bin_interleaved() -> None:
    bins = np.array([0, 1, 0, 2, 1, 0, -1, 2])
    np.testing.assert_array_equal(sweeps.select_balanced(bins, 3, 2), [0, 1, 3, 2, 4, 7])
    # a short bin simply runs out; the prefix stays balanced over the others
    np.testing.assert_array_equal(sweeps.select_balanced(bins, 3, 3), [0, 1, 3, 2, 4, 7, 5])


def test_pool_grows_at_the_rarest_bins_rate_until_full_or_bounded() -> None:
    counts = np.array([10, 10, 2, 10])
    # 2 of 100 samples in the rarest bin: 5 per bin needs 250 samples = 3 more shards of 50
    assert sweeps.pool_shards_needed(counts, 100, 5, 2, 10, 50) == 5
    assert sweeps.pool_shards_needed(counts, 100, 5, 2, 4, 50) == 4  # bounded
    assert sweeps.pool_shards_needed(counts, 100, 2, 2, 10, 50) == 2  # full
    # an empty bin counts as one sample so far: 2 per bin needs 200 samples
    assert sweeps.pool_shards_needed(np.array([3, 0]), 100, 2, 2, 10, 50) == 4
    assert sweeps.pool_shards_needed(np.array([3, 0]), 100, 1, 2, 10, 50) == 3  # grows by at least one shard


def test_binned_recall_matches_a_direct_count() -> None:
    rng = np.random.default_rng(0)
    add, diameter = rng.uniform(0, 0.05, 200), rng.uniform(0.05, 0.3, 200)
    bins = rng.integers(-1, 9, 200)
    recalls, counts = sweeps.binned_recall(add, diameter, bins, 9, 0.1)
    for b in range(9):
        sel = bins == b
        assert counts[b] == sel.sum()
        assert recalls[b] == pytest.approx(100 * np.mean(add[sel] < 0.1 * diameter[sel]), abs=0.006)


def test_subset_copies_the_selected_samples_in_order(tiny_set, tmp_path) -> None:
    out = sweeps.write_subset(tiny_set, np.array([4, 1, 3]), tmp_path / "subset", num_pool_shards=2, shard_size=2)
    copied, pool = load(out), load(tiny_set)
    assert len(sweeps.shard_paths(out)) == 2
    for key in ("target", "pose_gt", "visib_fract", "shape_seed"):
        np.testing.assert_array_equal(copied[key], pool[key][[4, 1, 3]], err_msg=key)
    np.testing.assert_array_equal(sweeps.read_key(out, "image")[0], sweeps.read_key(tiny_set, "image")[4])
    np.testing.assert_array_equal(sweeps.read_key(out, "scene_depth")[0], sweeps.read_key(tiny_set, "scene_depth")[4])
    stamp = (out / "shard_00000.npz").stat().st_mtime_ns
    sweeps.write_subset(tiny_set, np.array([4, 1, 3]), tmp_path / "subset", num_pool_shards=2, shard_size=2)
    assert (out / "shard_00000.npz").stat().st_mtime_ns == stamp  # same selection: reused


def test_a_set_made_with_other_settings_is_refused_before_generating(tiny_set, tmp_path, crop_size) -> None:
    folder = tmp_path / "set"
    folder.mkdir()
    shutil.copy(tiny_set / "config.json", folder / "config.json")
    other = sweeps.noise_set_config(20, crop_size)
    with pytest.raises(ValueError, match="other settings"):
        sweeps.ensure_set(folder, other, SEED, 3, workers=1)
    assert not sweeps.shard_paths(folder)


def test_a_set_written_before_a_generator_field_existed_is_still_accepted(tiny_set, tmp_path, crop_size) -> None:
    """Sets generated before ``occluder_count``/``occluder_spread`` existed used their defaults,
    so a config.json without them is the same set, not another one."""
    folder = tmp_path / "old-set"
    shutil.copytree(tiny_set, folder)
    config = json.loads((folder / "config.json").read_text())
    for key in ("occluder_count", "occluder_spread"):
        del config["synth"][key]
    (folder / "config.json").write_text(json.dumps(config))
    cfg = replace(sweeps.occlusion_set_config(crop_size), num_shapes=3)
    assert sweeps.ensure_set(folder, cfg, SEED, 6, workers=1, shard_size=3) == folder


def test_noise_sets_scale_the_rejection_bound_with_sigma(crop_size) -> None:
    assert sweeps.noise_set_config(10, crop_size).rot_noise_max_deg == 30
    assert sweeps.noise_set_config(30, crop_size).rot_noise_max_deg == 90
    assert sweeps.noise_set_config(30, crop_size).rot_noise_deg == 30


def test_methods_read_the_variant_and_report_missing_models(tmp_path) -> None:
    specs, missing = sweeps.parse_methods("gmflow,classical,init", str(model_dir()),
                                          [f"no GMC (B0)={tmp_path / 'absent'}"], classical_samples=50, limit=20)
    assert [s.method for s in specs] == ["gmflow", "classical", "init"]
    assert specs[0].variant == sweeps.model_variant(model_dir()) == "full"
    assert [s.limit for s in specs] == [20, 20, 20]  # the smaller cap wins
    assert missing == [{"label": "no GMC (B0)", "model": str(tmp_path / "absent"),
                        "reason": "no exported model (not trained)"}]
    with pytest.raises(ValueError):
        sweeps.parse_methods("gmflow", str(model_dir()), ["no-equals-sign"])


# ----------------------------------------------------------------------------- sweeps end to end


@pytest.fixture(scope="module")
def swept(tiny_set, noise_sets, tmp_path_factory, crop_size):
    """All three sweeps with the initial poses and the test model on the tiny sets."""
    root = tmp_path_factory.mktemp("sweeps")
    specs, missing = sweeps.parse_methods("gmflow,init", str(model_dir()), [f"no GMC (B0)={root / 'absent'}"])
    opts = sweeps.SweepOptions(sets=root / "sets", benchmark=tiny_set, out=root / "out", crop_size=crop_size,
                               threads=1, batch_size=4, progress=False, command="python -m model_export.sweeps --test")
    results = {
        "occlusion": sweeps.sweep_occlusion(specs, opts, folder=tiny_set),
        "noise": sweeps.sweep_noise(specs, opts, sigmas=(5, 30), folders=noise_sets),
        "iterations": sweeps.sweep_iterations(specs, opts),
    }
    for result in results.values():
        result["missing"], result["command"] = missing, opts.command
        sweeps.write_sweep(result, opts.out)
    return opts, specs, results


def test_sweep_files_are_written_and_the_png_is_an_image(swept) -> None:
    opts, _, results = swept
    for name in sweeps.SWEEPS:
        image = cv2.imread(str(opts.out / f"{name}.png"))
        assert image is not None and image.shape[0] > 200 and image.shape[1] > 200, name
        written = json.loads((opts.out / f"{name}.json").read_text())
        assert json.dumps(written, sort_keys=True) == json.dumps(results[name], sort_keys=True)
        table = (opts.out / f"{name}.md").read_text()
        assert "initial pose ADD-" in table and "Not run: no GMC (B0)" in table


def test_occlusion_recall_equals_a_direct_computation(swept, tiny_set) -> None:
    _, _, results = swept
    data = load(tiny_set)
    add = direct_add(data, data["pose_init"])
    bins = sweeps.occlusion_bin(1.0 - data["visib_fract"])
    init = next(s for s in results["occlusion"]["series"] if s["method"] == "init")
    assert init["count"] == [int((bins == b).sum()) for b in range(9)]
    for b in range(9):
        sel = bins == b
        expected = direct_recall(add[sel], data["diameter"][sel]) if sel.any() else None
        got = init["recall"]["0.1d@N=4"][b]
        assert (got is None) if expected is None else got == pytest.approx(expected), b


def test_noise_recall_equals_a_direct_computation_per_sigma(swept, noise_sets) -> None:
    _, _, results = swept
    init = next(s for s in results["noise"]["series"] if s["method"] == "init")
    assert results["noise"]["x"] == [5, 30]
    for j, folder in enumerate(noise_sets):
        data = load(folder)
        add = direct_add(data, data["pose_init"])
        assert init["recall"]["0.1d@N=4"][j] == pytest.approx(direct_recall(add, data["diameter"]))
        assert init["recall"]["0.05d@N=8"][j] == pytest.approx(direct_recall(add, data["diameter"], 0.05))
    # same seed, same scenes: only the initial rotation differs between the sigmas
    a, b = load(noise_sets[0]), load(noise_sets[1])
    np.testing.assert_array_equal(a["pose_gt"], b["pose_gt"])
    assert not np.array_equal(a["pose_init"], b["pose_init"])


def test_iteration_sweep_follows_the_pipelines_trace(swept, tiny_set) -> None:
    """Column N of the learned method's errors is the pose after N steps of the service loop."""
    opts, specs, results = swept
    data = load(tiny_set)
    pipeline = RefinementPipeline(OnnxRefinerModel(model_dir(), intra_op_threads=1), None, None)
    # the readouts that align contours need the shapes' templates, as the evaluation builds them
    templates = BenchmarkTemplates(ProceduralObjects()) if pipeline.loop.readout.needs_contour_templates else None
    prepared = [prepare_rendered(RefineTarget("", data["pose_init"][i].astype(np.float64)),
                                 data["K_crop"][i].astype(np.float64), data["target"][i], data["source"][i],
                                 data["source_depth"][i],
                                 contour_templates=templates.get(int(data["shape_seed"][i])) if templates else None)
                for i in range(len(data["diameter"]))]
    if templates is not None:
        templates.close()
    out = []  # in the evaluation's batches, so that onnxruntime sees the same batch shapes
    for start in range(0, len(prepared), opts.batch_size):
        out += pipeline.iterate(prepared[start:start + opts.batch_size], 8, return_trace=True)[0]
    err, _ = sweeps.evaluate_cached(specs[0], tiny_set, sweeps.ITERATION_RANGE, 4, opts.cache, progress=False)
    gm = next(s for s in results["iterations"]["series"] if s["method"] == "gmflow")
    for n in sweeps.ITERATION_RANGE:
        add = direct_add(data, np.stack([r.trace[n - 1] for r in out]))
        np.testing.assert_allclose(err.add[:, n], add, rtol=1e-5, atol=1e-7)
        assert gm["recall"]["0.1d"][n - 1] == pytest.approx(direct_recall(add, data["diameter"]))
    init = next(s for s in results["iterations"]["series"] if s["method"] == "init")
    assert len(set(init["recall"]["0.1d"])) == 1  # the initial poses do not move with N
    report = json.loads((opts.out / "reports" / "synth-v1" / "gmflow.json").read_text())
    assert report["samples"] == 6 and report["variant"] == "full"
    assert (opts.out / "reports" / "synth-v1-N8" / "gmflow.json").is_file()


def test_cached_errors_are_reused_and_invalidated_by_the_settings(swept, tiny_set, monkeypatch) -> None:
    opts, specs, _ = swept
    init = next(s for s in specs if s.method == "init")
    before, _ = sweeps.evaluate_cached(init, tiny_set, (4,), 4, opts.cache, progress=False)
    monkeypatch.setattr(sweeps, "run", lambda *a, **k: pytest.fail("re-evaluated despite a valid cache"))
    again, _ = sweeps.evaluate_cached(init, tiny_set, (4,), 4, opts.cache, progress=False)
    np.testing.assert_array_equal(before.add, again.add)
    assert before.vsd is not None
    np.testing.assert_array_equal(before.vsd, again.vsd)  # VSD errors are cached too
    with pytest.raises(pytest.fail.Exception):
        sweeps.evaluate_cached(replace(init, limit=2), tiny_set, (4,), 4, opts.cache, progress=False)


def test_results_tables_are_filled_from_the_reports(swept, tmp_path) -> None:
    opts, _, results = swept
    bench = {"model": "smoke", "model_dir": "models/x", "input_size": 128, "threads": 2, "repeats": 30, "cpu": "cpu",
             "stages": {"encode": {"onnxruntime": {"median_ms": 6.0, "p90_ms": 7.0},
                                   "pytorch": {"median_ms": 9.0, "p90_ms": 11.0}},
                        "end_to_end_N4": {"onnxruntime": {"median_ms": 31.5, "p90_ms": 35.0},
                                          "pytorch": {"median_ms": 52.3, "p90_ms": 60.0}}}}
    (opts.out / "bench_pipeline.json").write_text(json.dumps(bench))
    results_md = tmp_path / "results.md"
    shutil.copy(RESULTS_TEMPLATE, results_md)
    tables = sweeps.fill_results(opts.out, results_md)
    text = results_md.read_text()
    assert "Not measured yet" not in text and "Not run yet" not in text
    report = json.loads((opts.out / "reports" / "synth-v1" / "initial-pose.json").read_text())
    init_row = tables["tab1"].splitlines()[2]  # header, rule, "all"
    assert init_row.startswith("| all | ") and f"| {report['add_recall_pct']['ADD-0.1d all']['init']:.1f} |" in init_row
    assert "not trained" in tables["tab3"] and "| B0 |" in tables["tab3"]
    gm_n8 = json.loads((opts.out / "reports" / "synth-v1-N8" / "gmflow.json").read_text())
    # the tiny set stores its scene depth, so Tab. II has VSD and BOP's three-way average
    bop_n8 = gm_n8["bop"]["N=8"]
    assert f"| {bop_n8['AR'] / 100:.3f} | {bop_n8['AR_MSPD'] / 100:.3f} | {bop_n8['AR_VSD'] / 100:.3f} | " \
        f"{bop_n8['AR_MSSD'] / 100:.3f} |" in tables["tab2"]
    assert "31.5" in tables["tab4"] and "52.3" in tables["tab4"]
    assert "python -m model_export.sweeps --test" in tables["commands"]
    assert (opts.out / "tab1.md").read_text().strip() == tables["tab1"].strip()
    sweeps.fill_results(opts.out, results_md)
    assert results_md.read_text() == text  # idempotent: the blocks are replaced, not appended


def _report(label: str, variant: str, add01_n8: float) -> dict:
    recall = {f"ADD-{thr}d all": {"N=4": (add01_n8 - 2) * thr / 0.1, "N=8": add01_n8 * thr / 0.1} for thr in (0.05, 0.1)}
    return {"name": label.lower(), "label": label, "variant": variant, "config": {"method": "gmflow"},
            "add_recall_pct": recall}


def test_ablation_table_lists_every_learned_model_of_a_variant_shipped_one_first() -> None:
    reports = [_report("B0 no GMC", "no_gmc", 40.0), _report("A0 control", "full", 45.0),
               _report(sweeps.MAIN_LABEL, "full", 50.0)]
    rows = sweeps.table_ablation(reports, None).splitlines()[2:]
    assert rows[0].startswith("| A0 | GMFlow (full) | 25.0 | 50.0 |")
    assert rows[1].startswith("| A0′ | GMFlow (full): A0 control | 22.5 | 45.0 |")
    assert rows[2].startswith("| B0 | A0 → no Global Motion Capture: B0 no GMC | 20.0 | 40.0 |")
    assert rows[3] == "| C0 | A0 → no shape constraint on the flow | not trained | not trained |"
    assert rows[4] == "| E0 | A0: iterations 8 → 4 | 24.0 | 48.0 |"  # E0 is the shipped model at N = 4


# ----------------------------------------------------------------------------- qualitative figure


def test_examples_are_picked_by_visibility_and_border_truncation() -> None:
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    points = np.random.default_rng(0).uniform(-0.05, 0.05, (200, 3))
    centred, at_border = np.eye(4), np.eye(4)
    centred[2, 3] = at_border[2, 3] = 1.0
    at_border[0, 3] = 319.5 / 500  # object centre on the right image border
    assert figures.outside_fraction(K, centred, points) == 0.0
    assert 0.3 < figures.outside_fraction(K, at_border, points) < 0.7
    data = {"visib_fract": np.array([0.5, 0.99, 0.6, 0.8]), "K": np.stack([K] * 4),
            "pose_gt": np.stack([centred, centred, at_border, centred]), "points": np.stack([points] * 4),
            "diameter": np.ones(4)}
    assert figures.pick_examples(data) == {"complete": 1, "occluded": 0, "truncated": 2}
    assert figures.pick_examples(data, {"complete": 3})["complete"] == 3
    with pytest.raises(ValueError, match="truncated"):
        figures.pick_examples({k: v[:2] for k, v in data.items()})


def test_flow_colouring_and_inverse_warp() -> None:
    mask = np.zeros((32, 32), bool)
    mask[8:24, 8:24] = True
    rgb = figures.flow_to_rgb(np.zeros((32, 32, 2), np.float32), mask, 5.0)
    assert (rgb[mask] == 255).all() and (rgb[~mask] == 0).all()  # no motion = white, off the object black
    right = figures.flow_to_rgb(np.tile(np.float32([5.0, 0.0]), (32, 32, 1)), mask, 5.0)
    assert tuple(right[16, 16]) == (255, 0, 0)  # full length to the right: saturated red
    flow = np.tile(np.float32([3.0, -2.0]), (32, 32, 1))
    np.testing.assert_allclose(figures.invert_flow(flow)[4:28, 4:28], -flow[4:28, 4:28], atol=1e-5)
    render = np.random.default_rng(1).integers(0, 255, (32, 32, 3), dtype=np.uint8)
    warped, valid = figures.warp_render(render, mask, flow)
    # render pixel (u, v) lands at (u + 3, v - 2) in the target
    np.testing.assert_array_equal(warped[6:22, 11:27], render[8:24, 8:24])
    assert valid.sum() == mask.sum()


def test_qualitative_figure_on_the_tiny_set(tiny_set, tmp_path) -> None:
    out = tmp_path / "qualitative.png"
    rows = figures.make_figure(model_dir(), tiny_set, out, iterations=2, threads=1,
                               overrides={"complete": 0, "occluded": 1, "truncated": 2})
    image = cv2.imread(str(out))
    assert image is not None and image.shape[1] > image.shape[0] > 200
    assert [r["kind"] for r in rows] == list(figures.KINDS)
    data = load(tiny_set)
    assert rows[1]["add_over_d_initial"] == pytest.approx(
        metrics.add(data["pose_init"][1].astype(np.float64), data["pose_gt"][1].astype(np.float64),
                    data["points"][1].astype(np.float64)) / float(data["diameter"][1]), abs=1e-4)
    assert json.loads(out.with_suffix(".json").read_text())["rows"] == rows


def test_warping_the_render_with_the_true_pose_flow_lands_on_the_true_silhouette(tiny_set) -> None:
    """The figure's reconstruction: the render at P0 moved by the flow of the true pose covers
    the object's silhouette at the true pose (not the render's own, at P0)."""
    data = load(tiny_set)
    iou = lambda a, b: (a & b).sum() / max((a | b).sum(), 1)
    warped_iou, render_iou = [], []
    for i in range(len(data["diameter"])):
        K, pose_gt = data["K_crop"][i].astype(np.float64), data["pose_gt"][i].astype(np.float64)
        prepared = prepare_rendered(RefineTarget("", data["pose_init"][i].astype(np.float64)), K, data["target"][i],
                                    data["source"][i], data["source_depth"][i])
        flow = geo.pose_to_flow(prepared.points_obj, prepared.mask, K, pose_gt)
        _, valid = figures.warp_render(data["source"][i], prepared.mask, flow)
        truth = silhouette(prepared.mask.shape, K, make_shape(int(data["shape_seed"][i])), pose_gt)
        warped_iou.append(iou(valid, truth))
        render_iou.append(iou(prepared.mask, truth))
    warped_iou, render_iou = np.array(warped_iou), np.array(render_iou)
    assert (warped_iou > render_iou).sum() >= len(warped_iou) - 1, (warped_iou, render_iou)
    assert warped_iou.mean() > 0.7, warped_iou
