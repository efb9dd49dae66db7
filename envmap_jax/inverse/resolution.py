"""How fine a map the data support: cube face sizes from pixel counts and from a glossy
ball's lobe bandwidth, lobe sample counts, and the pixel window of a few texels.

A mirror ball spreads its pixels almost uniformly over the sphere of directions
(orthographic: ``dOmega = 4 dA`` in units of the ball radius), so ``P`` ball pixels
sample about ``P / k`` texels at ``k`` pixels per texel. A rough (GGX) ball low-passes the
map: its lobe passes detail of angular frequency ``w`` with gain ``x K_1(x)``,
``x = 2 alpha w`` (:func:`glossy_face_size`).
"""

from __future__ import annotations

import math

from ..errors import MaterialError

def check_roughness(roughness) -> float:
    r = float(roughness)
    if not (0.0 <= r <= 1.0):  # NaN fails both comparisons
        raise MaterialError(f"ball roughness must lie in [0, 1] (perceptual, alpha = r^2); got {roughness}")
    return r


def lobe_median_angle(roughness: float) -> float:
    """Half-angle (radians) of the cone around the mirror direction holding half of a GGX
    lobe's energy at normal incidence: ``2 atan(alpha)``, ``alpha = roughness^2``.

    The GGX half-vector density ``D(h) cos(theta_h)`` has the cumulative distribution
    ``P(tan^2 theta_h < t) = t / (alpha^2 + t)`` (median at ``tan theta_h = alpha``), and
    the reflected direction turns by ``2 theta_h``.
    """
    a = check_roughness(roughness) ** 2
    return 2.0 * math.atan(a)


def xk1_root(attenuation: float) -> float:
    """``x`` with ``x K_1(x) = attenuation`` (``x K_1(x)`` falls from 1 at 0 to 0 at infinity)."""
    from scipy.optimize import brentq
    from scipy.special import k1

    return float(brentq(lambda x: x * k1(x) - attenuation, 1e-6, 200.0, xtol=1e-10))


def glossy_face_size(
    roughness: float,
    num_pixels: int | None = None,
    *,
    attenuation: float = 0.1,
    pixels_per_texel: float = 8.0,
    minimum: int = 4,
    maximum: int = 256,
) -> int:
    """The largest power-of-two cube face the ball supports: the finer of what its lobe
    passes (bandwidth) and, given ``num_pixels``, what its pixels sample
    (:func:`choose_cube_size`, ``pixels_per_texel``), clamped to [``minimum``,
    ``maximum``]. ``roughness = 0`` (a mirror) has no bandwidth limit.

    Bandwidth (small-angle model). GGX slopes ``m`` have the density
    ``(1 / (pi alpha^2)) (1 + |m|^2 / alpha^2)^-2``, whose 2-D Fourier transform is
    ``(alpha |k|) K_1(alpha |k|)`` (a Matern-1 pair; 1 at k = 0). The reflected direction
    turns by twice the slope, so the lobe passes map detail of angular frequency ``w``
    (radians^-1) with gain ``T(w) = x K_1(x)``, ``x = 2 alpha w``. A face of ``S`` texels
    spans 90 degrees, texel pitch ``pi / (2 S)``, Nyquist frequency ``w = 2 S``, so its
    finest detail reaches the photo with gain ``T = x K_1(x)`` at ``x = 4 alpha S``.
    Texels whose detail the photo sees ``attenuation`` times weaker (default 0.1: at the
    1-2 % noise and model error of real probes, a 10x weaker signal is at the noise) are
    fixed by the prior, not the data, so ``S <= x* / (4 alpha)`` with
    ``x* K_1(x*) = attenuation`` (``x* = 3.21`` for 0.1): ``S = 0.80 / alpha``, i.e. a
    texel pitch of ``1.96 alpha``, about the lobe's median half-angle
    ``2 atan(alpha)`` (:func:`lobe_median_angle`) -- the texel is about half the lobe's
    angular width. The rule gives faces r = 0.1 -> 64, 0.2 -> 16, 0.3 -> 8, 0.4 -> 4.
    """
    r = check_roughness(roughness)
    if not (0.0 < attenuation < 1.0):
        raise ValueError(f"attenuation must lie in (0, 1); got {attenuation}")
    size = int(maximum)
    if r > 0.0:
        s = xk1_root(attenuation) / (4.0 * r * r)
        size = 2 ** int(math.floor(math.log2(max(s, 1.0))))
    if num_pixels is not None:
        size = min(size, choose_cube_size(num_pixels, pixels_per_texel, minimum, maximum))
    return int(min(max(size, minimum), maximum))


