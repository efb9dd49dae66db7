"""The report of a fit: typed records of what was chosen and why, and their JSON form.

:class:`FitReport` is built in one place (:func:`~.pipeline.fit_probe`, for one view or
several); :meth:`FitReport.to_dict` is the JSON the command line writes with ``--report``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return v.to_dict() if hasattr(v, "to_dict") else _jsonable(dataclasses.asdict(v))
    return v


@dataclasses.dataclass(frozen=True)
class FaceLevel:
    """One face size tried by the face search (:func:`~.pipeline.choose_face`): ``chi2_per_datum`` of its map
    (least-smoothed fit) against the data of the finest candidate, and the solve time."""

    size: int
    chi2_per_datum: float
    solve_s: float


@dataclasses.dataclass(frozen=True)
class FaceChoice:
    """The cube face used, the rule that chose it, the largest face the pixels and the
    ball's lobe allow (``cap``), and the levels the search went through."""

    size: int
    rule: str
    cap: int
    levels: tuple[FaceLevel, ...] = ()

    def to_dict(self) -> dict:
        return {"size": self.size, "rule": self.rule, "cap": self.cap,
                "levels": [dataclasses.asdict(lv) for lv in self.levels]}


@dataclasses.dataclass(frozen=True)
class PriorWeightChoice:
    """The prior weight (None for the parametric model), the rule, whether it sits at the
    search's lower or upper bound (each a warning: the data could not fix it), and the
    curve it was read from (rule-specific, JSON-ready)."""

    value: float | None
    rule: str
    at_floor: bool = False
    curve: Any = None
    at_ceiling: bool = False

    def to_dict(self) -> dict:
        out = {"value": self.value, "rule": self.rule, "at_floor": self.at_floor, "at_ceiling": self.at_ceiling}
        if self.curve is not None:
            out["curve"] = _jsonable(self.curve.to_dict() if hasattr(self.curve, "to_dict") else self.curve)
        return out


@dataclasses.dataclass(frozen=True)
class ResidualSummary:
    """chi^2 per active datum (censored entries only where violated), RMS misfit relative
    to the mean unclipped value, and the censored entries the model undershoots by more
    than 3 sigma."""

    chi2_per_datum: float
    rms_relative: float | None
    censored_violations: int

    @classmethod
    def of(cls, model_val, lin, sig, cen) -> "ResidualSummary":
        r_w = (model_val - lin) / sig
        active = (~cen) | (r_w < 0)
        chi2 = float(np.sum(np.where(active, r_w**2, 0)) / max(int(active.sum()), 1))
        rms = None
        if (~cen).any():
            rms = float(np.sqrt(np.mean(np.square((model_val - lin)[~cen]))) / max(float(np.mean(lin[~cen])), 1e-12))
        return cls(chi2, rms, int(np.sum(cen & (r_w < -3))))


@dataclasses.dataclass(frozen=True)
class SolveSummary:
    """Gauss-Newton / LM iterations in all, solves, whether the last converged, and the
    per-solve history."""

    iterations: int
    solves: int
    converged: bool
    history: tuple = ()


@dataclasses.dataclass(frozen=True)
class FitReport:
    """What :func:`~.pipeline.fit_probe` did, as typed fields; :meth:`to_dict` is the JSON.

    ``photos`` (sources), ``merged_brackets``, ``views``; ``sphere`` (the outline of each
    view: source, cx, cy, r and the detector's scores); ``camera`` (``"orthographic"`` or
    the field of view and where it came from); ``ball`` (name, kind, roughness and its
    source, tint); ``map_model`` (``"cube"`` or ``"sh"``), ``face`` (:class:`FaceChoice`),
    ``interpolation`` and its rule, ``loss``, ``prior``; ``prior_weight``
    (:class:`PriorWeightChoice`); ``solve`` (:class:`SolveSummary`); ``residual``
    (:class:`ResidualSummary`); ``noise`` (the noise model's numbers); ``uncertainty``
    (the method, or None); ``frame`` (the map's frame); ``time_s`` (stages, seconds);
    ``warnings`` (also printed by the command line); ``details`` (mode-specific records:
    the parametric selection table, the views' rotations and exposures, ...).
    """

    photos: tuple
    merged_brackets: bool
    views: int
    sphere: Any
    camera: str
    ball: dict
    map_model: str
    face: FaceChoice
    interpolation: str | None
    interpolation_rule: str | None
    loss: str
    prior: str | None
    prior_weight: PriorWeightChoice
    solve: SolveSummary
    residual: ResidualSummary
    noise: dict
    uncertainty: str | None
    frame: str
    time_s: dict
    warnings: tuple = ()
    details: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        """The JSON form (plain dicts, lists, numbers and strings)."""
        model = {
            "camera": self.camera, "ball": self.ball["name"], "ball_kind": self.ball["kind"],
            "ball_roughness": self.ball["roughness"], "tint": self.ball["tint"], "map": self.map_model,
            "face_size": self.face.size, "size_rule": self.face.rule, "face_size_cap": self.face.cap,
            "interpolation": self.interpolation, "interpolation_rule": self.interpolation_rule,
            "loss": self.loss, "prior": self.prior, "frame": self.frame,
        }
        model.update(_jsonable(self.details.get("model", {})))
        out = {
            "photos": list(self.photos), "merged_brackets": self.merged_brackets, "views": self.views,
            "sphere": _jsonable(self.sphere), "model": model, "face": self.face.to_dict(),
            "ball_roughness": _jsonable(self.ball.get("roughness_source")),
            "prior_weight": self.prior_weight.to_dict(),
            "solve": {"iterations": self.solve.iterations, "solves": self.solve.solves,
                      "converged": self.solve.converged, "history": _jsonable(list(self.solve.history))},
            "residual": dataclasses.asdict(self.residual), "noise_estimate": _jsonable(self.noise),
            "uncertainty": {"method": self.uncertainty}, "time_s": dict(self.time_s),
            "warnings": list(self.warnings),
        }
        for k, v in self.details.items():
            if k != "model":
                out[k] = _jsonable(v)
        return _finite(out)

    def __getitem__(self, key: str):
        """The JSON form's entry ``key`` (for code that reads the report as JSON)."""
        return self.to_dict()[key]


def _finite(v):
    """NaN and infinities as None (JSON has neither)."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_finite(x) for x in v]
    return v
