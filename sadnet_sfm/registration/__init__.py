"""IR -> visible registration: RANSAC gate, thin-plate spline (eq. 24), warping, pipeline."""

from sadnet_sfm.registration.ransac import ransac_inliers
from sadnet_sfm.registration.tps import TPS, fit_tps
from sadnet_sfm.registration.warp import (
    fit_homography,
    homography_backward_map,
    tps_backward_map,
    valid_region,
    warp_image,
)

__all__ = [
    "TPS",
    "fit_tps",
    "ransac_inliers",
    "fit_homography",
    "homography_backward_map",
    "tps_backward_map",
    "valid_region",
    "warp_image",
]
