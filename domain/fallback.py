"""The fallback statement (docs/guarantee.md §6): a lower bound, with a stated probability
under the GP model, on the realized reward of a fixed future path.

For a path p_1..p_m flown from p_0, step i (p_i-1 → p_i) takes a footprint of retained
soundings (`footprint`: a zig-zag along the segment at the retention spacing, minus those
closer than it to a retained sample or an earlier footprint point). Its realized reward is
``r_i = g(mu-_i; s-_i) - g(mu+_i; s+_i)``, ``g(mu; s) = max(beta s - |mu - level|, 0)`` (the
tent), s-/s+ the posterior sd at p_i given the data and the footprints of the steps before
i / up to i (deterministic: `_variances`, one `domain.gp.factor_rows` factorization a point),
and under the model ``mu-_i ~ N(mu(p_i), var(p_i) - s-_i^2)``, ``mu+_i ~ N(mu(p_i), var(p_i) -
s+_i^2)`` around today's posterior. `tent_moments` gives the tent's Gaussian mean and variance
in closed form, `reward_moments` the mean and variance of r_i (the two tents' covariance by
quadrature); the sum's sd is ``sqrt(sum var(r_i))`` if the steps' rewards are independent
(announced), at most ``sum sd(r_i)`` under any dependence (Minkowski: reported). The
announced bound is ``J + E[sum r_i] - z sd``, z the normal quantile of the confidence.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit
from scipy.special import ndtr, ndtri

from domain.gp import (
    FASTMATH,
    LocalGP,
    SampleSet,
    as_points,
    factor_rows,
    flat_model,
    gather_samples,
    unflat_model,
)
from domain.kernels import prior_mean


def footprint(points: np.ndarray, spacing: float, samples: SampleSet | None = None,
              lead: float = 0.0, on_track: bool = False
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fantasized retained soundings of a path: points (m + 1, 2), p_0 first; spacing the
    retention distance (m). Each segment gets ``n = max(1, ceil(2 len / spacing) - 1)``
    points at ``j len / n`` along it (j = 1..n), alternately (over the whole path)
    ``spacing / 2`` left and right of it (a 4-beam DVL's spread); `on_track` (a single
    beam): ``n = max(1, ceil(16 len / spacing) - 1)`` on it, dense as soundings are, so that
    about one a spacing is kept; those closer than `spacing` to a sample of
    `samples` or an earlier kept point are dropped (the retention rule). Returns the kept
    points (f, 2), before (m,) and after (m,): the points before step i are
    ``[:before[i]]``, and step i's reward counts ``[before[i]:after[i]]`` too: its own and
    those of the next step's first `lead` metres (the soundings the realized reward waits
    for: [planner] sample_delay_s at the vehicle's speed)."""
    p = as_points(points)
    a, d = p[:-1], np.diff(p, axis=0)
    ln = np.hypot(d[:, 0], d[:, 1])
    n = np.maximum(1, np.floor((16.0 if on_track else 2.0) * ln / spacing - 1e-9)).astype(
        np.int64)
    step = np.repeat(np.arange(len(d)), n)
    j = np.arange(len(step)) - np.repeat(np.cumsum(n) - n, n) + 1
    u = d[step] / np.maximum(ln[step], 1e-12)[:, None]
    side = np.where(np.arange(len(step)) % 2 == 0, 0.5, -0.5) * (0.0 if on_track else spacing)
    normal = np.stack([-u[:, 1], u[:, 0]], 1)
    pts = a[step] + u * (ln[step] * j / n[step])[:, None] + normal * side[:, None]
    ss = SampleSet(spacing)
    if samples is not None and len(samples):
        ss.extend_retained(samples.points, samples.depths, samples.times)
    keep = ss.add(pts, np.zeros(len(pts)), 0.0)
    ends = np.searchsorted(keep, np.cumsum(n))
    early = np.minimum(np.floor(lead * n / np.maximum(ln, 1e-12) + 1e-9), n).astype(np.int64)
    ahead = np.searchsorted(keep, np.cumsum(n) - n + early)    # each step's first metres
    after = np.concatenate([ahead[1:], ends[-1:]])
    before = np.concatenate([[0], ends[:-1]])[:len(ends)]
    return np.ascontiguousarray(pts[keep]), before.astype(np.int64), after.astype(np.int64)


