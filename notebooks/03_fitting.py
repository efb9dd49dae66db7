# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 03 · An environment map from a photo of a chrome ball
#
# With the ball's geometry and reflectance known, every pixel of its photo is *linear* in the map:
#
# $$y_p = \frac1K \sum_k F(\cos_k)\, L(r_k) + \text{noise}, \qquad L(r) = \text{cube lookup}$$
#
# over `K` sub-pixel samples with mirror direction `r_k` and the chrome Fresnel factor `F`.
# The lookup is bilinear for smooth scenes; where the photo holds a bright source (a peak
# over 100× the median, or clipped pixels) it is the texel the sample falls in, so each
# texel is the mean radiance of its solid angle and a sun smaller than a texel keeps its
# power (under the bilinear model the fit must build a broad 2 × 2 peak as bright as the
# sun's pixels, which holds too much power: 1.3× on a Mitsuba photo of rooitou_park).
# `fit_probe` finds cube texels `x ≥ 0` minimising a whitened data term (least squares: a
# robust loss would drop a sun's energy; with several views each photographer is masked)
# `Σ_p ρ((A x − y)_p / σ_p)` plus a smoothness prior `λ Σ_edges ((x_i − x_j)/s)²` on the
# seam-aware 4-neighbour graph of the cube (which fills directions nobody saw by harmonic
# interpolation). Clipped pixels only say `y_p ≤ (A x)_p` and enter as one-sided residuals
# (censoring). `λ` follows the discrepancy principle (`χ² = N`); where the model cannot reach
# the noise level, its misfit is taken as model error, estimated from the least-smoothed fit
# (`χ² = c N`, `c = χ²_min / (N − dof)`), and a weight left at the search's floor is a warning.
# With `size="auto"` the face size is chosen coarse to fine by generalised cross-validation,
# each level warm-starting the next (the report lists the levels). The solve is matrix-free
# Gauss–Newton (optimistix + a CG that works in float32), and the uncertainty is the
# Laplace approximation: the per-texel standard deviation `sqrt(diag H⁻¹)` of the
# Gauss–Newton Hessian `H = AᵀWA + λ'DᵀD`.
#
# **Frame**: the map comes out in the camera's frame (+Z back toward the camera, +X right,
# +Y up in the image). Pixel coordinates have their origin at the image's top-left corner.
#
# First a synthetic photo with a known answer, then a real one.

# %%
import sys

sys.dont_write_bytecode = True  # keep __pycache__ out of the notebooks folder

import time

import jax
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import LogNorm, TwoSlopeNorm
from matplotlib.patches import Circle

import envmap_jax as ej
from envmap_jax import io as eio
from envmap_jax.inverse import ProbeView, SphereCircle, downsample_photo, fit_probe, load_photo, photo_from_array, render_probe
from nbtools import cube_cross, data_file, luminance, machine_load, print_table, srgb_encode, tonemap

print("jax", jax.__version__, jax.default_backend(), "|", machine_load())
T_START = time.perf_counter()


def relative_residual(result, photo):
    """``(A x − y) / y`` on the ball pixels used (luminance-like channel mean), NaN elsewhere.

    A clipped pixel only bounds the model from below, so where the model is above it the
    residual is no misfit and is left out (NaN, blank)."""
    factor = result.report["model"]["working_downsample"]
    work = photo if factor == 1 else downsample_photo(photo, factor)
    r = np.asarray(result.residual, np.float64)
    r = np.where(np.asarray(work.clipped) & (r >= 0), np.nan, r)
    y = np.asarray(work.linear, np.float64)
    return r.mean(-1) / np.maximum(y.mean(-1), 0.05 * np.median(y))

# %% [markdown]
# ## 1 · A synthetic photo
#
# The truth is a real panorama at 6×64² (or the procedural sky without the data folder). A
# 128×128 photo of a chrome ball (perspective, 20° vertical field of view, the outline's
# radius 0.42 of the image) is rendered from it with 3×3 samples per pixel
# (`render_probe`), exposed so the median ball pixel sits at 25 % of the range, sRGB-encoded
# with Gaussian noise of 1 % of the code range, quantised to 8 bits and clipped: the
# bright sky near the sun saturates. The fit is at 6×16², four times coarser than the truth,
# so it is not an inverse crime (the model cannot reproduce the photo exactly).

