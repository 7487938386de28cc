"""Synthetic training and benchmark data rendered with the service's own renderer and crop.

One sample mimics one service request: a 640x480 camera image of a procedural object (random
pose at 0.4-1.2 m, random lighting, photo-like noise background, occluders in front of it,
truncation at the image border), a noisy initial pose (Euler N(0, 15 deg) per axis rejected
beyond 45 deg, translation N(0, (1, 1, 5) cm)), the crop around the *initial* pose computed by
:func:`service.geometry.compute_crop` and resampled with :func:`service.geometry.warp_to_crop`
exactly as the service does, and the source render at the initial pose with ``K_crop``, a black
background and the service's fixed lighting.  The ground-truth flow is derived in training
from the source depth and the two poses (:mod:`model_export.torch_geometry`).

Splits (``--split``): ``train`` (600 training shapes, an occluder in 60 % of scenes),
``train-occluded`` (the same shapes, 1-3 occluders in every scene: mostly < 0.7 visible),
``train-fine`` (the same shapes, initial poses about as far off as after one refinement pass:
for the render-and-refine passes after the first), ``train-flat`` (the ``train`` scenes with half
the objects painted one flat colour: textureless parts, which the other splits lack),
``synth-v1`` (the benchmark: 60 held-out shapes, full images and scene depth stored) and
``synth-v1-flat`` (the benchmark's shapes, every object flat-coloured, other seeds).

Everything is a function of ``(split seed, sample index)``: shards are reproducible.
Rendering needs a GL context, which does not survive ``fork``: shards are written by
``spawn`` workers.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from model_export.synth_v2 import IMAGE_SIZES, V2_KEYS, V2Config, V2SampleGenerator, occluded_v2_config, synth_v2_config
from model_export.shapes import HELD_OUT_SHAPE_OFFSET, TRAIN_SHAPES, make_shape, mesh_diameter, sample_surface_points
from model_export.sampling import (  # noqa: F401  (re-exported: the v1 generator's users import them from here)
    SCENE_DEPTH_KEY, SCENE_DEPTH_UNIT_M, decode_scene_depth, encode_scene_depth, random_rotation, sample_initial_pose)
from service.geometry import compute_crop, make_pose, warp_to_crop
from service.rendering import FIXED_LIGHTING, Lighting, Renderer, SceneItem

IMAGE_WIDTH, IMAGE_HEIGHT = 640, 480
FOCAL = 572.4  # LINEMOD-like camera
NUM_POINTS = 1000  # model points per sample for the point-matching loss
# Scene placements tried per sample.  Raising it keeps every existing sample bit-identical (the
# first tries consume the same random numbers); the occluded split needs more than 20.
MAX_PLACEMENT_ATTEMPTS = 200


@dataclass(frozen=True)
class SynthConfig:
    crop_size: int = 128
    crop_scale: tuple[float, float] = (1.1, 1.4)  # random in training; the benchmark fixes 1.2
    depth_range: tuple[float, float] = (0.4, 1.2)
    rot_noise_deg: float = 15.0
    rot_noise_max_deg: float = 45.0
    trans_noise_m: tuple[float, float, float] = (0.01, 0.01, 0.05)
    occluder_prob: float = 0.6
    occluder_count: tuple[int, int] = (1, 3)  # [low, high) occluders in a scene that has them
    occluder_spread: float = 0.35  # std of an occluder's offset from the object centre, in diameters
    min_visible: float = 0.2
    shape_offset: int = 0  # 0 = training shapes; HELD_OUT_SHAPE_OFFSET = benchmark shapes
    num_shapes: int = TRAIN_SHAPES
    # share of scenes whose object is painted one flat colour (textureless; its shading remains)
    flat_fraction: float = 0.0


def synth_v1_config() -> SynthConfig:
    """The public benchmark: held-out shapes, fixed inference crop scale."""
    return SynthConfig(crop_scale=(1.2, 1.2), shape_offset=HELD_OUT_SHAPE_OFFSET, num_shapes=60)


def occluded_train_config() -> SynthConfig:
    """Training shapes, every scene occluded by 1-3 objects placed closer to the centre:
    most visible fractions fall below 0.7 (the plain ``train`` split has only 11 % below 0.4)."""
    return SynthConfig(occluder_prob=1.0, occluder_count=(1, 4), occluder_spread=0.25, min_visible=0.15)


def fine_train_config() -> SynthConfig:
    """Training shapes with the initial-pose noise of a second pass: after one pass of the
    shipped model the median errors on synth-v1 are ~6 deg and (0.02, 0.02, 0.08) diameters
    (~(3, 3, 13) mm), so a quarter of the training noise in rotation, less than half in depth."""
    return SynthConfig(rot_noise_deg=4.0, rot_noise_max_deg=20.0, trans_noise_m=(0.004, 0.004, 0.02))


def flat_train_config() -> SynthConfig:
    """``train`` with half the objects flat-coloured."""
    return SynthConfig(flat_fraction=0.5)


def flat_benchmark_config() -> SynthConfig:
    """synth-v1's held-out shapes, every object flat-coloured."""
    return replace(synth_v1_config(), flat_fraction=1.0)