@njit(cache=True, nogil=True, fastmath=FASTMATH)
def _variances(q: np.ndarray, fp: np.ndarray, before: np.ndarray, after: np.ndarray,
               out: np.ndarray, *model: object) -> None:
    """At each p_i of q (m, 2), into out (m, 4): the data-only posterior mean, the latent
    variance given the data, given the data and fp[:before[i]] (the footprints before step
    i), and given fp[:after[i]] too (each footprint point a noisy observation within the
    local radius; module doc). model: `domain.gp.flat_model`."""
    grid, kern, prior = unflat_model(model)
    cap, L = 0, np.empty((1, 1))
    R2 = kern.radius * kern.radius
    N = grid.points.shape[0]
    tot = N + fp.shape[0]
    idx, z = np.empty(max(N, 1), dtype=np.int64), np.empty(max(N, 1))
    X, v = np.empty((max(tot, 1), 2)), np.empty(max(tot, 1))
    for i in range(q.shape[0]):
        px, py = q[i, 0], q[i, 1]
        nd = gather_samples(px, py, grid, kern.radius, X, idx)
        mean = prior_mean(px, py, prior)
        n = mid = nd
        for f in range(after[i]):
            if f == before[i]:
                mid = n         # the rows of step i's own footprint start here
            dn = px - fp[f, 0]
            de = py - fp[f, 1]
            if dn * dn + de * de <= R2:
                X[n, 0] = fp[f, 0]
                X[n, 1] = fp[f, 1]
                n += 1
        if before[i] == after[i]:
            mid = n             # step i adds no footprint point
        if n > cap:
            cap = max(n, 2 * cap)
            L = np.empty((cap, cap))
        mean, s0 = factor_rows(L, X, v, z, idx, grid, 0, nd, px, py, kern, mean, 0.0, True)
        _, s1 = factor_rows(L, X, v, z, idx, grid, nd, mid, px, py, kern, mean, s0, False)
        _, s2 = factor_rows(L, X, v, z, idx, grid, mid, n, px, py, kern, mean, s1, False)
        out[i, 0] = mean
        out[i, 1] = max(kern.sf2 - s0, 0.0)
        out[i, 2] = max(kern.sf2 - s1, 0.0)
        out[i, 3] = max(kern.sf2 - s2, 0.0)


def _ramp(u: np.ndarray, s: np.ndarray) -> np.ndarray:
    """E[(X - a)+] with u = d - a for X ~ N(d, s^2), s > 0."""
    w = u / s
    return s * np.exp(-0.5 * w * w) / math.sqrt(2.0 * math.pi) + u * ndtr(w)


