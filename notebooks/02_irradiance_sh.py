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
# # 02 · Irradiance: exact, spherical harmonics and `auto`
#
# The diffuse irradiance of a map at a unit normal `n` is
#
# $$E(n) = \int_{S^2} L(w)\,\max(0, n\cdot w)\,dw \;\approx\; \sum_t L_t\,\Omega_t\,\max(0, n\cdot w_t)$$
#
# (not divided by π; a Lambertian surface of albedo ρ sends `ρE/π`). The sum over every
# texel `t` (direction `w_t`, exact solid angle `Ω_t`) is the **exact** method, the reference
# here. **SH** (Ramamoorthi & Hanrahan 2001) projects the map on real spherical harmonics
# up to order `L`, `L_lm = Σ_t L_t Y_lm(w_t) Ω_t`, and uses the Funk–Hecke theorem:
# `E_lm = A_l L_lm` with `A_0 = π`, `A_1 = 2π/3`, `A_2 = π/4`, odd `A_l = 0` for `l > 1`
# (so orders 2 and 3 give the same result, as do 4 and 5, ...). **auto** keeps the brightest
# texels as exact directional lights and represents the rest by low-order SH or by one light
# per cell of a coarse cube grid, choosing the structure for an error target.
#
# The error of a method, per normal and channel, is `|E − E_ref| / max(E_ref, 0.01 mean E_ref)`
# (the library's definition: relative, with a floor so that near-black normals do not
# dominate). Maps: the built-in procedural sky (a 0.27° sun of radiance 1e5) and the Poly
# Haven *rooitou_park* panorama (a clear sky with a 7e4 sun), both as 6×32² cubes;
# normals: the 32×64 lat-long texel centres, so error maps are panoramas of normals.

# %%
import sys

sys.dont_write_bytecode = True  # keep __pycache__ out of the notebooks folder

import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import LogNorm, TwoSlopeNorm

import envmap_jax as ej
from envmap_jax import io as eio
from envmap_jax.maps import latlong as ll
from envmap_jax.maps.cubemap import texel_solid_angles
from nbtools import block, cube_cross, data_file, luminance, machine_load, print_table, show, timed, tonemap

print("jax", jax.__version__, jax.default_backend(), "|", machine_load())
T_START = time.perf_counter()

# %%
maps = {"procedural sky": ej.procedural_sky(32, kind="cube")}
park = data_file("envmaps", "polyhaven_1k", "rooitou_park_1k.hdr")
if park is not None:
    maps["rooitou_park"] = ej.to_cube(eio.read_envmap(park), 32, supersample=4)
else:
    print("../shared/data/envmaps/polyhaven_1k is absent: only the procedural sky is used")
normals = ll.texel_directions(32, 64)  # (32, 64, 3): a panorama of normals
rows = []
for name, env in maps.items():
    f = np.asarray(env.faces)
    lum = luminance(f)
    omega = np.asarray(texel_solid_angles(32))
    power = lum * omega
    top = np.sort(power.ravel())[::-1]
    rows.append((name, f.max(), np.median(lum), top[:4].sum() / power.sum(), top[:64].sum() / power.sum()))
print_table(rows, ["map (6×32²)", "peak", "median lum", "power in top 4 texels", "in top 64"])
show([tonemap(cube_cross(env.faces)) for env in maps.values()],
     [f"{n} (cross: −X +Z +X −Z)" for n in maps], size=2.6)

# %% [markdown]
# The sun is tiny but carries a large share of the power (top 4 texels above): exactly the
# case where a low-order expansion struggles, because a delta of light has energy in every band.
#
# ## Every method on both maps
#
# Each method is one jitted function of the cube faces, so we can time it after compilation
# (median of 3 calls; the first call, with compilation, is listed separately). SH at order
# `L` with no window, the Hann window `(1 + cos(π l / (L+1)))/2`, and the `nonneg` window
# (the gentlest heat kernel `exp(−t l(l+1))` that makes the order-`L` clamped-cosine kernel
# non-negative, hence the irradiance of a non-negative map non-negative).

# %%
def rel_error(e, ref):
    e, ref = np.asarray(e, np.float64), np.asarray(ref, np.float64)
    floor = 0.01 * ref.mean(axis=tuple(range(ref.ndim - 1)), keepdims=True)
    return np.abs(e - ref) / np.maximum(ref, floor)


