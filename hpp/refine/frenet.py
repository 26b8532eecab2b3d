"""Frenet frame of a densely interpolated reference route (paper Sec. III-F, "Reference routes").

Each route point r_i gets a unit tangent t_i and normal n_i (n = t rotated +90 deg, i.e. to the
left). Between points i and i+1 the frame is a *bilinear patch*: with w in [0, 1] along the
segment,

    y(s, d) = r_i + w * (r_{i+1} - r_i) + d * ((1 - w) n_i + w n_{i+1}),   s = s_i + w * L_i,

so the Cartesian -> Frenet map is continuous across points (no gaps on the outside of a bend,
unlike per-segment normals) and both directions are exact inverses of each other: the inverse
solves a quadratic in w in closed form. Before the first and after the last valid segment the
end patches are extrapolated.

The patch of a point is found from its nearest route point and the side of that point's normal
line (:meth:`FrenetFrame.locate`), so only one patch is inverted per point. Everything is
vectorised over batch and points, has no host synchronisation, and is differentiable by
autograd; :meth:`FrenetFrame.derivatives` gives the analytic derivatives the Gauss-Newton
solver uses. The refinement calls :meth:`~FrenetFrame.locate` once per evaluation with
precomputed per-segment tables (:meth:`FrenetFrame._build_tables`); :meth:`~FrenetFrame.project`
is the same computation returned as a :class:`FrenetProjection`.

Shapes: ``B`` batch, ``R`` route points, ``S = R - 1`` segments, ``P`` query points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

_EPS = 1e-9
#: Segments shorter than this (metres) are ignored (duplicate points).
MIN_SEGMENT_LENGTH = 1e-3


def _cross(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """z-component of the 2-D cross product of ``(..., 2)`` vectors."""
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _rot90(u: torch.Tensor) -> torch.Tensor:
    """``(..., 2)`` vectors rotated by +90 degrees (the left normal of a tangent)."""
    return torch.stack((-u[..., 1], u[..., 0]), dim=-1)


def _gather(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``values (B, S, *F)`` picked at ``index (B, P)`` -> ``(B, P, *F)``."""
    extra = values.shape[2:]
    idx = index.reshape(index.shape + (1,) * len(extra)).expand(index.shape + extra)
    return torch.gather(values, 1, idx)


@dataclass
class FrenetLocation:
    """Result of :meth:`FrenetFrame.locate` for ``P`` query points.

    Attributes:
        seg: ``(B, P)`` int64 segment index.
        blended: ``(B, P)`` bool, the point lies on the segment's bilinear patch (else: the
            segment's linear fallback frame is used).
        w: ``(B, P)`` coordinate along the segment (0 at its start, 1 at its end).
        d: ``(B, P)`` signed lateral offset (not masked by ``has_route``).
        table: ``(B, 39, P)`` the segment's constants (rows ``FrenetFrame._R0`` ...).
    """

    seg: torch.Tensor
    blended: torch.Tensor
    w: torch.Tensor
    d: torch.Tensor
    table: torch.Tensor


@dataclass
class FrenetProjection:
    """Frenet coordinates of ``P`` query points and their derivatives w.r.t. the point's xy.

    Attributes:
        s: ``(B, P)`` arc length along the route.
        d: ``(B, P)`` signed lateral offset, positive to the left of the route.
        heading: ``(B, P)`` heading of the route tangent at s (radians).
        speed_limit: ``(B, P)`` speed limit of the segment (m/s, 0 = unknown).
        segment: ``(B, P)`` int64 index of the segment the point projects onto.
        ds_dxy, dd_dxy, dheading_dxy: ``(B, P, 2)`` derivatives (piecewise, the segment fixed).
    """

    s: torch.Tensor
    d: torch.Tensor
    heading: torch.Tensor
    speed_limit: torch.Tensor
    segment: torch.Tensor
    ds_dxy: torch.Tensor
    dd_dxy: torch.Tensor
    dheading_dxy: torch.Tensor


