"""A context map's decomposition is bounded by its store's cap: CHOP keeps a (dz, dz) covariance
per tree node, so the map's PCD stops splitting nodes lighter than the total weight over
(stored points / ContextMap.PIECE_POINTS), which bounds its pieces (and a refit's memory) by the
store's cap, however finely the data could be cut."""
import numpy as np

from classmap.core.context_map import ContextMap
from classmap.core.pcd import PCD
from classmap.core.spaces import Dimension, StateSpace


def blob_world(n, seed=0):
    """400 tight blobs of states on a 20 x 20 grid; one action that moves +0.1 in x."""
    rng = np.random.default_rng(seed)
    centres = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0)), -1).reshape(-1, 2)
    s = centres[rng.integers(0, len(centres), n)] + 0.03 * rng.normal(size=(n, 2))
    ns = s + np.array([0.1, 0.0])
    return s, np.zeros(n, np.int64), ns, np.zeros(n), np.zeros(n, bool)


def fitted(decomposer=None, cap=256):
    space = StateSpace(dims=(Dimension("x", resolution=0.01), Dimension("y", resolution=0.01)), actions=("go",))
    cm = ContextMap(space, max_points_per_action=cap, refit_every=None, decomposer=decomposer)
    s, a, ns, r, d = blob_world(20_000)
    for lo in range(0, len(s), 500):
        cm.add(s[lo:lo + 500], a[lo:lo + 500], ns[lo:lo + 500], r[lo:lo + 500], d[lo:lo + 500])
    assert cm.refit()
    return cm


def test_pieces_are_capped_by_the_store_cap():
    cap = 256
    limit = cap // ContextMap.PIECE_POINTS
    capped = fitted(cap=cap).stats()["pieces"][0]
    # the same points decomposed without the cap: the data has finer structure than the cap allows
    free = fitted(decomposer=lambda eps: PCD(epsilon=eps), cap=cap).stats()["pieces"][0]
    # (every split node weighs >= total / limit: about 2 x limit leaves for a balanced tree)
    assert capped <= 2 * limit and capped < free
