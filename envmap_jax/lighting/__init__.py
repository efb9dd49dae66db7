"""lighting stage (see docs/conventions.md): what a map does to a surface.

- :mod:`.sh`: real spherical harmonics of any order (evaluation, projection, rotation, windows)
- :mod:`.irradiance`: diffuse irradiance, methods "exact", "sh", "auto"; irradiance maps
- :mod:`.lights`: environment <-> directional / disc lights (median cut)
- :mod:`.specular`: GGX-prefiltered mip chains and the split-sum table
- :mod:`.sh_export`: SH in three.js, Filament and glTF formats; the ``irradiance`` command's work
- :mod:`.quadrature`: texel directions, solid angles and accurate blocked sums (shared)
- :mod:`.split`: a map as a few clustered disc lights + a smooth residual (``LightSplit``)
- :mod:`.split_specular`: GGX shading with that split (exact BRDF on the discs, residual
  by filtered importance sampling or the split sum)
"""

from .irradiance import (
    RH_CONSTANTS,
    IrradianceModel,
    block_lights,
    clamped_cosine_kernel,
    clamped_cosine_sh,
    eval_irradiance_model,
    eval_quadratic_form,
    fit_irradiance_model,
    grid_lights,
    irradiance,
    irradiance_auto,
    irradiance_exact,
    irradiance_map,
    irradiance_quadratic_form,
    irradiance_sh_coeffs,
    sh_irradiance,
    texel_blocks,
)
from .lights import (
    Lights,
    brightest_texel_lights,
    extract_lights,
    lights_from_regions,
    lights_power,
    luminance,
    median_cut_regions,
    shade_lights,
)
from .sh import (
    LatLongProjection,
    apply_sh_window,
    latlong_projection,
    num_coeffs,
    project_latlong,
    project_latlong64,
    sh_band_window,
    sh_eval,
    sh_index,
    sh_project,
    sh_project_samples,
    sh_reconstruct,
    sh_rotate,
    sh_rotation_matrix,
    sh_window,
)
from .quadrature import blocked_weighted_sum, env_texels, map_blocks, map_layout, texel_geometry, tree_sum
from .split import LightClusters, LightSplit, find_light_clusters, select_clusters, split_env, split_lights
from .split_specular import SplitSpecular, cap_points, disc_point_count, prefilter_split, shade_lights_ggx
from .sh_export import export_sh, irradiance_command, sh_to_filament, sh_to_gltf, sh_to_threejs
from .specular import (
    PrefilteredCube,
    fresnel_nodes,
    ggx_split_sum,
    ggx_split_sum_fresnel,
    lobe_width,
    split_sum_fresnel_table,
    split_sum_levels,
    prefilter_ggx,
    roughness_to_lod,
    split_sum_lookup,
    split_sum_table,
    prefilter_ggx_rotated,
    mip_sampler,
)

__all__ = [
    # sh
    "num_coeffs",
    "sh_index",
    "sh_eval",
    "sh_project",
    "sh_project_samples",
    "project_latlong",
    "project_latlong64",
    "latlong_projection",
    "LatLongProjection",
    "sh_reconstruct",
    "sh_rotate",
    "sh_rotation_matrix",
    "sh_window",
    "sh_band_window",
    "apply_sh_window",
    # irradiance
    "RH_CONSTANTS",
    "clamped_cosine_sh",
    "clamped_cosine_kernel",
    "irradiance_sh_coeffs",
    "sh_irradiance",
    "irradiance_quadratic_form",
    "eval_quadratic_form",
    "irradiance_exact",
    "IrradianceModel",
    "eval_irradiance_model",
    "fit_irradiance_model",
    "irradiance_auto",
    "irradiance",
    "irradiance_map",
    "grid_lights",
    "block_lights",
    "texel_blocks",
    # lights
    "Lights",
    "shade_lights",
    "lights_power",
    "extract_lights",
    "brightest_texel_lights",
    "median_cut_regions",
    "lights_from_regions",
    "luminance",
    # specular
    "PrefilteredCube",
    "prefilter_ggx",
    "roughness_to_lod",
    "split_sum_table",
    "split_sum_lookup",
    "ggx_split_sum",
    # export
    "sh_to_threejs",
    "sh_to_filament",
    "sh_to_gltf",
    "export_sh",
    "irradiance_command",
    # quadrature
    "texel_geometry", "map_layout", "env_texels", "tree_sum", "blocked_weighted_sum", "map_blocks",
    # split
    "LightClusters", "LightSplit", "find_light_clusters", "select_clusters", "split_env", "split_lights",
    "SplitSpecular", "cap_points", "disc_point_count", "prefilter_split", "shade_lights_ggx",
    "prefilter_ggx_rotated", "mip_sampler",
    "fresnel_nodes", "ggx_split_sum_fresnel", "lobe_width", "split_sum_fresnel_table", "split_sum_levels",
]
