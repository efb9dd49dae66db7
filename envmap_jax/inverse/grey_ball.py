"""Clipped lights: their lower bounds, and their power from a grey ball in the same photo.

An 8-bit photo of a chrome ball clips the sun and bright lamps: those pixels are censored,
so the map fitted from the ball holds only a lower bound there. Two things follow.

**The bound.** For a mirror ball seen orthographically the mirror direction's solid angle
per unit of image area is constant, ``d omega / dA = 4 / R^2`` (``R`` the outline radius in
pixels; with ``theta = 2 theta_n`` and ``rho = R sin theta_n``,
``sin theta d theta d phi = 4 / R^2 rho d rho d phi``), and nearly so in perspective. A
clipped pixel's mean ``y_p >= c`` (the clip level) then bounds the power it sees:
``int_pixel L d omega >= (4 / R^2) c / F_p``, ``F_p`` the ball's reflectance there. The sum
over a clipped region is a lower bound on its light's power (:class:`ClippedLight`).

**The grey ball.** A diffuse ball of albedo ``rho`` in the same photo (the standard on-set
pair in visual effects) shows, at each unclipped pixel of normal ``n``,

    y(n) = rho / pi * int L(w) max(0, n . w) dw
         = rho / pi * ( E_rest(n) + sum_j P_j max(0, n . d_j) ),

for lights ``j`` much smaller than the cosine lobe (a disc of radius ``theta`` departs
from a point light by ``O(theta^2)`` relative, ~2e-5 for the sun). ``E_rest`` is the
irradiance of the chrome fit with the clipped regions' texels removed. The powers ``P_j``
are then linear unknowns: per channel, a non-negative least-squares solve in
``P_j - bound_j >= 0`` over the grey ball's pixels, weighted by their noise. The grey ball
sees only the low frequencies of the map, but that is all a power needs; where each light
sits and how large it is comes from the chrome ball.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float
from scipy.optimize import nnls

from ..errors import SphereNotFoundError
from ..lighting.irradiance import irradiance
from ..maps.cubemap import CubeMap, face_st, texel_solid_angles
from ..maps.sphere import safe_sqrt
from .model import Ball, ProbeView, SphereCircle, orthographic_ab, perspective_hit, pinhole_camera, sample_geometry, sphere_centre
from .photo import CLIPPED_INNER, Photo, clipped_regions, mirror_pixel_solid_angle


@dataclass(frozen=True)
class GreyBall:
    """A diffuse ball in the photo: its outline ``circle`` (pixels, origin top-left) and its
    ``albedo`` (default 0.18, the photographic grey card)."""

    circle: SphereCircle
    albedo: float = 0.18

    def __post_init__(self):
        if not (0.0 < float(self.albedo) <= 1.0):
            raise ValueError(f"grey-ball albedo must lie in (0, 1]; got {self.albedo}")
        if not (float(self.circle.r) > 0.0):
            raise ValueError(f"grey-ball radius must be positive; got {self.circle.r}")


class ClippedLight(NamedTuple):
    """One connected clipped region of the chrome ball and the light behind it.

    ``direction``: (3,) unit mean direction (map frame); ``texels``: (6, S, S) bool, the
    map texels its pixels look at; ``solid_angle``: sr of those texels; ``lower_bound``:
    (3,) power (map units x sr) its clipped pixels prove; ``power``: (3,) the estimate
    (``lower_bound`` without a grey ball); ``source``: how ``power`` was found;
    ``pixels``: how many clipped pixels."""

    direction: np.ndarray
    texels: np.ndarray
    solid_angle: float
    lower_bound: np.ndarray
    power: np.ndarray
    source: Literal["lower bound", "grey ball"]
    pixels: int

    def to_dict(self) -> dict:
        return {"direction": [float(v) for v in self.direction], "pixels": int(self.pixels),
                "texels": int(self.texels.sum()), "solid_angle_sr": float(self.solid_angle),
                "power_lower_bound": [float(v) for v in self.lower_bound],
                "power": [float(v) for v in self.power], "power_from": self.source}


class GreyBallFit(NamedTuple):
    """The map with each clipped light's power put back (``map``), the lights, and the grey
    ball's misfit ``chi2_per_datum`` (its pixels against ``rho / pi E``)."""

    map: CubeMap
    lights: tuple[ClippedLight, ...]
    chi2_per_datum: float
    num_pixels: int


_face_st = jax.jit(face_st)


