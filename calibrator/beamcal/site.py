"""Scene of the simulated calibration site: planar patches and a vectorised ray caster.

The site imitates Figure 3 of Glennie & Lichti (2010): a square courtyard enclosed by four
identical buildings placed pinwheel-fashion (each one rotated by 90° about the courtyard centre,
leaving a gap at one end of every side, closed further out by the next building's facade). Each
facade has a regular grid of recessed windows, two entrance recesses (back wall, side walls,
ceiling) and a steep mansard roof above it; a wood fence of boards with narrow gaps, turned 20°,
crosses two of the gaps; the ground slopes slightly and carries a raised lawn island (flat top,
four 20° banks) in the middle.

Site frame: x east, y north, z up, origin at the courtyard centre on the ground. Every *patch* is a
bounded piece of a plane (a rectangle or a polygon, optionally with rectangular holes or a regular
grid of holes). A patch carries the id of its calibration *plane* (index into ``Site.planes``,
n·r + d = 0 with |n| = 1) or -1 for surfaces that are not calibration features (window glass).
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

#: default reflectivity (0..1) of the materials, used for the simulated intensity
REFLECTIVITY = {"ground": 0.25, "plaster": 0.6, "glass": 0.08, "wood": 0.45, "concrete": 0.4}


@dataclasses.dataclass
class SiteConfig:
    """Dimensions of the site [m]. ``scale`` multiplies every horizontal dimension."""
    courtyard_m: float = 40.0           # side of the square courtyard (facade to facade)
    building_length_m: float = 30.0     # facade length along the courtyard (< courtyard_m)
    building_depth_m: float = 12.0
    building_height_m: float = 12.0
    floors: int = 3
    window_width_m: float = 1.4
    window_height_m: float = 1.6
    window_pitch_m: float = 3.0
    window_sill_m: float = 1.0          # sill height above each floor
    window_recess_m: float = 0.15       # glass behind the facade
    recess_positions: tuple = (0.53, 0.8)  # entrance recesses (loggias): centre / building_length
    recess_width_m: float = 4.0
    recess_depth_m: float = 1.5
    recess_height_m: float = 3.5
    fence_height_m: float = 1.8
    fence_setback_m: float = 4.0        # fence across the gap, this far behind the facade line
    fence_angle_deg: float = 20.0       # fence turned from the facade direction
    roof_pitch_deg: float = 60.0        # mansard roof above each facade
    roof_height_m: float = 2.5          # 0 = flat roof (no roof plane)
    fence_board_m: float = 0.14
    fence_gap_m: float = 0.02
    ground_slope: tuple = (0.004, -0.003)   # dz/dx, dz/dy of the ground plane
    island_top_half_m: float = 3.0      # raised lawn island at the centre (half side of its top)
    island_height_m: float = 0.8        # 0 = no island
    island_slope_deg: float = 20.0      # its grass banks
    scale: float = 1.0

    def scaled(self) -> "SiteConfig":
        """The horizontal dimensions multiplied by ``scale`` (scale 1 after)."""
        k = self.scale
        return dataclasses.replace(self, courtyard_m=self.courtyard_m * k,
                                   building_length_m=self.building_length_m * k,
                                   building_depth_m=self.building_depth_m * k,
                                   island_top_half_m=self.island_top_half_m * k, scale=1.0)


@dataclasses.dataclass
class Patch:
    """A bounded planar surface. Points p = origin + a·u + b·v; inside when (a, b) lies in the
    outline (rectangle [0, size_u]×[0, size_v], or ``polygon`` (K, 2) in (a, b)) and outside the
    holes. ``grid`` = (a0, pitch_a, width_a, count_a, b0, pitch_b, height_b, count_b) is a regular
    grid of rectangular cells; ``grid_mode`` "holes" cuts them out, "only" keeps only them."""
    name: str
    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    size_u: float
    size_v: float
    plane: int                      # calibration plane id, -1 = not a calibration feature
    material: str = "plaster"
    polygon: Optional[np.ndarray] = None
    holes: tuple = ()               # ((a0, a1, b0, b1), ...)
    grid: Optional[tuple] = None
    grid_mode: str = "holes"

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u, self.v)
        return n / np.linalg.norm(n)

    def contains(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Inside test for patch coordinates (a, b) (vectorised)."""
        if self.polygon is not None:
            inside = point_in_polygon(a, b, self.polygon)
        else:
            inside = (a >= 0.0) & (a <= self.size_u) & (b >= 0.0) & (b <= self.size_v)
        for a0, a1, b0, b1 in self.holes:
            inside &= ~((a > a0) & (a < a1) & (b > b0) & (b < b1))
        if self.grid is not None:
            in_cell = _in_grid(a, b, self.grid)
            inside &= in_cell if self.grid_mode == "only" else ~in_cell
        return inside