# %%
truth_path = data_file("envmaps", "polyhaven_1k", "kiara_1_dawn_1k.hdr")
if truth_path is not None:
    truth = ej.to_cube(eio.read_envmap(truth_path), 64, supersample=2)
    truth_name = truth_path.stem
else:
    print("../shared/data is absent: the truth is the built-in procedural sky")
    truth = ej.procedural_sky(64, kind="cube")
    truth_name = "procedural sky"

N, FOV, FACE = 128, 20.0, 16
true_circle = SphereCircle(N / 2, N / 2, 0.42 * N)
view = ProbeView(N, N, true_circle, FOV)
radiance = np.asarray(render_probe(truth, view, "chrome", spp=3, background=0.05), np.float64)
exposure = 0.25 / float(np.median(radiance[radiance > 0.06]))
rng = np.random.default_rng(0)
code = np.clip(np.round((srgb_encode(radiance * exposure) + 0.01 * rng.standard_normal(radiance.shape)) * 255) / 255, 0, 1)
photo = photo_from_array(code, hdr=False, source="synthetic chrome ball")
print(f"truth: {truth_name} 6×64²; photo {N}×{N}, clipped pixels {np.mean(np.asarray(photo.clipped).any(-1)):.1%}")

t0 = time.perf_counter()
fit = fit_probe(photo, size=FACE, fov=FOV, ball="chrome", model_error=0.02)
t_fit = time.perf_counter() - t0
rep = fit.report
print(f"fit_probe: {t_fit:.1f} s (prepare {rep['time_s']['prepare']:.1f}, solve {rep['time_s']['solve']:.1f}, "
      f"uncertainty {rep['time_s']['uncertainty']:.1f}; includes compilation)")
s = rep["sphere"]
print_table([("true", true_circle.cx, true_circle.cy, true_circle.r, "-"),
             ("detected", s["cx"], s["cy"], s["r"], f"{s['confidence']:.2f}")],
            ["outline", "cx px", "cy px", "r px", "confidence"], floatfmt=".2f")
print_table([(k, v) for k, v in [
    ("face size (used / cap)", f"{rep['model']['face_size']} / {rep['model']['face_size_cap']}"),
    ("ball pixels used", rep["model"]["ball_pixels"]),
    ("clipped fraction of those", rep["model"]["clipped_fraction"]),
    ("prior weight λ", rep["prior_weight"]["value"]),
    ("chosen by", rep["prior_weight"]["rule"]),
    ("Gauss-Newton steps / solves", f"{rep['solve']['iterations']} / {rep['solve']['solves']}"),
    ("χ² per datum", rep["residual"]["chi2_per_datum"]),
    ("rms relative residual", rep["residual"]["rms_relative"]),
    ("uncertainty method", rep["uncertainty"]["method"]),
]], ["report", "value"])

# %% [markdown]
# The photo with the detected outline (green) and the true one (dashed), the recovered map
# next to the truth reduced to the same 6×16² (area-correct) and multiplied by the photo's
# exposure, and the relative residual `(A x − y) / y` on the ball (blue: the model is too
# dark; blank: clipped pixels that the model correctly exceeds). The cube crosses read
# −X +Z +X −Z in the middle row; +Z, at the centre, is what the ball's centre reflects (the
# photographer's side), −Z, on the right, is behind the ball.

# %%
truth16 = np.asarray(ej.to_cube(truth, FACE).faces, np.float64) * exposure
est = np.asarray(fit.map.faces, np.float64)
std = np.asarray(fit.uncertainty.faces, np.float64)
k_disp = 1.0 / float(np.percentile(truth16, 90))