SPLITS = {"train": (SynthConfig, 0, False), "train-occluded": (occluded_train_config, 1, False),
          "train-fine": (fine_train_config, 3, False), "train-flat": (flat_train_config, 4, False),
          "synth-v1": (synth_v1_config, 2024, True),
          "synth-v1-flat": (flat_benchmark_config, 2025, True),
          # generator v2 (model_export.synth_v2): household-like objects with image textures, realistic scenes
          "train-v2": (V2Config, 100, False), "train-v2-occluded": (occluded_v2_config, 101, False),
          "synth-v2": (synth_v2_config, 2026, True)}  # name -> (config builder, default seed, full image)


def random_background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """Photo-like clutter: smooth colour noise, random shapes and lines, sensor-like grain."""
    low = rng.uniform(0, 255, size=(int(rng.integers(2, 12)), int(rng.integers(2, 12)), 3)).astype(np.float32)
    img = cv2.resize(low, (width, height), interpolation=cv2.INTER_CUBIC)
    img = np.clip(img, 0, 255).astype(np.uint8)
    for _ in range(int(rng.integers(5, 40))):
        colour = tuple(int(c) for c in rng.integers(0, 256, size=3))
        kind = rng.integers(0, 3)
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        if kind == 0:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(5, 200)), y + int(rng.integers(5, 200))), colour, -1)
        elif kind == 1:
            cv2.circle(img, (x, y), int(rng.integers(3, 80)), colour, -1)
        else:
            end = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            cv2.line(img, (x, y), end, colour, int(rng.integers(1, 8)))
    grain = np.empty(img.shape, dtype=np.int16)
    cv2.setRNGSeed(int(rng.integers(0, 2**31)))  # seeded per sample: shards stay reproducible
    cv2.randn(grain, 0, float(rng.uniform(2, 12)))  # cv2's RNG: ~10x faster than numpy's here
    return cv2.add(img.astype(np.int16), grain).clip(0, 255).astype(np.uint8)


def random_lighting(rng: np.random.Generator) -> Lighting:
    direction = rng.normal(size=3)
    direction[2] = abs(direction[2]) + 0.3  # light from roughly behind the camera
    return Lighting(
        ambient=float(rng.uniform(0.25, 0.8)),
        directional=float(rng.uniform(0.8, 3.5)),
        direction_cam=tuple(direction / np.linalg.norm(direction)),
        colour=tuple(rng.uniform(0.8, 1.0, size=3)),
    )


