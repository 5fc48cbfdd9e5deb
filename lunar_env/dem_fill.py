"""No-data filling of a DEM: the nearest valid cell, or harmonic (Laplace) interpolation
across each hole from its rim. Pure array functions; :func:`lunar_env.dem.read_dem`
decides when to fill and refuses what it should not."""

from __future__ import annotations

import numpy as np


def fill_nearest(heights: np.ndarray, invalid: np.ndarray) -> np.ndarray:
    """Each ``invalid`` cell takes the value of the nearest valid one."""
    from scipy import ndimage

    return heights[tuple(ndimage.distance_transform_edt(invalid, return_distances=False, return_indices=True))]


def fill_harmonic(heights: np.ndarray, labels: np.ndarray, n_holes: int, small_hole: int) -> np.ndarray:
    """Solve Laplace's equation over each no-data hole, valid cells held fixed.

    The smoothest surface through a hole's rim: linear ramps are reproduced exactly
    inside a hole, and nothing overshoots the rim's range (maximum principle). Grid
    edges are zero-gradient. A 4-connected hole's equations involve only the hole and
    its rim, so holes are independent: small ones are solved together (a block-
    diagonal system, cheap to factor), large ones each on its bounding box grown by
    one cell, so one large hole never makes the whole grid's system expensive. Holes of
    up to ``small_hole`` cells count as small.
    """
    from scipy import ndimage

    out = heights.astype(np.float64)
    ny, nx = heights.shape
    sizes = np.bincount(labels.ravel(), minlength=n_holes + 1)
    small = (sizes <= small_hole)[labels] & (labels > 0)
    if small.any():
        out[small] = solve_hole(out, small)
    for k, box in enumerate(ndimage.find_objects(labels), start=1):
        if box is None or sizes[k] <= small_hole:
            continue
        js, is_ = box
        grown = (slice(max(js.start - 1, 0), min(js.stop + 1, ny)), slice(max(is_.start - 1, 0), min(is_.stop + 1, nx)))
        sub = out[grown]  # a view: the solution lands in out
        sub[labels[grown] == k] = solve_hole(sub, labels[grown] == k)
    return out


def solve_hole(h: np.ndarray, hole: np.ndarray) -> np.ndarray:
    """Harmonic values at the ``hole`` cells of ``h``; every other cell is a fixed value.

    ``hole`` may hold several holes; cells of ``h`` that are not 4-neighbours of a
    hole cell are never read (so other, NaN, holes in ``h`` do no harm).
    """
    from scipy import sparse
    from scipy.sparse import linalg

    ny, nx = h.shape
    unknown = np.flatnonzero(hole.ravel())
    n = unknown.size
    index = np.full(h.size, -1, dtype=np.int64)
    index[unknown] = np.arange(n)
    jj, ii = np.divmod(unknown, nx)
    flat, diag, rhs = h.ravel(), np.zeros(n), np.zeros(n)
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    for dj, di in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nj, ni = jj + dj, ii + di
        ok = (nj >= 0) & (nj < ny) & (ni >= 0) & (ni < nx)
        src, nb = np.flatnonzero(ok), nj[ok] * nx + ni[ok]
        nb_idx = index[nb]
        diag[src] += 1.0
        unk = nb_idx >= 0
        rows.append(src[unk])
        cols.append(nb_idx[unk])
        rhs[src[~unk]] += flat[nb[~unk]]  # each src once per direction: no duplicates
    if n == 1:
        return rhs / diag
    r, c = np.concatenate(rows), np.concatenate(cols)
    # Non-singular: every hole touches a valid cell (all-no-data was refused).
    a = sparse.csc_matrix((-np.ones(r.size), (r, c)), shape=(n, n)) + sparse.diags(diag, format="csc")
    return np.atleast_1d(linalg.spsolve(a, rhs))

