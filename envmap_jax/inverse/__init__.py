"""inverse stage (see DESIGN.md): environment maps from photos of a shiny ball.

photo (load, linearise, censor clipped pixels, merge brackets) -> detect (find the ball)
-> model (the photo as a linear function of the cube texels; glossy: GGX lobes as samples)
-> fit (optimistix Gauss-Newton / Levenberg-Marquardt, matrix-free; or parametric: SH plus
spherical-Gaussian lights chosen by BIC; multiview: several views with estimated rotations
and exposures) -> uncertainty (per-texel posterior std).
"""

from .detect import SphereDetection, detect_sphere
from .fit import (
    FitResult,
    MapFit,
    ProbeData,
    RelativeCG,
    demo_fit,
    edge_differences,
    edge_pairs,
    fit_map,
    fit_probe,
    make_problem,
    robust_residual,
)
from .model import (
    Ball,
    ProbeOperator,
    ProbeSamples,
    ProbeView,
    SphereCircle,
    apply_operator,
    ball_samples,
    choose_cube_size,
    parse_ball,
    probe_operator,
    render_probe,
    render_samples,
    sample_geometry,
    sphere_from_rim,
)
from .glossy import RoughnessFit, fit_roughness, glossy_face_size, glossy_samples
from .multiview import MultiViewFit, ViewOverlapError, estimate_rotation, fit_views, refine_rotation
from .parametric import (
    ParametricEnv,
    ParametricFit,
    ParametricSelection,
    cube_size_for,
    fit_parametric,
    render_parametric,
    select_parametric,
)
from .photo import Photo, downsample_photo, estimate_noise, linearize, load_photo, merge_brackets, photo_from_array
from .uncertainty import posterior_std

__all__ = [
    "Ball", "FitResult", "MapFit", "Photo", "ProbeData", "ProbeOperator", "ProbeSamples", "ProbeView",
    "RelativeCG", "SphereCircle", "SphereDetection", "apply_operator", "ball_samples", "choose_cube_size",
    "demo_fit", "detect_sphere", "downsample_photo", "edge_differences", "edge_pairs", "estimate_noise",
    "fit_map", "fit_probe", "linearize", "load_photo", "make_problem", "merge_brackets", "parse_ball",
    "photo_from_array", "posterior_std", "probe_operator", "render_probe", "render_samples",
    "robust_residual", "sample_geometry", "sphere_from_rim",
    "RoughnessFit", "fit_roughness", "glossy_face_size", "glossy_samples",
    "MultiViewFit", "ViewOverlapError", "estimate_rotation", "fit_views", "refine_rotation",
    "ParametricEnv", "ParametricFit", "ParametricSelection", "cube_size_for", "fit_parametric",
    "render_parametric", "select_parametric",
]
