"""Connected components of a k-nearest-neighbour graph within pieces, as warp kernels.

``PCD._connect`` needs, per round, the weakly connected components of the graph whose
edges are a point's kNN links to points of its own piece. scipy's ``connected_components``
does it on one host core (0.6-1.0 s at 1M x 10 on the GPU host, with a float64 copy of
the graph and its transpose); here a union-find runs over the edges on the device.

One thread per edge (v, j): if ``nb[v, j]`` is in v's piece, it unites their trees. A
tree's root is its smallest node (a root is hooked only under a smaller one, with an
atomic compare-and-swap that succeeds only while it is still a root), so after a
compression pass every node holds the smallest node of its component, and numbering the
roots in increasing order numbers the components by their first node, as scipy does.
Inside the hooking kernel, other threads' writes are read with atomics (a plain load
may see a stale cached value on a GPU); the compression pass, a launch later, reads
plainly. The result does not depend on the threads' order.
"""
from __future__ import annotations

import numpy as np

from .backend import import_warp, warp_device

wp = import_warp()
wp.set_module_options({"enable_backward": False})


@wp.func
def _root(parent: wp.array(dtype=wp.int32), x: wp.int32):
    p = wp.atomic_add(parent, x, 0)  # an atomic read: another thread may have just hooked x
    while p != x:
        x = p
        p = wp.atomic_add(parent, x, 0)
    return x


@wp.kernel
def _hook_kernel(nb: wp.array2d(dtype=wp.int32), piece: wp.array(dtype=wp.int32),
                 parent: wp.array(dtype=wp.int32)):
    v, j = wp.tid()
    u = nb[v, j]
    if u < 0 or piece[u] != piece[v]:
        return
    a = _root(parent, v)
    b = _root(parent, u)
    while a != b:
        if a < b:
            t = a
            a = b
            b = t
        # hook the larger root under the smaller, only if it is still a root
        old = wp.atomic_cas(parent, a, a, b)
        if old == a:
            break
        a = _root(parent, old)
        b = _root(parent, b)


@wp.kernel
def _compress_kernel(parent: wp.array(dtype=wp.int32), root: wp.array(dtype=wp.int32)):
    v = wp.tid()
    x = parent[v]
    while parent[x] != x:
        x = parent[x]
    root[v] = x


def piece_components(neighbors, piece_of, device: str = "auto"):
    """Weakly connected components of the graph with an edge v -> neighbors[v, j] wherever
    both ends are in the same piece (``piece_of``). Returns ``(n_components, labels)``,
    the components numbered 0, 1, ... in the order of their smallest node (as
    ``scipy.sparse.csgraph.connected_components`` numbers them)."""
    neighbors = np.asarray(neighbors)
    piece_of = np.asarray(piece_of)
    if neighbors.ndim != 2:
        raise ValueError(f"neighbors must be 2-D (n points, k neighbours), got shape {neighbors.shape}")
    n, k = neighbors.shape
    if piece_of.shape != (n,):
        raise ValueError(f"piece_of must have shape ({n},), got {piece_of.shape}")
    if n >= 2**31:
        raise ValueError(f"at most {2**31 - 1} points, got {n}")
    if neighbors.size and (neighbors.min() < 0 or neighbors.max() >= n):
        raise ValueError(f"neighbors must index the {n} points (0 ... {n - 1})")
    if n == 0:
        return 0, np.zeros(0, dtype=np.int64)
    dev = warp_device(device)
    parent = wp.array(np.arange(n, dtype=np.int32), dtype=wp.int32, device=dev)
    if k:
        nb = wp.array(np.ascontiguousarray(neighbors, dtype=np.int32), dtype=wp.int32, device=dev)
        pieces = wp.array(np.ascontiguousarray(piece_of, dtype=np.int32), dtype=wp.int32, device=dev)
        wp.launch(_hook_kernel, dim=(n, k), inputs=[nb, pieces, parent], device=dev)
    root = wp.empty(n, dtype=wp.int32, device=dev)
    wp.launch(_compress_kernel, dim=n, inputs=[parent, root], device=dev)
    roots = root.numpy()
    is_root = roots == np.arange(n)
    number = np.cumsum(is_root) - 1  # roots in increasing order: components by their first node
    return int(is_root.sum()), number[roots].astype(np.int64)
