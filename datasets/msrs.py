"""The msrs_flow layout and its evaluation protocol live in the package:
:mod:`sadnet_sfm.registration.msrs` (``sadnet-sfm eval-matching`` needs them); re-exported
here beside the other data-set loaders."""

from sadnet_sfm.registration.msrs import *  # noqa: F401,F403
from sadnet_sfm.registration.msrs import CORRECT_PX, __all__  # noqa: F401