# The normals are an argument of every timed function, not a closed-over constant: XLA
# would otherwise evaluate the SH basis at compile time and the timing would miss it.
exact_fn = jax.jit(lambda faces, n: ej.irradiance_exact(ej.CubeMap(faces), n))


def sh_fn(order, window):
    return jax.jit(lambda faces, n: ej.sh_irradiance(ej.sh_project(ej.CubeMap(faces), order), n, window))


methods = {"exact": ("exact", "6×32² texels", exact_fn)}
for window in (None, "hann", "nonneg"):
    for order in range(1, 9):
        methods[f"sh{order}{'' if window is None else ' ' + window}"] = ("sh", f"L={order} {window or ''}".strip(),
                                                                       sh_fn(order, window))

results = {name: {} for name in maps}
for name, env in maps.items():
    for key, (method, detail, fn) in methods.items():
        e, first, med = timed(fn, env.faces, normals, repeats=3)
        results[name][key] = dict(method=method, detail=detail, E=np.asarray(e), first_s=first, time_s=med)
    # (a map of the same shape reuses the compiled functions: its "first call" is not a compile)
    ref = results[name]["exact"]["E"]
    for r in results[name].values():
        err = rel_error(r["E"], ref)
        r.update(err=err, err_mean=float(err.mean()), err_max=float(err.max()))

# %% [markdown]
# ### `auto`
#
# `irradiance_auto(env)` estimates the error of every candidate structure at 384 Fibonacci
# normals against the exact sum (cheap: one pass over the map per candidate family) and
# takes the cheapest candidate whose estimate is within half the target (mean 0.5 %, max 2 %)
# and whose cost is within 3× order-2 SH, else the cheapest that meets the target. The
# choice is made in numpy from the map's values (outside `jit`); the fitted model is then a
# jit- and grad-able function of the map with a fixed structure, which we time like the others
# (its "first call" column includes the choice).

# %%
auto_models = {}
for name, env in maps.items():
    t0 = time.perf_counter()
    model = ej.irradiance_auto(env, num_normals=int(np.prod(normals.shape[:-1])))
    choose_s = time.perf_counter() - t0
    auto_models[name] = model
    d = model.describe()
    k, order, grid = d["num_texel_lights"], max(d["order"], 0), d["grid_face_size"]
    fn = jax.jit(lambda faces, n, k=k, order=order, grid=grid, tex=model.light_texels: ej.fit_irradiance_model(
        ej.CubeMap(faces), k, order, None, grid, light_texels=tex)(n))
    e, first, med = timed(fn, env.faces, normals, repeats=3)
    err = rel_error(e, results[name]["exact"]["E"])
    detail = f"{k} lights + " + (f"grid 6×{grid}²" if grid else f"SH L={order}")
    results[name]["auto"] = dict(method="auto", detail=detail, E=np.asarray(e), first_s=first + choose_s, time_s=med,
                                 err=err, err_mean=float(err.mean()), err_max=float(err.max()), choose_s=choose_s)

for name in maps:
    print(f"\n{name}: {np.prod(normals.shape[:-1])} normals")
    print_table([(k, r["detail"], r["time_s"] * 1e3, r["first_s"], r["err_mean"], r["err_max"])
                 for k, r in results[name].items() if k == "exact" or k == "auto" or k.startswith("sh") and
                 (" " not in k or k.split()[0] in ("sh2", "sh4", "sh8"))],
                ["method", "detail", "time ms", "first call s", "mean err", "max err"])

# %% [markdown]
# Error against order, for every window, on both maps (orders 1–8; the odd orders repeat
# the even ones below them because `A_l = 0` for odd `l > 1`):

# %%
fig, axes = plt.subplots(1, len(maps), figsize=(5.5 * len(maps), 3.8), squeeze=False)
orders = np.arange(1, 9)
for ax, name in zip(axes[0], maps):
    for window, colour in ((None, "C0"), ("hann", "C1"), ("nonneg", "C2")):
        suffix = "" if window is None else " " + window
        mean = [results[name][f"sh{o}{suffix}"]["err_mean"] for o in orders]
        mx = [results[name][f"sh{o}{suffix}"]["err_max"] for o in orders]
        ax.semilogy(orders, mean, "o-", color=colour, label=f"SH {window or 'no window'}: mean")
        ax.semilogy(orders, mx, "s--", color=colour, alpha=0.6, label=f"SH {window or 'no window'}: max")
    ax.axhline(results[name]["auto"]["err_mean"], color="k", lw=1, label="auto: mean")
    ax.axhline(results[name]["auto"]["err_max"], color="k", lw=1, ls="--", label="auto: max")
    ax.set_xlabel("SH order L")
    ax.set_ylabel("relative error")
    ax.set_title(name)
    ax.grid(True, which="both", alpha=0.3)