fig, axes = plt.subplots(1, 4, figsize=(16, 3.4), gridspec_kw={"width_ratios": [1, 1.33, 1.33, 1]})
axes[0].imshow(code, interpolation="nearest")
axes[0].add_patch(Circle((s["cx"], s["cy"]), s["r"], fill=False, color="lime", lw=1.2))
axes[0].add_patch(Circle((true_circle.cx, true_circle.cy), true_circle.r, fill=False, color="w", ls="--", lw=0.8))
axes[0].set_title("photo (8-bit sRGB, noisy, clipped)", fontsize=9)
axes[1].imshow(tonemap(cube_cross(truth16), k_disp), interpolation="nearest")
axes[1].set_title("truth at 6×16² × exposure", fontsize=9)
axes[2].imshow(tonemap(cube_cross(est), k_disp), interpolation="nearest")
axes[2].set_title("recovered map 6×16²", fontsize=9)
im = axes[3].imshow(relative_residual(fit, photo), cmap="RdBu_r", norm=TwoSlopeNorm(0, -0.5, 0.5), interpolation="nearest")
axes[3].set_title("residual (A x − y) / y", fontsize=9)
fig.colorbar(im, ax=axes[3], fraction=0.046)
for ax in axes:
    ax.axis("off")
fig.tight_layout()
plt.show()

# %% [markdown]
# ### How good is it, and does the uncertainty know?
#
# Relative error against the truth, and the posterior standard deviation relative to the
# truth, per texel (luminance). A texel counts as *seen* when its std is below 10 % of the
# map's median (the ball hides a cone around −Z, where only the prior speaks), and as
# *saturated* when the truth exceeds the clip level (≈ 0.95 in these exposure units, where
# the photo gives only a lower bound: the estimate should reach it, not the truth).
# If the uncertainty is honest, the error should be within 2σ for about 95 % of the seen
# texels; here the map is four times coarser than the truth, so representation error (not
# in σ) also counts. Two regions are poorly determined and show as coloured, noisy texels in
# the recovered map: the horizon around the sun, where the photo is clipped (a lower bound
# per channel leaves the colour free), and the ring around −Z, seen only at the ball's rim
# where one pixel spans many texels. The uncertainty map flags both.

# %%
lum_t, lum_e, lum_s = luminance(truth16), luminance(est), luminance(std)
seen = lum_s < 0.1 * np.median(lum_t)
saturated = lum_t > 0.9
ok = seen & ~saturated
rel = np.abs(lum_e - lum_t) / lum_t
print_table([
    ("seen texels", f"{seen.mean():.1%}"),
    ("median relative error (seen, unsaturated)", f"{np.median(rel[ok]):.3f}"),
    ("90th percentile", f"{np.percentile(rel[ok], 90):.3f}"),
    ("|error| < 2σ (seen, unsaturated)", f"{np.mean(np.abs(lum_e - lum_t)[ok] < 2 * lum_s[ok]):.1%}"),
    ("saturated texels whose estimate reaches the clip level", f"{np.mean(lum_e[saturated & seen] >= 0.9):.1%}"
     if (saturated & seen).any() else "none saturated"),
    ("median std, unseen / seen", f"{np.median(lum_s[~seen]) / np.median(lum_s[seen]):.0f}×" if (~seen).any() else "-"),
], ["", "value"])

fig, axes = plt.subplots(1, 3, figsize=(15, 3.2))
im = axes[0].imshow(cube_cross(np.where(seen, rel, np.nan)), cmap="viridis", norm=LogNorm(1e-3, 1), interpolation="nearest")
axes[0].set_title("relative error |x − truth| / truth (seen texels)", fontsize=9)
fig.colorbar(im, ax=axes[0], fraction=0.03)
im = axes[1].imshow(cube_cross(lum_s / np.median(lum_t)), cmap="magma", norm=LogNorm(1e-3, 10), interpolation="nearest")
axes[1].set_title("posterior std / median radiance (uncertainty map)", fontsize=9)
fig.colorbar(im, ax=axes[1], fraction=0.03)
for ax in axes[:2]:
    ax.axis("off")
