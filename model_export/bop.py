"""BOP datasets (LM-O / YCB-V layout) as GMFlow samples: reader, initial poses, results CSV.

    python -m model_export.bop --root /data/lmo --split test --targets test_targets_bop19.json \\
        --init-csv coarse_lmo-test.csv --out data/lmo-test --full-image

Layout read (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    <root>/models/models_info.json, obj_{obj_id:06d}.ply          (mm; read by ObjectCatalog)
    <root>/<split>/<scene_id:06d>/scene_camera.json               {im_id: {cam_K: [9], ...}}
                                 /scene_gt.json                   {im_id: [{obj_id, cam_R_m2c: [9], cam_t_m2c: [3] mm}]}
                                 /scene_gt_info.json              {im_id: [{bbox_obj, bbox_visib, visib_fract, ...}]}
                                 /rgb/{im_id:06d}.png|.jpg
                                 /depth/{im_id:06d}.png           (optional; uint16 x depth_scale mm)
                                 /mask_visib/{im_id:06d}_{gt_id:06d}.png

Millimetres are converted to metres once, here, at the edge (the project's convention); the
results CSV (``scene_id,im_id,obj_id,score,R,t,time``: R 9 values row-major, t in mm, both
space-separated) is written back in millimetres so that bop_toolkit scores it as is.

:func:`make_sample` turns one instance and an initial pose into the same crop-level sample
dict as :mod:`model_export.synth` (``SHARD_KEYS``): the crop around the *initial* pose with
``service.geometry.compute_crop`` and the source render at that pose with ``K_crop`` and the
service's fixed lighting.  :func:`write_shards` stores such samples as ``shard_*.npz`` so that
``model_export.train`` (``--data`` / ``--val``) and the evaluator read BOP data like synthetic
data.
"""

from __future__ import annotations

import argparse
import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import cv2
import numpy as np

from model_export.synth import SCENE_DEPTH_KEY, SHARD_KEYS, SynthConfig, encode_scene_depth, sample_initial_pose
from service import geometry as geo
from service.catalog import MM_TO_M, ObjectCatalog
from service.metrics import symmetry_transforms
from service.rendering import FIXED_LIGHTING, Renderer, SceneItem

RGB_EXTENSIONS = (".png", ".jpg", ".jpeg")
RESULTS_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")
# Extra shard keys that name the BOP instance of each sample (for writing results back).
BOP_ID_KEYS = ("bop_scene_id", "bop_im_id", "bop_obj_id", "bop_gt_id")
MAX_TRAINING_SYMMETRIES = 64  # per sample in BOP shards (4 KB), for the symmetry-aware loss


class BopFormatError(ValueError):
    """A BOP file is missing or malformed; the message names the file."""


# ----------------------------------------------------------------------------- records


@dataclass(frozen=True)
class BopInstance:
    """One annotated object instance of one image.

    ``K`` is the camera's 3x3 intrinsics (pixels); ``pose`` the 4x4 object-to-camera ground
    truth in metres (OpenCV camera frame); ``bbox_*`` are BOP's ``(x, y, w, h)`` in pixels;
    ``gt_id`` is the instance's index in the image's ``scene_gt.json`` list (its mask file's
    second number)."""

    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    K: np.ndarray
    pose: np.ndarray
    visib_fract: float
    bbox_obj: tuple[int, int, int, int]
    bbox_visib: tuple[int, int, int, int]
    rgb_path: Path
    mask_visib_path: Path
    depth_path: Path | None = None  # None: the image has no depth (no VSD then)
    depth_scale_mm: float = 1.0  # scene_camera.json's depth_scale: mm per depth unit

    @property
    def object_id(self) -> str:
        """The catalog key (``models_info.json`` keys are the integer ids as strings)."""
        return str(self.obj_id)

    @property
    def key(self) -> tuple[int, int, int]:
        return self.scene_id, self.im_id, self.obj_id