class SampleGenerator:
    """Renders samples; owns a renderer, so use one generator per process/thread."""

    def __init__(self, cfg: SynthConfig) -> None:
        self.cfg = cfg
        self.renderer = Renderer(IMAGE_WIDTH, IMAGE_HEIGHT, max_meshes=cfg.num_shapes)
        self._meshes: dict[int, tuple] = {}

    def _shape(self, shape_seed: int):
        if shape_seed not in self._meshes:
            if len(self._meshes) > 2000:  # bound memory; all training shapes fit
                self._meshes.pop(next(iter(self._meshes)))
            mesh = make_shape(shape_seed)
            points = sample_surface_points(mesh, NUM_POINTS, seed=shape_seed)
            diameter = mesh_diameter(mesh.vertices)
            self._meshes[shape_seed] = (mesh, points, diameter)
        return self._meshes[shape_seed]

    def generate(self, rng: np.random.Generator, full_image: bool = False) -> dict:
        cfg = self.cfg
        shape_seed = cfg.shape_offset + int(rng.integers(0, cfg.num_shapes))
        mesh, points, diameter = self._shape(shape_seed)
        mesh_key: int | str = shape_seed
        # (the extra draw only where flat objects exist, so the other splits' samples are unchanged)
        if cfg.flat_fraction > 0 and rng.random() < cfg.flat_fraction:
            rgb = rng.integers(40, 231, size=3)
            # the renderer caches meshes by key: one per shape and colour (its LRU bounds them)
            mesh, mesh_key = flat_coloured(mesh, rgb), f"flat-{shape_seed}-" + "-".join(map(str, rgb))
        K = np.array([[FOCAL, 0, IMAGE_WIDTH / 2 + rng.normal(scale=5)],
                      [0, FOCAL, IMAGE_HEIGHT / 2 + rng.normal(scale=5)], [0, 0, 1.0]])
        for _attempt in range(MAX_PLACEMENT_ATTEMPTS):
            z = rng.uniform(*cfg.depth_range)
            # object centre anywhere in the image, so that some are truncated by the border
            u, v = rng.uniform(0, IMAGE_WIDTH), rng.uniform(0, IMAGE_HEIGHT)
            centre = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
            pose_gt = make_pose(random_rotation(rng), centre)
            items = [SceneItem(mesh_key, mesh, pose_gt)]
            if rng.random() < cfg.occluder_prob:
                for _ in range(int(rng.integers(*cfg.occluder_count))):
                    occ_seed = int(rng.integers(0, 10_000_000))
                    occ_key = cfg.shape_offset + occ_seed % cfg.num_shapes
                    occ_mesh = self._shape(occ_key)[0]
                    target = centre + rng.normal(scale=diameter * cfg.occluder_spread, size=3)
                    frac = rng.uniform(0.55, 0.9)
                    items.append(SceneItem(occ_key, occ_mesh, make_pose(random_rotation(rng), target * frac)))
            obj_only = self.renderer.render(items[:1], K, depth_only=True)
            if not obj_only.mask.any():
                continue
            scene = self.renderer.render(items, K, lighting=random_lighting(rng))
            visible = obj_only.mask & (np.abs(scene.depth - obj_only.depth) < 1e-4)
            # Visible fraction over the whole projection, border truncation included.
            total = self._full_projection_area(items[0], K)
            visib_fract = min(1.0, float(visible.sum()) / max(total, 1.0))
            if visib_fract >= cfg.min_visible:
                break
        else:
            raise RuntimeError(f"could not place a sufficiently visible object in {MAX_PLACEMENT_ATTEMPTS} attempts")
        background = random_background(rng, IMAGE_WIDTH, IMAGE_HEIGHT)
        image = np.where(scene.mask[..., None], scene.rgb, background)
        image = _photometric_jitter(image, rng)

        pose_init = sample_initial_pose(pose_gt, rng, cfg)
        crop = compute_crop(K, pose_init, points, cfg.crop_size, scale=float(rng.uniform(*cfg.crop_scale)))
        target_crop = warp_to_crop(image, crop)
        source = self.renderer.render([SceneItem(mesh_key, mesh, pose_init)], crop.K_crop, cfg.crop_size, cfg.crop_size,
                                      lighting=FIXED_LIGHTING)
        sample = {
            "target": target_crop,
            "source": source.rgb,
            "source_depth": source.depth,
            "K_crop": crop.K_crop.astype(np.float32),
            "K": K.astype(np.float32),
            "pose_init": pose_init.astype(np.float32),
            "pose_gt": pose_gt.astype(np.float32),
            "points": points.astype(np.float32),
            "diameter": np.float32(diameter),
            "visib_fract": np.float32(visib_fract),
            "shape_seed": np.int64(shape_seed),
        }
        if full_image:
            sample["image"] = image
            sample[SCENE_DEPTH_KEY] = encode_scene_depth(scene.depth)
        return sample

    def _full_projection_area(self, item: SceneItem, K: np.ndarray) -> float:
        """Object pixels over a field of view twice the image's (so border-truncated parts
        count), rendered at half resolution into the same viewport: area x4."""
        half = np.diag([0.5, 0.5, 1.0]) @ K
        half[0, 2] += IMAGE_WIDTH / 4
        half[1, 2] += IMAGE_HEIGHT / 4
        wide = self.renderer.render([item], half, depth_only=True)
        return 4.0 * float(wide.mask.sum())

    def close(self) -> None:
        self.renderer.close()


def flat_coloured(mesh, rgb: np.ndarray):
    """A copy of ``mesh`` with every vertex one colour (``rgb``, 0-255)."""
    flat = mesh.copy()
    flat.visual.vertex_colors = np.tile(np.append(np.asarray(rgb, dtype=np.uint8), 255), (len(flat.vertices), 1))
    return flat