def lobe_texels(roughness: float, face_size: int) -> float:
    """Texels of a face-``face_size`` cube under the lobe's 90 %-energy cone (half-angle
    ``2 atan(3 alpha)``: ``tan^2 theta_h = 9 alpha^2`` holds 90 % of ``D cos``), at the
    mean texel solid angle ``4 pi / (6 S^2)``."""
    a = check_roughness(roughness) ** 2
    cone = 2.0 * math.pi * (1.0 - math.cos(min(2.0 * math.atan(3.0 * a), math.pi)))
    return cone / (4.0 * math.pi / (6.0 * face_size * face_size))


def default_lobe_samples(roughness: float, face_size: int, subpixel_samples: int, per_pixel: int = 128,
                         per_texel: float = 4.0, maximum: int = 64) -> int:
    """Lobe samples per sub-pixel sample: ``per_pixel`` lobe samples per pixel in all, or
    ``per_texel`` per texel under the lobe (:func:`lobe_texels`) when a fine face puts
    more texels there, shared by the pixel's ``subpixel_samples``; a power of two, at
    most ``maximum``.

    Why 128: the operator's quadrature error (RMS over the ball pixels, relative, against a
    256-lobe-sample operator; 96^2 photo of potsdamer_platz, spp 2) is 1.4 / 2.3 / 2.7 %
    at 64 samples per pixel and 0.8 / 1.1 / 1.1 % at 128 for r = 0.2 / 0.3 / 0.4, and
    barely depends on the face (4 to 16): it comes from the map's contrast under the lobe.
    1 % stays below the 2 % model error a fit assumes, and it is noise-like (the lobe
    points decorrelate between pixels), so the fit averages it further.
    """
    k = max(int(subpixel_samples), 1)
    need = max(float(per_pixel), per_texel * lobe_texels(roughness, face_size)) / k
    m = 2 ** int(math.ceil(math.log2(max(need, 1.0))))
    return int(min(max(m, 1), maximum))

def choose_cube_size(num_pixels: int, pixels_per_texel: float = 8.0, minimum: int = 4, maximum: int = 256) -> int:
    """Cube face size supported by the probe: the largest power of two with at least
    ``pixels_per_texel`` ball pixels per map texel.

    A mirror ball spreads its pixels almost uniformly over the sphere of directions
    (orthographic: dOmega = 4 dA in units of the ball radius), so ``P`` ball pixels
    support about ``P / pixels_per_texel`` texels, ``6 S^2`` of them on a cube.
    """
    s = math.sqrt(max(num_pixels, 1) / (6.0 * pixels_per_texel))
    size = 2 ** int(math.floor(math.log2(max(s, 1.0))))
    return int(min(max(size, minimum), maximum))

def texel_window(radius_px: float, face: int, texels: float = 3.0) -> int:
    """Odd window (pixels) spanning ``texels`` cube texels at the centre of a ball of
    outline radius ``radius_px``: there a texel of ``pi / (2 S)`` radians covers
    ``radius_px pi / (4 S)`` pixels (mirror-ball mapping ``rho = sin(theta / 2)``)."""
    px = radius_px * math.pi / (4.0 * face)
    return 2 * int(math.ceil(0.5 * texels * px)) + 1
