"""Synthetic scenes with exact ground truth (``sadnet_sfm.scenes.synthetic``: the demo's
object-in-a-room scene, rendered with open3d)."""