def _photometric_jitter(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    gain = rng.uniform(0.7, 1.3) * rng.uniform(0.85, 1.15, size=3)
    img = cv2.convertScaleAbs(image.astype(np.float32) * gain.astype(np.float32), alpha=1.0,
                              beta=float(rng.uniform(-25, 25)))
    if rng.random() < 0.3:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.2))
    noise = np.empty(img.shape, dtype=np.int16)
    cv2.setRNGSeed(int(rng.integers(0, 2**31)))
    cv2.randn(noise, 0, float(rng.uniform(0, 6)))
    return cv2.add(img.astype(np.int16), noise).clip(0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- shards

FULL_IMAGE_KEYS = ("image", SCENE_DEPTH_KEY)


SHARD_KEYS = ("target", "source", "source_depth", "K_crop", "K", "pose_init", "pose_gt", "points",
              "diameter", "visib_fract", "shape_seed")


def make_generator(cfg: SynthConfig | V2Config, seed: int, shard_index: int,
                   full_image: bool) -> SampleGenerator | V2SampleGenerator:
    """The generator of ``cfg``'s kind for one shard.  v2 full-image shards stack their camera
    images, so each has one image size: every fourth shard 1280x720, the others 640x480."""
    if isinstance(cfg, V2Config):
        size = IMAGE_SIZES[int(shard_index % 4 == 3)] if full_image else None
        return V2SampleGenerator(cfg, pool_seed=(seed, shard_index), image_size=size)
    return SampleGenerator(cfg)


def write_shard(args: tuple[SynthConfig | V2Config, int, int, int, str, bool]) -> str:
    cfg, seed, shard_index, size, out_dir, full_image = args
    gen = make_generator(cfg, seed, shard_index, full_image)
    samples = [gen.generate(np.random.default_rng([seed, shard_index, i]), full_image=full_image)
               for i in range(size)]
    gen.close()
    keys = SHARD_KEYS + (V2_KEYS if isinstance(cfg, V2Config) else ()) + (FULL_IMAGE_KEYS if full_image else ())
    path = Path(out_dir) / f"shard_{shard_index:05d}.npz"
    tmp = path.with_name(path.name + ".tmp")  # a trainer refreshing the folder never sees half a shard
    with open(tmp, "wb") as f:
        np.savez(f, **{k: np.stack([s[k] for s in samples]) for k in keys})
    os.replace(tmp, path)
    return str(path)


def generate_shards(out_dir: Path, cfg: SynthConfig, seed: int, num_samples: int, shard_size: int,
                    workers: int, full_image: bool = False) -> list[str]:
    out_dir.mkdir(parents=True, exist_ok=True)
    num_shards = (num_samples + shard_size - 1) // shard_size
    todo = []
    for i in range(num_shards):
        size = min(shard_size, num_samples - i * shard_size)
        if not (out_dir / f"shard_{i:05d}.npz").exists():  # resumable
            todo.append((cfg, seed, i, size, str(out_dir), full_image))
    (out_dir / "config.json").write_text(json.dumps({"synth": asdict(cfg), "seed": seed, "num_samples": num_samples,
                                                     "shard_size": shard_size, "full_image": full_image}, indent=1))
    ctx = mp.get_context("spawn")  # GL contexts do not survive fork
    with ctx.Pool(workers) as pool:
        paths = list(tqdm(pool.imap_unordered(write_shard, todo), total=len(todo), desc="shards"))
    return sorted(paths)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Render synthetic GMFlow training/benchmark shards.")
    parser.add_argument("--out", type=Path, required=True, help="folder the shard_*.npz files are written to")
    parser.add_argument("--split", choices=sorted(SPLITS), default="train",
                        help="train: training shapes, occluders in 60 %% of scenes; train-occluded: occluders in "
                             "every scene; train-fine: initial poses as far off as after one pass; train-flat: train "
                             "with half the objects flat-coloured (textureless); synth-v1: the benchmark (held-out "
                             "shapes, full images and scene depth); synth-v1-flat: the benchmark's shapes, every "
                             "object flat-coloured; train-v2: generator v2 (household-like shape families, image "
                             "textures, support plane and wall or photo, 3D occluders and distractors, several lights, "
                             "per-sample cameras, sensor noise); train-v2-occluded: v2 with occluders in every scene; "
                             "synth-v2: the v2 benchmark (held-out objects, a held-out shape and texture family, "
                             "held-out photos; full images and scene depth). Default: train")
    parser.add_argument("--num-samples", type=int, default=20000, help="default: 20000")
    parser.add_argument("--shard-size", type=int, default=250, help="samples per shard file (default: 250)")
    parser.add_argument("--workers", type=int, default=2, help="spawned render processes (default: 2)")
    parser.add_argument("--seed", type=int, default=None,
                        help="default: " + ", ".join(f"{seed} for {name}" for name, (_, seed, _) in SPLITS.items()))
    parser.add_argument("--crop-size", type=int, default=128,
                        help="crop side in pixels; must match the model's input size (default: 128)")
    parser.add_argument("--full-image", action="store_true",
                        help="also keep each sample's camera image and scene depth (the benchmarks always do), so "
                             "that render-and-refine passes can be evaluated on held-out training-split samples")
    args = parser.parse_args(argv)
    build, default_seed, full = SPLITS[args.split]
    cfg = replace(build(), crop_size=args.crop_size)
    seed = default_seed if args.seed is None else args.seed
    t0 = time.time()
    generate_shards(args.out, cfg, seed, args.num_samples, args.shard_size, args.workers,
                    full_image=full or args.full_image)
    print(f"wrote {args.num_samples} samples to {args.out} in {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
