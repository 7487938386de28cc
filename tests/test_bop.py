"""The BOP reader on a tiny BOP-format folder written here: two scenes of demo objects
rendered with the service's renderer, with their scene_gt / scene_camera / scene_gt_info
files, masks, a BOP19 target list and a results CSV."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from model_export import bop
from model_export.data import ShardDataset
from model_export.evaluation.config import EvalConfig
from model_export.evaluation.report import evaluate
from model_export.synth import SCENE_DEPTH_KEY, SHARD_KEYS, decode_scene_depth
from service import geometry as geo
from service.catalog import ObjectCatalog
from service.rendering import Renderer, SceneItem
from service.scenes import FOCAL, HEIGHT, WIDTH, Scene, background, make_scene, perturb, random_rotation
from tests.support import DEMO_OBJECTS

SPLIT = "test"
# scene 1: two images of objects 1 and 2 side by side (PNG); scene 2: one image of object 2
# twice, one occluding the other (JPEG, like BOP's PBR renders)
EXTENSIONS = {1: ".png", 2: ".jpg"}
CROP = 64
DEPTH_SCALE_MM = 0.1  # depth PNGs in 0.1 mm units, like YCB-V's


@dataclass(frozen=True)
class Written:
    """What the fixture wrote for one instance (the reader's expected output)."""

    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    K: np.ndarray
    pose: np.ndarray  # metres
    visib_fract: float
    px_count_visib: int


def _bbox(mask: np.ndarray) -> list[int]:
    v, u = np.nonzero(mask)
    if len(u) == 0:
        return [-1, -1, -1, -1]
    return [int(u.min()), int(v.min()), int(u.max() - u.min() + 1), int(v.max() - v.min() + 1)]


def write_models(root: Path, object_ids: list[str]) -> Path:
    models = root / "models"
    models.mkdir(parents=True)
    info = json.loads((DEMO_OBJECTS / "models_info.json").read_text())
    (models / "models_info.json").write_text(json.dumps({k: info[k] for k in object_ids}))
    for k in object_ids:
        shutil.copy(DEMO_OBJECTS / f"obj_{int(k):06d}.ply", models)
    return models


def overlapping_twins(catalog: ObjectCatalog, renderer: Renderer, rng: np.random.Generator) -> Scene:
    """Object 2 twice, the second in front of and partly over the first (an occlusion)."""
    K = np.array([[FOCAL, 0, WIDTH / 2 - 0.5], [0, FOCAL, HEIGHT / 2 - 0.5], [0, 0, 1.0]])
    poses = [geo.make_pose(random_rotation(rng), [0.0, 0.0, 0.7]), geo.make_pose(random_rotation(rng), [0.02, 0.005, 0.5])]
    items = [SceneItem("2", catalog.get("2").mesh, p) for p in poses]
    rendered = renderer.render(items, K)
    image = np.where(rendered.mask[..., None], rendered.rgb, background(rng))
    return Scene(image, K, ["2", "2"], poses, poses)


def write_scene(scene_dir: Path, ext: str, scenes: list[Scene], catalog: ObjectCatalog, renderer: Renderer,
                scene_id: int) -> list[Written]:
    for sub in ("rgb", "depth", "mask_visib"):
        (scene_dir / sub).mkdir(parents=True)
    cameras, gts, infos, written = {}, {}, {}, []
    for im_id, scene in enumerate(scenes):
        cv2.imwrite(str(scene_dir / "rgb" / f"{im_id:06d}{ext}"), cv2.cvtColor(scene.image, cv2.COLOR_RGB2BGR))
        cameras[str(im_id)] = {"cam_K": scene.K.reshape(-1).tolist(), "depth_scale": DEPTH_SCALE_MM}
        items = [SceneItem(oid, catalog.get(oid).mesh, pose) for oid, pose in zip(scene.object_ids, scene.poses_gt)]
        all_depth = renderer.render(items, scene.K, depth_only=True).depth
        cv2.imwrite(str(scene_dir / "depth" / f"{im_id:06d}.png"),
                    np.round(all_depth * 1000.0 / DEPTH_SCALE_MM).astype(np.uint16))
        gts[str(im_id)], infos[str(im_id)] = [], []
        for gt_id, item in enumerate(items):
            alone = renderer.render([item], scene.K, depth_only=True)
            visible = alone.mask & (np.abs(all_depth - alone.depth) < 1e-5)
            cv2.imwrite(str(scene_dir / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png"), visible.astype(np.uint8) * 255)
            visib = float(visible.sum() / max(alone.mask.sum(), 1))
            gts[str(im_id)].append({"cam_R_m2c": item.pose[:3, :3].reshape(-1).tolist(),
                                    "cam_t_m2c": (item.pose[:3, 3] * 1000.0).tolist(), "obj_id": int(item.key)})
            infos[str(im_id)].append({"bbox_obj": _bbox(alone.mask), "bbox_visib": _bbox(visible),
                                      "px_count_all": int(alone.mask.sum()), "px_count_valid": int(alone.mask.sum()),
                                      "px_count_visib": int(visible.sum()), "visib_fract": visib})
            written.append(Written(scene_id, im_id, gt_id, int(item.key), scene.K, item.pose, visib, int(visible.sum())))
    for name, content in (("scene_camera", cameras), ("scene_gt", gts), ("scene_gt_info", infos)):
        (scene_dir / f"{name}.json").write_text(json.dumps(content))
    return written


@pytest.fixture(scope="module")
def tiny_bop(tmp_path_factory) -> tuple[Path, list[Written]]:
    root = tmp_path_factory.mktemp("bop")
    catalog = ObjectCatalog(write_models(root, ["1", "2"]))
    rng = np.random.default_rng(0)
    with Renderer(WIDTH, HEIGHT) as renderer:
        spread = [make_scene(catalog, renderer, rng, object_ids=ids) for ids in (["1", "2"], ["2", "1"])]
        written = write_scene(root / SPLIT / "000001", ".png", spread, catalog, renderer, scene_id=1)
        twins = [overlapping_twins(catalog, renderer, rng)]
        written += write_scene(root / SPLIT / "000002", ".jpg", twins, catalog, renderer, scene_id=2)
    assert 0.2 < written[-2].visib_fract < 0.9 and written[-1].visib_fract == 1.0  # the occlusion is real
    return root, written


@pytest.fixture(scope="module")
def dataset(tiny_bop) -> bop.BopDataset:
    return bop.BopDataset(tiny_bop[0], SPLIT)


# ----------------------------------------------------------------------------- reader


def test_reader_yields_every_instance_in_metres_with_its_camera_and_visibility(tiny_bop, dataset):
    _, written = tiny_bop
    instances = list(dataset.instances())
    assert dataset.scene_ids() == [1, 2]
    assert [(i.scene_id, i.im_id, i.gt_id, i.obj_id) for i in instances] == \
        [(w.scene_id, w.im_id, w.gt_id, w.obj_id) for w in written]
    for inst, w in zip(instances, written):
        np.testing.assert_allclose(inst.pose, w.pose, atol=1e-12)  # mm in the file, metres here
        assert 0.3 < inst.pose[2, 3] < 1.0  # demo scenes are 0.45-0.8 m away: really metres
        np.testing.assert_array_equal(inst.K, w.K)
        assert inst.visib_fract == pytest.approx(w.visib_fract)
        assert inst.rgb_path.suffix == EXTENSIONS[w.scene_id] and inst.rgb_path.is_file()
        mask = cv2.imread(str(inst.mask_visib_path), cv2.IMREAD_GRAYSCALE)
        assert int((mask > 0).sum()) == w.px_count_visib
        x, y, width, height = inst.bbox_visib
        assert (mask[y:y + height, x:x + width] > 0).sum() == w.px_count_visib  # bbox encloses the mask
        assert inst.object_id in dataset.catalog


def test_min_visible_fraction_filters_instances(tiny_bop, dataset):
    _, written = tiny_bop
    threshold = float(np.median([w.visib_fract for w in written]))
    kept = list(dataset.instances(min_visib_fract=threshold))
    assert [i.visib_fract >= threshold for i in kept] == [True] * len(kept)
    assert len(kept) == sum(w.visib_fract >= threshold for w in written)


def test_bop19_targets_select_the_most_visible_instances(tiny_bop, dataset, tmp_path):
    _, written = tiny_bop
    targets_path = tmp_path / "test_targets_bop19.json"
    targets_path.write_text(json.dumps([{"scene_id": 1, "im_id": 0, "obj_id": 2, "inst_count": 1},
                                        {"scene_id": 2, "im_id": 0, "obj_id": 2, "inst_count": 1}]))
    targets = bop.read_targets(targets_path)
    assert targets == [bop.BopTarget(1, 0, 2, 1), bop.BopTarget(2, 0, 2, 1)]
    picked = list(dataset.instances(targets))
    twins = [w for w in written if w.scene_id == 2]
    most_visible = max(twins, key=lambda w: w.visib_fract)
    assert [(i.scene_id, i.im_id, i.gt_id) for i in picked] == [(1, 0, 1), (2, 0, most_visible.gt_id)]


def test_images_outside_the_targets_need_not_exist(tiny_bop, tmp_path):
    """BOP19 test archives ship only the target images."""
    root = shutil.copytree(tiny_bop[0], tmp_path / "bop19")
    (root / SPLIT / "000001" / "rgb" / "000001.png").unlink()
    partial = bop.BopDataset(root, SPLIT)
    targets = [bop.BopTarget(1, 0, 1, 1), bop.BopTarget(1, 0, 2, 1)]
    assert [(i.im_id, i.obj_id) for i in partial.instances(targets)] == [(0, 1), (0, 2)]
    with pytest.raises(bop.BopFormatError, match="000001"):
        list(partial.instances())


def test_missing_annotation_file_is_named(tmp_path):
    scene = tmp_path / SPLIT / "000001"
    scene.mkdir(parents=True)
    (scene / "scene_camera.json").write_text("{}")
    (scene / "scene_gt.json").write_text("{}")
    with pytest.raises(bop.BopFormatError, match="scene_gt_info.json"):
        list(bop.BopDataset(tmp_path, SPLIT).instances())


# ----------------------------------------------------------------------------- results CSV


def _estimates(instances: list[bop.BopInstance], seed: int) -> list[bop.BopEstimate]:
    rng = np.random.default_rng(seed)
    return [bop.BopEstimate(i.scene_id, i.im_id, i.obj_id, float(rng.uniform()), perturb(i.pose, rng),
                            float(rng.uniform(0.01, 0.1))) for i in instances]


def test_results_csv_round_trip(dataset, tmp_path):
    estimates = _estimates(list(dataset.instances()), seed=1)
    path = tmp_path / "gmflow_tiny-test.csv"
    bop.write_results_csv(path, estimates)
    header = path.read_text().splitlines()[0]
    assert header == "scene_id,im_id,obj_id,score,R,t,time"
    first_t = [float(v) for v in path.read_text().splitlines()[1].split(",")[5].split()]
    np.testing.assert_allclose(first_t, estimates[0].pose[:3, 3] * 1000.0)  # millimetres in the file
    back = bop.read_results_csv(path)
    assert [(e.scene_id, e.im_id, e.obj_id, e.score, e.time) for e in back] == \
        [(e.scene_id, e.im_id, e.obj_id, e.score, e.time) for e in estimates]
    for a, b in zip(back, estimates):
        np.testing.assert_allclose(a.pose, b.pose, rtol=0, atol=1e-12)


def test_malformed_results_row_names_the_line(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,0,2,0.5,1 0 0 0 1 0 0 0 1,1 2,-1\n")
    with pytest.raises(bop.BopFormatError, match="line 2"):
        bop.read_results_csv(path)


def test_initial_poses_from_a_results_csv_are_matched_to_their_instances(dataset, tmp_path):
    instances = list(dataset.instances())
    estimates = _estimates(instances, seed=2)
    dropped = 1  # this instance gets no estimate
    extra = bop.BopEstimate(2, 0, 1, 0.9, instances[0].pose, -1.0)  # an object the image does not hold
    shuffled = [estimates[i] for i in np.random.default_rng(3).permutation(len(estimates)) if i != dropped] + [extra]
    path = tmp_path / "coarse.csv"
    bop.write_results_csv(path, shuffled)
    matched = bop.match_initial_poses(instances, bop.read_results_csv(path))
    for i, (inst, pose) in enumerate(zip(instances, matched)):
        if i == dropped:
            assert pose is None
        else:  # scene 2 holds object 2 twice: each instance gets its own estimate
            np.testing.assert_allclose(pose, estimates[i].pose, atol=1e-12)


def test_noisy_initial_poses_follow_the_training_noise_model(dataset):
    instances = list(dataset.instances())
    poses = bop.noisy_initial_poses(instances, seed=4)
    assert len(poses) == len(instances)
    for inst, pose in zip(instances, poses):
        assert 0 < geo.rotation_angle_deg(inst.pose[:3, :3], pose[:3, :3]) <= 45.0
        assert np.abs(pose[:3, 3] - inst.pose[:3, 3]).max() < 0.3
    np.testing.assert_array_equal(np.stack(poses), np.stack(bop.noisy_initial_poses(instances, seed=4)))


# ----------------------------------------------------------------------------- samples


def test_sample_at_the_true_pose_renders_onto_the_visible_mask(dataset):
    """With P0 = P_gt the source render must cover the object in the target crop: the crop
    and K_crop conventions of the sample agree with the dataset's K and masks."""
    with Renderer(CROP, CROP) as renderer:
        for inst in dataset.instances():
            sample = bop.make_sample(inst, inst.pose, dataset.catalog, renderer, crop_size=CROP)
            assert set(sample) == set(SHARD_KEYS) | {"symmetries"} | set(bop.BOP_ID_KEYS)
            assert sample["target"].shape == (CROP, CROP, 3) and sample["target"].dtype == np.uint8
            assert sample["source_depth"].shape == (CROP, CROP) and sample["points"].shape == (1000, 3)
            assert sample["diameter"] == pytest.approx(dataset.catalog.info(inst.object_id).diameter)
            crop = geo.compute_crop(inst.K, inst.pose, dataset.catalog.get(inst.object_id).points, CROP)
            np.testing.assert_allclose(sample["K_crop"], crop.K_crop, rtol=1e-6)
            visible = geo.warp_to_crop(cv2.imread(str(inst.mask_visib_path), cv2.IMREAD_GRAYSCALE), crop,
                                       interpolation=cv2.INTER_NEAREST) > 0
            rendered = sample["source_depth"] > 0
            iou = (visible & rendered).sum() / (visible | rendered).sum()
            assert iou > 0.85 * inst.visib_fract, (inst.key, iou)


def test_shards_from_bop_are_read_by_the_trainer(dataset, tmp_path):
    instances = list(dataset.instances())
    poses = bop.noisy_initial_poses(instances, seed=5)
    paths = bop.write_shards(dataset, instances, poses, tmp_path / "shards", crop_size=CROP, shard_size=3)
    assert [p.name for p in paths] == ["shard_00000.npz", "shard_00001.npz"]
    data = ShardDataset(tmp_path / "shards")
    assert len(data) == len(instances)
    batch = data.batch(np.arange(len(instances)))
    assert tuple(batch["target"].shape) == (len(instances), 3, CROP, CROP)
    np.testing.assert_allclose(batch["pose_init"].numpy(), np.stack(poses), atol=1e-6)
    # the loss's symmetries travel with every sample (the demo objects have none: identity)
    assert tuple(batch["symmetries"].shape) == (len(instances), bop.MAX_TRAINING_SYMMETRIES, 4, 4)
    np.testing.assert_allclose(batch["symmetries"].numpy(), np.broadcast_to(np.eye(4), batch["symmetries"].shape))
    with np.load(paths[1]) as shard:
        assert shard["bop_gt_id"].tolist() == [i.gt_id for i in instances[3:]]


def test_command_line_writes_shards_from_a_results_csv(tiny_bop, dataset, tmp_path):
    root, _ = tiny_bop
    instances = list(dataset.instances())
    csv_path = tmp_path / "init.csv"
    bop.write_results_csv(csv_path, _estimates(instances, seed=6))
    out = tmp_path / "cli"
    bop.main(["--root", str(root), "--split", SPLIT, "--init-csv", str(csv_path), "--out", str(out),
              "--crop-size", str(CROP), "--full-image"])
    with np.load(out / "shard_00000.npz") as shard:
        assert shard["image"].shape == (len(instances), 480, 640, 3)
        assert shard["bop_obj_id"].tolist() == [i.obj_id for i in instances]
        depth = decode_scene_depth(shard[SCENE_DEPTH_KEY])
    # the scene depth comes through in metres (depth_scale applied): the first image's PNG
    raw = cv2.imread(str(root / SPLIT / "000001" / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(depth[0], raw * DEPTH_SCALE_MM / 1000.0, atol=1e-4)
    assert 0.3 < np.median(depth[0][depth[0] > 0]) < 1.0


def test_evaluate_scores_bop_shards_with_the_datasets_meshes(tiny_bop, dataset, tmp_path):
    """VSD on BOP shards needs the models folder (``--meshes``); without it the report says so."""
    root, _ = tiny_bop
    instances = list(dataset.instances())
    bop.write_shards(dataset, instances, bop.noisy_initial_poses(instances, seed=8), tmp_path / "shards",
                     crop_size=CROP, full_image=True)
    base = EvalConfig(data=str(tmp_path / "shards"), method="init", iterations=(1,), default_iterations=1)
    without = evaluate(replace(base, out=str(tmp_path / "a")), progress=False)
    assert "AR_VSD" not in without["bop"]["init"] and "--meshes" in without["bop_note"]
    with_meshes = evaluate(replace(base, out=str(tmp_path / "b"), meshes=str(root / "models")), progress=False)
    assert 0.0 <= with_meshes["bop"]["init"]["AR_VSD"] <= 100.0
    # MSSD/MSPD do not depend on where the (here symmetry-free) objects come from
    assert with_meshes["bop"]["init"]["AR_MSSD"] == without["bop"]["init"]["AR_MSSD"]
