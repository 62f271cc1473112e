"""Hand-off of an object-only sparse model to the tools that consume it.

- :mod:`~sadnet_sfm.handoff.export`: ``sadnet-sfm export`` (nerfstudio, instant-ngp, 3DGS,
  OpenMVS, COLMAP), images undistorted with pycolmap and masks warped with the same maps;
- :mod:`~sadnet_sfm.handoff.viewer`: ``sadnet-sfm viz`` (one static ``viewer.html``);
- :mod:`~sadnet_sfm.handoff.mesh`: ``sadnet-sfm mesh`` (visual hull + sparse points, CPU).
"""
