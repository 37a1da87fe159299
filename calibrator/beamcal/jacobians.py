"""The plane condition of the self-calibration and its analytic partial derivatives.

For point i (laser l, scan j, plane k) with observations R (raw range) and ε (encoder angle):

    f = n_k · (R(ω, φ, κ)_j · l(R, ε; s, D, δ, β, H, V) + t_j) + d_k

with l from Eq. (1) (model.eq1_points) and the pose convention of geometry.py. The partials are

    B = ∂f/∂(R, ε)                         (N, 2)
    A = ∂f/∂(s, D, δ, β, H, V | ω, φ, κ, x, y, z | n1, n2, n3, d)   (N, 6 | 6 | 4)

all vectorised over points. Everything per (scan, plane) pair that does not depend on the point
(R_jᵀ n_k, the rotated rotation-derivatives, n_k·t_j + d_k) is tabulated once so that a point
costs a handful of gathers and multiply-adds.
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

LASER_COLUMNS = ("dist_scale", "dist_offset_m", "vert_correction_rad", "rot_correction_rad",
                 "horiz_offset_m", "vert_offset_m")
POSE_COLUMNS = ("omega_rad", "phi_rad", "kappa_rad", "x_m", "y_m", "z_m")
PLANE_COLUMNS = ("n1", "n2", "n3", "d_m")


def rotations(poses: np.ndarray):
    """R = Rz(κ)·Ry(φ)·Rx(ω) per scan and its derivatives: (S,3,3) and (S,3,3,3) [∂ω, ∂φ, ∂κ]."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    n = len(poses)
    co, so = np.cos(poses[:, 0]), np.sin(poses[:, 0])
    cp, sp = np.cos(poses[:, 1]), np.sin(poses[:, 1])
    ck, sk = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    z, o = np.zeros(n), np.ones(n)
    rx = np.stack([o, z, z, z, co, -so, z, so, co], -1).reshape(n, 3, 3)
    ry = np.stack([cp, z, sp, z, o, z, -sp, z, cp], -1).reshape(n, 3, 3)
    rz = np.stack([ck, -sk, z, sk, ck, z, z, z, o], -1).reshape(n, 3, 3)
    drx = np.stack([z, z, z, z, -so, -co, z, co, -so], -1).reshape(n, 3, 3)
    dry = np.stack([-sp, z, cp, z, z, z, -cp, z, -sp], -1).reshape(n, 3, 3)
    drz = np.stack([-sk, -ck, z, ck, -sk, z, z, z, z], -1).reshape(n, 3, 3)
    rot = rz @ ry @ rx
    d_rot = np.stack([rz @ ry @ drx, rz @ dry @ rx, drz @ ry @ rx], axis=1)
    return rot, d_rot


@dataclasses.dataclass
class PairTables:
    """Per (scan, plane) pair quantities, flattened with index pair = scan·P + plane."""
    m: np.ndarray        # (S·P, 3)  R_jᵀ n_k: the plane normal in the scanner frame
    dm: np.ndarray       # (S·P, 3, 3)  (∂R_j/∂ω,φ,κ)ᵀ n_k
    c0: np.ndarray       # (S·P,)  n_k·t_j + d_k
    te: Optional[np.ndarray] = None   # (S·P, 2, 3) R_jᵀ e_a for plane tangent vectors e_1, e_2
    te0: Optional[np.ndarray] = None  # (S·P, 2)   e_a·t_j
    rot: Optional[np.ndarray] = None  # (S·P, 3, 3) R_j, for site points
    t: Optional[np.ndarray] = None    # (S·P, 3)   t_j


def pair_tables(poses: np.ndarray, planes: np.ndarray, tangent: Optional[np.ndarray] = None,
                site_points: bool = False) -> PairTables:
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    planes = np.asarray(planes, dtype=np.float64).reshape(-1, 4)
    rot, d_rot = rotations(poses)
    n = planes[:, :3]
    m = np.einsum("sji,pj->spi", rot, n).reshape(-1, 3)
    dm = np.einsum("saji,pj->spai", d_rot, n).reshape(-1, 3, 3)
    c0 = (poses[:, None, 3:6] @ n.T[None]).reshape(len(poses), len(planes)) + planes[None, :, 3]
    out = PairTables(m=m, dm=dm, c0=c0.reshape(-1))
    if tangent is not None:
        out.te = np.einsum("sji,paj->spai", rot, tangent).reshape(-1, 2, 3)
        out.te0 = np.einsum("sj,paj->spa", poses[:, 3:6], tangent).reshape(-1, 2)
    if site_points:
        out.rot = np.repeat(rot, len(planes), axis=0)
        out.t = np.repeat(poses[:, 3:6], len(planes), axis=0)
    return out


@dataclasses.dataclass
class Linearisation:
    f: np.ndarray          # (N,) condition value (point-to-plane distance when |n| = 1)
    b: np.ndarray          # (N, 2) ∂f/∂R, ∂f/∂ε
    a_laser: np.ndarray    # (N, 6)
    a_pose: np.ndarray     # (N, 6)
    a_plane: np.ndarray    # (N, 4) ∂f/∂(n, d), or (N, 3) ∂f/∂(tangent a, b, d) if a tangent was given
    cos_incidence: np.ndarray  # (N,) |n·beam direction|


