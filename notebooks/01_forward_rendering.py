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
# # 01 · Forward rendering under an environment map
#
# Spheres of four materials and a triangle mesh lit by a real HDR map, the map itself as
# the skybox, a dynamic cube map (a scene seen from a point, used as the light of a mirror
# sphere), and the gradient of a rendered image with respect to every texel of the map.
#
# **Conventions** (docs/conventions.md). World frame right-handed, +Y up. A direction `w` means
# "light arriving from `w`", `L(w)` is the radiance seen looking along `w`. Cube faces are in
# OpenGL order +X, −X, +Y, −Y, +Z, −Z and a direction picks its face and texel exactly as
# GLSL's `samplerCube`. A surface point with normal `n` seen along `−v` reflects the
# direction `r = 2 (n·v) n − v`.
#
# Everything runs at small sizes (6×32² cube, 128 px images, 4 samples per pixel) so the
# notebook takes about a minute on two CPU cores.

# %%
import sys

sys.dont_write_bytecode = True  # keep __pycache__ out of the notebooks folder

import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import envmap_jax as ej
from envmap_jax import io as eio
from envmap_jax.maps.cubemap import texel_solid_angles
from nbtools import block, cube_cross, data_file, machine_load, print_table, show, tonemap

print("jax", jax.__version__, jax.default_backend(), "|", machine_load())
T_START = time.perf_counter()

# %% [markdown]
# ## The map
#
# A Poly Haven panorama (1024×512 lat-long RGBE, CC0) read by `envmap_jax.io.read_envmap`
# and resampled area-correctly (`to_cube` averages sub-texel samples weighted by their
# solid angle, so the total power is kept) to a 6×32² cube. Without `../shared/data` the
# built-in procedural sky (`procedural_sky`: sky, ground, a 0.27° sun of radiance 1e5 and
# three coloured disc lamps) stands in.

# %%
MAP_NAME = "kiara_1_dawn_1k"
path = data_file("envmaps", "polyhaven_1k", f"{MAP_NAME}.hdr")
t0 = time.perf_counter()
if path is not None:
    source = eio.read_envmap(path)
    cube = ej.to_cube(source, 32, supersample=4)
    pano = ej.to_latlong(source, 64, supersample=4)
    label = MAP_NAME
else:
    print("../shared/data/envmaps/polyhaven_1k is absent: using the built-in procedural sky instead")
    cube = ej.procedural_sky(32, kind="cube")
    pano = ej.procedural_sky(64, kind="latlong")
    label = "procedural sky"
block(cube.faces)
print(f"map: {label}; cube {cube.faces.shape}, lat-long {pano.image.shape}; {time.perf_counter() - t0:.1f} s")
peak = float(jnp.max(cube.faces))
print(f"peak radiance {peak:.4g}, median {float(jnp.median(cube.faces)):.3g}")

EXPOSURE = 1.0 / float(np.percentile(np.asarray(pano.image), 90))  # one exposure for every picture
show([tonemap(pano.image, EXPOSURE), tonemap(cube_cross(cube.faces), EXPOSURE)],
     ["lat-long 64×128 (centre column looks along +Z)", "cube 6×32², horizontal cross (−X +Z +X −Z)"],
     size=2.6)

# %% [markdown]
# ## Four spheres
#
# The unit sphere at the origin seen by the default camera (eye (0, 0, 4), 30° vertical
# field of view), 128×128 pixels, 2×2 stratified samples per pixel (box filter):
#
# * **mirror**: `L_o = L(r)`, a single bilinear cube lookup per sample;
# * **chrome**: `L_o = F(n·v) L(r)` with the exact conductor Fresnel of chromium
#   (complex index η + iκ per channel, Mitsuba 3's constants), ≈0.55 at normal incidence and
#   rising to 1 at grazing angles — visibly darker in the middle than the mirror;
# * **GGX 0.2**: a rough perfect reflector with perceptual roughness 0.2 (α = r² = 0.04),
#   shaded by the split-sum approximation: a GGX-prefiltered mip chain along `r` times the
#   directional-albedo table. We prefilter once with the level roughness list (0, 0.2), so
#   the sphere reads an exact level;
# * **diffuse 0.8**: Lambertian, `L_o = ρ E(n) / π` with the irradiance
#   `E(n) = ∫ L(w) max(0, n·w) dw` from a 6×32² irradiance cube made by the lighting
#   stage's `auto` method (see notebook 02).
#
# Where a ray misses the sphere, the pixel shows the skybox `L(−view)`.