axes[2].loglog(lum_s[ok] / lum_t[ok], rel[ok], ".", ms=3, alpha=0.5, label="seen, unsaturated")
if (saturated & seen).any():
    axes[2].loglog(lum_s[saturated & seen] / lum_t[saturated & seen], rel[saturated & seen], "r.", ms=4, label="saturated")
lim = np.array([1e-3, 1.0])
axes[2].loglog(lim, 2 * lim, "k--", lw=1, label="error = 2σ")
axes[2].set_xlabel("σ / truth")
axes[2].set_ylabel("|error| / truth")
axes[2].legend(fontsize=8)
axes[2].grid(alpha=0.3)
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 2 · A real photo
#
# `tokyo.jpg` from FrostKiwi/Mirrorball (MIT): a large mirror-ball sculpture in Tokyo,
# photographed with a phone, 2960×2960 8-bit sRGB, already cropped around the ball. We
# linearise it (sRGB EOTF, clipped pixels censored), box-reduce it 16× (the ball's radius
# becomes ~90 px), detect the outline (Canny + circle Hough + sub-pixel rim fit) and fit a
# 6×16² map. The camera's intrinsics are not published; the author's calibration gives the
# angular diameter of the directions visible on the ball, `sphere_fov = 306°`, so the rim
# reflects `θ_rim = 153°` from the view axis. For a pinhole camera the rim of a ball of
# angular radius α reflects `180° − α`, so `α = 27°` and, for an outline of radius `R` in an
# image of height `H`, the vertical field of view is `2 atan((H/2) / R · tan α)`.
# `model_error = 0.05` adds 5 % of the local maximum (over about three texels) in quadrature
# to each pixel's noise: a sculpture is not an ideal chrome sphere, and a map of finite
# resolution misplaces detail finer than a texel, by an amount that scales with the
# brightest detail nearby rather than with the pixel itself.
#
# Without the data folder, the everett_kitchen2 crops are tried, and without those the cell
# says so and stops.

# %%
tokyo = data_file("probes", "frostkiwi_mirrorball", "tokyo.jpg")
real = None
if tokyo is not None:
    t0 = time.perf_counter()
    full = load_photo(tokyo)
    small = downsample_photo(full, 16)
    det = ej.detect_sphere(np.asarray(small.linear))
    alpha = np.radians(180.0 - 306.0 / 2)
    fov = float(np.degrees(2 * np.arctan((small.height / 2) / det.circle.r * np.tan(alpha))))
    # The author's crop (top, bottom, left, right of 2960 px) as an independent check of the outline.
    t_, b_, l_, r_, n_ = 32, 39, 63, 17, 2960
    crop = ((l_ + n_ - r_) / 32, (t_ + n_ - b_) / 32, ((n_ - r_ - l_) + (n_ - b_ - t_)) / 64)
    print(f"loaded {full.width}×{full.height}, reduced to {small.width}×{small.height}; "
          f"load + reduce + detect {time.perf_counter() - t0:.1f} s; field of view {fov:.1f}°")
    print_table([("detected", *det.circle, f"{det.confidence:.2f}"), ("author's crop (÷16)", *crop, "-")],
                ["outline", "cx px", "cy px", "r px", "confidence"], floatfmt=".2f")
    t0 = time.perf_counter()
    real = fit_probe(small, sphere=tuple(det.circle), fov=fov, size=16, ball="chrome", model_error=0.05)
    real_photo, real_circle, real_name = small, det.circle, "tokyo.jpg"
    print(f"fit_probe: {time.perf_counter() - t0:.1f} s")
else:
    kitchen = data_file("probes", "multi_illumination_everett_kitchen2", "probes", "dir_0_chrome32.jpg")
    if kitchen is not None:
        print("tokyo.jpg is absent: fitting the everett_kitchen2 32×32 chrome-ball crop instead")
        real_photo = load_photo(kitchen)
        real_circle = SphereCircle(16.0, 16.0, 15.5)
        real = fit_probe(real_photo, sphere=tuple(real_circle), size=4, ball="mirror", orthographic=True, model_error=0.05)
        real_name = kitchen.name
    else:
        print("../shared/data/probes is absent: no real photo to fit")

