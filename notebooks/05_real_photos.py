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
# # 05 · Real chrome-ball photographs
#
# The shared photos in `../shared/data/probes/` are what people actually shoot: balls that
# fill the frame (FrostKiwi), a 32×32 crop (the Multi-Illumination dataset's everett
# kitchen), exposure brackets with EXIF and the same brackets cropped by hand without it
# (olapietka). For each this notebook shows
#
# * the **detected outline** (`detect_sphere`: the outermost ring of edges concentric with a
#   candidate circle, fitted as an ellipse) against the reference circle where one exists
#   (FrostKiwi's crop numbers in SOURCES.md), with its confidence;
# * the **naive unwrap**: the crop inside the outline read as an orthographic mirror ball
#   (`maps.probe_maps.MirrorBall`) and resampled to a lat-long panorama, what HDRShop-style
#   tools give, the reference a fit should be compared with;
# * the **noise model** (`inverse.noise.estimate_photo_noise`): the sensor term from
#   flat-region residuals and the JPEG quantisation table read off the 8×8 block DCT;
# * for the brackets, the **camera response** recovered from them (`merge_exposures`) and
#   the exposure times it used, and the lower bound on a clipped light's power.
#
# Fits are not run here (a whole `envmap-jax fit` of a 4096² photo takes tens of seconds);
# `scripts/bench_fit_real.py` runs them and its table is shown at the end when present.

# %%
import sys

sys.dont_write_bytecode = True  # keep __pycache__ out of the notebooks folder

import json
import time

import matplotlib.pyplot as plt
import numpy as np

from envmap_jax.inverse.detect import detect_sphere
from envmap_jax.inverse.noise import estimate_photo_noise
from envmap_jax.inverse.photo import clipped_light_bound, load_photo, merge_exposures
from envmap_jax.io import read_image
from envmap_jax.maps.convert import to_latlong
from envmap_jax.maps.probe_maps import MirrorBall
from nbtools import RESULTS, data_file, print_table, tonemap

T0 = time.perf_counter()
CROPS = {"tokyo": (32, 39, 63, 17, 2960), "lamp": (151, 110, 145, 119, 4096),
         "room": (71, 62, 62, 74, 4096), "tisch": (84, 150, 116, 118, 4000)}


def reduce(img, f):
    """Box-reduce by f (a sum of strided views: fast on 16 Mpx photos)."""
    h, w = img.shape[0] // f * f, img.shape[1] // f * f
    return sum(img[i:h:f, j:w:f] for i in range(f) for j in range(f)) / (f * f)


def unwrap(linear, circle, n=128, height=64):
    """The naive unwrap: the square around the outline resampled to n x n, as a mirror ball."""
    from scipy.ndimage import map_coordinates

    cx, cy, r = circle
    t = (np.arange(n) + 0.5) / n * 2 - 1
    xs, ys = cx + r * t[None, :], cy + r * t[:, None]
    ball = np.stack([map_coordinates(linear[..., c], [ys - 0.5 + 0 * xs, xs - 0.5 + 0 * ys], order=1, mode="nearest")
                     for c in range(3)], -1)
    return np.asarray(to_latlong(MirrorBall(ball.astype(np.float32)), height).image)


# %% [markdown]
# ## FrostKiwi: balls filling the frame
#
# Detection runs on the photo reduced 8× (about 500 px: the outline to a few tenths of a
# percent of the radius; full resolution costs ~10 s a photo); the noise model on a central
# 1024² crop aligned to the JPEG's 8×8 grid (the block structure must stay in place).

