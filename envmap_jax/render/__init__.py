"""render stage (see docs/conventions.md): cameras, G-buffers (analytic sphere, embree meshes),
materials and shading, the ``render`` entry point and dynamic cube maps."""

from .camera import (
    Camera,
    generate_rays,
    look_at,
    model_matrix,
    orthographic,
    project,
    projection_matrix,
    rays_from_raster,
    subpixel_offsets,
    view_matrix,
)
from .dynamic import dynamic_cubemap, face_camera
from .geometry import GBuffer, Mesh, intersect_sphere, load_mesh, mesh_from_arrays, raycast_mesh
from .materials import Material, make_material, parse_material
from .render import Sphere, render, render_gbuffer, render_to_file, unit_sphere
from .shading import (
    CONDUCTOR_PRESETS,
    background,
    composite,
    eye_space_reflection,
    fresnel_conductor,
    fresnel_dielectric,
    fresnel_schlick,
    irradiance_quadrature,
    mirror_direction,
    shade,
    shade_diffuse,
    shade_ggx_fis,
    shade_ggx_reference,
    shade_ggx_split_sum,
    shade_mirror,
    shade_plastic,
)

__all__ = [
    "Camera", "generate_rays", "look_at", "model_matrix", "orthographic", "project",
    "projection_matrix", "rays_from_raster", "subpixel_offsets", "view_matrix",
    "dynamic_cubemap", "face_camera",
    "GBuffer", "Mesh", "intersect_sphere", "load_mesh", "mesh_from_arrays", "raycast_mesh",
    "Material", "make_material", "parse_material",
    "Sphere", "render", "render_gbuffer", "render_to_file", "unit_sphere",
    "CONDUCTOR_PRESETS", "background", "composite", "eye_space_reflection",
    "fresnel_conductor", "fresnel_dielectric", "fresnel_schlick", "irradiance_quadrature",
    "mirror_direction", "shade", "shade_diffuse", "shade_ggx_fis", "shade_ggx_reference", "shade_ggx_split_sum",
    "shade_mirror", "shade_plastic",
]
