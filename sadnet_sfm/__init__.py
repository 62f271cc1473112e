"""sadnet_sfm: object-only SfM and semantic-region IR/visible registration (SA-DNet)."""

import logging

__version__ = "0.1.0"

logger = logging.getLogger("sadnet_sfm")
logger.addHandler(logging.NullHandler())
