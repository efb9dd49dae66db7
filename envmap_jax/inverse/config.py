"""The configuration of a fit: one typed object, one set of defaults for every layer.

:class:`FitConfig` holds the choices of :func:`~.pipeline.fit_probe` (and the defaults of
:func:`~.solve.fit_map` and :func:`~.multiview.fit_views`, which read theirs from it).
What belongs to the photos themselves (the outline, the field of view, exposure times,
rotations) is passed beside it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal, Union, get_args

from ..errors import MaterialError

Loss = Literal["l2", "huber", "cauchy"]
LossChoice = Literal["auto", "l2", "huber", "cauchy"]
Prior = Literal["relative", "smooth", "tv"]
PriorRule = Literal["auto", "discrepancy", "model_error", "gcv", "misfit"]
Interpolation = Literal["bilinear", "area"]
InterpolationChoice = Literal["auto", "bilinear", "area"]
MapModel = Literal["cube", "sh"]
Solver = Literal["gn", "lm"]
Response = Literal["srgb", "linear"]


def _check_literal(name: str, value, kind) -> None:
    allowed = get_args(kind)
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}; got {value!r}")


def _auto_or_int(name: str, value, low: int, high: int) -> None:
    if value == "auto":
        return
    if not (isinstance(value, int) and not isinstance(value, bool) and low <= value <= high):
        raise ValueError(f"{name} must be 'auto' or an integer in [{low}, {high}]; got {value!r}")


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """How :func:`~.pipeline.fit_probe` fits a map (checked on construction; ``ValueError``
    or :class:`~envmap_jax.errors.MaterialError` for a bad value).

    Model:

    * ``ball``: material string of the probe (:func:`~.model.parse_ball`: ``"chrome"``,
      ``"mirror"``, ``"chrome:0.3"``, ...) or a :class:`~.model.Ball`.
    * ``roughness``: None (the ball's own), a perceptual GGX roughness in [0, 1], or
      ``"fit"`` (:func:`~.roughness.fit_roughness`).
    * ``model``: ``"cube"`` (texels) or ``"sh"`` (SH plus spherical-Gaussian lights,
      :mod:`.parametric`); ``sh_order``, ``num_lights``: ``"auto"`` (BIC) or integers.
    * ``size``: the cube face, or ``"auto"``: the finest of ``face_sizes`` that still
      improves the criterion over the next coarser (``face_criterion``: ``"gcv"``, see
      :func:`~.pipeline.choose_face`; ``"cap"``: the largest allowed face), capped by the
      pixels (at least ``min_pixels_per_texel`` ball pixels per texel) and a glossy ball's
      lobe bandwidth. A rough ball's photo is reduced to ``pixels_per_texel`` pixels per
      texel of the face its lobe supports.
    * ``interpolation``: how a pixel sees the texels (``"auto"``: area where the photo
      holds a source far brighter than the rest, bilinear otherwise).
    * ``orthographic``: None (perspective when a field of view is known), True or False.

    Data: ``model_error`` (relative to the local maximum, added to the noise; ``"auto"``:
    estimated from the least-smoothed fit at the face chosen, :mod:`.noise_level`;
    ``"photo"``: estimated for photos made from 8-bit codes (any input not a linear float
    file), 0.02 for linear HDR photos; in either case
    :attr:`provisional_model_error` for the face search and for the paths that do not
    estimate it: several views, batches, the parametric model),
    ``spp`` (sub-pixel samples per side), ``margin`` (pixels inside the outline; None:
    1 for a detected outline, 0.5 for a given one), ``max_radius`` (the ball radius the
    working photo is reduced to at most, pixels), ``response`` and ``clip_level`` of
    8-bit photos.

    Solve: ``loss`` (``"auto"``: l2), ``prior`` (``"relative"``, ``"smooth"``, ``"tv"``),
    ``prior_weight`` (a number or a rule: ``"auto"``, ``"discrepancy"``,
    ``"model_error"``, ``"gcv"``, ``"misfit"``; :func:`~.solve.fit_map`), ``prior_range`` (the search's bounds),
    ``max_solves``, ``solver`` (``"gn"`` or ``"lm"``), ``delta`` (robust loss scale, in
    units of sigma), ``uncertainty`` (per-texel posterior std), ``uncertainty_max_face``
    (above this face the std is estimated on this face's problem and spread over the finer
    texels: :func:`~.uncertainty.coarse_posterior_std`), ``progress``.
    """

    ball: object = "chrome"
    roughness: Union[float, Literal["fit"], None] = None
    model: MapModel = "cube"
    sh_order: Union[int, Literal["auto"]] = "auto"
    num_lights: Union[int, Literal["auto"]] = "auto"
    size: Union[int, Literal["auto"]] = "auto"
    face_sizes: tuple = (8, 16, 32, 64, 128, 256)
    face_criterion: Literal["gcv", "cap"] = "gcv"
    interpolation: InterpolationChoice = "auto"
    orthographic: Union[bool, None] = None
    model_error: Union[float, Literal["auto", "photo"]] = 0.02
    spp: int = 2
    margin: Union[float, None] = None
    max_radius: int = 448
    pixels_per_texel: float = 8.0
    min_pixels_per_texel: float = 1.0
    response: Union[Response, float] = "srgb"
    clip_level: float = 0.98
    loss: LossChoice = "auto"
    prior: Prior = "relative"
    prior_weight: Union[float, PriorRule] = "auto"
    prior_range: tuple = (1e-6, 1e3)
    max_solves: int = 6
    solver: Solver = "gn"
    delta: float = 3.0
    uncertainty: bool = True
    uncertainty_max_face: int = 64
    progress: bool = False

    def __post_init__(self):
        _check_literal("model", self.model, MapModel)
        _check_literal("interpolation", self.interpolation, InterpolationChoice)
        _check_literal("loss", self.loss, LossChoice)
        _check_literal("prior", self.prior, Prior)
        _check_literal("solver", self.solver, Solver)
        if isinstance(self.response, str):
            _check_literal("response", self.response, Response)
        _check_literal("face_criterion", self.face_criterion, Literal["gcv", "cap"])
        _auto_or_int("sh_order", self.sh_order, 0, 8)
        _auto_or_int("num_lights", self.num_lights, 0, 8)
        if self.size != "auto" and not (isinstance(self.size, int) and not isinstance(self.size, bool) and self.size >= 1):
            raise ValueError(f"size must be 'auto' or a positive integer; got {self.size!r}")
        if isinstance(self.prior_weight, str):
            _check_literal("prior_weight", self.prior_weight, PriorRule)
        elif not (float(self.prior_weight) >= 0 and math.isfinite(float(self.prior_weight))):
            raise ValueError(f"prior_weight must be a rule or a number >= 0; got {self.prior_weight!r}")
        me = self.model_error
        if not (me in ("auto", "photo") or (isinstance(me, (int, float)) and not isinstance(me, bool) and me >= 0
                                            and math.isfinite(me))):
            raise ValueError(f"model_error must be 'auto', 'photo' or a number >= 0; got {me!r}")
        r = self.roughness
        if r is not None and not (r == "fit" or (isinstance(r, (int, float)) and not isinstance(r, bool)
                                                  and 0.0 <= float(r) <= 1.0)):
            raise MaterialError(f"roughness must be a number in [0, 1] (perceptual, alpha = r^2) or 'fit'; got {r!r}")
        lo, hi = (float(v) for v in self.prior_range)
        if not (0 < lo < hi and math.isfinite(hi)):
            raise ValueError(f"prior_range must be (low, high) with 0 < low < high; got {self.prior_range}")
        sizes = tuple(int(s) for s in self.face_sizes)
        if not sizes or sorted(sizes) != list(sizes) or sizes[0] < 1:
            raise ValueError(f"face_sizes must be increasing positive integers; got {self.face_sizes}")
        for name in ("spp", "max_radius", "max_solves", "uncertainty_max_face"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name} must be a positive integer; got {v!r}")

    def replace(self, **changes) -> "FitConfig":
        """A copy with ``changes`` (checked again)."""
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise TypeError(f"unknown FitConfig field(s): {', '.join(unknown)}")
        return dataclasses.replace(self, **changes)

    @property
    def provisional_model_error(self) -> float:
        """``model_error`` as a number: the given one, or 0.02 for ``"auto"`` and ``"photo"``
        (what the face search compares levels under, before the estimate)."""
        return 0.02 if self.model_error in ("auto", "photo") else float(self.model_error)

    def estimates_model_error(self, from_codes: bool) -> bool:
        """Whether the fit estimates the model error (:mod:`.noise_level`): ``"auto"``, or
        ``"photo"`` for a photo made from 8-bit codes (``from_codes``: JPEG or PNG, whose
        quantisation, block artefacts and demosaicing no fixed fraction describes)."""
        return self.model_error == "auto" or (self.model_error == "photo" and from_codes)

    @property
    def data_loss(self) -> Loss:
        """The loss used: ``"auto"`` is l2 (a robust loss treats a sun finer than a texel
        as an outlier and drops its energy; several views' photographers are masked)."""
        return "l2" if self.loss == "auto" else self.loss


DEFAULTS = FitConfig()