axes[0, -1].legend(fontsize=7, ncol=2)
fig.tight_layout()
plt.show()

# %% [markdown]
# ### Error maps
#
# The exact irradiance (tone-mapped) and the relative error of SH at orders 2 and 8 (no
# window), order 2 with the `nonneg` window, and `auto`, as panoramas of normals (row 0 =
# normal +Y, the centre column = normal +Z; logarithmic colour scale, max over channels).
# The SH error is largest where the sun's clamped-cosine lobe has its edge (a kink that low
# orders cannot follow) and on the side facing away from the sun, where the true irradiance
# is small and the ringing is not.

# %%
keys = ["sh2", "sh8", "sh2 nonneg", "auto"]
fig, axes = plt.subplots(len(maps), 1 + len(keys), figsize=(3.3 * (1 + len(keys)), 1.9 * len(maps) + 0.6), squeeze=False)
for row, name in zip(axes, maps):
    ex = results[name]["exact"]["E"]
    row[0].imshow(tonemap(ex), interpolation="nearest")
    row[0].set_title(f"{name}: exact E(n)", fontsize=8)
    for ax, key in zip(row[1:], keys):
        r = results[name][key]
        im = ax.imshow(np.maximum(r["err"].max(-1), 1e-5), norm=LogNorm(1e-4, 3.0), cmap="inferno", interpolation="nearest")
        ax.set_title(f"{key}: mean {r['err_mean']:.2g}, max {r['err_max']:.2g}", fontsize=8)
    for ax in row:
        ax.axis("off")
fig.colorbar(im, ax=axes.ravel().tolist(), fraction=0.02, label="relative error")
plt.show()

# %% [markdown]
# ## Ringing and windows
#
# The irradiance of a unit directional light at angle θ from the normal is `max(0, cos θ)`.
# Its order-`L` SH approximation is the kernel `k_L(x) = Σ_{l≤L} (2l+1)/(4π) A_l w_l P_l(x)`,
# `x = cos θ` (`clamped_cosine_kernel`). Truncation makes it ring: at order 2 without a
# window it dips to −0.0396 behind the light (−3.96 % of the irradiance of the light at
# normal incidence; −3.7 % of the kernel's own peak, 1.0625). The Hann window is not a cure at low order (at `L = 2` it damps
# band 1 more than band 2 and the dip gets *deeper*, −6.7 %); the `nonneg` window removes it
# by construction, at the price of extra blur (the larger errors in the table above).

# %%
theta = np.linspace(0.0, np.pi, 721)
x = np.cos(theta)
fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
rows = []
for order, ls in ((2, "-"), (4, "--"), (8, ":")):
    for window, colour in ((None, "C0"), ("hann", "C1"), ("nonneg", "C2")):
        k = ej.clamped_cosine_kernel(order, x, window)
        for ax in axes:
            ax.plot(np.degrees(theta), k, ls, color=colour, label=f"L={order} {window or 'none'}")
        rows.append((order, window or "none", k.max(), k.min(), k.min() / k.max()))
for ax in axes:
    ax.plot(np.degrees(theta), np.maximum(x, 0), "k", lw=2, alpha=0.4, label="max(0, cos θ)")
    ax.set_xlabel("angle between normal and light θ (degrees)")
    ax.grid(alpha=0.3)
axes[0].set_ylabel("irradiance of a unit light")
axes[1].set_ylim(-0.08, 0.05)
axes[1].set_xlim(60, 180)
axes[1].set_title("zoom: the negative lobes")
axes[0].legend(fontsize=7, ncol=3)
fig.tight_layout()
plt.show()
print_table(rows, ["order", "window", "kernel max", "kernel min", "min / max"], floatfmt=".4f")

# %% [markdown]
# The same on the sun alone (the procedural sky with every texel below half the peak set
# to 0): left, the order-2 SH *radiance* reconstruction `Σ L_lm Y_lm(w)` of the sun, whose
# negative lobes are as large as a third of its peak (a delta function truncated at band 2);
# middle, order-2 SH irradiance, negative on the far side of the sun; right, the same with
# the `nonneg` window, non-negative everywhere. Blue is negative (diverging colour scale,
# relative to each panel's maximum).