def linearise(laser_params: np.ndarray, poses: np.ndarray, planes: np.ndarray,
              laser, scan, plane, range_m, encoder_rad,
              tangent: Optional[np.ndarray] = None, tables: Optional[PairTables] = None) -> Linearisation:
    """f, B and A at the given parameters and observations.

    laser_params (L, 6) in model.PARAMETER_NAMES order, poses (S, 6), planes (P, 4) = (n, d).
    With ``tangent`` (P, 2, 3) the plane columns are ∂f/∂a, ∂f/∂b, ∂f/∂d for a normal update
    n + a·e_1 + b·e_2 (the unit-normal constraint eliminated in the tangent space).
    """
    laser = np.asarray(laser, dtype=np.intp)
    scan = np.asarray(scan, dtype=np.intp)
    plane = np.asarray(plane, dtype=np.intp)
    rng = np.asarray(range_m, dtype=np.float64)
    enc = np.asarray(encoder_rad, dtype=np.float64)
    n_planes = len(np.asarray(planes).reshape(-1, 4))
    if tables is None:
        tables = pair_tables(poses, planes, tangent, site_points=tangent is None)
    pair = scan * n_planes + plane

    m = tables.m[pair]
    l, f0, b, a_laser, cos_inc = point_partials(laser_params, laser, rng, enc, m)
    lx, ly, lz = l[:, 0], l[:, 1], l[:, 2]
    f = f0 + tables.c0[pair]
    n = len(rng)

    a_pose = np.empty((n, 6))
    dm = tables.dm[pair]
    for k in range(3):
        a_pose[:, k] = dm[:, k, 0] * lx + dm[:, k, 1] * ly + dm[:, k, 2] * lz
    # ∂f/∂t = n: R_j m = n, but gathering n by plane is cheaper
    normals = np.asarray(planes, dtype=np.float64).reshape(-1, 4)[plane, :3]
    a_pose[:, 3:6] = normals

    if tangent is None:
        rt, t = tables.rot[pair], tables.t[pair]
        a_plane = np.empty((n, 4))
        for k in range(3):
            a_plane[:, k] = rt[:, k, 0] * lx + rt[:, k, 1] * ly + rt[:, k, 2] * lz + t[:, k]
        a_plane[:, 3] = 1.0
    else:
        te, te0 = tables.te[pair], tables.te0[pair]
        a_plane = np.empty((n, 3))
        for k in range(2):
            a_plane[:, k] = te[:, k, 0] * lx + te[:, k, 1] * ly + te[:, k, 2] * lz + te0[:, k]
        a_plane[:, 2] = 1.0
    return Linearisation(f=f, b=b, a_laser=a_laser, a_pose=a_pose, a_plane=a_plane,
                         cos_incidence=cos_inc)


def point_partials(laser_params, laser, range_m, encoder_rad, m):
    """The point-dependent core: scanner-frame point l (N, 3), m·l (N,), B (N, 2), the laser
    columns m·∂l/∂(s, D, δ, β, H, V) (N, 6) and |m·u| (cos incidence) for normals m (N, 3) given
    in the scanner frame (m = R_jᵀ n_k)."""
    lp = np.asarray(laser_params, dtype=np.float64)
    # per-laser trigonometry, gathered (cheaper than per point)
    sd, cd = np.sin(lp[:, 2])[laser], np.cos(lp[:, 2])[laser]
    s, d_off, beta, h, v = (lp[laser, k] for k in (0, 1, 3, 4, 5))
    theta = encoder_rad - beta
    st, ct = np.sin(theta), np.cos(theta)
    r = s * range_m + d_off
    ux, uy, uz = cd * st, cd * ct, sd                       # beam direction
    n = len(range_m)
    l = np.empty((n, 3))
    l[:, 0] = r * ux - h * ct
    l[:, 1] = r * uy + h * st
    l[:, 2] = r * uz + v
    # ∂l/∂θ (= ∂l/∂ε = −∂l/∂β); its z component is zero
    tx = r * uy + h * st
    ty = -r * ux + h * ct
    mx, my, mz = m[:, 0], m[:, 1], m[:, 2]
    ml = mx * l[:, 0] + my * l[:, 1] + mz * l[:, 2]
    m_u = mx * ux + my * uy + mz * uz
    m_t = mx * tx + my * ty
    b = np.empty((n, 2))
    b[:, 0] = s * m_u
    b[:, 1] = m_t
    a = np.empty((n, 6))
    a[:, 0] = range_m * m_u
    a[:, 1] = m_u
    a[:, 2] = r * (-(mx * st + my * ct) * sd + mz * cd)
    a[:, 3] = -m_t
    a[:, 4] = -mx * ct + my * st
    a[:, 5] = mz
    return l, ml, b, a, np.abs(m_u)


def condition(laser_params, poses, planes, laser, scan, plane, range_m, encoder_rad) -> np.ndarray:
    """f alone (used by the finite-difference tests and for misclosures)."""
    return linearise(laser_params, poses, planes, laser, scan, plane, range_m, encoder_rad).f


def tangent_basis(normals: np.ndarray) -> np.ndarray:
    """(P, 2, 3) orthonormal vectors e_1, e_2 perpendicular to each unit normal."""
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    axis = np.zeros_like(normals)
    axis[np.arange(len(normals)), np.argmin(np.abs(normals), axis=1)] = 1.0
    e1 = np.cross(normals, axis)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(normals, e1)
    return np.stack([e1, e2], axis=1)
