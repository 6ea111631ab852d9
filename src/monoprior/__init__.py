"""MonoPrior-Fusion: monocular-prior-guided multi-frame metric depth and TSDF meshes."""

__version__ = "0.1.0"
