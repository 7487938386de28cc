"""The score a client thresholds, and the never-worse judgment, per model folder.

Two kinds of score, reported as ``ServerInfo.score_kind``:

- ``p_add_0.1d``: the calibrated probability that the returned pose is within 0.1 of the
  object's diameter (ADD, or ADD-S for symmetric objects).  The score stage's features
  (:mod:`service.score_features`) go through a logistic model and an isotonic map fitted
  offline on training-split samples (``model_export.calibrate``); the parameters live in the
  model folder as ``score_calibration.json``, named in the manifest and sha256-checked with
  the graphs.  The same file holds two more fitted heads: the probability that the *start*
  pose is correct (the score when the start pose is kept) and the probability that the
  refined pose ends worse than the start (its ADD(-S) above the start's by more than 0.01 d);
  above the file's ``never_worse_threshold`` the start pose is judged better.
- ``confirmed_consistency``: the former score (``service.pipeline.confirmed_score``), for a
  model folder without the file, or served with a readout the file was not fitted for.  Its
  never-worse judgment compares the two poses by the image evidence alone: the start pose is
  judged better where more rendered cells correlate with the target there than at the
  refined pose (``score_features.PhotometricEvidence``).  A weaker judgment than the fitted
  one: on the default model's 800 held-out training-split renders it kept 17 % of the start
  poses and cut the worse results from 42 to 33 % at 0.6 points of ADD-0.1d recall, where the
  fitted head reaches 25 % (docs/api.md).  The start pose's score is then its former score.

Validation happens when the model loads: a malformed file is a :class:`ModelError`, which
keeps the server from serving (it exits non-zero with the reason in the log), as a graph
that fails its check does.
"""

from __future__ import annotations

import functools
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.errors import ModelError
from service.readout import VISIBLE_NCC_THRESHOLD
from service.score_features import FEATURE_NAMES, PhotometricEvidence, ScoreInputs, score_features

log = logging.getLogger(__name__)

CALIBRATED_KIND = "p_add_0.1d"
CONSISTENCY_KIND = "confirmed_consistency"
CALIBRATION_FORMAT = "gmflow-score-calibration/1"
CALIBRATION_FILE = "score_calibration.json"  # in the model folder, named in the manifest
HEADS = ("correct", "initial_correct", "worse")  # the fitted heads every calibration file holds
CONSISTENCY_NEVER_WORSE_MARGIN = 0.0  # photo_share at the start above the refined pose's by more than this


@dataclass(frozen=True)
class Assessment:
    """The score stage's verdict on one object."""

    score: float  # for the refined pose, in [0, 1]
    initial_better: bool  # the start pose is judged closer to the truth than the refined one
    initial_score: float  # the score the start pose gets when it is returned instead
    features: np.ndarray | None = None  # FEATURE_NAMES order; None where the scorer needs none


class Scorer:
    """One score kind: an :class:`Assessment` of each refined object."""

    kind: str = ""

    def assess(self, inputs: ScoreInputs) -> Assessment:
        raise NotImplementedError


class ConsistencyScorer(Scorer):
    """The former score; the never-worse judgment by the photometric evidence at both poses
    (only that: none of the calibrated score's other features)."""

    kind = CONSISTENCY_KIND

    def assess(self, inputs: ScoreInputs) -> Assessment:
        evidence = PhotometricEvidence(inputs.prepared)
        share = lambda ncc: float((ncc > VISIBLE_NCC_THRESHOLD).mean()) if len(ncc) else 0.0
        gain = share(evidence.cell_ncc(inputs.pose)) - share(evidence.cell_ncc_at_start())
        return Assessment(inputs.consistency_score, gain < -CONSISTENCY_NEVER_WORSE_MARGIN,
                          inputs.initial_consistency_score)


BasisColumns = tuple[np.ndarray, np.ndarray, np.ndarray]


def basis_columns(knots) -> BasisColumns:
    """Per basis column of hinge knots (one sequence per feature), in the weights' order (each
    feature, then its hinges): the feature it reads, the knot subtracted (0 for the feature
    itself) and whether it is a hinge."""
    source, knot, hinge = [], [], []
    for j, feature_knots in enumerate(knots):
        source += [j] * (1 + len(feature_knots))
        knot += [0.0, *feature_knots]
        hinge += [False] + [True] * len(feature_knots)
    return np.array(source, np.intp), np.array(knot, np.float64), np.array(hinge)


def hinge_basis(z: np.ndarray, columns: BasisColumns) -> np.ndarray:
    """(..., features) standardised features -> (..., basis size): each feature and max(0, z - k)
    at its knots.  One gather and one subtraction rather than a column per hinge: per object the
    heads are on the request path."""
    source, knot, hinge = columns
    shifted = z[..., source] - knot
    # row-major like the column stack it replaced, so that products with it sum in the same order
    return np.ascontiguousarray(np.where(hinge, np.maximum(shifted, 0.0), shifted))


