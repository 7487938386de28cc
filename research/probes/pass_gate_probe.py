"""Probe: which objects gain from a second and third render-and-refine pass, and can the
pipeline tell them apart from what it already knows after a pass?

On held-out training-split samples with full images (``gmflow synth --full-image``), the service's
pipeline (``RefinementPipeline.refine`` from the camera image, then ``another_pass`` twice) records
after every pass the pose, the calibrated score and how far the pass moved the pose (the mean
displacement of the object's points between the pass's start and end, in diameters; the first
pass starts at the initial pose).  Then it replays pass policies over those records (``service.pipeline.PassPolicy``):
*another pass only while the last one moved the pose more than tau* or *only while its score is
below s*, at most two or three passes, answered by the pass the object stopped at or by its
best-scored pass, and prints their ADD(-S)-0.1d recall by visibility and appearance with the
mean passes run and a paired test against one pass.

``nice -n 19 .venv/bin/python -m research.probes.pass_gate_probe --model models/gmflow-small \
--data data/heldout/train-v2-403 --cache data/heldout/pass-gate-v2-403.npz \
--templates data/templates/heldout``
"""

from __future__ import annotations

import time

import numpy as np
from scipy.stats import binomtest
from tqdm import tqdm

from model_export.evaluation.objects import BenchmarkObjects, synthetic_objects
from model_export.evaluation.probes import appearance_groups, appearance_table, cached_outputs, probe_parser, recall_table
from model_export.evaluation.shards import ShardArrays, load_benchmark, shard_symmetries
from service import metrics
from service.model import OnnxRefinerModel
from service.pipeline import PassPolicy, RefinementPipeline, RefineOptions, RefineTarget
from service.rendering import RendererPool
from service.template_cache import TemplateCache

PASSES = 3
MOVE_GATES_D = (0.0, 0.005, 0.01, 0.02, 0.03, 0.05, 0.08, 0.12)
SCORE_GATES = (None, 0.9, 0.7, 0.5, 0.3)  # None: every pass asked for runs


def scored_by_adds(data: dict[str, np.ndarray], i: int) -> bool:
    """Whether sample ``i``'s poses count by ADD-S: flagged symmetric, or with symmetries in its shard."""
    flagged = bool(data["symmetric"][i]) if "symmetric" in data else False
    return flagged or ("symmetries" in data and len(shard_symmetries(data["symmetries"][i])) > 1)


