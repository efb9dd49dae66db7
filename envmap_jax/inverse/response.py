"""The camera response recovered from exposure brackets (Debevec & Malik 1997).

A camera maps exposure ``X = E t`` (radiance ``E`` times exposure time ``t``) to a code
value ``Z = f(X)`` through an unknown monotone curve (the JPEG tone curve). With
``g = ln f^-1``, every pixel ``i`` of photo ``j`` gives ``g(Z_ij) = ln E_i + ln t_j``.
Over a few hundred pixels seen in every bracket this is linear least squares in the
``L`` values of ``g`` (one per code level, per channel), the ``ln E_i`` and, when the
exposure times are not trusted, the ``ln t_j``:

    min  sum_ij w(Z_ij) [g(Z_ij) - ln E_i - ln t_j]^2  +  lambda sum_z w(z) (g - g_s)''(z)^2

with the hat weight ``w(z) = min(z, 1 - z)`` (mid-tones are the best measured) and the
second-difference smoothness prior of weight ``lambda`` (``smoothness``) on the curve's
departure from sRGB's ``g_s = ln srgb_eotf`` (Debevec's prior on ``g''`` itself bends
every gamma-like curve straight at dark codes, where ``ln`` of it curves hardest). Gauges:

* the overall scale of ``E``: ``g(0.5) = ln srgb_eotf(0.5)`` per channel, so mid-grey
  stays where the sRGB assumption puts it (and the white balance at mid-grey is kept);
* with free exposure times, also ``ln t_0`` and the *exponent*: ``g -> k g``,
  ``ln t -> k ln t`` fits the same data (Grossberg & Nayar's ambiguity), so a second
  anchor ``g(0.25) = ln srgb_eotf(0.25)`` fixes it. Only ratios of times are measured
  then; the first photo's EXIF time (if any) sets the scale.

:func:`recover_response` returns a :class:`CameraResponse`: the curve (for the report),
the exposure times used and how they were obtained, and the fit's residual.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import numpy as np
from jaxtyping import Float

from ..errors import PhotoError

ExposureSource = Literal["given", "exif", "measured"]


def srgb_eotf(code: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding: code values in [0, 1] to linear values."""
    c = np.clip(np.asarray(code, np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4)


def srgb_oetf(linear: np.ndarray) -> np.ndarray:
    """Inverse of :func:`srgb_eotf` (linear values in [0, 1] to code values)."""
    x = np.clip(np.asarray(linear, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055)


class CameraResponse(NamedTuple):
    """A camera response: ``linear[k, c]`` is the linear value (arbitrary units, mid-grey as
    sRGB's) of code ``codes[k]`` in channel ``c``.

    ``kind``: ``"debevec"`` (recovered) or ``"srgb"`` (assumed). ``exposure_times`` (P,)
    seconds (or relative units when no EXIF time set the scale) of the brackets it was
    recovered from, ``exposure_source`` how they were obtained, ``exif_times`` what EXIF
    said (None where absent), ``rms_log`` the RMS of the weighted data residual in natural
    log units, ``smoothness`` the prior's weight, ``num_pixels`` the pixels used, ``note``
    one line for the report (why measured times were used, ...).
    """

    codes: Float[np.ndarray, "L"]
    linear: Float[np.ndarray, "L 3"]
    kind: str = "srgb"
    exposure_times: tuple | None = None
    exposure_source: str | None = None
    exif_times: tuple | None = None
    rms_log: float = 0.0
    smoothness: float = 0.0
    num_pixels: int = 0
    note: str = ""

    def to_linear(self, code: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Linear values and their slope ``d linear / d code`` for (..., 3) codes in [0, 1]."""
        c = np.clip(np.asarray(code, np.float64), 0.0, 1.0)
        lin = np.empty(c.shape)
        slope = np.empty(c.shape)
        mid = 0.5 * (self.codes[1:] + self.codes[:-1])
        for ch in range(3):
            lin[..., ch] = np.interp(c[..., ch], self.codes, self.linear[:, ch])
            slope[..., ch] = np.interp(c[..., ch], mid, np.diff(self.linear[:, ch]) / np.diff(self.codes))
        return lin, slope

    def gamma(self) -> np.ndarray:
        """(3,) the effective exponent ``d ln linear / d ln code`` between codes 0.2 and 0.8
        (sRGB: 2.09), a one-number summary of the curve for the report."""
        return _effective_gamma(self.codes, self.linear)

    def to_dict(self) -> dict:
        idx = np.linspace(0, len(self.codes) - 1, 17).round().astype(int)
        return {
            "kind": self.kind, "exposure_times": None if self.exposure_times is None else list(self.exposure_times),
            "exposure_source": self.exposure_source,
            "exif_times": None if self.exif_times is None else list(self.exif_times),
            "rms_log": float(self.rms_log), "smoothness": float(self.smoothness), "num_pixels": int(self.num_pixels),
            "gamma": [float(v) for v in self.gamma()], "note": self.note,
            "curve": {"code": [float(self.codes[i]) for i in idx],
                      "linear": [[float(v) for v in self.linear[i]] for i in idx]},
        }


def srgb_response(levels: int = 256) -> CameraResponse:
    """The sRGB EOTF as a :class:`CameraResponse` (what an 8-bit photo is assumed to be)."""
    codes = np.linspace(0.0, 1.0, levels)
    return CameraResponse(codes, np.repeat(srgb_eotf(codes)[:, None], 3, axis=1), "srgb")


# Exponents (d ln linear / d ln code over codes 0.2-0.8) of plausible camera tone curves:
# sRGB is 2.09, flatter JPEG tone curves ~1.5; outside this range the EXIF
# times, not the camera, are the likelier explanation.
_GAMMA_RANGE = (1.4, 3.5)


def _effective_gamma(codes: np.ndarray, linear: np.ndarray) -> np.ndarray:
    lo, hi = np.interp([0.2, 0.8], codes, np.arange(len(codes))).astype(int)
    return (np.log(linear[hi]) - np.log(linear[lo])) / math.log(codes[hi] / codes[lo])


def _hat(z):
    return np.minimum(z, 1.0 - z)


def _sample_pixels(codes: np.ndarray, valid: np.ndarray, num: int, seed: int) -> np.ndarray:
    """Indices of ``num`` pixels spread over the brightness range of the middle exposure,
    valid (registered, unclipped somewhere) and smooth (a JPEG block or a misregistered edge
    makes a pixel's code depend on its neighbours, not on its radiance alone)."""
    p, n = codes.shape[:2]
    mid = codes[p // 2].mean(axis=-1)
    cand = np.nonzero(valid)[0]
    if len(cand) < num:
        return cand
    rng = np.random.default_rng(seed)
    bins = np.clip((mid[cand] * 16).astype(int), 0, 15)
    out = []
    per = max(1, num // 16)
    for b in range(16):
        pool = cand[bins == b]
        if len(pool):
            out.append(rng.choice(pool, size=min(per, len(pool)), replace=False))
    sel = np.concatenate(out)
    if len(sel) < num:
        rest = np.setdiff1d(cand, sel)
        sel = np.concatenate([sel, rng.choice(rest, size=min(num - len(sel), len(rest)), replace=False)])
    return sel


def _solve_channel(z: np.ndarray, log_t: np.ndarray | None, levels: int, smoothness: float,
                   anchors: list[tuple[int, float]]):
    """Debevec-Malik least squares for one channel. ``z`` (N, P) integer code levels.
    Returns (g (levels,), ln E (N,), ln t (P,), weighted data residuals). Sparse normal
    equations: a few hundred pixels give ~1000 rows of 3 non-zeros each."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    n, p = z.shape
    free_t = log_t is None
    n_unk = levels + n + (p if free_t else 0)
    ii, jj = np.meshgrid(np.arange(n), np.arange(p), indexing="ij")
    ii, jj = ii.ravel(), jj.ravel()
    zz = z.ravel()
    m = len(zz)
    w_data = _hat(zz / (levels - 1)) + 1e-3
    r_idx = [np.arange(m), np.arange(m)]
    c_idx = [zz, levels + ii]
    v = [np.ones(m), -np.ones(m)]
    b_data = np.zeros(m)
    if free_t:
        r_idx.append(np.arange(m))
        c_idx.append(levels + n + jj)
        v.append(-np.ones(m))
    else:
        b_data = np.asarray(log_t, np.float64)[jj]
    # smoothness rows: sqrt(lambda) w(k) (g[k-1] - 2 g[k] + g[k+1]); the factor
    # (levels - 1) / 16 keeps lambda's meaning independent of the number of levels
    k = np.arange(1, levels - 1)
    w_s = math.sqrt(smoothness) * (_hat(k / (levels - 1)) + 1e-3) * (levels - 1) / 16.0
    rs = m + np.arange(len(k))
    r_idx += [rs, rs, rs]
    c_idx += [k - 1, k, k + 1]
    v += [np.ones(len(k)), -2 * np.ones(len(k)), np.ones(len(k))]
    a = sp.csr_matrix((np.concatenate(v), (np.concatenate(r_idx), np.concatenate(c_idx))),
                      shape=(m + len(k), n_unk))
    w = np.concatenate([w_data, w_s])
    # the prior pulls g'' toward sRGB's (ln of any gamma curve bends hard at dark codes:
    # a prior toward g'' = 0 flattens it there), i.e. it smooths g - ln srgb_eotf
    g_ref = np.log(np.maximum(srgb_eotf(np.arange(levels) / (levels - 1)), srgb_eotf(0.5 / (levels - 1))))
    b = np.concatenate([b_data, g_ref[k - 1] - 2 * g_ref[k] + g_ref[k + 1]])
    # gauges as stiff penalties: g(anchor) = value, and ln t_0 = 0 with free times
    pen_c = [kk for kk, _ in anchors] + ([levels + n] if free_t else [])
    pen_v = [val for _, val in anchors] + ([0.0] if free_t else [])
    aw = sp.diags(w) @ a
    normal = (aw.T @ aw).tolil()
    rhs = aw.T @ (w * b)
    big = 1e6
    for c_, val in zip(pen_c, pen_v):
        normal[c_, c_] += big
        rhs[c_] += big * val
    sol = spsolve(normal.tocsc(), rhs)
    g = sol[:levels]
    log_e = sol[levels:levels + n]
    lt = sol[levels + n:] if free_t else np.asarray(log_t, np.float64)
    res = (a[:m] @ sol - b_data) * w_data
    return g, log_e, lt, res


def recover_response(
    codes: Float[np.ndarray, "P H W 3"],
    exposure_times=None,
    *,
    valid: np.ndarray | None = None,
    smoothness: float = 50.0,
    num_pixels: int = 400,
    levels: int = 256,
    exif_times=None,
    tolerance: float = 1.5,
    seed: int = 0,
) -> CameraResponse:
    """The camera response from ``P >= 2`` registered brackets of one view (module doc).

    Arguments:
        codes: (P, H, W, 3) code values in [0, 1] (as stored in the files).
        exposure_times: (P,) seconds given by the user (``"given"``), or None.
        exif_times: (P,) EXIF times (None entries where absent); used when
            ``exposure_times`` is None and they are complete, distinct and consistent with
            the pixels: their fit's residual is at most ``tolerance`` times that of a fit
            with free (measured) times. Otherwise the times are measured.
        valid: (H, W) pixels usable (registered onto the same scene point in every bracket).
        smoothness: the prior's weight ``lambda``; num_pixels: pixels sampled; levels: code levels.

    Returns: :class:`CameraResponse` (``exposure_times`` in seconds when given or EXIF, else
    relative to the first photo, scaled by its EXIF time when it has one).

    Raises :class:`PhotoError` when the brackets do not overlap in well-exposed pixels.
    """
    codes = np.asarray(codes, np.float64)
    if codes.ndim != 4 or codes.shape[-1] != 3 or codes.shape[0] < 2:
        raise PhotoError(f"recovering a response needs (P >= 2, H, W, 3) brackets; got shape {codes.shape}")
    p = codes.shape[0]
    flat = codes.reshape(p, -1, 3)
    z = np.clip(np.round(flat * (levels - 1)), 0, levels - 1).astype(int)
    # usable: not clipped (or black) in at least two brackets, in every channel
    ok = (z > 2) & (z < levels - 3)
    use = (ok.all(axis=-1).sum(axis=0) >= 2)
    if valid is not None:
        use &= np.asarray(valid, bool).ravel()
    sel = _sample_pixels(flat, use, num_pixels, seed)
    if len(sel) < 20:
        raise PhotoError("the brackets share too few well-exposed pixels to recover the camera's response")
    zs = z[:, sel]  # (P, N, 3)
    kmid, kq = (levels - 1) // 2, (levels - 1) // 4
    anchor1 = (kmid, float(np.log(srgb_eotf(kmid / (levels - 1)))))
    anchor2 = (kq, float(np.log(srgb_eotf(kq / (levels - 1)))))

    def fit(log_t):
        gs, lts, res = [], [], []
        for ch in range(3):
            anchors = [anchor1] if log_t is not None else [anchor1, anchor2]
            g, _, lt, r = _solve_channel(zs[:, :, ch].T, log_t, levels, smoothness, anchors)
            gs.append(g)
            lts.append(lt)
            res.append(r)
        rr = np.concatenate(res)
        return np.stack(gs, -1), np.mean(lts, axis=0), float(np.sqrt(np.mean(rr * rr)))

    exif = None if exif_times is None else tuple(None if t is None else float(t) for t in exif_times)
    note = ""
    if exposure_times is not None:
        times = np.asarray(exposure_times, np.float64)
        if times.shape != (p,) or np.any(~np.isfinite(times)) or np.any(times <= 0):
            raise PhotoError(f"exposure times must be {p} positive numbers; got {list(np.atleast_1d(times))}")
        g, _, rms = fit(np.log(times))
        source = "given"
    else:
        g_free, lt_free, rms_free = fit(None)
        usable = exif is not None and all(t is not None and t > 0 for t in exif) and len(set(exif)) == p
        if usable:
            g, _, rms = fit(np.log(np.asarray(exif)))
            # EXIF times scaled by a common power fit as well as the true ones (the exponent
            # ambiguity), so disagreement shows as a worse fit or as an implausible curve
            gam = float(np.mean(_effective_gamma(np.linspace(0.0, 1.0, levels), np.exp(g))))
            if rms <= tolerance * rms_free + 1e-3 and _GAMMA_RANGE[0] <= gam <= _GAMMA_RANGE[1]:
                times, source = np.asarray(exif), "exif"
            else:
                note = (f"EXIF exposure times {[round(t, 6) for t in exif]} disagree with the pixels (with them the "
                        f"response would have log residual {rms:.3f} against {rms_free:.3f}, exponent {gam:.2f}): "
                        "exposure times measured from the pixels instead")
                usable = False
        if not usable:
            g, rms = g_free, rms_free
            scale = exif[0] if exif is not None and exif[0] else 1.0
            times = scale * np.exp(lt_free - lt_free[0])
            source = "measured"
            if not note:
                note = "exposure times measured from the pixels the brackets share"
    # a response is monotone: enforce it (the prior keeps violations to noise level)
    g = np.maximum.accumulate(g, axis=0)
    lin = np.exp(g)
    lin[0] = 0.0  # code 0 is black (below the data's range the curve is extrapolated)
    codes_grid = np.linspace(0.0, 1.0, levels)
    return CameraResponse(codes_grid, lin, "debevec", tuple(float(t) for t in times), source, exif, rms,
                          float(smoothness), int(len(sel)), note)