@dataclass(frozen=True)
class FrenetKernelTables:
    """:class:`FrenetFrame` for the compiled backend: ``point_affine (B, 2, 2R)``,
    ``point_const (B, 1, 2R)``, ``table (B, 39, S)``, ``first`` / ``last (B,)`` int64 valid
    segment range, ``seg_valid (B, S)`` bool, ``gapless`` (valid segments form one block)."""

    point_affine: np.ndarray
    point_const: np.ndarray
    table: np.ndarray
    first: np.ndarray
    last: np.ndarray
    seg_valid: np.ndarray
    gapless: bool


class FrenetFrame:
    """Frenet frame built from a padded batch of routes.

    Args:
        route: ``(B, R, 5)`` [x, y, heading, curvature, s] in the ego frame. Only xy and the
            first valid point's s are used: tangents come from the geometry (the mean direction
            of the adjacent segments), so a wrong heading column cannot twist the frame.
        route_valid: ``(B, R)`` bool.
        speed_limit: optional ``(B, R)`` m/s per point (0 = unknown).

    A sample needs at least one valid segment (two consecutive valid points at least
    ``MIN_SEGMENT_LENGTH`` apart); :attr:`has_route` ``(B,)`` says which samples have one. For
    the others every projection returns zeros.
    """

    def __init__(self, route: torch.Tensor, route_valid: torch.Tensor, speed_limit: torch.Tensor | None = None):
        if route.dim() != 3 or route.shape[-1] < 2:
            raise ValueError(f"route must be (B, R, >=2), got {tuple(route.shape)}")
        if route_valid.shape != route.shape[:2]:
            raise ValueError(f"route_valid {tuple(route_valid.shape)} does not match route {tuple(route.shape)}")
        B, R = route.shape[:2]
        dtype, device = route.dtype, route.device
        if R < 2:
            # Zero-length route: keep one dummy segment so shapes stay valid, mark it invalid.
            route = torch.zeros(B, 2, route.shape[-1], dtype=dtype, device=device)
            route_valid = torch.zeros(B, 2, dtype=torch.bool, device=device)
            speed_limit = None
            R = 2
        finite_point = torch.isfinite(route[..., :2]).all(-1)
        point_valid = route_valid.bool() & finite_point
        xy = torch.where(point_valid[..., None], route[..., :2], torch.zeros_like(route[..., :2]))
        seg_vec = xy[:, 1:] - xy[:, :-1]  # (B, S, 2)
        seg_len_raw = seg_vec.norm(dim=-1)
        seg_valid = point_valid[:, 1:] & point_valid[:, :-1] & (seg_len_raw > MIN_SEGMENT_LENGTH)
        seg_len = torch.where(seg_valid, seg_len_raw, torch.ones_like(seg_len_raw))
        seg_dir = torch.where(seg_valid[..., None], seg_vec / seg_len[..., None], torch.zeros_like(seg_vec))
        # Point tangents: mean direction of the valid segments before and after each point.
        zeros = torch.zeros_like(seg_dir[:, :1])
        tangent_sum = torch.cat((seg_dir, zeros), 1) + torch.cat((zeros, seg_dir), 1)  # (B,R,2)
        tangent_norm = tangent_sum.norm(dim=-1, keepdim=True)
        fallback_dir = torch.zeros_like(tangent_sum)
        fallback_dir[..., 0] = 1.0
        tangent = torch.where(tangent_norm > 1e-6, tangent_sum / tangent_norm.clamp_min(1e-6), fallback_dir)
        self.has_route = seg_valid.any(dim=1)  # (B,)
        seg_index = torch.arange(R - 1, device=device)
        big = R + 1
        self.first_segment = torch.where(seg_valid, seg_index, big).min(dim=1).values.clamp_max(R - 2)
        self.last_segment = torch.where(seg_valid, seg_index, -1).max(dim=1).values.clamp_min(0)
        # Arc length: geometric, offset by the route's own s at the first valid segment's start
        # so that s agrees with route_stop_s.
        cum = torch.cumsum(torch.where(seg_valid, seg_len, torch.zeros_like(seg_len)), dim=1)
        seg_start_s = torch.cat((torch.zeros_like(cum[:, :1]), cum[:, :-1]), 1)  # (B, S)
        if route.shape[-1] >= 5:
            s_col = torch.where(point_valid, route[..., 4], torch.zeros_like(route[..., 4]))
            offset = torch.gather(s_col, 1, self.first_segment[:, None])
            offset = offset - torch.gather(seg_start_s, 1, self.first_segment[:, None])
            seg_start_s = seg_start_s + torch.where(torch.isfinite(offset), offset, torch.zeros_like(offset))
        self.points = xy  # (B, R, 2)
        self.tangent = tangent  # (B, R, 2)
        self.normal = _rot90(tangent)  # (B, R, 2)
        self.seg_dir = seg_dir  # (B, S, 2)
        self.seg_len = seg_len  # (B, S)
        self.seg_valid = seg_valid  # (B, S)
        self.seg_start_s = seg_start_s  # (B, S)
        if speed_limit is None or speed_limit.shape != route_valid.shape:
            self.speed_limit = torch.zeros(B, R - 1, dtype=dtype, device=device)
        else:
            sl = torch.where(point_valid & torch.isfinite(speed_limit), speed_limit, torch.zeros_like(speed_limit))
            self.speed_limit = sl[:, :-1].clamp_min(0.0)

        self._build_tables()

    # ------------------------------------------------------------------ precomputed tables
    #: Rows of the per-segment table (see :meth:`_build_tables`); 2-vectors take two rows.
    _R0, _V, _LTN, _M2A, _TN, _TDN, _W_LO, _W_HI = 0, 2, 10, 11, 12, 13, 14, 15
    _LT, _RLT, _DN, _RDN, _RN0, _RRT, _N0, _T0, _DT, _RDT = range(16, 36, 2)
    _L, _S0, _LIMIT = 36, 37, 38

    def _build_tables(self) -> None:
        """Everything :meth:`locate` needs that does not depend on the query point.

        * ``_point_affine (B, 2, 2R)`` and ``_point_const (B, 1, 2R)``: two quantities per route
          point that are affine in the query point p, evaluated for all points by one
          ``baddbmm``: ``|r_i|^2 - 2 p . r_i`` (= |p - r_i|^2 - |p|^2, for the nearest point;
          ``+inf`` for points on no valid segment) and ``(p - r_i) x n_i`` (the side of the
          normal line through r_i that p is on).
        * ``_table (B, 39, S)``: per-segment constants of the patch inversion and of the
          outputs (rows ``_R0`` ...; 2-vectors as two rows, ``rot(v)`` = v turned +90 deg),
          gathered once per query point.
        """
        r, nrm = self.points, self.normal
        rx, ry = r.unbind(-1)
        nx, ny = nrm.unbind(-1)
        # A point is a candidate if it belongs to a valid segment.
        no = torch.zeros_like(self.seg_valid[:, :1])
        on_route = torch.cat((self.seg_valid, no), 1) | torch.cat((no, self.seg_valid), 1)
        self._point_affine = torch.cat((torch.stack((-2 * rx, -2 * ry), 1), torch.stack((ny, -nx), 1)), 2)  # (B, 2, 2R)
        self._point_const = torch.cat(
            (torch.where(on_route, rx * rx + ry * ry, torch.full_like(rx, float("inf"))), ry * nx - rx * ny), 1
        )[:, None]  # (B, 1, 2R)
        r0, n0 = self.points[:, :-1], self.normal[:, :-1]
        dn = self.normal[:, 1:] - n0
        t, L = self.seg_dir, self.seg_len
        tn = _cross(t, n0)
        tdn = _cross(t, dn)
        S = L.shape[1]
        seg_index = torch.arange(S, device=L.device)
        tol = 1e-6
        inf_s = torch.full_like(L, float("inf"))
        # Admissible patch coordinate: w in [0, 1] (with a small tolerance); the end patches
        # extrapolate (no bound on that side); invalid segments never qualify (lower = +inf).
        w_lo = torch.where(seg_index == self.first_segment[:, None], -inf_s, torch.full_like(L, -tol))
        w_lo = torch.where(self.seg_valid, w_lo, inf_s)
        w_hi = torch.where(seg_index == self.last_segment[:, None], inf_s, torch.full_like(L, 1 + tol))
        tan0 = self.tangent[:, :-1]
        dtan = self.tangent[:, 1:] - tan0
        # q . V_m for the four maps m of the inversion, V (2, 4): b0 = q x dn, c2 = 2 q x n0,
        # h = t x q, u = q . t / L  (u x v = u . (v_y, -v_x), t x q = q . rot(t)).
        # V is (B, S, 2, 4), flattened to 8 rows in (component, map) order. tn = 1 on invalid
        # segments keeps d = h / (tn + w tdn) finite there (never used; no 0/0 for autograd).
        V = torch.stack((_rot90(dn) * -1, _rot90(n0) * -2, _rot90(t), t / L[..., None]), -1)
        rows = [r0, V.flatten(-2)] + [
            v[..., None]
            for v in (L * tn, 2 * L * tdn, torch.where(self.seg_valid, tn, torch.ones_like(tn)), tdn, w_lo, w_hi)
        ]
        Lt = L[..., None] * t
        rows += [Lt, _rot90(Lt), dn, _rot90(dn), _rot90(n0), -t, n0, tan0, dtan, _rot90(dtan)]
        rows += [v[..., None] for v in (L, self.seg_start_s, self.speed_limit * self.has_route[:, None])]
        self._table = torch.cat(rows, -1).transpose(1, 2).contiguous()  # (B, 39, S)
        self._first = self.first_segment[:, None]
        self._last = self.last_segment[:, None]
        # Valid segments form one block per sample (the usual padded route): then clamping to
        # [first, last] always lands on a valid segment (decided once, one host sync).
        inside = (seg_index >= self._first) & (seg_index <= self._last)
        self._gapless = bool((self.seg_valid | ~inside | ~self.has_route[:, None]).all())
        like = self.seg_len
        self._zero = torch.zeros((), dtype=like.dtype, device=like.device)
        self._one = torch.ones((), dtype=like.dtype, device=like.device)
        self._tiny = torch.full((), 1e-6, dtype=like.dtype, device=like.device)
        self._det_min = torch.full((), 1e-9, dtype=like.dtype, device=like.device)
        self._one_long = torch.ones((), dtype=torch.long, device=like.device)

    def kernel_tables(self) -> "FrenetKernelTables":
        """The frame's precomputed tables as float64 numpy arrays (the compiled backend's
        interface, :mod:`hpp.refine.compiled`; row layout of ``table``: the ``_R0 .. _LIMIT``
        class constants)."""

        def arr(t: torch.Tensor, dtype=np.float64) -> np.ndarray:
            return np.ascontiguousarray(t.detach().cpu().numpy(), dtype=dtype)

        return FrenetKernelTables(
            arr(self._point_affine),
            arr(self._point_const),
            arr(self._table),
            arr(self.first_segment, np.int64),
            arr(self.last_segment, np.int64),
            arr(self.seg_valid, np.bool_),
            bool(self._gapless),
        )

    # ------------------------------------------------------------------ Cartesian -> Frenet
    # (hot path of the motion problem: constants are 0-dim tensors, not Python numbers, since a
    # Python scalar operand costs an extra tensor construction per op)
    def locate(self, xy: torch.Tensor) -> "FrenetLocation":
        """Patch search for the points ``xy (B, 2, P)`` (x row, y row): the segment each point
        projects onto and its patch coordinates (the first half of :meth:`project`).

        The patches are bounded by the normal lines through the route points, so a point near
        the route lies on one of the two patches next to its nearest route point r_k: the
        segment ahead of r_k if the point is ahead of r_k's normal line, else the one behind
        (an invalid one is replaced by the other; the ends extrapolate). This is the patch that
        contains the point wherever the patches do not overlap (everywhere closer to the
        route than its radius of curvature, unless the route comes back near itself). On that
        segment the quadratic of the bilinear patch gives (w, d); if it has no admissible root
        (far from the route, beyond the centre of a bend) the linear (un-blended) frame of that
        segment is used. One ``(B, P, 2R)`` product, everything else is ``(B, P)``, and no
        host synchronisation.
        """
        B, _, P = xy.shape
        R = self.points.shape[1]
        Q = torch.baddbmm(self._point_const, xy.transpose(1, 2), self._point_affine)  # (B,P,2R)
        nearest = Q[..., :R].argmin(-1, keepdim=True)  # (B,P,1)
        ahead = torch.gather(Q[..., R:], 2, nearest)[..., 0] >= self._zero
        k = nearest[..., 0]
        behind = k - self._one_long
        seg = torch.where(ahead, k, behind).clamp_(self._first, self._last)
        if not self._gapless:
            other = torch.where(ahead, behind, k).clamp_(self._first, self._last)
            seg = torch.where(torch.gather(self.seg_valid, 1, seg), seg, other)
        table = torch.gather(self._table, 2, seg[:, None, :].expand(-1, self._table.shape[1], -1))
        q = xy - table[:, self._R0 : self._R0 + 2]
        b0, c2, h, u = (q[:, :, None] * table[:, self._V : self._V + 8].view(B, 2, 4, P)).sum(1).unbind(1)
        Ltn, m2a, tn, tdn, w_lo, w_hi = table[:, self._LTN : self._W_HI + 1].unbind(1)
        # (q - w L t) x (n0 + w dn) = 0  ->  a w^2 + b w + c = 0, stable root near c / (L t x n0).
        b = b0 - Ltn
        disc = torch.addcmul(b * b, m2a, c2)  # b^2 - 4ac
        den = disc.clamp_min(0.0).sqrt() - b
        ok = (disc >= self._zero) & (den > self._tiny)
        w = c2 / torch.where(ok, den, self._one)
        # p = r0 + w L t + d N(w)  ->  t x q = d (t x N(w)).
        d = h / torch.addcmul(tn, w, tdn)
        blended = ok & (w >= w_lo) & (w <= w_hi)
        return FrenetLocation(
            seg=seg, blended=blended, w=torch.where(blended, w, u), d=torch.where(blended, d, h), table=table
        )

    def derivatives(self, loc: "FrenetLocation") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Derivatives of (s, d, heading) w.r.t. the point's (x, y) at a :meth:`locate` result,
        the segment held fixed: ``(ds_dxy, dd_dxy, dheading_dxy)``, each ``(B, 2, P)`` (not
        masked by :attr:`has_route`).

        ``dp = m1 dw + m2 dd`` with ``m1 = L t + d dn``, ``m2 = N(w)`` on a bilinear patch and
        ``m1 = L t``, ``m2 = n`` in the linear fallback frame, so ``dw/dp = -rot(m2) / det``,
        ``dd/dp = rot(m1) / det`` with ``det = m1 x m2 = -m1 . rot(m2)``.
        """
        tab = loc.table
        blended = loc.blended[:, None]
        d_blend = torch.where(blended, loc.d[:, None], self._zero)
        rot_m1 = torch.addcmul(tab[:, self._RLT : self._RLT + 2], tab[:, self._RDN : self._RDN + 2], d_blend)
        m1 = torch.addcmul(tab[:, self._LT : self._LT + 2], tab[:, self._DN : self._DN + 2], d_blend)
        rot_m2 = torch.where(
            blended,
            torch.addcmul(tab[:, self._RN0 : self._RN0 + 2], tab[:, self._RDN : self._RDN + 2], loc.w[:, None]),
            tab[:, self._RRT : self._RRT + 2],
        )
        det = (m1 * rot_m2).sum(1, keepdim=True)  # -det
        det = torch.where(det.abs() <= self._det_min, -self._det_min, det)
        inv = det.reciprocal()  # -1/det
        dw = rot_m2 * inv
        dd = rot_m1 * -inv
        # heading = atan2(T) with T = tan0 + w dtan: dheading/dw = (T x dtan) / |T|^2.
        T = self.tangent_at(loc)
        dh_dw = (T * tab[:, self._RDT : self._RDT + 2]).sum(1, keepdim=True).neg_() / (T * T).sum(
            1, keepdim=True
        ).clamp_min(_EPS)
        return dw * tab[:, self._L : self._L + 1], dd, dw * dh_dw

    def arc_length(self, loc: "FrenetLocation") -> torch.Tensor:
        """``(B, P)`` arc length s at a :meth:`locate` result (not masked by has_route)."""
        return torch.addcmul(loc.table[:, self._S0], loc.w, loc.table[:, self._L])

    def speed_limit_at(self, loc: "FrenetLocation") -> torch.Tensor:
        """``(B, P)`` speed limit of the segment (0 = unknown or no route)."""
        return loc.table[:, self._LIMIT]

    def tangent_at(self, loc: "FrenetLocation") -> torch.Tensor:
        """Blended (unnormalised) route tangent ``T = tan_i + w (tan_{i+1} - tan_i)``,
        ``(B, 2, P)``: the reference heading is ``atan2(T_y, T_x)``."""
        return torch.addcmul(
            loc.table[:, self._T0 : self._T0 + 2], loc.table[:, self._DT : self._DT + 2], loc.w[:, None]
        )

    def project(self, xy: torch.Tensor) -> FrenetProjection:
        """Frenet coordinates of ``xy (B, P, 2)`` (see :class:`FrenetProjection`)."""
        loc = self.locate(xy.transpose(1, 2))
        T = self.tangent_at(loc)
        ds, dd, dh = self.derivatives(loc)
        # Samples without a route: zeros everywhere.
        has = self.has_route[:, None]
        zero = torch.zeros_like(loc.w)

        def scalar(v: torch.Tensor) -> torch.Tensor:
            return torch.where(has, v, zero)

        def vector(v: torch.Tensor) -> torch.Tensor:
            return torch.where(has[..., None], v.transpose(1, 2), zero[..., None])

        return FrenetProjection(
            s=scalar(self.arc_length(loc)),
            d=scalar(loc.d),
            heading=scalar(torch.atan2(T[:, 1], T[:, 0])),
            speed_limit=scalar(self.speed_limit_at(loc)),
            segment=loc.seg,
            ds_dxy=vector(ds),
            dd_dxy=vector(dd),
            dheading_dxy=vector(dh),
        )

    def to_frenet(self, xy: torch.Tensor) -> torch.Tensor:
        """``xy (B, P, 2)`` -> ``(B, P, 2)`` [s, d]."""
        proj = self.project(xy)
        return torch.stack((proj.s, proj.d), -1)

    # ------------------------------------------------------------------ Frenet -> Cartesian
    def to_cartesian(self, sd: torch.Tensor) -> torch.Tensor:
        """``sd (B, P, 2)`` [s, d] -> ``(B, P, 2)`` xy (extrapolating past the route's ends)."""
        s, d = sd[..., 0], sd[..., 1]
        S = self.seg_len.shape[1]
        seg_index = torch.arange(S, device=sd.device)
        started = (s[..., None] >= self.seg_start_s[:, None]) & self.seg_valid[:, None]  # (B,P,S)
        seg = torch.where(started, seg_index, -1).max(dim=-1).values
        seg = torch.where(seg < 0, self.first_segment[:, None].expand_as(seg), seg)
        r0 = _gather(self.points[:, :-1], seg)
        n0 = _gather(self.normal[:, :-1], seg)
        dn = _gather(self.normal[:, 1:], seg) - n0
        t = _gather(self.seg_dir, seg)
        L = _gather(self.seg_len, seg)
        w = (s - _gather(self.seg_start_s, seg)) / L
        xy = r0 + (w * L)[..., None] * t + d[..., None] * (n0 + w[..., None] * dn)
        return torch.where(self.has_route[:, None, None], xy, torch.zeros_like(xy))