def _texels_of(dirs: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(face, row, col) of the face-``size`` texel each direction (N, 3) falls in: one
    compiled call for every pixel of every region (per region, eagerly, each region's
    length would compile its own programs)."""
    face, s, t = _face_st(jnp.asarray(dirs, jnp.float32))
    col = np.clip((np.asarray(s) * size).astype(int), 0, size - 1)
    row = np.clip((np.asarray(t) * size).astype(int), 0, size - 1)
    return np.asarray(face), row, col


def _texel_mask(texels: tuple[np.ndarray, np.ndarray, np.ndarray], sel: np.ndarray, size: int) -> np.ndarray:
    face, row, col = texels
    mask = np.zeros((6, size, size), bool)
    mask[face[sel], row[sel], col[sel]] = True
    return mask


def clipped_lights(view: ProbeView, photo: Photo, ball: Ball, size: int,
                   inner: float = CLIPPED_INNER) -> tuple[ClippedLight, ...]:
    """The clipped regions on the chrome ball of ``view`` in ``photo``
    (:func:`~.photo.clipped_regions`), each with its direction, the texels of a face-``size``
    map it covers and the power its pixels prove: ``sum value / F(cos) * 4 / r^2``, the
    bound of :func:`~.photo.clipped_light_bound` with the ball's Fresnel per pixel (module
    doc).

    Returns lights sorted by decreasing bound (the brightest first); empty when nothing on
    the ball is clipped.
    """
    c = view.circle
    lab = clipped_regions(photo, (c.cx, c.cy, c.r), inner)
    if lab.max() == 0:
        return ()
    iy, ix = np.nonzero(lab)
    geo = sample_geometry(view, jnp.asarray(ix + 0.5), jnp.asarray(iy + 0.5))
    hit = np.asarray(geo.hit)
    dirs = np.asarray(geo.dirs, np.float64)
    refl = np.asarray(ball.reflectance(geo.cos), np.float64).reshape(-1, 3)
    level = np.asarray(photo.linear, np.float64)[iy, ix]
    omega = np.asarray(texel_solid_angles(size), np.float64)
    per_pixel_sr = mirror_pixel_solid_angle(c.r)
    texels = _texels_of(dirs, size)
    lights = []
    for k in range(1, int(lab.max()) + 1):
        sel = (lab[iy, ix] == k) & hit
        if not sel.any():  # a region of rim pixels whose centres miss the ball
            continue
        d = dirs[sel].mean(axis=0)
        d = d / np.linalg.norm(d)
        tex = _texel_mask(texels, sel, size)
        bound = (level[sel] / np.maximum(refl[sel], 1e-6)).sum(axis=0) * per_pixel_sr
        lights.append(ClippedLight(d, tex, float(omega[tex].sum()), bound, bound.copy(), "lower bound", int(sel.sum())))
    return tuple(sorted(lights, key=lambda l: -float(l.lower_bound.sum())))


class GreyBallRows(NamedTuple):
    """The grey ball's unclipped pixels: ``normals`` (P, 3) in the map frame, ``value`` and
    ``sigma`` (P, 3) linear."""

    normals: Float[Array, "P 3"]
    value: np.ndarray
    sigma: np.ndarray


def grey_ball_rows(view: ProbeView, photo: Photo, grey: GreyBall, inner: float = 0.92) -> GreyBallRows:
    """The pixels of the grey ball (centres within ``inner`` of its outline radius: the rim's
    pixels mix ball and background), unclipped in every channel, and their normals.

    ``view`` is the chrome ball's view (its camera, field of view and rotation); the grey
    ball's own outline is ``grey.circle``.
    Raises :class:`SphereNotFoundError` when the outline leaves the photo or fewer than 20
    pixels remain.
    """
    c = grey.circle
    if c.cx - c.r < -1 or c.cy - c.r < -1 or c.cx + c.r > photo.width + 1 or c.cy + c.r > photo.height + 1:
        raise SphereNotFoundError(f"the grey ball ({c.cx:.1f}, {c.cy:.1f}, r {c.r:.1f}) leaves the {photo.width}x{photo.height} photo")
    yy, xx = np.mgrid[: photo.height, : photo.width] + 0.5
    sel = (np.hypot(xx - c.cx, yy - c.cy) < inner * c.r) & ~np.asarray(photo.clipped).any(axis=-1)
    iy, ix = np.nonzero(sel)
    gview = ProbeView(view.width, view.height, c, view.fov_deg, None, view.rotation)
    x, y = jnp.asarray(ix + 0.5, jnp.float32), jnp.asarray(iy + 0.5, jnp.float32)
    if gview.orthographic:
        a, b, rho2 = orthographic_ab(gview, x, y)
        normals, hit = jnp.stack([a, b, safe_sqrt(1.0 - rho2)], axis=-1), rho2 <= 1.0
    else:
        _, normals, hit = perspective_hit(pinhole_camera(gview), sphere_centre(gview), x, y, gview.width, gview.height)
    if gview.rotation is not None:
        normals = jnp.einsum("ij,...j->...i", jnp.asarray(gview.rotation, normals.dtype), normals)
    hit = np.asarray(hit)
    if hit.sum() < 20:
        raise SphereNotFoundError(f"the grey ball has {int(hit.sum())} usable pixels (unclipped, inside its outline); at least 20 are needed")
    value = np.asarray(photo.linear, np.float64)[iy, ix][hit]
    sigma = np.asarray(photo.sigma, np.float64)[iy, ix][hit]
    return GreyBallRows(jnp.asarray(np.asarray(normals)[hit], jnp.float32), value, np.maximum(sigma, 1e-9))


def fit_clipped_powers(cube: CubeMap, lights: tuple[ClippedLight, ...], rows: GreyBallRows, albedo: float,
                       max_angle_deg: float = 60.0) -> GreyBallFit:
    """Each clipped light's power from the grey ball (module doc), and the map with it put back.

    The clipped regions' texels are replaced by their light's power spread evenly over
    them (``P_j / Omega_j``); everything else is ``cube`` as fitted from the chrome ball.
    A light that no grey-ball pixel faces within ``max_angle_deg`` (behind the ball, as
    the camera sees it) lights the grey ball only at grazing normals, where its power is
    not determined: it keeps its bound (``source`` stays ``"lower bound"``).

    Arguments:
        cube: the chrome fit, (6, S, S, 3), in photo units.
        lights: from :func:`clipped_lights` on the same face size.
        rows: from :func:`grey_ball_rows`.
        albedo: the grey ball's diffuse albedo.
    """
    faces = np.asarray(cube.faces, np.float64)
    rest = faces.copy()
    for light in lights:
        rest[light.texels] = 0.0
    e_rest = np.asarray(irradiance(CubeMap(jnp.asarray(rest, cube.faces.dtype)), rows.normals, method="exact"), np.float64)
    n = np.asarray(rows.normals, np.float64)
    k = albedo / np.pi
    design = k * np.stack([np.clip(n @ light.direction, 0.0, None) for light in lights], axis=-1)  # (P, J)
    seen = np.max(n @ np.stack([light.direction for light in lights]).T, axis=0) > np.cos(np.radians(max_angle_deg))
    bound = np.stack([light.lower_bound for light in lights])  # (J, 3)
    power = bound.copy()
    for ch in range(3):
        w = 1.0 / rows.sigma[:, ch]
        rhs = (rows.value[:, ch] - k * e_rest[:, ch] - design @ bound[:, ch]) * w
        if seen.any():
            excess, _ = nnls(design[:, seen] * w[:, None], rhs)
            power[seen, ch] += excess
    resid = (rows.value - k * e_rest - design @ power) / rows.sigma
    out = rest.copy()
    fitted = []
    for light, p, s in zip(lights, power, seen):
        out[light.texels] = p / light.solid_angle
        fitted.append(light._replace(power=p, source="grey ball" if s else "lower bound"))
    fitted.sort(key=lambda l: -float(l.power.sum()))
    return GreyBallFit(CubeMap(jnp.asarray(out, cube.faces.dtype)), tuple(fitted), float(np.mean(resid**2)), int(n.shape[0]))


def clipped_message(lights: tuple[ClippedLight, ...], grey: bool) -> str | None:
    """The one line the command prints about clipped lights (None when nothing is clipped)."""
    if not lights:
        return None
    top = lights[0]
    p = ", ".join(f"{v:.4g}" for v in (top.power if grey else top.lower_bound))
    if grey:
        return f"the brightest light is clipped on the chrome ball; its power from the grey ball: {p} (map units x sr)"
    return (f"the brightest light is clipped: its power is at least {p} (map units x sr); "
            "give brackets or a grey ball (--grey-ball CX,CY,R)")
