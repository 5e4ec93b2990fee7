"""Local Gaussian-process map of the lake bed (paper §II, DESIGN §4.3).

Everything here is pure maths: no clock, no files, no bus. Shared by the mapping service (the
authoritative map) and the planner (a replica used to score paths).

Frame: NED, a horizontal point is ``(north, east)`` in metres; depth is positive down, metres.

- :class:`GPParams` — hyper-parameters (paper §VI defaults).
- :class:`PriorLine` — prior mean from the distance to a line segment.
- :func:`se_kernel` — the (decaying) squared-exponential kernel.
- :class:`SampleSet` — the retained data set: ordered, append-only, spatially indexed, with the
  retention rule (a sounding joins only if it is ``>= retain_distance`` from every retained
  sample).
- :class:`LocalGP` — the local GP: a prediction at ``p`` is the *exact* GP on the retained
  samples within ``local_radius`` of ``p`` (``d <= local_radius``), noise ``sigma_n``.

Implementation notes (speed without approximation):

- Queries are grouped by the size ``n`` of their neighbourhood and factorized as a stack with
  one batched LAPACK call. Each query's matrix is *bordered* with the residual vector and the
  cross-covariance vector, ``[[K + s_n^2 I, r, k], [r^T, c_r, 0], [k^T, 0, c_k]]``; its
  Cholesky factor carries ``z = L^-1 r`` and ``v = L^-1 k`` in its last two rows, so no
  separate triangular solves are needed: ``mean = m + v.z`` and ``var = s_f^2 - v.v``.
- Kernel values between samples are computed once per batch and spatial chunk and gathered,
  because ``exp`` dominates otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["GPParams", "PriorLine", "se_kernel", "SampleSet", "LocalGP"]


@dataclass(frozen=True)
class GPParams:
    """GP hyper-parameters (metres).

    sigma_f: prior standard deviation of the depth (m); length_scale: kernel length (m);
    sigma_n: sounding noise standard deviation (m); retain_distance: minimum spacing of
    retained samples (m); local_radius: neighbourhood radius of a local prediction (m).
    """

    sigma_f: float = 5.0
    length_scale: float = 40.0
    sigma_n: float = 2.5
    retain_distance: float = 6.0
    local_radius: float = 40.0


@dataclass(frozen=True)
class PriorLine:
    """Prior mean depth from a line segment (DESIGN §4.3, paper §VI).

    ``m(p) = max(depth_max * (1 - (d/width)^2), 0)`` with ``d`` the Euclidean distance from
    ``p`` to the *segment* ``line = ((n0, e0), (n1, e1))`` (beyond an end, the distance to that
    end). depth_max and width in metres.
    """

    line: tuple[tuple[float, float], tuple[float, float]]
    depth_max: float = 25.0
    width: float = 300.0

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance (m) from each point (n, 2) to the segment; returns (n,)."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        a = np.asarray(self.line[0], dtype=float)
        b = np.asarray(self.line[1], dtype=float)
        ab = b - a
        ab2 = float(ab @ ab)
        if ab2 == 0.0:
            t = np.zeros(len(p))
        else:
            t = np.clip(((p - a) @ ab) / ab2, 0.0, 1.0)
        c = a + t[:, None] * ab
        return np.hypot(p[:, 0] - c[:, 0], p[:, 1] - c[:, 1])

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Prior mean depth (m, positive down) at points (n, 2); returns (n,)."""
        d = self.distance(points)
        return np.maximum(self.depth_max * (1.0 - (d / self.width) ** 2), 0.0)


def se_kernel(a: np.ndarray, b: np.ndarray, params: GPParams) -> np.ndarray:
    """Squared-exponential kernel ``sigma_f^2 exp(-|a-b|^2 / (2 l^2))``.

    a (n, 2), b (m, 2) in metres; returns (n, m). (The paper's equation drops the minus sign;
    the kernel decays.)
    """
    a = np.asarray(a, dtype=float).reshape(-1, 2)
    b = np.asarray(b, dtype=float).reshape(-1, 2)
    d2 = _sqdist(a, b)
    return params.sigma_f**2 * np.exp(d2 * (-0.5 / params.length_scale**2))


