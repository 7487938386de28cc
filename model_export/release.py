"""``python -m model_export.release --run runs/gmflow-small-v2 --out models/gmflow-small``

Turns a training run into a shippable model folder:

1. strips ``last.pt`` (or ``--checkpoint``) to weights + configs (no optimiser state: a few
   MB) as ``<out>/checkpoint.pt``;
2. exports ``encoder.onnx`` + ``step.onnx`` + ``manifest.json`` from that stripped file (so the
   manifest's source sha256 is the shipped checkpoint's);
3. copies the run's ``metrics.csv`` as ``training_metrics.csv`` and plots ``training_curve.png``.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
from pathlib import Path

import torch

from model_export.export import export
from model_export.train import load_checkpoint
from service.readout import READOUTS


def strip_checkpoint(src: Path, dst: Path) -> dict:
    ckpt = load_checkpoint(src)
    slim = {k: ckpt[k] for k in ("model", "step", "model_config", "train_config") if k in ckpt}
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(slim, dst)
    return slim


def plot_curve(metrics_csv: Path, out_png: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    rows: dict[int, dict] = {}
    with open(metrics_csv) as f:
        for row in csv.DictReader(f):
            rows[int(row["step"])] = row  # a resumed run may repeat steps: keep the last
    steps = sorted(rows)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    ax1.plot(steps, [float(rows[s]["pose"]) for s in steps], label="pose loss (last iter, 0.1 d units)")
    ax1.plot(steps, [float(rows[s]["flow_px"]) for s in steps], label="flow L1 (last iter, px)")
    ax1.set_xlabel("step")
    ax1.legend()
    ax1.grid(alpha=0.3)
    val_keys = [k for k in rows[steps[0]] if k.startswith("val_add01")]
    for k in val_keys:
        pts = [(s, 100 * float(rows[s][k])) for s in steps if rows[s].get(k)]
        if pts:
            ax2.plot(*zip(*pts), marker="o", label=k.replace("val_add01_", "ADD-0.1d "))
    ax2.set_xlabel("step")
    ax2.set_ylabel("recall on 96 synth-v1 samples (%)")
    ax2.legend()
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="training output folder (last.pt, metrics.csv)")
    parser.add_argument("--checkpoint", type=Path, default=None, help="default: <run>/last.pt")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--iterations", type=int, default=4, help="default iterations recorded in the manifest")
    parser.add_argument("--pose-readout", choices=READOUTS, default="flow_pnp_visible_aligned_contour",
                        help="recorded in the manifest (service.readout); the default is the shipped model's "
                             "(since 2026-12-24), so that a candidate is evaluated as it would ship")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    shipped = args.out / "checkpoint.pt"
    slim = strip_checkpoint(args.checkpoint or args.run / "last.pt", shipped)
    manifest = export(shipped, args.out, args.iterations, benchmark=True, pose_readout=args.pose_readout)
    if (args.run / "metrics.csv").exists():
        shutil.copy(args.run / "metrics.csv", args.out / "training_metrics.csv")
        plot_curve(args.out / "training_metrics.csv", args.out / "training_curve.png")
    print(json.dumps({"step": slim["step"], "out": str(args.out), "sha256": manifest["sha256"],
                      "benchmark": manifest.get("benchmark")}, indent=1))


if __name__ == "__main__":
    main()
