"""Visibility filter and sample refinement of a fused cloud against its depth maps.

A TSDF leaves a band of negative distance behind every observed surface; in
the shadow of a roof edge, where no view sees the ground, that band yields
"bevel" points hanging beyond the edge, and zero crossings sit on the voxel
lattice, up to a voxel from where the depth maps put an edge. A max-height
DSM turns both into roofs that overhang by a cell. So a fused point is kept
only when

* some view *supports* it: its z-depth agrees with that view's depth map
  within ``support_tol``, at the pixel nearest its projection or, failing
  that, at one of the 2x2 pixels around it; and
* no view sees *through* it: no view's depth map (nearest pixel) lies more
  than ``free_tol`` beyond the point where that view does not support it
  (the point would float in space the view saw as empty).

Refinement (``refine``) then decides what the output points are:

* ``"samples"`` (default): for every kept fused point, the depth samples
  that support it, one per supporting view (its nearest pixel, or the best
  of the 2x2 pixels near an edge), each sample once, coloured from its
  image. The fused volume decides which surfaces exist and removes what the
  views contradict; the depth maps say exactly where they are (each sample
  within ``support_tol`` of the fused surface), as densely as they saw them.
* ``"sample"``: the single best-agreeing sample per fused point.
* ``"none"``: the fused points themselves.

Everything is in the local project frame (metres); views are
:class:`~zedmap_gis.products.ortho.LocalView` (depth maps in their frame's
distorted pixel grid), processed one at a time.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..model import PointCloud, pixel_ray_grid
from .ortho import LocalView, view_extent

REFINE_MODES = ("samples", "sample", "none")


@dataclass
class _State:
    """Per-point bookkeeping across views, and the samples collected so far."""

    supported: np.ndarray
    violated: np.ndarray
    best_err: np.ndarray  # "sample": depth difference of the best sample (nearest-pixel ones first)
    best_near: np.ndarray
    best_key: np.ndarray
    best_pt: np.ndarray
    best_rgb: np.ndarray
    samples: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)

    @classmethod
    def new(cls, pts: np.ndarray) -> _State:
        n = len(pts)
        return cls(np.zeros(n, bool), np.zeros(n, bool), np.full(n, np.inf), np.zeros(n, bool),
                   np.full(n, -1, np.int64), pts.copy(), np.zeros((n, 3), np.uint8))


class SampleClaims:
    """The depth samples already output, across calls of :func:`visibility_filter` on the
    chunks of one cloud: one bit per depth-map pixel (views in the same order every call),
    so that a sample supporting points of two chunks is output once."""

    def __init__(self) -> None:
        self._bits = np.zeros(0, np.uint8)

    def claim(self, keys: np.ndarray) -> np.ndarray:
        """Mask of the (distinct) sample keys not claimed before; they are claimed now."""
        keys = np.asarray(keys, dtype=np.int64)
        if len(keys) == 0:
            return np.zeros(0, bool)
        byte = keys >> 3
        need = int(byte.max()) + 1
        if need > len(self._bits):
            self._bits = np.concatenate([self._bits, np.zeros(max(need - len(self._bits), len(self._bits)),
                                                              np.uint8)])
        bit = np.left_shift(1, keys & 7).astype(np.uint8)
        new = (self._bits[byte] & bit) == 0
        np.bitwise_or.at(self._bits, byte[new], bit[new])
        return new


def visibility_filter(
    cloud: PointCloud,
    views: Iterable[LocalView],
    support_tol: float,
    free_tol: float,
    refine: str = "samples",
    chunk: int = 2_000_000,
    tile_points: int = 0,
    workers: int = 1,
    claims: SampleClaims | None = None,
) -> tuple[PointCloud, dict[str, Any]]:
    """The filtered (and refined) cloud, local frame, and statistics (tolerances in metres).

    A point's verdict depends on the point and the views only, so the cloud
    can be processed in tiles: with ``tile_points`` > 0, the points are cut
    along x into tiles of at most that many, each tile meets only the views
    whose ground extent overlaps it, and the samples are de-duplicated across
    tiles, so the working memory stays bounded by a tile whatever the
    flight's area. ``views`` must then be iterable several times (a list, or
    the products' view store); with ``tile_points`` 0 it may be iterated
    once. ``workers`` > 1 filters that many tiles at a time in threads (NumPy
    and OpenCV release the GIL in the heavy loops). The input cloud is not
    modified. A cloud too large for memory is filtered chunk by chunk, with
    one ``claims`` shared by the calls (samples are then output once across
    chunks, as across tiles).
    """
    if refine not in REFINE_MODES:
        raise ValueError(f"refine must be one of {', '.join(REFINE_MODES)}, not {refine!r}")
    pts = np.asarray(cloud.points, dtype=np.float64)
    normals = cloud.normals if cloud.normals is not None and len(cloud.normals) == len(pts) else None
    colors = cloud.colors if cloud.colors is not None and len(cloud.colors) == len(pts) else None
    if tile_points <= 0 or len(pts) <= tile_points:
        tiles = [np.arange(len(pts))]
    else:
        order = np.argsort(pts[:, 0], kind="stable")
        tiles = [np.sort(order[s:s + tile_points]) for s in range(0, len(order), tile_points)]
    parts, keys = [], []
    totals = {"points_supported": 0, "free_space_violations": 0, "fused_points_kept": 0}
    n_views = 0
    extents: dict[int, tuple[float, float, float, float] | None] = {}

    def run(idx: np.ndarray) -> tuple[Any, ...]:
        sub = pts[idx]
        bbox = (sub[:, 0].min(), sub[:, 1].min(), sub[:, 0].max(), sub[:, 1].max()) if len(sub) else None
        return _filter_tile(
            sub, None if colors is None else colors[idx], None if normals is None else normals[idx],
            views, bbox, extents, support_tol, free_tol, refine, chunk)

    if workers > 1 and len(tiles) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="visibility") as pool:
            results = list(pool.map(run, tiles))
    else:
        results = [run(idx) for idx in tiles]
    for xyz, rgb, nrm, key, counts, n_seen in results:
        parts.append([xyz, rgb, nrm])
        keys.append(key)
        n_views = max(n_views, n_seen)
        for k in totals:
            totals[k] += counts[k]
    del results
    # A sample supporting points in two tiles is kept once (its first occurrence).
    # The output is gathered one attribute at a time, each tile's part released as
    # soon as it is copied: the peak is the tiles' parts plus one attribute.
    bounds = np.cumsum([0] + [len(p[0]) for p in parts])
    sel = None
    if refine != "none" and (len(tiles) > 1 or claims is not None):
        key = np.concatenate(keys) if keys else np.zeros(0, np.int64)
        keys.clear()
        sel = np.zeros(len(key), bool)
        sel[np.unique(key, return_index=True)[1]] = True
        if claims is not None:
            sel[sel] = claims.claim(key[sel])
        del key

    def gather(j: int, empty: np.ndarray | None) -> np.ndarray | None:
        if not parts:
            return empty
        if any(p[j] is None for p in parts):
            return None
        chunks = []
        for i, p in enumerate(parts):
            chunks.append(p[j] if sel is None else p[j][sel[bounds[i]:bounds[i + 1]]])
            p[j] = None
        return np.concatenate(chunks)

    xyz = gather(0, np.zeros((0, 3)))
    rgb = gather(1, None)
    nrm = gather(2, None)
    parts.clear()
    out = PointCloud(points=xyz, colors=rgb, normals=nrm, info=cloud.info)
    stats = {
        "views": n_views,
        "points_in": len(pts),
        **totals,
        "points_out": len(out.points),
        "refine": refine,
        "tiles": len(tiles),
        "support_tol_m": float(support_tol),
        "free_tol_m": float(free_tol),
    }
    return out, stats


def _overlaps(a: tuple[float, float, float, float] | None, b: tuple[float, float, float, float] | None,
              pad: float = 1.0) -> bool:
    if a is None or b is None:
        return False
    return a[0] - pad <= b[2] and b[0] - pad <= a[2] and a[1] - pad <= b[3] and b[1] - pad <= a[3]


def _filter_tile(
    pts: np.ndarray, colors: np.ndarray | None, normals: np.ndarray | None, views: Iterable[LocalView],
    bbox: tuple[float, float, float, float] | None, extents: dict[int, Any],
    support_tol: float, free_tol: float, refine: str, chunk: int,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray, dict[str, int], int]:
    """One tile of points against the views that overlap it: output points, colours, normals,
    sample keys (view pixel ids; fused-point indices for ``"none"``), counts and views used."""
    st = _State.new(pts)
    order = np.argsort(pts[:, 0], kind="stable") if len(pts) else np.zeros(0, np.int64)
    xs = pts[order, 0]
    n_views = 0
    key_base = 0
    for i, view in enumerate(views):
        h, w = view.depth.shape
        if i not in extents:
            extents[i] = view_extent(view)
        ext = extents[i]
        if ext is not None and _overlaps(ext, bbox):
            n_views += 1
            pad = 1.0
            lo, hi = np.searchsorted(xs, ext[0] - pad), np.searchsorted(xs, ext[2] + pad, side="right")
            cand = order[lo:hi]
            cand = cand[(pts[cand, 1] >= ext[1] - pad) & (pts[cand, 1] <= ext[3] + pad)]
            for s in range(0, len(cand), chunk):
                idx = cand[s:s + chunk]
                _test_view(pts[idx], idx, view, support_tol, free_tol, st, key_base, refine)
        key_base += h * w
    keep = st.supported & ~st.violated
    counts = {"points_supported": int(st.supported.sum()), "free_space_violations": int(st.violated.sum()),
              "fused_points_kept": int(keep.sum())}
    if refine == "none":
        sel = np.nonzero(keep)[0]
        return (pts[sel], None if colors is None else colors[sel], None if normals is None else normals[sel],
                sel.astype(np.int64), counts, n_views)
    if refine == "sample":
        kept = np.nonzero(keep)[0]
        _, first = np.unique(st.best_key[kept], return_index=True)
        sel = np.sort(kept[first])
        return (st.best_pt[sel], st.best_rgb[sel], None if normals is None else normals[sel],
                st.best_key[sel], counts, n_views)
    if st.samples:
        src = np.concatenate([s[0] for s in st.samples])
        key = np.concatenate([s[1] for s in st.samples])
        xyz = np.concatenate([s[2] for s in st.samples])
        rgb = np.concatenate([s[3] for s in st.samples])
        st.samples.clear()
        ok = keep[src]
        src, key, xyz, rgb = src[ok], key[ok], xyz[ok], rgb[ok]
        _, first = np.unique(key, return_index=True)
        first = np.sort(first)
    else:
        src = key = np.zeros(0, np.int64)
        xyz, rgb = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        first = np.zeros(0, np.int64)
    return (xyz[first], rgb[first], None if normals is None else normals[src[first]], key[first], counts, n_views)


def _test_view(
    X: np.ndarray, idx: np.ndarray, view: LocalView, support_tol: float, free_tol: float,
    st: _State, key_base: int, refine: str,
) -> None:
    """Update the per-point state with one view (``X = points[idx]``)."""
    R, C = np.asarray(view.R, float), np.asarray(view.C, float)
    Xc = (X - C) @ R.T
    z = Xc[:, 2]
    front = np.nonzero(z > 1e-6)[0]
    if len(front) == 0:
        return
    uv = view.camera.project(Xc[front])
    h, w = view.depth.shape
    u, v = uv[:, 0], uv[:, 1]
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    front, u, v = front[inside], u[inside], v[inside]
    if len(front) == 0:
        return
    zf = z[front]
    gi = idx[front]
    D = view.depth.ravel()
    # Nearest pixel (flat indices into the depth map; a NaN depth fails every comparison
    # below, so unknown pixels never support and never see through).
    un = np.rint(u).astype(np.int64)
    vn = np.rint(v).astype(np.int64)
    kn = vn * w + un
    dn = D[kn]
    err_n = np.abs(dn - zf)
    ok_n = err_n <= support_tol
    # Best of the 2x2 neighbours (for points within a pixel of a depth edge in this view).
    u0 = np.floor(u).astype(np.int64)
    v0 = np.floor(v).astype(np.int64)
    k00 = v0 * w + u0
    du = np.where(u0 + 1 < w, 1, 0)
    dv = np.where(v0 + 1 < h, w, 0)
    best = np.full(len(front), np.inf)
    bk = kn.copy()
    for k in (k00, k00 + du, k00 + dv, k00 + dv + du):
        dd = np.abs(D[k] - zf)
        better = dd < best
        best[better] = dd[better]
        bk[better] = k[better]
    ok_any = ok_n | (best <= support_tol)
    st.supported[gi[ok_any]] = True
    through = (dn > zf + free_tol) & ~ok_any
    st.violated[gi[through]] = True
    if refine == "none" or not ok_any.any():
        return
    # This view's sample for each point it supports: the nearest pixel, else the best neighbour.
    k = np.nonzero(ok_any)[0]
    sk = np.where(ok_n[k], kn[k], bk[k])
    sv, su = np.divmod(sk, w)
    serr = np.where(ok_n[k], err_n[k], best[k])
    if refine == "sample":
        g = gi[k]
        near = ok_n[k]
        better = (near & ~st.best_near[g]) | ((near == st.best_near[g]) & (serr < st.best_err[g]))
        if not better.any():
            return
        sk, su, sv, serr, g, near = sk[better], su[better], sv[better], serr[better], g[better], near[better]
        st.best_err[g], st.best_near[g] = serr, near
        st.best_key[g] = key_base + sk
        st.best_pt[g] = _sample(view, su, sv, R, C)
        st.best_rgb[g] = _colour(view, su, sv)
        return
    st.samples.append((gi[k], key_base + sk, _sample(view, su, sv, R, C), _colour(view, su, sv)))


def _sample(view: LocalView, u: np.ndarray, v: np.ndarray, R: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Local-frame points of the depth samples at pixel centres (u, v)."""
    rays = pixel_ray_grid(view.camera)[v, u]
    return (rays * view.depth[v, u].astype(np.float64)[:, None]) @ R + C


def _colour(view: LocalView, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    if view.image is None or view.image.shape[:2] != view.depth.shape:
        return np.full((len(u), 3), 128, np.uint8)
    return np.ascontiguousarray(view.image[v, u, :3], dtype=np.uint8)