def _sqdist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distances (n, m) between a (n, 2) and b (m, 2), by coordinate differences
    (no |a|^2 + |b|^2 - 2ab cancellation)."""
    dn = a[:, None, 0] - b[None, :, 0]
    de = a[:, None, 1] - b[None, :, 1]
    return dn * dn + de * de


# --------------------------------------------------------------------------------------------
# Retained data set
# --------------------------------------------------------------------------------------------


class SampleSet:
    """The retained data set: ordered, append-only, with a spatial index.

    Retention uses a uniform grid hash with cell size ``retain_distance`` (a closer retained
    sample can only be in the 3 x 3 cells around a sounding). Neighbourhood queries use a
    ``cKDTree`` over the samples, rebuilt lazily; samples appended since the last build are
    searched by brute force until they are numerous enough to justify a rebuild.

    ``version`` increments on every change (use it as a cache key).
    """

    _TAIL_MIN = 256

    def __init__(self, retain_distance: float) -> None:
        self.retain_distance = float(retain_distance)
        self._r2 = self.retain_distance**2
        self._cell = self.retain_distance if self.retain_distance > 0 else 1.0
        self._inv_cell = 1.0 / self._cell
        self._cap = 1024
        self._pts = np.empty((self._cap, 2))
        self._dep = np.empty(self._cap)
        self._t = np.empty(self._cap)
        self._k = 0
        self._grid: dict[tuple[int, int], list[tuple[float, float]]] = {}
        self.version = 0
        self._tree: cKDTree | None = None
        self._tree_k = 0

    # ---- storage -------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._k

    def _view(self, a: np.ndarray) -> np.ndarray:
        v = a[: self._k]
        v.flags.writeable = False
        return v

    @property
    def points(self) -> np.ndarray:
        """Retained positions (k, 2), (north, east) m. A read-only view."""
        return self._view(self._pts)

    @property
    def depths(self) -> np.ndarray:
        """Retained depths (k,), m positive down. A read-only view."""
        return self._view(self._dep)

    @property
    def times(self) -> np.ndarray:
        """Vehicle times (k,), s. A read-only view."""
        return self._view(self._t)

    def _reserve(self, extra: int) -> None:
        need = self._k + extra
        if need <= self._cap:
            return
        cap = self._cap
        while cap < need:
            cap *= 2
        for name in ("_pts", "_dep", "_t"):
            old = getattr(self, name)
            new = np.empty((cap,) + old.shape[1:])
            new[: self._k] = old[: self._k]
            setattr(self, name, new)
        self._cap = cap

    def _append(self, points: np.ndarray, depths: np.ndarray, times: np.ndarray) -> None:
        n = len(points)
        if n == 0:
            return
        self._reserve(n)
        k = self._k
        self._pts[k : k + n] = points
        self._dep[k : k + n] = depths
        self._t[k : k + n] = times
        self._k = k + n
        self.version += 1

    # ---- retention -----------------------------------------------------------------------
    def add(self, points: np.ndarray, depths: np.ndarray, times: np.ndarray) -> np.ndarray:
        """Apply the retention rule to a batch of soundings, in order.

        points (n, 2) m, depths (n,) m, times (n,) s. A sounding is retained only if it is at
        least ``retain_distance`` from every retained sample, including those retained earlier
        in this batch. Non-finite points are never retained. Returns the indices (into the
        batch, ascending) of the retained soundings.
        """
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        dep = np.asarray(depths, dtype=float).reshape(-1)
        tim = np.broadcast_to(np.asarray(times, dtype=float), dep.shape)
        if len(pts) != len(dep):
            raise ValueError("points and depths differ in length")
        keep: list[int] = []
        grid = self._grid
        r2 = self._r2
        inv = self._inv_cell
        floor = math.floor
        isfinite = math.isfinite
        for i, (pn, pe) in enumerate(pts.tolist()):
            if not (isfinite(pn) and isfinite(pe)):
                continue
            ci = floor(pn * inv)
            cj = floor(pe * inv)
            ok = True
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    cell = grid.get((ci + di, cj + dj))
                    if cell is None:
                        continue
                    for qn, qe in cell:
                        dn = pn - qn
                        de = pe - qe
                        if dn * dn + de * de < r2:
                            ok = False
                            break
                    if not ok:
                        break
                if not ok:
                    break
            if ok:
                keep.append(i)
                grid.setdefault((ci, cj), []).append((pn, pe))
        idx = np.asarray(keep, dtype=np.intp)
        self._append(pts[idx], dep[idx], tim[idx])
        return idx

    def extend_retained(self, points: np.ndarray, depths: np.ndarray, times: np.ndarray) -> None:
        """Append already-retained samples without applying the rule (replica, journal).

        points (n, 2) m, depths (n,) m, times (n,) s. They enter the retention index, so later
        :meth:`add` calls respect them.
        """
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        dep = np.asarray(depths, dtype=float).reshape(-1)
        tim = np.broadcast_to(np.asarray(times, dtype=float), dep.shape)
        if len(pts) != len(dep):
            raise ValueError("points and depths differ in length")
        inv = self._inv_cell
        grid = self._grid
        for pn, pe in pts.tolist():
            key = (math.floor(pn * inv), math.floor(pe * inv))
            grid.setdefault(key, []).append((pn, pe))
        self._append(pts, dep, tim)

    def add_one(self, point: np.ndarray, depth: float, t: float) -> None:
        """Append one already-retained sample (see :meth:`extend_retained`)."""
        self.extend_retained(np.asarray(point, dtype=float).reshape(1, 2), [depth], [t])

    # ---- neighbourhoods ------------------------------------------------------------------
    def _index(self) -> tuple[cKDTree | None, int]:
        """The KD-tree over the first ``tree_k`` samples (rebuilt when the tail is large)."""
        k = self._k
        if self._tree is None or k - self._tree_k > max(self._TAIL_MIN, self._tree_k // 4):
            self._tree = cKDTree(self._pts[:k].copy()) if k else None
            self._tree_k = k
        return self._tree, self._tree_k

    def neighbour_pairs(
        self, queries: np.ndarray, radius: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """All (query, sample) pairs with ``|q - p| <= radius``.

        queries (q, 2) m. Returns ``(qi, si)`` int arrays, sorted by query then sample index.
        """
        q = np.asarray(queries, dtype=float).reshape(-1, 2)
        k = self._k
        if k == 0 or len(q) == 0:
            e = np.empty(0, dtype=np.intp)
            return e, e.copy()
        tree, tk = self._index()
        parts_q: list[np.ndarray] = []
        parts_s: list[np.ndarray] = []
        if tree is not None and tk:
            lists = tree.query_ball_point(q, radius, return_sorted=False)
            counts = np.fromiter(map(len, lists), dtype=np.intp, count=len(q))
            total = int(counts.sum())
            if total:
                flat = np.fromiter(_chain(lists), dtype=np.intp, count=total)
                parts_q.append(np.repeat(np.arange(len(q)), counts))
                parts_s.append(flat)
        if tk < k:
            tail = self._pts[tk:k]
            d2 = _sqdist(q, tail)
            qi, sj = np.nonzero(d2 <= radius * radius)
            parts_q.append(qi)
            parts_s.append(sj + tk)
        if not parts_q:
            e = np.empty(0, dtype=np.intp)
            return e, e.copy()
        qi = np.concatenate(parts_q)
        si = np.concatenate(parts_s)
        order = np.lexsort((si, qi))
        return qi[order], si[order]

    def neighbours(self, queries: np.ndarray, radius: float) -> list[np.ndarray]:
        """Indices (ascending) of the samples within ``radius`` (``<=``) of each query.

        queries (q, 2) m; returns a list of q int arrays.
        """
        q = np.asarray(queries, dtype=float).reshape(-1, 2)
        qi, si = self.neighbour_pairs(q, radius)
        bounds = np.searchsorted(qi, np.arange(len(q) + 1))
        return [si[bounds[i] : bounds[i + 1]] for i in range(len(q))]


def _chain(lists):  # type: ignore[no-untyped-def]
    for x in lists:
        yield from x


# --------------------------------------------------------------------------------------------
# Local GP
# --------------------------------------------------------------------------------------------


@dataclass
class _Neighbourhoods:
    """Neighbour structure of a batch of queries: query ``i`` uses samples
    ``si[start[i]:start[i+1]]`` (ascending), ``counts = diff(start)``."""

    counts: np.ndarray
    start: np.ndarray
    si: np.ndarray


class LocalGP:
    """Local GP over a :class:`SampleSet` (DESIGN §4.3, paper eq. (3)-(4)).

    A prediction at ``p`` is the exact GP posterior of the latent depth ``f(p)`` given the
    retained samples within ``local_radius`` of ``p`` (``<=``), each with noise ``sigma_n``;
    prior mean ``prior``, kernel :func:`se_kernel`. The object reads ``samples`` live: new
    samples are used by the next call.
    """

    # Spatial chunk (m) for sharing kernel values between nearby queries.
    _CHUNK = 100.0
    # Cap on the elements of one stacked matrix batch (memory bound, ~64 MB of float64).
    _MAX_BATCH_ELEMS = 8_000_000

    def __init__(self, params: GPParams, prior: PriorLine, samples: SampleSet) -> None:
        if not (params.sigma_f > 0 and params.length_scale > 0 and params.sigma_n > 0):
            raise ValueError("sigma_f, length_scale and sigma_n must be > 0")
        if not params.local_radius >= 0:
            raise ValueError("local_radius must be >= 0")
        self.params = params
        self.prior = prior
        self.samples = samples
        self._sf2 = params.sigma_f**2
        self._sn2 = params.sigma_n**2
        self._g = -0.5 / params.length_scale**2
        self._radius = float(params.local_radius)
        self._resid = np.empty(0)

    # ---- helpers -------------------------------------------------------------------------
    def kernel(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Kernel matrix (n, m) between a (n, 2) and b (m, 2)."""
        return se_kernel(a, b, self.params)

    def residuals(self) -> np.ndarray:
        """``depth - prior(point)`` of every retained sample (k,), computed incrementally."""
        k = len(self.samples)
        have = len(self._resid)
        if have > k:  # a different (shorter) sample set was swapped in
            have = 0
            self._resid = np.empty(0)
        if have < k:
            pts = self.samples.points[have:k]
            new = self.samples.depths[have:k] - self.prior(pts)
            self._resid = np.concatenate([self._resid[:have], new])
        return self._resid

    def _neighbourhoods(self, q: np.ndarray) -> _Neighbourhoods:
        qi, si = self.samples.neighbour_pairs(q, self._radius)
        counts = np.bincount(qi, minlength=len(q)).astype(np.intp)
        start = np.zeros(len(q) + 1, dtype=np.intp)
        np.cumsum(counts, out=start[1:])
        return _Neighbourhoods(counts, start, si)

    def _groups(self, nb: _Neighbourhoods, q: np.ndarray) -> list[np.ndarray]:
        """Queries with neighbours, grouped by neighbourhood size, each group split so that its
        stacked matrices stay under the memory cap. Returns a list of query-index arrays."""
        counts = nb.counts
        has = np.nonzero(counts)[0]
        if len(has) == 0:
            return []
        order = has[np.argsort(counts[has], kind="stable")]
        c = counts[order]
        cuts = np.nonzero(np.diff(c))[0] + 1
        out: list[np.ndarray] = []
        for g in np.split(order, cuts):
            n = int(counts[g[0]])
            per = max(1, self._MAX_BATCH_ELEMS // ((n + 4) * (n + 4)))
            for s in range(0, len(g), per):
                out.append(g[s : s + per])
        return out

    def _data_matrices(
        self, q: np.ndarray, nb: _Neighbourhoods, qs: np.ndarray, extra: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Stacked bordered matrices for the queries ``qs`` (all with the same count n).

        Returns ``(M, rows, X)``: M (B, n+extra, n+extra) with the noisy data covariance
        ``K_SS + s_n^2 I`` in the leading n x n block (the rest uninitialised), rows (B, n)
        sample indices, X (B, n, 2) their coordinates.
        """
        n = int(nb.counts[qs[0]])
        rows = nb.si[nb.start[qs][:, None] + np.arange(n)]
        X = self.samples.points[rows]
        M = np.empty((len(qs), n + extra, n + extra))
        A = M[:, :n, :n]
        dn = X[:, :, None, 0] - X[:, None, :, 0]
        de = X[:, :, None, 1] - X[:, None, :, 1]
        np.multiply(dn, dn, out=A)
        A += de * de
        A *= self._g
        np.exp(A, out=A)
        A *= self._sf2
        d = np.arange(n)
        A[:, d, d] += self._sn2
        return M, rows, X

    def _cross(self, X: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Kernel between stacked points X (B, n, 2) and one point per stack p (B, 2): (B, n)."""
        dn = X[:, :, 0] - p[:, None, 0]
        de = X[:, :, 1] - p[:, None, 1]
        return self._sf2 * np.exp((dn * dn + de * de) * self._g)

    # ---- prediction ----------------------------------------------------------------------
    def _posterior(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Data-only posterior mean (Q,) and latent variance (Q,) at q (Q, 2)."""
        Q = len(q)
        mean = self.prior(q) if Q else np.empty(0)
        var = np.full(Q, self._sf2)
        if Q == 0 or len(self.samples) == 0:
            return mean, var
        resid = self.residuals()
        nb = self._neighbourhoods(q)
        sf2, sn2 = self._sf2, self._sn2
        for qs in self._groups(nb, q):
            n = int(nb.counts[qs[0]])
            M, rows, X = self._data_matrices(q, nb, qs, 2)
            r = resid[rows]
            kq = self._cross(X, q[qs])
            # [S, r, q] bordering; diagonal terms bound the Schur complements away from 0.
            rr = np.einsum("bi,bi->b", r, r) / sn2
            M[:, n, :n] = r
            M[:, :n, n] = r
            M[:, n, n] = rr + 1.0
            M[:, n + 1, :n] = kq
            M[:, :n, n + 1] = kq
            M[:, n + 1, n] = 0.0
            M[:, n, n + 1] = 0.0
            M[:, n + 1, n + 1] = sf2 * (1.0 + rr) + 1.0
            L = np.linalg.cholesky(M)
            z = L[:, n, :n]
            v = L[:, n + 1, :n]
            mean[qs] += np.einsum("bi,bi->b", v, z)
            var[qs] = sf2 - np.einsum("bi,bi->b", v, v)
        return mean, var

    def predict(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean (q,) and std (q,) of the latent depth f at points (q, 2), m.

        Each query uses only the retained samples within ``local_radius`` of it; with none,
        mean = prior and std = sigma_f. The std excludes the sounding noise.
        """
        q = np.ascontiguousarray(np.asarray(points, dtype=float).reshape(-1, 2))
        mean, var = self._posterior(q)
        return mean, np.sqrt(np.maximum(var, 0.0))