# %%
camera = ej.look_at((0.0, 0.0, 4.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 30.0)
W = H = 128
SPP = 4

t0 = time.perf_counter()
prefiltered = ej.prefilter_ggx(cube, roughness=(0.0, 0.2), samples=256)
block(prefiltered.levels[-1].faces)
t_prefilter = time.perf_counter() - t0

rows, images = [], {}
for name, material, kw in [
    ("mirror", "mirror", {}),
    ("chrome", "chrome", {}),
    ("GGX 0.2", "ggx:0.2", {"prefiltered": prefiltered}),
    ("diffuse 0.8", "diffuse:0.8", {}),
]:
    t0 = time.perf_counter()
    img = block(ej.render(cube, "sphere", material, camera, W, H, SPP, **kw))
    dt = time.perf_counter() - t0
    images[name] = np.asarray(img)
    centre = images[name][H // 2 - 4 : H // 2 + 4, W // 2 - 4 : W // 2 + 4].mean(axis=(0, 1))
    rows.append((name, material, dt, *centre))
print(f"GGX prefilter (levels r = 0, 0.2; 256 samples): {t_prefilter:.1f} s")
print_table(rows, ["sphere", "material", "render s (incl. compile)", "centre R", "centre G", "centre B"])
show([tonemap(im, EXPOSURE) for im in images.values()], list(images), size=2.6)

# %% [markdown]
# The chrome ball reflects the same scene as the mirror, scaled by its Fresnel term; the
# ratio chrome / mirror at the centre pixel is the normal-incidence reflectance `F(1)`:

# %%
ratio = images["chrome"][H // 2, W // 2] / images["mirror"][H // 2, W // 2]
cr = ej.CONDUCTOR_PRESETS["chrome"]
f_normal = np.asarray(ej.fresnel_conductor(jnp.ones(()), jnp.asarray(cr["eta"]), jnp.asarray(cr["k"])))
print_table([("chrome / mirror, centre pixel", *ratio), ("F_conductor(cos = 1), chromium", *f_normal)],
            ["", "R", "G", "B"], floatfmt=".4f")

# %% [markdown]
# ## A mesh
#
# The Stanford bunny (Mitsuba's 1k-triangle test mesh) ray-cast with embree (visibility is
# not differentiated; everything after the hit is JAX). Vertex normals are angle-weighted and
# interpolated. We scale it to a height of about 1.6 world units, centre it, and place the camera on a
# circle of view around its bounding sphere so it fills the frame. Shown in chrome and
# diffuse. The few black pixels near the silhouette (the ears) are where the interpolated
# normal faces away from the camera: the BSDFs are one-sided, as in Mitsuba, so such a
# shading point reflects nothing.

# %%
mesh_path = data_file("meshes", "bunny_lowres_mitsuba.ply") or data_file("meshes", "suzanne.obj")


def placed_mesh(path, height=1.6, at=(0.0, 0.0, 0.0)):
    """Load a mesh and scale/translate it to ``height`` world units, centred at ``at``."""
    m = ej.load_mesh(path)
    v = np.asarray(m.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    v = (v - 0.5 * (lo + hi)) * (height / (hi - lo)[1]) + np.asarray(at)
    return ej.mesh_from_arrays(v, np.asarray(m.faces))


def framing_camera(mesh, direction=(0.4, 0.25, 1.0), fov=30.0, margin=1.1):
    """A camera on ``direction`` from the mesh's bounding-sphere centre that fits the sphere."""
    v = np.asarray(mesh.vertices, np.float64)
    c = 0.5 * (v.min(0) + v.max(0))
    r = np.linalg.norm(v - c, axis=1).max()
    d = np.asarray(direction) / np.linalg.norm(direction)
    dist = margin * r / np.sin(np.radians(fov) / 2)
    return ej.look_at(tuple(c + dist * d), tuple(c), (0.0, 1.0, 0.0), fov)


if mesh_path is None:
    print("../shared/data/meshes is absent: skipping the mesh render")
else:
    bunny = placed_mesh(mesh_path)
    print(f"{mesh_path.name}: {bunny.num_faces} triangles")
    cam_mesh = framing_camera(bunny)
    mesh_imgs = {}
    for name, material in [("chrome bunny", "chrome"), ("diffuse bunny", "diffuse:0.8")]:
        t0 = time.perf_counter()
        mesh_imgs[name] = np.asarray(block(ej.render(cube, bunny, material, cam_mesh, W, H, SPP)))
        print(f"{name}: {time.perf_counter() - t0:.1f} s")
    show([tonemap(im, EXPOSURE) for im in mesh_imgs.values()], list(mesh_imgs), size=2.8)

# %% [markdown]
# ## The skybox
#
# With nothing in the way, a camera sees the map itself: pixel ray `d` shows `L(d)`
# (the same seamless bilinear cube lookup the reflections use). Four 90° views, looking
# along +Z, +X, −Z and up (+Y), then the wide view of the whole sphere of directions as a
# lat-long panorama.

# %%
views = []
for name, fwd, up in [("+Z", (0, 0, 1), (0, 1, 0)), ("+X", (1, 0, 0), (0, 1, 0)),
                      ("−Z", (0, 0, -1), (0, 1, 0)), ("+Y (up)", (0, 1, 0), (0, 0, -1))]:
    cam = ej.look_at((0.0, 0.0, 0.0), tuple(float(a) for a in fwd), up, 90.0)
    _, dirs = ej.generate_rays(cam, 96, 96, 1)
    views.append(tonemap(np.asarray(ej.lookup(cube, dirs[:, :, 0])), EXPOSURE))
show(views, [f"skybox looking {n}" for n in ("+Z", "+X", "−Z", "+Y (up)")], size=2.3)

# %% [markdown]
# ## A dynamic cube map
#
# `dynamic_cubemap(env, scene, center)` renders the six 90° views of a mesh scene from
# `center` (each mesh shaded under the distant map, misses see the map), as a `CubeMap` in
# our face orientation. Used as the light of a mirror sphere at that centre, the sphere now
# reflects the nearby objects, not only the distant map. (The primary render draws only the
# sphere; the meshes are seen in its reflection. A cube map from the centre ignores the
# parallax between the centre and the surface point, the usual approximation of dynamic
# environment maps.)

# %%
if mesh_path is not None:
    suzanne_path = data_file("meshes", "suzanne.obj") or mesh_path
    scene = [
        (placed_mesh(mesh_path, height=1.8, at=(-1.4, -0.5, 1.8)), "diffuse:0.85,0.3,0.2"),
        (placed_mesh(suzanne_path, height=1.4, at=(1.5, 0.1, 1.7)), "gold"),
    ]
    t0 = time.perf_counter()
    dyn = ej.dynamic_cubemap(cube, scene, center=(0.0, 0.0, 0.0), size=32, spp=1)
    block(dyn.faces)
    t_dyn = time.perf_counter() - t0
    cam_dyn = ej.look_at((0.0, 0.4, 5.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 28.0)
    t0 = time.perf_counter()
    ball_static = np.asarray(block(ej.render(cube, "sphere", "mirror", cam_dyn, W, H, SPP)))
    ball_dynamic = np.asarray(block(ej.render(dyn, "sphere", "mirror", cam_dyn, W, H, SPP)))
    print(f"dynamic cube map 6×32²: {t_dyn:.1f} s; two mirror-sphere renders: {time.perf_counter() - t0:.2f} s")
    changed = np.abs(np.asarray(dyn.faces) - np.asarray(cube.faces)).max(-1) > 1e-3 * peak
    print(f"texels that see a mesh: {changed.mean():.1%} of the cube")
    show([tonemap(cube_cross(dyn.faces), EXPOSURE), tonemap(ball_static, EXPOSURE), tonemap(ball_dynamic, EXPOSURE)],
         ["dynamic cube map (cross)", "mirror sphere, distant map", "mirror sphere, dynamic map"], size=2.6)

# %% [markdown]
# ## Gradient of an image with respect to the map
#
# `render` is differentiable in the map. For the mirror sphere with the background off,
# take the loss `ℓ = mean over pixels and channels of the image` and its gradient
# `∂ℓ/∂faces` (6×32²×3). Each pixel sample is a bilinear blend of the four texels around
# its reflected direction, so `∂ℓ/∂texel` counts how densely the ball's samples land on
# that texel: proportional to the texel's solid angle `Ω_t` (largest at face centres, about
# 5× its value at the corners of a cube face) times the density of reflected directions.
# A distant (orthographic) mirror ball spreads its pixels uniformly over directions
# (`dΩ = 4 dA / R²`), so the right panel, `∂ℓ/∂texel / Ω_t`, is nearly flat; with the
# camera at distance 4 the ball misses a cone around −Z (hidden behind it) and the density
# rises toward the rim. The faint stripes along face edges and centre lines are aliasing
# between the 96² pixel grid and the texel grid. `ℓ` is linear in the map, so a finite
# difference on one texel must reproduce the gradient.

# %%
def sphere_loss(faces):
    img = ej.render(ej.CubeMap(faces), "sphere", "mirror", camera, 96, 96, SPP, background=False)
    return jnp.mean(img)


t0 = time.perf_counter()
loss_val, grad = jax.value_and_grad(sphere_loss)(cube.faces)
grad = np.asarray(block(grad))
t_grad = time.perf_counter() - t0

face, i, j = 4, 16, 16  # a +Z texel near the face centre
eps = 1e-2 * float(jnp.max(cube.faces))
bumped = cube.faces.at[face, i, j, 1].add(eps)
fd = (float(sphere_loss(bumped)) - float(loss_val)) / eps
print(f"loss {float(loss_val):.5g}; value + gradient {t_grad:.1f} s; "
      f"all finite: {bool(np.isfinite(grad).all())}")
print_table([(f"face +Z texel ({i}, {j}), green", grad[face, i, j, 1], fd, abs(grad[face, i, j, 1] - fd) / abs(fd))],
            ["", "autodiff", "finite difference", "relative difference"], floatfmt=".5g")

g = grad.sum(-1)
density = g / np.asarray(texel_solid_angles(32))
seen = g > 0
print(f"texels with zero gradient (hidden behind the ball): {1 - seen.mean():.1%}; "
      f"gradient / solid angle over seen texels: min/median/max = "
      f"{density[seen].min() / np.median(density[seen]):.2f} / 1 / {density[seen].max() / np.median(density[seen]):.2f}")
fig, axes = plt.subplots(1, 2, figsize=(11, 3.4))
for ax, field, title in [(axes[0], g / g.max(), "∂ℓ/∂texel (sum over channels) / max"),
                         (axes[1], density / np.median(density[seen]), "∂ℓ/∂texel / Ω_texel, / median")]:
    im = ax.imshow(cube_cross(field), cmap="magma", interpolation="nearest")
    ax.set_title(title + "  (cross: −X +Z +X −Z)", fontsize=9)
    ax.axis("off")
    fig.colorbar(im, ax=ax, fraction=0.03)
fig.tight_layout()
plt.show()

# %%
print(f"notebook wall time: {time.perf_counter() - T_START:.0f} s")
