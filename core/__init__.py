"""classmap.core: Principal Component Decomposition (PCD) and the context map.

No I/O, no zenoh, no MuJoCo: numpy, scipy and (optionally) warp only.
"""
from .agent import ClassAgent, ClassPolicy
from .context_map import ContextMap, LookupResult
from .pcd import PCD
from .spaces import Dimension, StateSpace
from .store import PointStore, StoreChanges

__all__ = ["PCD", "ClassAgent", "ClassPolicy", "ContextMap", "LookupResult", "StateSpace", "Dimension", "PointStore", "StoreChanges"]
