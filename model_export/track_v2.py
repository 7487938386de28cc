"""Tracking sequences of the generator-v2 world, evaluated through TrackPose as a robot's video
stream would run: ``python -m model_export.track_v2 --model models/gmflow-small --out <dir>``.

Each sequence is one held-out v2 object (benchmark object seeds) in a v2 scene (support plane,
wall or photo, distractors, coloured lights, a per-sequence camera at 640x480), moving slowly:
about 1 deg and 2 mm per frame about and along random directions.  In the second half an
occluder (another generated object) sweeps across in front of it.  The stream starts 3 deg and
5 mm from the truth.  The objects are exported as a BOP models folder (textured GLB in mm,
``models_info.json`` with the symmetries of the flat-coloured symmetric ones), ``gmflow serve
--objects`` serves them, and the sequences are streamed with ``PoseRefinerClient.track``.

Reported: the share of frames within 0.1 d (ADD, ADD-S for symmetric objects) overall, before
and after the occluder arrives, and the tracks lost (a frame beyond 0.3 d), before the occluder
or at all.  The camera's settings and noise pattern are fixed per sequence (a real camera's
white balance does not flicker); its auto-exposure follows each frame.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from model_export.synth_v2 import (BENCHMARK_OBJECT_SEED_OFFSET, GeneratedObject, Placed, V2SampleGenerator,
                                   axis_angle_rotation, apply_sensor, make_generated_object, synth_v2_config)
from model_export.textures import photo_background
from service import geometry as geo
from service import metrics

WIDTH, HEIGHT = 640, 480
ROTATION_STEP_DEG = 1.0  # per frame
TRANSLATION_STEP_M = 0.002  # per frame
START_OFFSET = (3.0, 0.005)  # deg, m: how far from the truth the stream starts
CORRECT, LOST = 0.1, 0.3  # in diameters


@dataclass
class TrackSequence:
    index: int
    obj: GeneratedObject
    K: np.ndarray
    images: list[np.ndarray]  # (H, W, 3) uint8 each
    poses_gt: list[np.ndarray]  # 4x4 object-to-camera each
    occluder_from: int  # first frame with the occluder in view

    @property
    def object_id(self) -> str:
        return str(self.index + 1)


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def make_sequence(index: int, seed: int, frames: int) -> TrackSequence:
    """Sequence ``index`` of the set ``seed`` (deterministic)."""
    rng = np.random.default_rng([seed, index])
    cfg = replace(synth_v2_config(), occluder_prob=0.0, min_visible=0.6)  # the occluder comes later, by hand
    gen = V2SampleGenerator(cfg, pool_seed=(seed, index), image_size=(WIDTH, HEIGHT))
    try:
        obj = make_generated_object(BENCHMARK_OBJECT_SEED_OFFSET + int(rng.integers(0, 2**40)))
        K = gen.camera(rng, WIDTH, HEIGHT)
        up = gen.up_direction(rng)
        while True:  # an arrangement whose object stays inside the image for the whole sequence
            pose_gt, items, lights, ambient = gen.place(rng, obj, K, WIDTH, HEIGHT, up)
            centre_uv = geo.project_points(K, pose_gt[:3, 3][None])[0]
            if 0.25 * WIDTH < centre_uv[0] < 0.75 * WIDTH and 0.25 * HEIGHT < centre_uv[1] < 0.75 * HEIGHT:
                break
        axis, direction = _random_unit(rng), _random_unit(rng)
        occluder = gen.pool_object(int(rng.integers(0, 24)))
        occluder_turn = axis_angle_rotation(_random_unit(rng), rng.uniform(0, 2 * np.pi))
        side = np.cross(pose_gt[:3, 3], up)
        side /= np.linalg.norm(side)
        background = photo_background(rng, WIDTH, HEIGHT, held_out=True)
        sensor_seed = [seed, index, 7]
        occluder_from = frames // 2
        images, poses = [], []
        for f in range(frames):
            rotation = axis_angle_rotation(axis, np.radians(ROTATION_STEP_DEG * f)) @ pose_gt[:3, :3]
            pose = geo.make_pose(rotation, pose_gt[:3, 3] + direction * TRANSLATION_STEP_M * f)
            scene = [replace(items[0], pose=pose)] + items[1:]
            if f >= occluder_from:  # sweeping from one side of the object to the other
                progress = (f - occluder_from) / max(frames - occluder_from - 1, 1)
                lateral = side * (obj.diameter + occluder.diameter) * (progress - 0.5) * 1.6
                position = pose[:3, 3] * 0.75 + lateral
                scene.append(Placed(("object", -1), occluder.mesh, geo.make_pose(occluder_turn, position),
                                    occluder.appearance.image, occluder.appearance.metallic,
                                    occluder.appearance.roughness))
            rgb, depth = gen.scene_renderer.render(scene, lights, ambient, K, WIDTH, HEIGHT)
            rgb = np.where((depth > 0)[..., None], rgb, background)
            images.append(apply_sensor(rgb, np.random.default_rng(sensor_seed)))
            poses.append(pose)
        return TrackSequence(index, obj, K, images, poses, occluder_from)
    finally:
        gen.close()


def export_objects(sequences: list[TrackSequence], folder: Path) -> None:
    """A BOP models folder of the sequences' objects: textured GLB in millimetres and
    ``models_info.json`` (diameter in mm; the symmetries of the symmetric ones)."""
    folder.mkdir(parents=True, exist_ok=True)
    info = {}
    for seq in sequences:
        mesh = seq.obj.mesh.copy()
        mesh.apply_scale(1000.0)
        mesh.export(folder / f"obj_{int(seq.object_id):06d}.glb")
        entry = {"diameter": 1000.0 * seq.obj.diameter, "name": f"v2-{seq.obj.family}-{seq.obj.seed}"}
        if seq.obj.symmetric:
            shape = seq.obj.shape
            discrete = []
            for t in shape.discrete_symmetries:
                m = np.array(t, dtype=np.float64)
                m[:3, 3] *= 1000.0
                discrete.append(m.reshape(-1).tolist())
            entry["symmetries_discrete"] = discrete
            if shape.symmetric_axis is not None:
                entry["symmetries_continuous"] = [{"axis": list(map(float, shape.symmetric_axis)), "offset": [0, 0, 0]}]
        info[seq.object_id] = entry
    (folder / "models_info.json").write_text(json.dumps(info, indent=1))


def perturbed_start(pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``pose`` turned START_OFFSET[0] deg about a random axis and moved START_OFFSET[1] m."""
    rotation = axis_angle_rotation(_random_unit(rng), np.radians(START_OFFSET[0])) @ pose[:3, :3]
    return geo.make_pose(rotation, pose[:3, 3] + _random_unit(rng) * START_OFFSET[1])