def _in_grid(a, b, grid) -> np.ndarray:
    a0, pa, wa, na, b0, pb, hb, nb = grid
    ia = np.floor((a - a0) / pa)
    ib = np.floor((b - b0) / pb)
    fa = a - a0 - ia * pa
    fb = b - b0 - ib * pb
    return (ia >= 0) & (ia < na) & (ib >= 0) & (ib < nb) & (fa < wa) & (fb < hb)


def point_in_polygon(a: np.ndarray, b: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd rule for points (a, b) against a polygon (K, 2) (vectorised over the points)."""
    inside = np.zeros(np.shape(a), dtype=bool)
    k = len(polygon)
    for i in range(k):
        (a1, b1), (a2, b2) = polygon[i], polygon[(i + 1) % k]
        if b1 == b2:
            continue
        crosses = (b1 > b) != (b2 > b)
        a_cross = a1 + (b - b1) * (a2 - a1) / (b2 - b1)
        inside ^= crosses & (a < a_cross)
    return inside


@dataclasses.dataclass
class Hits:
    """Nearest hit of each ray: distance along the (unit) ray (inf = none), plane id (-1 = none or
    not a calibration plane), patch index (-1 = none), incidence angle [rad] between the ray and
    the surface normal (NaN if none)."""
    distance_m: np.ndarray
    plane: np.ndarray
    patch: np.ndarray
    incidence_rad: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.patch >= 0


class Site:
    """A list of patches and the calibration planes they lie on."""

    def __init__(self, patches: list, planes: np.ndarray, plane_names: list, config=None):
        self.patches = patches
        self.planes = np.asarray(planes, dtype=np.float64).reshape(-1, 4)
        self.plane_names = list(plane_names)
        self.config = config
        for p in patches:
            if p.plane >= 0:
                n, d = self.planes[p.plane, :3], self.planes[p.plane, 3]
                assert abs(n @ p.normal) > 1 - 1e-12 and abs(n @ p.origin + d) < 1e-9, p.name

    @property
    def plane_count(self) -> int:
        return len(self.planes)

    def intersect(self, origins: np.ndarray, directions: np.ndarray, max_range_m: float = np.inf,
                  min_range_m: float = 1e-6, chunk: int = 262144) -> Hits:
        """Nearest hit along rays r(t) = origin + t·direction (directions of unit length), for
        min_range_m < t ≤ max_range_m."""
        origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        n = len(directions)
        origins = np.broadcast_to(origins, (n, 3))
        dist = np.full(n, np.inf)
        patch = np.full(n, -1, dtype=np.int32)
        cos_inc = np.full(n, np.nan)
        for start in range(0, n, chunk):
            sl = slice(start, min(n, start + chunk))
            self._intersect_chunk(origins[sl], directions[sl], max_range_m, min_range_m,
                                  dist[sl], patch[sl], cos_inc[sl])
        plane_of_patch = np.array([p.plane for p in self.patches] + [-1], dtype=np.int32)
        plane = plane_of_patch[patch]          # patch -1 picks the trailing -1
        return Hits(distance_m=dist, plane=plane, patch=patch,
                    incidence_rad=np.arccos(np.clip(cos_inc, 0.0, 1.0)))

    def _intersect_chunk(self, o, u, max_range_m, min_range_m, dist, patch, cos_inc):
        for index, p in enumerate(self.patches):
            normal = p.normal
            denominator = u @ normal
            height = (o - p.origin) @ normal           # signed distance of the origin
            with np.errstate(divide="ignore", invalid="ignore"):
                t = -height / denominator
            # surfaces are one-sided (solid buildings): only rays against the normal hit
            candidate = (denominator < 0) & (t > min_range_m) & (t <= max_range_m) & (t < dist)
            if not candidate.any():
                continue
            idx = np.nonzero(candidate)[0]
            q = o[idx] + t[idx, None] * u[idx] - p.origin
            inside = p.contains(q @ p.u, q @ p.v)
            idx = idx[inside]
            dist[idx] = t[idx]
            patch[idx] = index
            cos_inc[idx] = -denominator[idx]


def _rect(name, origin, u, v, size_u, size_v, plane, material="plaster", **kw) -> Patch:
    u = np.asarray(u, float)
    v = np.asarray(v, float)
    return Patch(name=name, origin=np.asarray(origin, float), u=u / np.linalg.norm(u),
                 v=v / np.linalg.norm(v), size_u=size_u, size_v=size_v, plane=plane,
                 material=material, **kw)


def build_site(config: Optional[SiteConfig] = None) -> Site:
    """The default courtyard (independent of any random seed)."""
    cfg = (config or SiteConfig()).scaled()
    patches, planes, names = [], [], []

    def add_plane(name, patch_list):
        pid = len(planes)
        first = patch_list[0]
        n = first.normal
        planes.append(np.r_[n, -n @ first.origin])
        names.append(name)
        for p in patch_list:
            p.plane = pid
            patches.append(p)

    half = cfg.courtyard_m / 2.0
    # ground: a large octagon around the courtyard, sloping slightly
    gx, gy = cfg.ground_slope
    ground_normal = np.array([-gx, -gy, 1.0])
    ground_normal /= np.linalg.norm(ground_normal)
    ex = np.array([1.0, 0.0, gx])
    ey = np.cross(ground_normal, ex)
    ex = ex / np.linalg.norm(ex)
    ey = ey / np.linalg.norm(ey)
    r_ground = half + cfg.building_depth_m + 10.0
    angles = np.deg2rad(22.5 + 45.0 * np.arange(8))
    octagon = np.c_[np.cos(angles), np.sin(angles)] * r_ground / np.cos(np.deg2rad(22.5))
    add_plane("ground", [Patch("ground", origin=np.zeros(3), u=ex, v=ey, size_u=0, size_v=0,
                               plane=-1, material="ground", polygon=octagon)])

    # a raised lawn island in the middle of the courtyard: flat top and four grass banks. Its
    # banks, 4–6 m from the stations, are the only near-horizontal surfaces a level scan sees
    # closer than 65° incidence (its lowest laser looks 24.9° down: the ground is seen ≥ 65°).
    if cfg.island_height_m > 0:
        top, height_i = cfg.island_top_half_m, cfg.island_height_m
        slope = np.deg2rad(cfg.island_slope_deg)
        zb = -0.3
        base = top + (height_i - zb) / np.tan(slope)
        length_i = (height_i - zb) / np.sin(slope)
        trapezoid = np.array([[0.0, 0.0], [2 * base, 0.0], [base + top, length_i],
                              [base - top, length_i]])
        for k, label in enumerate(("S", "E", "N", "W")):
            c, s_ = np.cos(k * np.pi / 2), np.sin(k * np.pi / 2)
            rot = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]])
            u = rot @ [1.0, 0.0, 0.0]
            v = rot @ [0.0, np.cos(slope), np.sin(slope)]
            add_plane(f"island.{label}", [Patch(f"island.{label}", origin=rot @ [-base, -base, zb],
                                                u=u, v=v, size_u=0, size_v=0, plane=-1,
                                                material="ground", polygon=trapezoid)])
        add_plane("island.top", [_rect("island.top", [-top, -top, height_i], [1, 0, 0], [0, 1, 0],
                                       2 * top, 2 * top, -1, material="ground")])

    # four identical buildings; the template faces south along y = +half, from the NW corner east
    length, depth, height = cfg.building_length_m, cfg.building_depth_m, cfg.building_height_m
    floor_h = height / cfg.floors
    n_win = int((length - 1.0) // cfg.window_pitch_m)
    win_a0 = (length - n_win * cfg.window_pitch_m) / 2.0 + (cfg.window_pitch_m - cfg.window_width_m) / 2.0
    grid = (win_a0, cfg.window_pitch_m, cfg.window_width_m, n_win,
            floor_h + cfg.window_sill_m, floor_h, cfg.window_height_m, cfg.floors - 1)
    recesses = [(length * c - cfg.recess_width_m / 2.0, length * c + cfg.recess_width_m / 2.0)
                for c in cfg.recess_positions]
    for k, label in enumerate(("N", "W", "S", "E")):
        rot = np.array([[np.cos(k * np.pi / 2), -np.sin(k * np.pi / 2), 0],
                        [np.sin(k * np.pi / 2), np.cos(k * np.pi / 2), 0], [0, 0, 1.0]])

        def at(x, y, z):
            return rot @ np.array([x, y, z], float)

        east, north, up = rot @ [1.0, 0, 0], rot @ [0, 1.0, 0], np.array([0, 0, 1.0])
        x0 = -half - depth          # the facade reaches past the corner to close it
        facade_len = length + depth
        # windows and the recess in facade coordinates (a along +east from x0, b up)
        grid_k = (grid[0] + depth,) + grid[1:]
        zb = -0.5       # walls reach below the sloping ground
        grid_k = (grid_k[0], grid_k[1], grid_k[2], grid_k[3], grid_k[4] - zb) + grid_k[5:]
        holes = tuple((r0 + depth, r1 + depth, -1.0, cfg.recess_height_m - zb)
                      for r0, r1 in recesses)
        # facade: u = east, v = up, so n = east × up = −north, toward the courtyard
        add_plane(f"{label}.facade", [_rect(f"{label}.facade", at(x0, half, zb), east, up,
                                            facade_len, height - zb, -1, holes=holes, grid=grid_k)])
        patches.append(_rect(f"{label}.glass", at(x0, half + cfg.window_recess_m, zb), east,
                             up, facade_len, height - zb, -1, material="glass", grid=grid_k,
                             grid_mode="only"))
        yb = half + cfg.recess_depth_m
        h = cfg.recess_height_m
        for m, (r0, r1) in enumerate(recesses):
            xr0, xr1 = -half + r0, -half + r1
            tag = f"{label}.recess{m + 1}"
            add_plane(f"{tag}.back", [_rect(f"{tag}.back", at(xr0, yb, zb), east, up,
                                            cfg.recess_width_m, h - zb, -1)])
            # side walls: the west one faces east (n = north × up), the east one west
            add_plane(f"{tag}.west", [_rect(f"{tag}.west", at(xr0, half, zb), north, up,
                                            cfg.recess_depth_m, h - zb, -1)])
            add_plane(f"{tag}.east", [_rect(f"{tag}.east", at(xr1, yb, zb), -north, up,
                                            cfg.recess_depth_m, h - zb, -1)])
            # ceiling faces down: n = north × east = −up
            add_plane(f"{tag}.ceiling", [_rect(f"{tag}.ceiling", at(xr0, half, h), north, east,
                                               cfg.recess_depth_m, cfg.recess_width_m, -1,
                                               material="concrete")])
        xe = -half + length
        # wood fence across the gap (buildings N and S only): boards with narrow gaps
        if label in ("N", "S"):
            gap_len = cfg.courtyard_m - length
            pitch = cfg.fence_board_m + cfg.fence_gap_m
            slits = (cfg.fence_board_m, pitch, cfg.fence_gap_m, int(gap_len / pitch) - 1,
                     -1.0, 10.0, cfg.fence_height_m + 2.0, 1)
            yf = half + cfg.fence_setback_m
            a = np.deg2rad(cfg.fence_angle_deg)
            along = np.cos(a) * east + np.sin(a) * north
            add_plane(f"{label}.fence", [_rect(f"{label}.fence", at(xe, yf, zb), along, up,
                                               gap_len / np.cos(a), cfg.fence_height_m - zb, -1,
                                               material="wood", grid=slits)])
        # steep (mansard) roof above the facade, facing the courtyard and the sky:
        # n = east × (cos p·north + sin p·up) = −sin p·north + cos p·up
        if cfg.roof_height_m > 0:
            p = np.deg2rad(cfg.roof_pitch_deg)
            add_plane(f"{label}.roof", [_rect(f"{label}.roof", at(x0, half, height), east,
                                              np.cos(p) * north + np.sin(p) * up, facade_len,
                                              cfg.roof_height_m / np.sin(p), -1,
                                              material="concrete")])
    return Site(patches, np.array(planes), names, config=cfg)
