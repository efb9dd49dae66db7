"""The inverse stage: environment maps from photos of a shiny ball.

Modules, each depending only on those listed before it (and on ``maps``, ``lighting``,
``render``):

* ``photo`` (load, linearise, censor clipped pixels, merge brackets), ``model`` (the
  ball's outline, material and view; where each pixel looks), ``resolution`` (map sizes
  the data support), ``solvers`` (linear solvers and the optimistix solver factory),
  ``rotations``, ``programs`` (traced solves kept between processes);
* ``detect`` (find the ball), ``lobes`` (GGX lobe samples of a rough ball);
* ``samples`` (the ball's pixels and their sub-samples), ``operator`` (the sparse photo
  operator and the texel graph), ``data`` (values, noise, censoring);
* ``problem`` (residuals, priors, losses; the linearised normal equations);
* ``uncertainty`` (posterior std), ``prior_weight`` (discrepancy, GCV, misfit rules),
  ``noise_level`` (the model error estimated from a least-smoothed fit),
  ``roughness`` (a glossy ball's roughness), ``alignment`` (a view's rotation and
  exposure against a reference map), ``parametric`` (SH plus spherical-Gaussian lights);
* ``solve`` (``fit_map``: one map at a fixed or chosen prior weight);
* ``multiview`` (``fit_views``: several views in one map);
* ``grey_ball`` (clipped lights: their bounds, and their power from a grey ball);
* ``pipeline`` (``fit_probe``: photos -> map, uncertainty, report).
* ``batch`` (``fit_probes``: many photos, one compiled program per group, vmapped and sharded).

``config`` (:class:`FitConfig`, the defaults of every layer) and ``report``
(:class:`FitReport`) are leaves.
"""

from .alignment import ViewOverlapError as ViewOverlapError
from .detect import Ellipse as Ellipse
from .detect import fit_ellipse as fit_ellipse
from .detect import score_circles as score_circles
from .grey_ball import ClippedLight as ClippedLight
from .grey_ball import GreyBall as GreyBall
from .grey_ball import GreyBallFit as GreyBallFit
from .grey_ball import clipped_lights as clipped_lights
from .grey_ball import fit_clipped_powers as fit_clipped_powers
from .grey_ball import grey_ball_rows as grey_ball_rows
from .noise import NoiseEstimate as NoiseEstimate
from .noise import estimate_photo_noise as estimate_photo_noise
from .noise_level import NoiseLevel as NoiseLevel
from .noise_level import estimate_noise_level as estimate_noise_level
from .photo import BracketMerge as BracketMerge
from .photo import CameraChoice as CameraChoice
from .photo import ClippedLightBound as ClippedLightBound
from .photo import camera_from_exif as camera_from_exif
from .photo import clipped_light_bound as clipped_light_bound
from .photo import merge_exposures as merge_exposures
from .programs import program_cache as program_cache
from .programs import use_program_cache as use_program_cache
from .registration import BracketRegistration as BracketRegistration
from .registration import locate_brackets as locate_brackets
from .response import CameraResponse as CameraResponse
from .response import recover_response as recover_response
from .config import FitConfig as FitConfig
from .alignment import estimate_rotation as estimate_rotation
from .alignment import refine_rotation as refine_rotation
from .data import ProbeData as ProbeData
from .data import concat_data as concat_data
from .data import probe_data as probe_data
from .detect import SphereDetection as SphereDetection
from .detect import detect_sphere as detect_sphere
from .model import Ball as Ball
from .model import ProbeView as ProbeView
from .model import SphereCircle as SphereCircle
from .model import parse_ball as parse_ball
from .model import sample_geometry as sample_geometry
from .model import sphere_from_rim as sphere_from_rim
from .model import sphere_outline as sphere_outline
from .multiview import MultiViewFit as MultiViewFit
from .multiview import fit_views as fit_views
from .operator import ProbeOperator as ProbeOperator
from .operator import apply_operator as apply_operator
from .operator import edge_differences as edge_differences
from .operator import edge_pairs as edge_pairs
from .operator import probe_operator as probe_operator
from .parametric import ParametricEnv as ParametricEnv
from .parametric import ParametricFit as ParametricFit
from .parametric import ParametricSelection as ParametricSelection
from .parametric import cube_size_for as cube_size_for
from .parametric import fit_parametric as fit_parametric
from .parametric import render_parametric as render_parametric
from .parametric import select_parametric as select_parametric
from .photo import Photo as Photo
from .photo import downsample_photo as downsample_photo
from .photo import estimate_noise as estimate_noise
from .photo import linearize as linearize
from .photo import load_photo as load_photo
from .photo import merge_brackets as merge_brackets
from .photo import photo_from_array as photo_from_array
from .pipeline import FitResult as FitResult
from .pipeline import fit_probe as fit_probe
from .batch import BatchFit as BatchFit
from .batch import GroupFit as GroupFit
from .batch import batch_mesh as batch_mesh
from .batch import canonical_photo as canonical_photo
from .batch import fit_probes as fit_probes
from .problem import Problem as Problem
from .report import FitReport as FitReport
from .problem import make_problem as make_problem
from .problem import robust_residual as robust_residual
from .resolution import choose_cube_size as choose_cube_size
from .resolution import glossy_face_size as glossy_face_size
from .roughness import RoughnessFit as RoughnessFit
from .roughness import fit_roughness as fit_roughness
from .rotations import check_rotation as check_rotation
from .rotations import rotation_angle_deg as rotation_angle_deg
from .samples import ProbeSamples as ProbeSamples
from .samples import ball_samples as ball_samples
from .samples import glossy_samples as glossy_samples
from .samples import render_probe as render_probe
from .samples import render_samples as render_samples
from .solve import MapFit as MapFit
from .solve import fit_map as fit_map
from .solvers import RelativeCG as RelativeCG
from .uncertainty import posterior_std as posterior_std

__all__ = [
    "BatchFit", "GroupFit", "batch_mesh", "canonical_photo", "fit_probes",
    "Ellipse", "fit_ellipse", "score_circles", "ClippedLight", "GreyBall", "GreyBallFit", "clipped_lights", "fit_clipped_powers", "grey_ball_rows", "NoiseEstimate", "estimate_photo_noise", "BracketMerge", "CameraChoice", "ClippedLightBound", "camera_from_exif", "clipped_light_bound", "merge_exposures", "BracketRegistration", "locate_brackets", "CameraResponse", "recover_response",
    "Ball", "FitConfig", "FitReport", "FitResult", "MapFit", "MultiViewFit", "ParametricEnv", "ParametricFit", "ParametricSelection", "Photo",
    "Problem", "ProbeData", "ProbeOperator", "ProbeSamples", "ProbeView", "RelativeCG", "RoughnessFit",
    "NoiseLevel", "SphereCircle", "SphereDetection", "ViewOverlapError", "apply_operator", "ball_samples", "check_rotation",
    "choose_cube_size", "concat_data", "cube_size_for", "detect_sphere", "downsample_photo", "edge_differences",
    "edge_pairs", "estimate_noise", "estimate_noise_level", "estimate_rotation", "fit_map", "fit_parametric", "fit_probe", "fit_roughness",
    "fit_views", "glossy_face_size", "glossy_samples", "linearize", "load_photo", "make_problem", "merge_brackets",
    "parse_ball", "photo_from_array", "posterior_std", "probe_data", "probe_operator", "refine_rotation",
    "render_parametric", "render_probe", "render_samples", "robust_residual", "rotation_angle_deg",
    "sample_geometry", "select_parametric", "sphere_from_rim", "sphere_outline",
    "program_cache", "use_program_cache",
]