# %%
rows, panels, titles = [], [], []
have_fk = data_file("probes", "frostkiwi_mirrorball", "tokyo.jpg") is not None
for name in CROPS if have_fk else []:
    code, meta = read_image(data_file("probes", "frostkiwi_mirrorball", f"{name}.jpg"), linearize="none")
    f = 8
    small = reduce(code, f)
    det = detect_sphere(small, linear=False)
    t, b, l, r_, n = CROPS[name]
    ref = ((l + n - r_) / 2 / f, (t + n - b) / 2 / f, ((n - r_ - l) + (n - b - t)) / 4 / f)
    phi = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    err = np.abs(det.ellipse.radial_distance(np.stack([ref[0] + ref[2] * np.cos(phi), ref[1] + ref[2] * np.sin(phi)], -1))).max()
    h0 = (code.shape[0] // 2 - 512) // 8 * 8
    w0 = (code.shape[1] // 2 - 512) // 8 * 8
    noise = estimate_photo_noise(code[h0:h0 + 1024, w0:w0 + 1024])
    lin = np.where(small <= 0.04045, small / 12.92, ((small + 0.055) / 1.055) ** 2.4)
    pano = unwrap(lin, det.circle)
    rows.append([name, f"{code.shape[1]}x{code.shape[0]}", 100 * err / ref[2], det.confidence, noise.jpeg_quality,
                 float(np.median(noise.sigma)), noise.read[1]])
    panels += [small, pano]
    titles += [f"{name}: conf {det.confidence:.2f}", f"{name}: naive unwrap"]
    fig_outline = det.outline(360)
    panels_outline = (name, small, fig_outline, ref)
    if name == "tisch":
        tisch_outline = panels_outline
if rows:
    print_table(rows, ["photo", "size", "outline err % r", "confidence", "JPEG quality", "median sigma", "read noise (G)"])

# %%
if panels:
    fig, axes = plt.subplots(len(panels) // 4 + (len(panels) % 4 > 0), 4, figsize=(14, 3.6 * ((len(panels) + 3) // 4)))
    for ax, img, title in zip(axes.ravel(), panels, titles):
        ax.imshow(np.clip(img, 0, 1) if img.shape[0] > 100 else tonemap(img))
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    plt.tight_layout()
    plt.show()

# %% [markdown]
# The outline on the checkerboard photo (`tisch`), where the ball's rim is dark against the
# black squares on one side and a darker reflection band sits just inside it elsewhere:
# the outermost supported ring (green) against the reference circle (red dashed).

# %%
if have_fk:
    name, small, outline, ref = tisch_outline
    fig, ax = plt.subplots(1, 2, figsize=(10, 5))
    for a, (x0, y0) in zip(ax, ((ref[0] - ref[2] - 20, ref[1] - 40), (ref[0] - 40, ref[1] - ref[2] - 20))):
        a.imshow(np.clip(small, 0, 1))
        a.plot(outline[:, 0] - 0.5, outline[:, 1] - 0.5, "g-", lw=1)
        p = np.linspace(0, 2 * np.pi, 400)
        a.plot(ref[0] + ref[2] * np.cos(p) - 0.5, ref[1] + ref[2] * np.sin(p) - 0.5, "r--", lw=1)
        a.set_xlim(x0, x0 + 80)
        a.set_ylim(y0 + 80, y0)
        a.set_title("tisch: left rim" if a is ax[0] else "tisch: top rim")
    plt.show()

# %% [markdown]
# ## Everett kitchen: 32×32 crops
#
# The ball fills the crop (the frame-filling candidate); the Hough transform alone found
# reflections inside it (r 8 and 13). Five of the 25 flash directions:

# %%
ev = []
for i in (0, 6, 12, 18, 24):
    p = data_file("probes", "multi_illumination_everett_kitchen2", "probes", f"dir_{i}_chrome32.jpg")
    if p is None:
        continue
    code, _ = read_image(p, linearize="none")
    det = detect_sphere(code, linear=False)
    ev.append((i, code, det))
if ev:
    print_table([[i, *(round(v, 2) for v in d.circle), round(d.confidence, 2)] for i, _, d in ev],
                ["dir", "cx", "cy", "r", "confidence"])
    fig, axes = plt.subplots(1, len(ev), figsize=(3 * len(ev), 3))
    for ax, (i, code, det) in zip(np.atleast_1d(axes), ev):
        o = det.outline(200)
        ax.imshow(code, interpolation="nearest")
        ax.plot(o[:, 0] - 0.5, o[:, 1] - 0.5, "g-", lw=1)
        ax.set_title(f"dir {i}: r {det.circle.r:.1f}")
        ax.axis("off")
    plt.show()

# %% [markdown]
# ## Olapietka: brackets with and without EXIF
#
# `raw1-3` carry EXIF times 1/10, 1/40, 1/160 s. Under the sRGB assumption their pixels
# disagree with those times; with the camera's response recovered from the brackets
# (Debevec–Malik, smoothness prior toward sRGB's curvature) they agree, and the curve is
# flatter than sRGB (a JPEG tone curve). `rec1-3` are crops without EXIF: the exposure
# times are measured from the pixels the brackets share (their exponent fixed at sRGB's
# between codes 0.25 and 0.5: unknown times leave it undetermined).

# %%
sets = {}
for label, names in (("raw1-3 (EXIF)", ("raw1", "raw2", "raw3")), ("rec1-3 (no EXIF)", ("rec1", "rec2", "rec3"))):
    paths = [data_file("probes", "olapietka_multiexposure", f"{n}.jpg") for n in names]
    if all(p is not None for p in paths):
        m = merge_exposures([load_photo(p) for p in paths])
        sets[label] = m
        print(f"{label}: times {[round(t, 5) for t in m.exposure_times]} ({m.response.exposure_source}), "
              f"exponent {np.round(m.response.gamma(), 2)}; {'; '.join(m.notes) or 'no notes'}")
if sets:
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    c = np.linspace(0.0, 1.0, 256)
    ax[0].plot(c, np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4), "k--", label="sRGB")
    for (label, m), style in zip(sets.items(), ("-", ":")):
        for ch, col in enumerate("rgb"):
            ax[0].plot(m.response.codes, m.response.linear[:, ch], col + style, lw=1, label=f"{label} {col}")
    ax[0].set_xlabel("code value")
    ax[0].set_ylabel("linear (mid-grey as sRGB)")
    ax[0].set_yscale("log")
    ax[0].set_ylim(1e-3, 2)
    ax[0].legend(fontsize=7)
    ax[0].set_title("camera response recovered from the brackets")
    m = sets.get("rec1-3 (no EXIF)") or next(iter(sets.values()))
    ax[1].imshow(tonemap(np.asarray(m.photo.linear)))
    ax[1].set_title("rec1-3 merged (tone-mapped)")
    ax[1].axis("off")
    plt.show()

# %% [markdown]
# A clipped light: in a single 8-bit photo a lamp or the sun clips. Its pixels are lower
# bounds, and on a mirror ball every pixel sees the same solid angle `4/r²`, so the clipped
# region bounds the light's power from below (`clipped_light_bound`). With the brackets
# merged, fewer pixels clip and the bound rises toward the light's power.

# %%
p = data_file("probes", "olapietka_multiexposure", "rec1.jpg")
if p is not None and sets:
    single = load_photo(p)
    det = detect_sphere(np.asarray(single.linear))
    for label, ph in (("rec1 alone", single), ("rec1-3 merged", sets["rec1-3 (no EXIF)"].photo)):
        b = clipped_light_bound(ph, det.circle)
        print(f"{label}: " + ("nothing clipped" if b is None else b.message))

# %% [markdown]
# ## The fits (from `scripts/bench_fit_real.py`)
#
# When the benchmark has been run, its table: outline error, confidence, the noise model,
# the clipped bound, the exposures, and the whole `envmap-jax fit` call's face, χ²/N (of
# the final fit, in the noise it used), the model error it estimated, the prior weight it
# chose, the brightest light's power, time and peak memory.

# %%
for fname in ("bench_fit_real.json", "bench_fit_real_quick.json"):
    path = RESULTS / fname
    if path.exists():
        res = json.loads(path.read_text())
        print(f"{fname} (CPU {res['cpu']}):")
        print_table([[r["name"], r.get("detect", {}).get("confidence"), r["noise"]["jpeg_quality"],
                      r.get("fit", {}).get("face"), r.get("fit", {}).get("chi2_per_datum"),
                      r.get("fit", {}).get("model_error"), (r.get("fit", {}).get("prior_weight") or {}).get("value"),
                      r.get("fit", {}).get("light_power"), r.get("fit", {}).get("time_s")] for r in res["rows"]],
                    ["photo", "confidence", "JPEG q", "face", "chi2/N", "model error k", "prior weight",
                     "light power", "fit s"])
        break
else:
    print("scripts/bench_fit_real.py has not been run yet")
print(f"notebook time {time.perf_counter() - T0:.1f} s")