def sequence_errors(seq: TrackSequence, poses: list[np.ndarray]) -> np.ndarray:
    """ADD(-S) per frame, in diameters."""
    return np.array([metrics.add_or_adds(p, gt, seq.obj.points.astype(np.float64), seq.obj.symmetric)
                     for p, gt in zip(poses, seq.poses_gt)]) / seq.obj.diameter


def summarize(sequences: list[TrackSequence], errors: list[np.ndarray]) -> dict:
    before = np.concatenate([e[: s.occluder_from] for s, e in zip(sequences, errors)])
    after = np.concatenate([e[s.occluder_from:] for s, e in zip(sequences, errors)])
    every = np.concatenate(errors)
    lost = [bool((e > LOST).any()) for e in errors]
    lost_before = [bool((e[: s.occluder_from] > LOST).any()) for s, e in zip(sequences, errors)]
    return {
        "sequences": len(sequences), "frames": int(len(every)),
        "within_0.1d_pct": round(100 * float((every < CORRECT).mean()), 1),
        "within_0.1d_before_occluder_pct": round(100 * float((before < CORRECT).mean()), 1),
        "within_0.1d_with_occluder_pct": round(100 * float((after < CORRECT).mean()), 1),
        "tracks_lost": int(sum(lost)), "tracks_lost_before_occluder": int(sum(lost_before)),
        "first_lost_frame": [int(np.argmax(e > LOST)) if (e > LOST).any() else None for e in errors],
        "median_error_d": round(float(np.median(every)), 4),
    }


