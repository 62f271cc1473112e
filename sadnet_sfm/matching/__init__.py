"""sROI-guided HOL-Deep matching (paper Sec. III-B, eqs. 9-16)."""

from sadnet_sfm.matching.hdm import (
    HDMConfig,
    decay_lambda,
    extract_features,
    hdm_match,
    hdm_scores,
    sroi_sigma,
)
from sadnet_sfm.matching.hol import (
    HOL_DIM,
    LAYERS,
    chi2_cost,
    chi2_cost_fast,
    hol_descriptors,
)

__all__ = [
    "HDMConfig",
    "HOL_DIM",
    "LAYERS",
    "chi2_cost",
    "chi2_cost_fast",
    "decay_lambda",
    "extract_features",
    "hdm_match",
    "hdm_scores",
    "hol_descriptors",
    "sroi_sigma",
]