@dataclass(frozen=True)
class LogisticHead:
    """P(event | features) = isotonic(sigmoid(w . basis(z) + b)), z the head's ``features``
    (names, FEATURE_NAMES order or any) standardised with ``mean`` and ``scale``; basis(z) is z
    and, per feature, max(0, z - k) at its ``knots`` (a piecewise-linear response per feature;
    no knots = plain logistic regression).  The isotonic map is piecewise linear through
    (``iso_x``, ``iso_y``), both non-decreasing."""

    features: tuple[str, ...]
    mean: np.ndarray
    scale: np.ndarray
    knots: tuple[tuple[float, ...], ...]
    weights: np.ndarray
    bias: float
    iso_x: np.ndarray
    iso_y: np.ndarray

    @functools.cached_property
    def columns(self) -> np.ndarray:
        """Indices of the head's features in FEATURE_NAMES."""
        return np.array([FEATURE_NAMES.index(n) for n in self.features], dtype=np.intp)

    @functools.cached_property
    def _basis_columns(self) -> BasisColumns:
        return basis_columns(self.knots)

    def basis(self, features: np.ndarray) -> np.ndarray:
        """(..., len(features)) the head's features -> (..., basis size)."""
        return hinge_basis((np.asarray(features, dtype=np.float64) - self.mean) / self.scale, self._basis_columns)

    def logistic(self, features: np.ndarray) -> np.ndarray:
        logit = self.basis(features) @ self.weights + self.bias
        return 1.0 / (1.0 + np.exp(-np.clip(logit, -40.0, 40.0)))

    def probability(self, features: np.ndarray) -> np.ndarray:
        """For (..., len(FEATURE_NAMES)) score features (the head picks its own)."""
        return np.interp(self.logistic(np.asarray(features)[..., self.columns]), self.iso_x, self.iso_y)

    @classmethod
    def from_dict(cls, d: dict, where: str) -> "LogisticHead":
        def vector(key: str, size: int | None = None) -> np.ndarray:
            values = d.get(key)
            if not isinstance(values, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                        for v in values):
                raise ModelError(f"{where}.{key}: expected a list of numbers")
            out = np.asarray(values, dtype=np.float64)
            if size is not None and len(out) != size:
                raise ModelError(f"{where}.{key}: expected {size} values, got {len(out)}")
            if not np.isfinite(out).all():
                raise ModelError(f"{where}.{key}: values must be finite")
            return out

        names = d.get("features")
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            raise ModelError(f"{where}.features: expected a list of feature names")
        unknown = [n for n in names if n not in FEATURE_NAMES]
        if unknown or len(set(names)) != len(names):
            raise ModelError(f"{where}.features: unknown or repeated names {unknown or names} "
                             f"(known: {', '.join(FEATURE_NAMES)})")
        features = len(names)
        knots = d.get("knots", [[] for _ in range(features)])
        if (not isinstance(knots, list) or len(knots) != features
                or not all(isinstance(k, list) and all(isinstance(v, (int, float)) and math.isfinite(v) for v in k)
                           for k in knots)):
            raise ModelError(f"{where}.knots: expected {features} lists of finite numbers")
        scale = vector("scale", features)
        if (scale <= 0).any():
            raise ModelError(f"{where}.scale: values must be > 0")
        bias = d.get("bias")
        if not isinstance(bias, (int, float)) or isinstance(bias, bool) or not math.isfinite(bias):
            raise ModelError(f"{where}.bias: expected a finite number")
        iso_x, iso_y = vector("iso_x"), vector("iso_y")
        if len(iso_x) < 2 or len(iso_x) != len(iso_y):
            raise ModelError(f"{where}: iso_x and iso_y need the same length, at least 2")
        if (np.diff(iso_x) < 0).any() or (np.diff(iso_y) < 0).any():
            raise ModelError(f"{where}: iso_x and iso_y must be non-decreasing")
        if iso_y[0] < 0 or iso_y[-1] > 1:
            raise ModelError(f"{where}.iso_y: probabilities must lie in [0, 1]")
        size = features + sum(len(k) for k in knots)
        return cls(tuple(names), vector("mean", features), scale, tuple(tuple(float(v) for v in k) for k in knots),
                   vector("weights", size), float(bias), iso_x, iso_y)

    def to_dict(self) -> dict:
        return {"features": list(self.features), "mean": self.mean.tolist(), "scale": self.scale.tolist(),
                "knots": [list(k) for k in self.knots], "weights": self.weights.tolist(), "bias": self.bias,
                "iso_x": self.iso_x.tolist(), "iso_y": self.iso_y.tolist()}