@dataclass(frozen=True)
class BopTarget:
    """One entry of a BOP19 target list (``test_targets_bop19.json``)."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


@dataclass(frozen=True)
class BopEstimate:
    """One row of a BOP results CSV; ``pose`` 4x4 object-to-camera in metres, ``time`` in
    seconds (-1 = unknown, bop_toolkit's convention)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    pose: np.ndarray
    time: float = -1.0

    @property
    def key(self) -> tuple[int, int, int]:
        return self.scene_id, self.im_id, self.obj_id


def _read_json(path: Path) -> object:
    if not path.is_file():
        raise BopFormatError(f"{path} is missing")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BopFormatError(f"{path}: not valid JSON ({exc})") from exc


def pose_from_bop(cam_R_m2c: Sequence[float], cam_t_m2c: Sequence[float]) -> np.ndarray:
    """BOP's R (9, row-major) and t (3, mm) -> 4x4 pose in metres."""
    return geo.make_pose(np.asarray(cam_R_m2c, dtype=np.float64).reshape(3, 3),
                         np.asarray(cam_t_m2c, dtype=np.float64) * MM_TO_M)


class BopDataset:
    """A BOP dataset folder: ``<root>/<split>/<scene>/...`` and ``<root>/<models>/``.

    Scene files are read lazily, one scene at a time, so that a large split does not load
    all its annotations at once."""

    def __init__(self, root: str | Path, split: str = "test", models: str = "models") -> None:
        self.root = Path(root)
        self.split_dir = self.root / split
        self.models_dir = self.root / models
        if not self.split_dir.is_dir():
            raise BopFormatError(f"split folder {self.split_dir} is missing")
        self._catalog: ObjectCatalog | None = None

    @property
    def catalog(self) -> ObjectCatalog:
        """The dataset's object models (mm -> metres, surface points, symmetries)."""
        if self._catalog is None:
            self._catalog = ObjectCatalog(self.models_dir)
        return self._catalog

    def scene_ids(self) -> list[int]:
        return sorted(int(p.name) for p in self.split_dir.iterdir() if p.is_dir() and p.name.isdigit())

    def scene_instances(self, scene_id: int, im_ids: set[int] | None = None) -> Iterator[BopInstance]:
        """Every annotated instance of one scene (or of its images ``im_ids``), by image id
        then ``gt_id``.  Images outside ``im_ids`` need not be on disk (BOP19 test archives
        hold the target images only)."""
        scene_dir = self.split_dir / f"{scene_id:06d}"
        cameras = _read_json(scene_dir / "scene_camera.json")
        gts = _read_json(scene_dir / "scene_gt.json")
        infos = _read_json(scene_dir / "scene_gt_info.json")
        for im_key in sorted(gts, key=int):
            im_id = int(im_key)
            if im_ids is not None and im_id not in im_ids:
                continue
            if im_key not in cameras:
                raise BopFormatError(f"{scene_dir / 'scene_camera.json'} has no entry for image {im_id}")
            K = np.asarray(cameras[im_key]["cam_K"], dtype=np.float64).reshape(3, 3)
            image_infos = infos.get(im_key, [])
            if len(image_infos) != len(gts[im_key]):
                raise BopFormatError(f"{scene_dir / 'scene_gt_info.json'}: image {im_id} has {len(image_infos)} "
                                     f"entries for {len(gts[im_key])} ground-truth instances")
            rgb_path = self._rgb_path(scene_dir, im_id)
            depth_path = scene_dir / "depth" / f"{im_id:06d}.png"
            for gt_id, (gt, info) in enumerate(zip(gts[im_key], image_infos)):
                yield BopInstance(
                    scene_id=scene_id, im_id=im_id, gt_id=gt_id, obj_id=int(gt["obj_id"]), K=K,
                    pose=pose_from_bop(gt["cam_R_m2c"], gt["cam_t_m2c"]),
                    visib_fract=float(info.get("visib_fract", np.nan)),
                    bbox_obj=tuple(int(v) for v in info.get("bbox_obj", (-1, -1, -1, -1))),
                    bbox_visib=tuple(int(v) for v in info.get("bbox_visib", (-1, -1, -1, -1))),
                    rgb_path=rgb_path,
                    mask_visib_path=scene_dir / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png",
                    depth_path=depth_path if depth_path.is_file() else None,
                    depth_scale_mm=float(cameras[im_key].get("depth_scale", 1.0)),
                )

    @staticmethod
    def _rgb_path(scene_dir: Path, im_id: int) -> Path:
        for ext in RGB_EXTENSIONS:  # BOP test images are PNG, the PBR renders JPEG
            path = scene_dir / "rgb" / f"{im_id:06d}{ext}"
            if path.is_file():
                return path
        raise BopFormatError(f"no image {im_id:06d}{{{','.join(RGB_EXTENSIONS)}}} in {scene_dir / 'rgb'}")

    def instances(self, targets: Sequence[BopTarget] | None = None, min_visib_fract: float = 0.0,
                  scene_ids: Iterable[int] | None = None) -> Iterator[BopInstance]:
        """Instances of the split, or only those a BOP19 target list asks for.

        With ``targets``, each ``(scene, image, object)`` entry yields at most ``inst_count``
        instances of that object in that image, the most visible first (BOP19 counts the
        instances with a visible fraction of at least 0.1)."""
        wanted = None if targets is None else {(t.scene_id, t.im_id, t.obj_id): t.inst_count for t in targets}
        if scene_ids is None:
            scene_ids = sorted({t.scene_id for t in targets}) if targets is not None else self.scene_ids()
        for scene_id in scene_ids:
            im_ids = None if wanted is None else {im for (sc, im, _) in wanted if sc == scene_id}
            by_image: dict[int, list[BopInstance]] = {}
            for inst in self.scene_instances(scene_id, im_ids):
                if inst.visib_fract >= min_visib_fract or not np.isfinite(inst.visib_fract):
                    by_image.setdefault(inst.im_id, []).append(inst)
            for im_id in sorted(by_image):
                if wanted is None:
                    yield from by_image[im_id]
                    continue
                for obj_id in sorted({i.obj_id for i in by_image[im_id]}):
                    count = wanted.get((scene_id, im_id, obj_id), 0)
                    same = sorted((i for i in by_image[im_id] if i.obj_id == obj_id), key=lambda i: -i.visib_fract)
                    yield from sorted(same[:count], key=lambda i: i.gt_id)


def read_targets(path: str | Path) -> list[BopTarget]:
    """``test_targets_bop19.json``: a list of ``{scene_id, im_id, obj_id, inst_count}``."""
    raw = _read_json(Path(path))
    if not isinstance(raw, list):
        raise BopFormatError(f"{path}: expected a list of targets")
    return [BopTarget(int(t["scene_id"]), int(t["im_id"]), int(t["obj_id"]), int(t.get("inst_count", 1))) for t in raw]


# ----------------------------------------------------------------------------- results CSV


def write_results_csv(path: str | Path, estimates: Iterable[BopEstimate]) -> None:
    """BOP results CSV: R row-major and t in **mm**, each space-separated; floats are written
    with ``repr`` so that reading gives back the same numbers."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(RESULTS_HEADER)
        for e in estimates:
            rot = " ".join(repr(float(v)) for v in e.pose[:3, :3].reshape(-1))
            trans = " ".join(repr(float(v) / MM_TO_M) for v in e.pose[:3, 3])
            writer.writerow([e.scene_id, e.im_id, e.obj_id, repr(float(e.score)), rot, trans, repr(float(e.time))])


def read_results_csv(path: str | Path) -> list[BopEstimate]:
    """Inverse of :func:`write_results_csv` (and the format of any BOP submission)."""
    out = []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = set(RESULTS_HEADER) - set(reader.fieldnames or ())
        if missing:
            raise BopFormatError(f"{path}: header lacks {sorted(missing)}")
        for line, row in enumerate(reader, start=2):
            try:
                rot = np.array(row["R"].split(), dtype=np.float64)
                trans = np.array(row["t"].split(), dtype=np.float64)
                if rot.size != 9 or trans.size != 3:
                    raise ValueError(f"R has {rot.size} values and t {trans.size} (want 9 and 3)")
                out.append(BopEstimate(int(row["scene_id"]), int(row["im_id"]), int(row["obj_id"]), float(row["score"]),
                                       pose_from_bop(rot, trans), float(row["time"] or -1)))
            except ValueError as exc:
                raise BopFormatError(f"{path} line {line}: {exc}") from exc
    return out


# ----------------------------------------------------------------------------- initial poses


def match_initial_poses(instances: Sequence[BopInstance], estimates: Sequence[BopEstimate]) -> list[np.ndarray | None]:
    """An initial pose for each instance from a results CSV (e.g. a coarse estimator's).

    Estimates are matched within the same (scene, image, object); when an image holds several
    instances of one object, pairs are taken greedily by the distance between the estimated
    and the true translation, each estimate used once.  Instances left without an estimate
    get ``None``."""
    by_key: dict[tuple[int, int, int], list[int]] = {}
    for i, e in enumerate(estimates):
        by_key.setdefault(e.key, []).append(i)
    inst_by_key: dict[tuple[int, int, int], list[int]] = {}
    for j, inst in enumerate(instances):
        inst_by_key.setdefault(inst.key, []).append(j)
    result: list[np.ndarray | None] = [None] * len(instances)
    for key, inst_idx in inst_by_key.items():
        est_idx = by_key.get(key, [])
        pairs = sorted((float(np.linalg.norm(estimates[e].pose[:3, 3] - instances[j].pose[:3, 3])), j, e)
                       for j in inst_idx for e in est_idx)
        used_inst, used_est = set(), set()
        for _, j, e in pairs:
            if j not in used_inst and e not in used_est:
                result[j] = estimates[e].pose.copy()
                used_inst.add(j)
                used_est.add(e)
    return result


def noisy_initial_poses(instances: Sequence[BopInstance], seed: int, cfg: SynthConfig | None = None) -> list[np.ndarray]:
    """Initial poses from the training noise model (Euler N(0, 15 deg) per axis capped at
    45 deg, translation N(0, (1, 1, 5) cm)); instance ``i`` uses the stream ``(seed, i)``."""
    cfg = cfg or SynthConfig()
    return [sample_initial_pose(inst.pose, np.random.default_rng([seed, i]), cfg) for i, inst in enumerate(instances)]


# ----------------------------------------------------------------------------- samples


def training_symmetries(info) -> np.ndarray:
    """(MAX_TRAINING_SYMMETRIES, 4, 4) float32 symmetry transforms of a ``service.catalog.ObjectInfo``
    for the training loss (``losses.nearest_symmetric_pose``): identity first, continuous
    symmetries in 32 steps (11.25°, coarse enough for picking the nearest equivalent), evenly
    thinned when discrete x continuous exceeds the maximum, padded with the identity."""
    syms = symmetry_transforms(info.symmetries_discrete, info.symmetries_continuous, info.diameter,
                               max_discretisation_step=np.pi / 32)
    if len(syms) > MAX_TRAINING_SYMMETRIES:
        syms = [syms[i] for i in np.linspace(0, len(syms) - 1, MAX_TRAINING_SYMMETRIES).round().astype(int)]
    out = np.tile(np.eye(4, dtype=np.float32), (MAX_TRAINING_SYMMETRIES, 1, 1))
    out[:len(syms)] = np.asarray(syms, dtype=np.float32)
    return out


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise BopFormatError(f"{path} could not be decoded")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_depth_m(instance: BopInstance) -> np.ndarray:
    """The instance's image depth (H, W) float32 in metres (0 = no measurement)."""
    raw = cv2.imread(str(instance.depth_path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise BopFormatError(f"{instance.depth_path} is not a single-channel depth image")
    return raw.astype(np.float32) * np.float32(instance.depth_scale_mm * MM_TO_M)


def make_sample(instance: BopInstance, pose_init: np.ndarray, catalog: ObjectCatalog, renderer: Renderer,
                crop_size: int = 128, crop_scale: float = 1.2, image: np.ndarray | None = None,
                full_image: bool = False) -> dict[str, np.ndarray]:
    """One crop-level sample with the keys and dtypes of ``model_export.synth.SHARD_KEYS``.

    Does what the service does for a request: crop around ``pose_init`` (object points
    projected with the image's ``K``), render the object at ``pose_init`` with ``K_crop`` and
    the fixed lighting.  ``shape_seed``
    holds the BOP object id (BOP samples have no procedural shape), and the ``bop_*`` keys
    name the instance."""
    obj = catalog.get(instance.object_id)
    image = read_rgb(instance.rgb_path) if image is None else image
    crop = geo.compute_crop(instance.K, pose_init, obj.points, crop_size, scale=crop_scale)
    source = renderer.render([SceneItem(instance.object_id, obj.mesh, pose_init)], crop.K_crop, crop_size, crop_size,
                             lighting=FIXED_LIGHTING)
    sample = {
        "target": geo.warp_to_crop(image, crop),
        "source": source.rgb,
        "source_depth": source.depth,
        "K_crop": crop.K_crop.astype(np.float32),
        "K": instance.K.astype(np.float32),
        "pose_init": np.asarray(pose_init, dtype=np.float32),
        "pose_gt": instance.pose.astype(np.float32),
        "points": obj.points.astype(np.float32),
        "symmetries": training_symmetries(obj.info),
        "diameter": np.float32(obj.info.diameter),
        "visib_fract": np.float32(instance.visib_fract),
        "shape_seed": np.int64(instance.obj_id),
        "bop_scene_id": np.int64(instance.scene_id),
        "bop_im_id": np.int64(instance.im_id),
        "bop_obj_id": np.int64(instance.obj_id),
        "bop_gt_id": np.int64(instance.gt_id),
    }
    if full_image:
        sample["image"] = image
        if instance.depth_path is not None:
            sample[SCENE_DEPTH_KEY] = encode_scene_depth(read_depth_m(instance))
    return sample


def write_shards(dataset: BopDataset, instances: Sequence[BopInstance], poses_init: Sequence[np.ndarray], out_dir: Path,
                 crop_size: int = 128, crop_scale: float = 1.2, shard_size: int = 250,
                 full_image: bool = False) -> list[Path]:
    """Samples of ``instances`` as ``shard_{i:05d}.npz`` (readable by ``ShardDataset``).

    Runs in this process (one GL context, no workers): a BOP test split has thousands of
    instances, not the tens of thousands synthetic training needs."""
    out_dir.mkdir(parents=True, exist_ok=True)
    keys = SHARD_KEYS + ("symmetries",) + BOP_ID_KEYS + (("image",) if full_image else ())
    if full_image and instances and all(inst.depth_path is not None for inst in instances):
        keys += (SCENE_DEPTH_KEY,)  # every image has depth: the set supports VSD
    paths = []
    renderer = Renderer(crop_size, crop_size)
    try:
        for shard_index, start in enumerate(range(0, len(instances), shard_size)):
            samples, cached_path, cached_image = [], None, None
            for inst, pose0 in zip(instances[start:start + shard_size], poses_init[start:start + shard_size]):
                if inst.rgb_path != cached_path:  # instances of one image are consecutive
                    cached_path, cached_image = inst.rgb_path, read_rgb(inst.rgb_path)
                samples.append(make_sample(inst, pose0, dataset.catalog, renderer, crop_size, crop_scale,
                                           image=cached_image, full_image=full_image))
            path = out_dir / f"shard_{shard_index:05d}.npz"
            np.savez(path, **{k: np.stack([s[k] for s in samples]) for k in keys})
            paths.append(path)
    finally:
        renderer.close()
    return paths


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Turn a BOP dataset split into GMFlow sample shards.")
    parser.add_argument("--root", type=Path, required=True, help="dataset folder (holds models/ and the split)")
    parser.add_argument("--split", default="test", help="split folder, e.g. test, train_pbr")
    parser.add_argument("--models", default="models", help="models folder name under --root")
    parser.add_argument("--targets", type=Path, default=None, help="BOP19 target list (test_targets_bop19.json)")
    parser.add_argument("--init-csv", type=Path, default=None, help="initial poses from a BOP results CSV")
    parser.add_argument("--noise-seed", type=int, default=0, help="seed of the noisy initial poses (no --init-csv)")
    parser.add_argument("--min-visib", type=float, default=0.0, help="skip instances less visible than this")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--crop-size", type=int, default=128)
    parser.add_argument("--crop-scale", type=float, default=1.2)
    parser.add_argument("--shard-size", type=int, default=250)
    parser.add_argument("--full-image", action="store_true", help="store the whole image (for pipeline evaluation)")
    args = parser.parse_args(argv)

    dataset = BopDataset(args.root, args.split, args.models)
    targets = None
    if args.targets is not None:  # BOP ships the target list beside the split: look there too
        path = args.targets if args.targets.exists() else args.root / args.targets
        targets = read_targets(path)
    instances = [i for i in dataset.instances(targets, args.min_visib) if i.object_id in dataset.catalog]
    if args.init_csv:
        matched = match_initial_poses(instances, read_results_csv(args.init_csv))
        kept = [(i, p) for i, p in zip(instances, matched) if p is not None]
        print(f"{len(kept)} of {len(instances)} instances have an initial pose in {args.init_csv}")
        instances, poses = [i for i, _ in kept], [p for _, p in kept]
    else:
        poses = noisy_initial_poses(instances, args.noise_seed)
    paths = write_shards(dataset, instances, poses, args.out, args.crop_size, args.crop_scale, args.shard_size,
                         args.full_image)
    print(f"wrote {len(instances)} samples in {len(paths)} shards to {args.out}")


if __name__ == "__main__":
    main()
