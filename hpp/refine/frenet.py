"""Frenet frame of a densely interpolated reference route (paper Sec. III-F, "Reference routes").

Each route point r_i gets a unit tangent t_i and normal n_i (n = t rotated +90 deg, i.e. to the
left). Between points i and i+1 the frame is a *bilinear patch*: with w in [0, 1] along the
segment,

    y(s, d) = r_i + w * (r_{i+1} - r_i) + d * ((1 - w) n_i + w n_{i+1}),   s = s_i + w * L_i,

so the Cartesian -> Frenet map is continuous across points (no gaps on the outside of a bend,
unlike per-segment normals) and both directions are exact inverses of each other: the inverse
solves a quadratic in w in closed form. Before the first and after the last valid segment the
end patches are extrapolated. Everything is vectorised over batch, points and segments and is
differentiable by autograd; :meth:`FrenetFrame.project` also returns the analytic derivatives
that the Gauss-Newton solver uses.

Shapes: ``B`` batch, ``R`` route points, ``S = R - 1`` segments, ``P`` query points.
"""
from __future__ import annotations

from dataclasses import dataclass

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

    def __init__(self, route: torch.Tensor, route_valid: torch.Tensor,
                 speed_limit: torch.Tensor | None = None):
        if route.dim() != 3 or route.shape[-1] < 2:
            raise ValueError(f"route must be (B, R, >=2), got {tuple(route.shape)}")
        if route_valid.shape != route.shape[:2]:
            raise ValueError(f"route_valid {tuple(route_valid.shape)} does not match route "
                             f"{tuple(route.shape)}")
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
        seg_vec = xy[:, 1:] - xy[:, :-1]                                        # (B, S, 2)
        seg_len_raw = seg_vec.norm(dim=-1)
        seg_valid = point_valid[:, 1:] & point_valid[:, :-1] & (seg_len_raw > MIN_SEGMENT_LENGTH)
        seg_len = torch.where(seg_valid, seg_len_raw, torch.ones_like(seg_len_raw))
        seg_dir = torch.where(seg_valid[..., None], seg_vec / seg_len[..., None],
                              torch.zeros_like(seg_vec))
        # Point tangents: mean direction of the valid segments before and after each point.
        zeros = torch.zeros_like(seg_dir[:, :1])
        tangent_sum = torch.cat((seg_dir, zeros), 1) + torch.cat((zeros, seg_dir), 1)  # (B,R,2)
        tangent_norm = tangent_sum.norm(dim=-1, keepdim=True)
        fallback_dir = torch.zeros_like(tangent_sum)
        fallback_dir[..., 0] = 1.0
        tangent = torch.where(tangent_norm > 1e-6, tangent_sum / tangent_norm.clamp_min(1e-6),
                              fallback_dir)
        self.has_route = seg_valid.any(dim=1)                                   # (B,)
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
            seg_start_s = seg_start_s + torch.where(torch.isfinite(offset), offset,
                                                    torch.zeros_like(offset))
        self.points = xy                        # (B, R, 2)
        self.tangent = tangent                  # (B, R, 2)
        self.normal = _rot90(tangent)           # (B, R, 2)
        self.seg_dir = seg_dir                  # (B, S, 2)
        self.seg_len = seg_len                  # (B, S)
        self.seg_valid = seg_valid              # (B, S)
        self.seg_start_s = seg_start_s          # (B, S)
        if speed_limit is None or speed_limit.shape != route_valid.shape:
            self.speed_limit = torch.zeros(B, R - 1, dtype=dtype, device=device)
        else:
            sl = torch.where(point_valid & torch.isfinite(speed_limit), speed_limit,
                             torch.zeros_like(speed_limit))
            self.speed_limit = sl[:, :-1].clamp_min(0.0)

    # ------------------------------------------------------------------ Cartesian -> Frenet
    def project(self, xy: torch.Tensor) -> FrenetProjection:
        """Frenet coordinates of ``xy (B, P, 2)`` (see :class:`FrenetProjection`)."""
        B, P = xy.shape[:2]
        r0 = self.points[:, :-1]                 # (B, S, 2)
        n0 = self.normal[:, :-1]
        dn = self.normal[:, 1:] - n0
        t = self.seg_dir
        L = self.seg_len
        q = xy[:, :, None, :] - r0[:, None]      # (B, P, S, 2)
        tn = _cross(t, n0)[:, None]              # (B, 1, S)
        tdn = _cross(t, dn)[:, None]
        Lb = L[:, None]
        # (q - w L t) x (n0 + w dn) = 0  ->  a w^2 + b w + c = 0, stable root near c / (L t x n0).
        a = -Lb * tdn
        b = _cross(q, dn[:, None]) - Lb * tn
        c = _cross(q, n0[:, None])
        disc = b * b - 4.0 * a * c
        den = -b + torch.sqrt(disc.clamp_min(0.0))
        ok = (disc >= 0) & (den > 1e-6)
        w = 2.0 * c / torch.where(ok, den, torch.ones_like(den))
        N = n0[:, None] + w[..., None] * dn[:, None]          # (B, P, S, 2)
        e = q - (w * Lb)[..., None] * t[:, None]
        d = (e * N).sum(-1) / (N * N).sum(-1).clamp_min(_EPS)
        seg_index = torch.arange(L.shape[1], device=xy.device)
        tol = 1e-6
        lower_ok = (w >= -tol) | (seg_index == self.first_segment[:, None])[:, None]
        upper_ok = (w <= 1 + tol) | (seg_index == self.last_segment[:, None])[:, None]
        cand = ok & lower_ok & upper_ok & self.seg_valid[:, None]
        key = torch.where(cand, d.abs(), torch.full_like(d, float("inf")))
        best = key.argmin(dim=-1)                               # (B, P)
        any_cand = cand.any(dim=-1)
        # Fallback far from the route (no patch contains the point): nearest segment by the
        # clamped Euclidean projection, linear (un-blended) frame there.
        w_lin = (q * t[:, None]).sum(-1) / Lb
        foot = w_lin.clamp(0, 1)[..., None] * (Lb[..., None] * t[:, None])
        dist2 = ((q - foot) ** 2).sum(-1)
        dist2 = torch.where(self.seg_valid[:, None], dist2, torch.full_like(dist2, float("inf")))
        nearest = dist2.argmin(dim=-1)
        seg = torch.where(any_cand, best, nearest)

        def pick(v: torch.Tensor) -> torch.Tensor:  # (B, P, S[, F]) at seg -> (B, P[, F])
            i = seg.reshape(B, P, 1, *([1] * (v.dim() - 3)))
            i = i.expand(B, P, 1, *v.shape[3:])
            return torch.gather(v, 2, i).squeeze(2)

        t_s = _gather(t, seg)                    # (B, P, 2)
        L_s = _gather(L, seg)
        dn_s = _gather(dn, seg)
        q_s = pick(q)
        w_bl, d_bl, N_s = pick(w), pick(d), pick(N)
        w_ln = (q_s * t_s).sum(-1) / L_s
        d_ln = _cross(t_s, q_s)
        w_s = torch.where(any_cand, w_bl, w_ln)
        d_s = torch.where(any_cand, d_bl, d_ln)
        # Derivatives: dp = (L t + d dn) dw + N dd (bilinear), or dp = L t dw + n dd (linear).
        n_lin = _rot90(t_s)
        m1 = L_s[..., None] * t_s + torch.where(any_cand[..., None], d_s[..., None] * dn_s,
                                                torch.zeros_like(dn_s))
        m2 = torch.where(any_cand[..., None], N_s, n_lin)
        det = _cross(m1, m2)
        det = torch.where(det.abs() > 1e-9, det, torch.full_like(det, 1e-9))
        dw_dxy = torch.stack((m2[..., 1], -m2[..., 0]), -1) / det[..., None]
        dd_dxy = torch.stack((-m1[..., 1], m1[..., 0]), -1) / det[..., None]
        s = _gather(self.seg_start_s, seg) + w_s * L_s
        # Reference heading: direction of the blended point tangent.
        tan0 = _gather(self.tangent[:, :-1], seg)
        dtan = _gather(self.tangent[:, 1:], seg) - tan0
        T = tan0 + w_s[..., None] * dtan
        heading = torch.atan2(T[..., 1], T[..., 0])
        dheading_dw = _cross(T, dtan) / (T * T).sum(-1).clamp_min(_EPS)
        has = self.has_route[:, None]
        zero = torch.zeros_like(s)
        zero2 = torch.zeros_like(dw_dxy)
        return FrenetProjection(
            s=torch.where(has, s, zero),
            d=torch.where(has, d_s, zero),
            heading=torch.where(has, heading, zero),
            speed_limit=torch.where(has, _gather(self.speed_limit, seg), zero),
            segment=seg,
            ds_dxy=torch.where(has[..., None], L_s[..., None] * dw_dxy, zero2),
            dd_dxy=torch.where(has[..., None], dd_dxy, zero2),
            dheading_dxy=torch.where(has[..., None], dheading_dw[..., None] * dw_dxy, zero2),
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
