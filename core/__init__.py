"""classmap.core: Principal Component Decomposition (PCD) and the context map.

No I/O, no zenoh, no MuJoCo: numpy, scipy and (optionally) warp only.
"""
from .pcd import PCD

__all__ = ["PCD"]
