"""Validation tools, kept out of the production path: synthetic probe photos (analytic
sky, Mitsuba 3) and the metrics that compare a recovered map with the truth."""

from .metrics import aligned_log_rmse as aligned_log_rmse
from .metrics import aligned_psnr as aligned_psnr
from .metrics import evaluate_fit as evaluate_fit
from .metrics import exposure_scale as exposure_scale
from .metrics import rgb_angular_error as rgb_angular_error
from .metrics import si_rmse as si_rmse
from .metrics import sphere_pixel_mask as sphere_pixel_mask
from .metrics import three_sphere_materials as three_sphere_materials
from .metrics import three_sphere_metrics as three_sphere_metrics
from .metrics import three_sphere_renders as three_sphere_renders
from .photos import analytic_probe_photo as analytic_probe_photo
from .photos import encode_srgb as encode_srgb
from .photos import ldr_photo as ldr_photo
from .photos import local_scale_sigma as local_scale_sigma
from .photos import mitsuba_envmap_image as mitsuba_envmap_image
from .photos import mitsuba_probe_photo as mitsuba_probe_photo
from .photos import off_axis_centre as off_axis_centre
from .photos import outline_circle as outline_circle
from ..inverse.model import sphere_outline as sphere_outline
from .photos import mitsuba_variant as mitsuba_variant
from .photos import probe_camera_distance as probe_camera_distance
from .photos import probe_circle as probe_circle
from .photos import with_local_sigma as with_local_sigma
from ..inverse.uncertainty import observed_texels as observed_texels