def run(model: str, num_sequences: int, frames: int, seed: int, workdir: Path, iterations: int = 0,
        extra_server_args: list[str] | None = None) -> dict:
    from service.client import PoseRefinerClient  # noqa: PLC0415  (gRPC client: only when streaming)
    from service.demo import start_local_server  # noqa: PLC0415

    t0 = time.time()
    sequences = [make_sequence(i, seed, frames) for i in range(num_sequences)]
    render_s = time.time() - t0
    export_objects(sequences, workdir / "objects")
    proc, target = start_local_server(model, str(workdir / "objects"), extra_server_args)
    errors = []
    try:
        with PoseRefinerClient(target, timeout_s=60.0) as client:
            client.wait_ready(120)
            for seq in sequences:
                start = perturbed_start(seq.poses_gt[0], np.random.default_rng([seed, seq.index, 11]))
                results = client.track(seq.object_id, seq.K, start, seq.images, iterations=iterations, timeout_s=600)
                errors.append(sequence_errors(seq, [r.pose for r in results]))
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    report = summarize(sequences, errors)
    report.update({"model": model, "seed": seed, "iterations": iterations or "server default",
                   "serve_args": list(extra_server_args or []),
                   "render_s": round(render_s, 1), "per_sequence_error_d": [e.round(4).tolist() for e in errors],
                   "families": [s.obj.family for s in sequences],
                   "appearance": [s.obj.appearance.cls for s in sequences]})
    return report


def markdown(report: dict, command: str) -> str:
    rows = [("frames within 0.1 d", f"{report['within_0.1d_pct']} %"),
            ("... before the occluder arrives", f"{report['within_0.1d_before_occluder_pct']} %"),
            ("... with the occluder sweeping across", f"{report['within_0.1d_with_occluder_pct']} %"),
            ("tracks lost (a frame > 0.3 d)", f"{report['tracks_lost']} of {report['sequences']}"),
            ("... before the occluder arrives", f"{report['tracks_lost_before_occluder']} of {report['sequences']}"),
            ("median error", f"{report['median_error_d']} d")]
    lines = [f"# TrackPose on v2 sequences: {report['model']}", "",
             f"{report['sequences']} sequences of {report['frames'] // max(report['sequences'], 1)} frames "
             f"(seed {report['seed']}), iterations per frame: {report['iterations']}"
             f"{', server flags: ' + shlex.join(report['serve_args']) if report.get('serve_args') else ''}. "
             f"Command: `{command}`", "",
             "| | |", "|---|---|"] + [f"| {k} | {v} |" for k, v in rows]
    lines += ["", "Objects: " + ", ".join(f"{f} ({a})" for f, a in zip(report["families"], report["appearance"])),
              "First frame beyond 0.3 d per sequence: " + ", ".join(str(x) for x in report["first_lost_frame"])]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="models/gmflow-small", help="exported model folder (default: %(default)s)")
    parser.add_argument("--sequences", type=int, default=8, help="default: %(default)s")
    parser.add_argument("--frames", type=int, default=24, help="frames per sequence (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=2027, help="default: %(default)s")
    parser.add_argument("--iterations", type=int, default=0, help="per frame; 0 = the server's TrackPose default")
    parser.add_argument("--serve-args", default="", help="extra `gmflow serve` flags of the server the streams run on, "
                        "one string (e.g. '--never-worse true --track-lost-score 0.3'); default: none")
    parser.add_argument("--out", type=Path, required=True, help="report folder (report.md, report.json)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as workdir:  # the exported meshes are rebuilt from the seed
        report = run(args.model, args.sequences, args.frames, args.seed, Path(workdir), args.iterations,
                     shlex.split(args.serve_args))
    command = "python -m model_export.track_v2 " + shlex.join(argv if argv is not None else sys.argv[1:])
    (args.out / "report.json").write_text(json.dumps(report, indent=1))
    (args.out / "report.md").write_text(markdown(report, command))
    print(markdown(report, command))


if __name__ == "__main__":
    main()