# %%
if real is not None:
    rep = real.report
    print_table([(k, v) for k, v in [
        ("face size (used / cap)", f"{rep['model']['face_size']} / {rep['model']['face_size_cap']}"),
        ("camera", rep["model"]["camera"]),
        ("ball pixels used", rep["model"]["ball_pixels"]),
        ("clipped fraction", rep["model"]["clipped_fraction"]),
        ("relative noise (median σ / median pixel)", rep["noise_estimate"]["relative"]),
        ("prior weight λ", rep["prior_weight"]["value"]),
        ("chosen by", rep["prior_weight"]["rule"]),
        ("Gauss-Newton steps / solves", f"{rep['solve']['iterations']} / {rep['solve']['solves']}"),
        ("χ² per datum", rep["residual"]["chi2_per_datum"]),
        ("rms relative residual", rep["residual"]["rms_relative"]),
    ]], ["report", "value"])
    est = np.asarray(real.map.faces, np.float64)
    std = np.asarray(real.uncertainty.faces, np.float64)
    pano = np.asarray(ej.to_latlong(real.map, 32).image)
    k_disp = 1.0 / float(np.percentile(est, 90))
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.6), gridspec_kw={"width_ratios": [1, 1.33, 2]})
    axes[0].imshow(srgb_encode(np.asarray(real_photo.linear)), interpolation="nearest")
    axes[0].add_patch(Circle((real_circle.cx, real_circle.cy), real_circle.r, fill=False, color="lime", lw=1.2))
    axes[0].set_title(f"{real_name} (reduced) and the detected outline", fontsize=9)
    axes[1].imshow(tonemap(cube_cross(est), k_disp), interpolation="nearest")
    axes[1].set_title("recovered map 6×16² (cross)", fontsize=9)
    axes[2].imshow(tonemap(pano, k_disp), interpolation="nearest")
    axes[2].set_title("recovered map as lat-long (centre column: +Z, toward the camera)", fontsize=9)
    for ax in axes:
        ax.axis("off")
    fig.tight_layout()
    plt.show()

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.4), gridspec_kw={"width_ratios": [1.33, 1]})
    im = axes[0].imshow(cube_cross(luminance(std) / np.median(luminance(est))), cmap="magma", norm=LogNorm(1e-3, 10),
                        interpolation="nearest")
    axes[0].set_title("uncertainty: posterior std / median radiance", fontsize=9)
    fig.colorbar(im, ax=axes[0], fraction=0.03)
    im = axes[1].imshow(relative_residual(real, real_photo), cmap="RdBu_r", norm=TwoSlopeNorm(0, -0.5, 0.5),
                        interpolation="nearest")
    axes[1].set_title("residual (A x − y) / y", fontsize=9)
    fig.colorbar(im, ax=axes[1], fraction=0.046)
    for ax in axes:
        ax.axis("off")
    fig.tight_layout()
    plt.show()

# %% [markdown]
# The residual of the real photo is structured, not noise: a 6×16² map (texels of about 6°)
# cannot hold the skyscrapers' edges that a 180-pixel ball resolves, and the sculpture is
# neither a perfect sphere nor exactly chromium. Where `χ²` per datum stays well above 1
# even at the smallest weight, the discrepancy principle cannot reach `χ² = N` and
# `fit_probe` aims at `χ² = c N` instead, with the overdispersion `c` estimated from the
# least-smoothed fit (the report says which rule it used, and warns when the weight stays at
# the search's floor). The recovered map's large-scale light (the bright sky, the dark
# ground and buildings) is what a 16² map can carry; the uncertainty map is lowest where the
# ball sees the scene head-on and grows toward −Z, behind the ball, where the coloured
# blotches of the recovered map sit (directions seen only at the rim, at grazing angles).

# %%
print(f"notebook wall time: {time.perf_counter() - T_START:.0f} s")