def _square(u: np.ndarray, s: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """E[(u + s Z)^2 1(lo < Z < hi)], Z standard normal, s > 0, lo < hi (either infinite)."""
    phi = lambda w: np.exp(-0.5 * w * w) / math.sqrt(2.0 * math.pi)  # noqa: E731
    p = ndtr(hi) - ndtr(lo)
    m1 = phi(lo) - phi(hi)
    m2 = p + np.where(np.isfinite(lo), lo * phi(lo), 0.0) \
        - np.where(np.isfinite(hi), hi * phi(hi), 0.0)
    return u * u * p + 2.0 * u * s * m1 + s * s * m2


def tent_moments(d: np.ndarray, s: np.ndarray, c: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance of the tent ``max(c - |X|, 0)`` for X ~ N(d, s^2) (arrays, broadcast;
    c >= 0, s >= 0). The tent is ``(X + c)+ - 2 X+ + (X - c)+``, so its mean is three ramps
    (``E[(X - a)+] = s phi((d - a)/s) + (d - a) Phi((d - a)/s)``); its square is ``(X + c)^2``
    on (-c, 0) and ``(X - c)^2`` on (0, c), so its second moment is two truncated second
    moments of a normal. s = 0: the tent at d, variance 0."""
    d, s, c = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (d, s, c)))
    det = s <= 1e-12 * np.maximum(1.0, c)
    ss = np.where(det, 1.0, s)
    with np.errstate(divide="ignore", invalid="ignore"):
        mean = _ramp(d + c, ss) - 2.0 * _ramp(d, ss) + _ramp(d - c, ss)
        a, b, m = (-c - d) / ss, -d / ss, (c - d) / ss
        second = _square(d + c, ss, a, b) + _square(d - c, ss, b, m)
    tent = np.maximum(c - np.abs(d), 0.0)
    mean = np.where(det, tent, np.maximum(mean, 0.0))
    var = np.where(det, 0.0, np.maximum(second - mean * mean, 0.0))
    return mean, var


#: Gauss-Legendre nodes and weights on [0, 1] for E[A E[B | mu-]] (each half of A's tent)
_GL_X, _GL_W = (0.5 * a + b for a, b in zip(np.polynomial.legendre.leggauss(24), (0.5, 0.0),
                                              strict=True))


def reward_moments(d: np.ndarray, sa: np.ndarray, ca: np.ndarray, sw: np.ndarray,
                   cb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance of ``r = max(ca - |X|, 0) - max(cb - |X + W|, 0)`` with
    X ~ N(d, sa^2) and W ~ N(0, sw^2) independent (X = mu- - level, X + W = mu+ - level):
    the tents' moments (`tent_moments`) and their covariance,
    ``E[A h(X)] - E[A] E[B]`` with ``h(x) = E[B | X = x]`` a tent mean, integrated over A's
    support by Gauss-Legendre on each half of the tent (smooth there). Arrays (m,)."""
    d, sa, ca, sw, cb = (np.asarray(x, dtype=float) for x in (d, sa, ca, sw, cb))
    ea, va = tent_moments(d, sa, ca)
    eb, vb = tent_moments(d, np.hypot(sa, sw), cb)
    u = ca[:, None] * _GL_X[None, :]               # |x| on (0, ca): x = +-u, A = ca - u
    w = ca[:, None] * _GL_W[None, :] * (ca[:, None] - u)
    cross = np.zeros_like(d)
    for x in (u, -u):
        h, _ = tent_moments(x, sw[:, None], cb[:, None])
        z = (x - d[:, None]) / np.where(sa > 0, sa, 1.0)[:, None]
        cross += (w * h * np.exp(-0.5 * z * z)).sum(1) / (np.where(sa > 0, sa, 1.0)
                                                           * math.sqrt(2.0 * math.pi))
    cov = np.where(sa > 0, cross - ea * eb, 0.0)   # sa = 0: A is a constant
    return ea - eb, np.maximum(va + vb - 2.0 * cov, 0.0)


class Statement(NamedTuple):
    """The fallback statement of a path (module doc): the expected realized reward of its m
    steps, its sd if the steps' rewards are independent (root of the sum of variances: what
    isobath announces, docs/guarantee.md §6) and its sd bound under any dependence (the sum
    of the steps' sds), m; and the per-step terms (m,): the expected rewards and their sds."""

    expected: float
    sd: float
    sd_any: float
    step_expected: np.ndarray
    step_sd: np.ndarray

    def bound(self, confidence: float) -> float:
        """E - z sd with z the normal quantile of `confidence`: the announced reward-to-go."""
        return self.expected - float(ndtri(confidence)) * self.sd


def statement(gp: LocalGP, level: float, beta: float, points: np.ndarray, lead: float = 0.0,
              on_track: bool = False) -> Statement:
    """The fallback statement of flying points (m + 1, 2) (p_0 = the start, first) on `gp`'s
    data (module doc); footprints at `gp.params.retain_distance`, `lead` (m) and `on_track`
    as in `footprint`."""
    p = as_points(points)
    q = np.ascontiguousarray(p[1:])
    out = np.empty((len(q), 4))
    if len(q):
        fp, before, after = footprint(p, float(gp.params.retain_distance), gp.samples, lead,
                                      on_track)
        _variances(q, fp, before, after, out, *flat_model(gp.grid(), gp.kern, gp.prior))
    mu, v0, v1, v2 = out.T
    er, var = reward_moments(mu - level, np.sqrt(np.maximum(v0 - v1, 0.0)), beta * np.sqrt(v1),
                             np.sqrt(np.maximum(v1 - v2, 0.0)), beta * np.sqrt(v2))
    sd = np.sqrt(var)
    return Statement(float(er.sum()), float(np.sqrt(var.sum())), float(sd.sum()), er, sd)