# %%
sky = maps["procedural sky"]
sun_faces = jnp.where(sky.faces >= 0.5 * jnp.max(sky.faces), sky.faces, 0.0)
sun = ej.CubeMap(sun_faces)
print(f"sun-only map: {int(jnp.sum(jnp.any(sun_faces > 0, -1)))} texels")
c2 = ej.sh_project(sun, 2)
panels = {
    "order-2 SH radiance of the sun": ej.sh_reconstruct(c2, normals),
    "order-2 SH irradiance": ej.sh_irradiance(c2, normals),
    "order-2 SH irradiance, nonneg window": ej.sh_irradiance(c2, normals, "nonneg"),
    "exact irradiance": ej.irradiance_exact(sun, normals),
}
fig, axes = plt.subplots(1, 4, figsize=(15, 2.4))
rows = []
for ax, (title, val) in zip(axes, panels.items()):
    v = luminance(np.asarray(val))
    im = ax.imshow(v / v.max(), cmap="RdBu_r", norm=TwoSlopeNorm(0.0, -0.2, 1.0), interpolation="nearest")
    ax.set_title(title, fontsize=8)
    ax.axis("off")
    rows.append((title, v.min() / v.max(), float(np.mean(v < 0))))
fig.colorbar(im, ax=axes.ravel().tolist(), fraction=0.015)
plt.show()
print_table(rows, ["", "min / max", "fraction of normals < 0"], floatfmt=".4f")

# %% [markdown]
# ## What `auto` chose, and why
#
# The report of each fitted model (`IrradianceModel.describe()`), then the candidates it
# weighed, cheapest first, among those whose *estimated* error met the target with the
# safety factor (✓), plus the cheapest plain-SH candidates for comparison. The measured
# error (against the exact sum at all 2048 normals) is in the table above.

# %%
for name, model in auto_models.items():
    d = model.describe()
    print(f"\n{name}: family {d['family']!r}, {d['num_texel_lights']} texel lights, "
          + (f"grid 6×{d['grid_face_size']}²" if d["grid_face_size"] else f"SH order {d['order']}")
          + f"; status: {d['status']}")
    print(f"  estimated mean / max error {d['est_mean']:.2g} / {d['est_max']:.2g} "
          f"(targets {d['target_mean']:g} / {d['target_max']:g}, safety {d['safety']}); "
          f"measured {results[name]['auto']['err_mean']:.2g} / {results[name]['auto']['err_max']:.2g}")
    print(f"  cost {d['cost_ratio_vs_sh2']:.1f}× order-2 SH; the texel lights carry "
          f"{d['light_power_fraction']:.0%} of the map's power; choice took {results[name]['auto']['choose_s']:.1f} s")
    cands = d["candidates"]
    ok = lambda c: c["est_mean"] <= d["safety"] * d["target_mean"] and c["est_max"] <= d["safety"] * d["target_max"]  # noqa: E731
    shown = sorted([c for c in cands if ok(c)], key=lambda c: c["cost_ratio"])[:6]
    shown += sorted([c for c in cands if c["family"] == "sh" and c["num_texel_lights"] == 0], key=lambda c: c["order"])
    chosen = (d["num_texel_lights"], d["light_block"], d["order"], d["grid_face_size"])
    print_table([("→" if (c["num_texel_lights"], c["light_block"], c["order"], c["grid_face_size"]) == chosen else "",
                  c["family"], c["num_texel_lights"], f"{c['light_block']}²", c["order"] if c["family"] == "sh" else "-",
                  c["grid_face_size"] or "-", c["cost_ratio"], c["est_mean"], c["est_max"], "✓" if ok(c) else "")
                 for c in shown],
                ["", "family", "lights", "texels each", "SH order", "grid", "cost × SH2", "est mean", "est max",
                 "meets"])

# %% [markdown]
# In words: on a map whose power sits in a few texels, no SH order alone meets a 2 % max
# error (the table's plain-SH rows), because the sun's clamped-cosine lobe has a kink that
# every band contributes to. Taking the brightest texels out as exact lights removes the
# kink; what is left is smooth and a low order (or a coarse grid of lights) represents it
# well. `auto` reports the structure it took, so the choice can be frozen
# (`irradiance(env, n, method="auto", num_lights=K, order=L)`) and used under `jit`/`grad`.

# %%
print(f"notebook wall time: {time.perf_counter() - T_START:.0f} s")