@dataclass(frozen=True)
class ScoreCalibration:
    """A model folder's ``score_calibration.json``: the fitted heads (each with its features),
    the never-worse threshold and what the fit was for (readout, iterations)."""

    heads: dict[str, LogisticHead]
    never_worse_threshold: float
    pose_readout: str
    iterations: int
    record: dict  # how and on what it was fitted, its held-out check (reported, not used)

    @classmethod
    def from_dict(cls, d: object, where: str = "score_calibration.json") -> "ScoreCalibration":
        if not isinstance(d, dict):
            raise ModelError(f"{where}: expected a JSON object")
        if d.get("format") != CALIBRATION_FORMAT:
            raise ModelError(f"{where}: format must be {CALIBRATION_FORMAT!r}, got {d.get('format')!r}")
        if d.get("score_kind") != CALIBRATED_KIND:
            raise ModelError(f"{where}: score_kind must be {CALIBRATED_KIND!r}, got {d.get('score_kind')!r}")
        heads = d.get("heads")
        if not isinstance(heads, dict) or set(heads) != set(HEADS):
            raise ModelError(f"{where}.heads: expected exactly {', '.join(HEADS)}")
        parsed = {}
        for name in HEADS:
            if not isinstance(heads[name], dict):
                raise ModelError(f"{where}.heads.{name}: expected an object")
            parsed[name] = LogisticHead.from_dict(heads[name], f"{where}.heads.{name}")
        threshold = d.get("never_worse_threshold")
        if not isinstance(threshold, (int, float)) or isinstance(threshold, bool) or not 0 <= threshold <= 1:
            raise ModelError(f"{where}.never_worse_threshold: expected a number in [0, 1]")
        readout, iterations = d.get("pose_readout"), d.get("iterations")
        if not isinstance(readout, str) or not isinstance(iterations, int) or iterations < 1:
            raise ModelError(f"{where}: pose_readout (a name) and iterations (>= 1) are required")
        return cls(parsed, float(threshold), readout, iterations, dict(d.get("record", {})))

    @classmethod
    def load(cls, path: Path) -> "ScoreCalibration":
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ModelError(f"{path}: not a readable JSON file ({exc})") from exc
        return cls.from_dict(data, str(path))

    def to_dict(self) -> dict:
        return {"format": CALIBRATION_FORMAT, "score_kind": CALIBRATED_KIND, "pose_readout": self.pose_readout,
                "iterations": self.iterations, "never_worse_threshold": self.never_worse_threshold,
                "heads": {name: head.to_dict() for name, head in self.heads.items()}, "record": self.record}


class CalibratedScorer(Scorer):
    """``p_add_0.1d``: the fitted heads of a :class:`ScoreCalibration` on the score features."""

    kind = CALIBRATED_KIND

    def __init__(self, calibration: ScoreCalibration) -> None:
        self.calibration = calibration

    def probabilities(self, features: np.ndarray) -> dict[str, np.ndarray]:
        """Every head's probability for (..., len(FEATURE_NAMES)) features."""
        return {name: head.probability(features) for name, head in self.calibration.heads.items()}

    def assess(self, inputs: ScoreInputs) -> Assessment:
        features = score_features(inputs)
        p = {name: float(v) for name, v in self.probabilities(features).items()}
        return Assessment(p["correct"], p["worse"] > self.calibration.never_worse_threshold, p["initial_correct"],
                          features)


def _calibration_file(model_dir: Path, manifest: dict, entry: object, where: str) -> Path:
    name = entry.get("file") if isinstance(entry, dict) else None
    if not isinstance(name, str) or not name or Path(name).name != name:
        raise ModelError(f"{model_dir / 'manifest.json'}: {where}.file must name a file in the folder")
    if name not in (manifest.get("sha256") or {}):
        raise ModelError(f"{model_dir / 'manifest.json'}: {name} is not in its sha256 table")
    return model_dir / name


def calibration_path(model_dir: Path, manifest: dict) -> Path | None:
    """The model folder's calibration file as its manifest names it (``score_calibration.file``),
    or None; a named file must be in the manifest's sha256 table (ModelError otherwise)."""
    entry = manifest.get("score_calibration")
    return None if entry is None else _calibration_file(model_dir, manifest, entry, "score_calibration")


def other_calibration_paths(model_dir: Path, manifest: dict) -> list[Path]:
    """The calibrations fitted for readouts other than the manifest's (``score_calibrations``:
    a list of entries like ``score_calibration``), so that a server told ``--pose-readout`` one
    of them still serves a calibrated score; each file in the sha256 table."""
    entries = manifest.get("score_calibrations", [])
    if not isinstance(entries, list):
        raise ModelError(f"{model_dir / 'manifest.json'}: score_calibrations must be a list")
    return [_calibration_file(model_dir, manifest, e, f"score_calibrations[{i}]") for i, e in enumerate(entries)]


def make_scorer(calibrations: dict[str, ScoreCalibration], pose_readout: str) -> Scorer:
    """The calibrated scorer where the model folder has a calibration fitted for ``pose_readout``
    (``calibrations``: by the readout each was fitted for), the former score otherwise (said in
    the log: ServerInfo.score_kind reports it too)."""
    if pose_readout in calibrations:
        return CalibratedScorer(calibrations[pose_readout])
    if calibrations:
        log.warning("the model folder's score calibrations were fitted for the %s readout%s, not %s: serving the %s "
                    "score", ", ".join(sorted(calibrations)), "s" if len(calibrations) > 1 else "", pose_readout,
                    CONSISTENCY_KIND)
    return ConsistencyScorer()