def run_passes(args, data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per sample and pass: ADD(-S) error and move (diameters), score, and seconds per pass."""
    model = OnnxRefinerModel(args.model, intra_op_threads=args.threads)
    catalog = BenchmarkObjects(synthetic_objects(data))
    size = model.spec.input_size
    # every pass runs and each result is its own pass's: the gates are replayed afterwards
    pipeline = RefinementPipeline(model, catalog, RendererPool(size, size),
                                  template_cache=TemplateCache(args.templates),
                                  passes=PassPolicy(answer="last", stop_score=0.0))
    n = len(data["diameter"])
    err, moved, score = (np.zeros((n, PASSES)) for _ in range(3))
    seconds = np.zeros((n, PASSES))
    options = RefineOptions(iterations=args.iterations)
    images = ShardArrays("the pass gate probe")
    images.attach(data)
    for i in tqdm(range(n), desc="passes"):
        symmetric = bool(data["symmetric"][i]) if "symmetric" in data else False
        oid = catalog.register(int(data["shape_seed"][i]), data["points"][i], data["diameter"][i], symmetric)
        image, K = images[i], data["K"][i].astype(np.float64)
        pose0, gt = data["pose_init"][i].astype(np.float64), data["pose_gt"][i].astype(np.float64)
        points, diameter = data["points"][i].astype(np.float64), float(data["diameter"][i])
        pipeline.contour_templates(oid)  # built (or read) before the clock: the service does it at warm-up
        t0 = time.perf_counter()
        results, _, _ = pipeline.refine(image, K, [RefineTarget(oid, pose0)], options)
        start = pose0
        for k in range(PASSES):
            if k:
                t0 = time.perf_counter()
                results, _ = pipeline.another_pass(image, K, results, args.iterations)
            seconds[i, k] = time.perf_counter() - t0
            r = results[0]
            err[i, k] = metrics.add_or_adds(r.pose, gt, points, scored_by_adds(data, i)) / diameter
            moved[i, k] = metrics.add(r.pose, start, points) / diameter  # mean point displacement
            score[i, k] = r.score
            start = r.pose
    pipeline.renderers.close()
    pipeline.polish_renderers.close()
    pipeline.template_renderers.close()
    return {"err": err, "moved": moved, "score": score, "seconds": seconds}


def replay(out: dict[str, np.ndarray], passes: int, go_on: np.ndarray, keep: str) -> tuple[np.ndarray, np.ndarray]:
    """Each object's error under a pass policy, and the passes it ran: it takes pass k + 2 after
    pass k + 1 while ``go_on[i, k]`` (and ``passes`` allows); ``keep`` "last" answers with the
    pass it stopped at, "best_score" with its best-scored pass so far."""
    n = len(out["err"])
    err, ran = np.zeros(n), np.zeros(n, int)
    for i in range(n):
        stop = passes - 1
        for k in range(passes - 1):
            if not go_on[i, k]:
                stop = k
                break
        scores = out["score"][i, :stop + 1]
        # the service's PassPolicy: a tie goes to the later pass
        answer = stop - int(np.argmax(scores[::-1])) if keep == "best_score" else stop
        err[i], ran[i] = out["err"][i, answer], stop + 1
    return err, ran


def main(argv: list[str] | None = None) -> None:
    parser = probe_parser(__doc__)
    parser.add_argument("--cache", required=True, help="per-pass records (.npz): written if missing, else read")
    parser.add_argument("--templates", required=True, help="folder of contour template files (the server's cache)")
    args = parser.parse_args(argv)
    data = load_benchmark(args.data, args.limit)
    out = cached_outputs(args.cache, lambda: run_passes(args, data))
    n = len(out["err"])
    always = np.ones((n, PASSES - 1), bool)
    variants: dict[str, tuple[np.ndarray, np.ndarray]] = {"1 pass": (out["err"][:, 0], np.ones(n, int))}
    for tau in MOVE_GATES_D:
        variants[f"3, moved > {tau:.3f} d"] = replay(out, PASSES, out["moved"][:, :-1] > tau, "last")
    for passes in (2, 3):
        for s in SCORE_GATES:
            go_on = always if s is None else out["score"][:, :-1] < s
            for keep in ("last", "best_score"):
                gate = "every pass" if s is None else f"score < {s:.1f}"
                variants[f"{passes}, {gate}, {keep}"] = replay(out, passes, go_on, keep)
    correct = {label: err < 0.1 for label, (err, _) in variants.items()}
    one = correct["1 pass"]
    width = 30
    print(f"{n} samples from {args.data}, N = {args.iterations} per pass; variants: at most P passes, another "
          "pass while the gate holds, answering with the last or the best-scored pass")
    print("ADD(-S)-0.1d recall (%) by visibility, the mean passes run, and against 1 pass (only 1 / only it, p):")
    lines = recall_table(correct, data["visib_fract"], width)
    print(lines[0] + f"{'passes':>10s}{'vs 1 pass':>22s}")
    print(lines[1])
    for line, (label, (_, ran)) in zip(lines[2:], variants.items()):
        lost, gained = int((one & ~correct[label]).sum()), int((~one & correct[label]).sum())
        p = binomtest(gained, lost + gained).pvalue if lost + gained else 1.0
        print(line + f"{ran.mean():10.2f}{f'{lost} / {gained}, p = {p:.3f}':>22s}")
    print("by appearance:")
    print("\n".join(appearance_table(correct, appearance_groups(data), width)))
    start_err = np.array([metrics.add_or_adds(data["pose_init"][i].astype(np.float64),
                                              data["pose_gt"][i].astype(np.float64),
                                              data["points"][i].astype(np.float64), scored_by_adds(data, i))
                          for i in range(n)]) / data["diameter"]
    print("ended worse than the start (> 0.01 d): " + ", ".join(
        f"{label} {100 * (variants[label][0] > start_err + 0.01).mean():.1f} %"
        for label in ("1 pass", "3, every pass, last", "3, every pass, best_score", "3, score < 0.9, best_score")))
    print("pass moves (median d): " + ", ".join(f"pass {k + 1} {np.median(out['moved'][:, k]):.3f}"
                                               for k in range(PASSES)))
    print("seconds per pass (median): " + ", ".join(f"pass {k + 1} {1e3 * np.median(out['seconds'][:, k]):.1f} ms"
                                                  for k in range(PASSES)))


if __name__ == "__main__":
    main()
