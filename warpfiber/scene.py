"""Scene building from a config: grain bed geometry (the geometric deposit), the fiber (or disk)
and its constants, the physical constants of a world (SPEC §2)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .config import Config
from .model import Physics, Scene


@dataclasses.dataclass(frozen=True)
class FiberConstants:
    """The fiber's (or disk's) constants, in units of d, m and m g."""

    E_f: float  # Young's modulus eta E_c (0 for a disk)
    n_seg: int  # segments (a disk: one of zero length)
    rest_length: float  # l_f (0 for a disk)
    k_axial: float  # E_f A_f / l_f
    k_bend: float  # E_f I_f / l_f
    radius: float  # d_f / 2 (a disk: D / 2)
    node_mass: np.ndarray  # (n_seg + 1,) masses of the nodes


def fiber_constants(cfg: Config) -> FiberConstants:
    """Beam constants of the fiber: E_f = eta E_c, A_f = pi d_f^2/4, I_f = pi d_f^4/64,
    k_a = E_f A_f / l_f, k_b = E_f I_f / l_f, node masses rho_f A_f l_f / 2 per adjacent segment;
    a disk of diameter D: two coincident nodes of half its sphere's mass each."""
    f = cfg.fiber
    rho = cfg.bed.density
    if f.kind == "disk":
        r = 0.5 * f.disk_diameter
        mass = rho * 4.0 / 3.0 * math.pi * r * r * r
        return FiberConstants(E_f=0.0, n_seg=1, rest_length=0.0, k_axial=0.0, k_bend=0.0, radius=r,
                              node_mass=np.full(2, 0.5 * mass))
    e_f = f.eta * cfg.contact.young
    area = math.pi * f.diameter**2 / 4.0
    inertia = math.pi * f.diameter**4 / 64.0
    l_f = f.segment_length
    n = f.n_segments
    half = rho * area * l_f / 2.0
    node_mass = np.full(n + 1, 2.0 * half)
    node_mass[[0, -1]] = half
    return FiberConstants(E_f=e_f, n_seg=n, rest_length=l_f, k_axial=e_f * area / l_f, k_bend=e_f * inertia / l_f,
                          radius=f.diameter / 2.0, node_mass=node_mass)


def fiber_nodes(cfg: Config, centre: tuple[float, float]) -> np.ndarray:
    """Node positions of the straight fiber at cfg.fiber.angle (degrees from +x) about its centre
    (the middle node); a disk is two coincident nodes at the centre."""
    c = np.asarray(centre, np.float64)
    if cfg.fiber.kind == "disk":
        return np.stack([c, c])
    n = cfg.fiber.n_segments
    a = math.radians(cfg.fiber.angle)
    s = (np.arange(n + 1) - n / 2.0) * cfg.fiber.segment_length
    # start at the bottom end for the default vertical fiber (node 0 deepest)
    direction = np.array([math.cos(a), math.sin(a)])
    return c + s[:, None] * direction


def driven_node(cfg: Config) -> int:
    """Index of the middle (driven) node."""
    return 0 if cfg.fiber.kind == "disk" else cfg.fiber.n_segments // 2


def physics_from_config(cfg: Config, dt: float, local_damping: float = 0.0,
                        fiber_substeps: int | None = None) -> Physics:
    """The scalar constants of a world at step dt; fiber_substeps: the chain's sub-steps, by
    default time.fiber_substeps (`plan.time_steps` resolves "auto")."""
    n = cfg.time.fiber_substeps if fiber_substeps is None else fiber_substeps
    if n == "auto":
        raise ValueError('time.fiber_substeps = "auto": resolved by plan.plan_run, pass fiber_substeps')
    c = cfg.contact
    return Physics(
        dt=dt, young=c.young, kt_ratio=c.tangential_ratio, damping_ratio=c.damping_ratio, gamma=c.gamma,
        mu_grain=c.friction, mu_fiber=cfg.fiber.friction, gravity=(0.0, -cfg.gravity.g),
        local_damping=local_damping, skin=c.skin, top_pressure=cfg.bed.top_pressure,
        fiber_substeps=n,
    )


def grain_radii(n: int, polydispersity: float, rng: np.random.Generator) -> np.ndarray:
    """Radii with diameters uniform in d (1 +- p)."""
    return 0.5 * (1.0 + polydispersity * rng.uniform(-1.0, 1.0, n))


def _periodic(dx: np.ndarray | float, box_length: float):
    """Minimum image of an x offset in the periodic box."""
    return dx - box_length * np.round(dx / box_length)


class _Deposit:
    """Grains placed so far, in columns of width >= one grain diameter (periodic in x)."""

    def __init__(self, box_length: float, r_max: float, capacity: int):
        self.L = box_length
        self.ncol = max(3, int(box_length // (2.0 * r_max)))
        self.cols: list[list[int]] = [[] for _ in range(self.ncol)]
        self.top = np.zeros(self.ncol)  # highest grain top of each column
        self.x = np.empty((capacity, 2))
        self.r = np.empty(capacity)
        self.n = 0

    def col(self, x: float) -> int:
        return int(x % self.L / self.L * self.ncol) % self.ncol

    def near(self, x: float, span: int) -> np.ndarray:
        c = self.col(x)
        cols = {(c + k) % self.ncol for k in range(-span, span + 1)}
        return np.array([i for k in cols for i in self.cols[k]], dtype=np.int64)

    def add(self, p: np.ndarray, r: float) -> None:
        if self.n == len(self.r):
            self.x = np.concatenate([self.x, np.empty_like(self.x)])
            self.r = np.concatenate([self.r, np.empty_like(self.r)])
        p = np.array([p[0] % self.L, p[1]])
        self.x[self.n], self.r[self.n] = p, r
        c = self.col(p[0])
        self.cols[c].append(self.n)
        self.top[c] = max(self.top[c], p[1] + r)
        self.n += 1

    def fall(self, p: np.ndarray, r: float, skip: int) -> tuple[np.ndarray, int]:
        """Straight down from p to the first grain met (its index) or the floor (-1)."""
        idx = self.near(p[0], 1)
        idx = idx[idx != skip]
        dx = _periodic(self.x[idx, 0] - p[0], self.L)
        reach = r + self.r[idx]
        hit = np.abs(dx) < reach
        y_hit = self.x[idx[hit], 1] + np.sqrt(reach[hit] ** 2 - dx[hit] ** 2)
        below = y_hit <= p[1] + 1e-9
        if below.any():
            k = int(np.argmax(np.where(below, y_hit, -np.inf)))
            if y_hit[k] > r:
                return np.array([p[0], y_hit[k]]), int(idx[hit][k])
        return np.array([p[0], r]), -1

    def roll(self, p: np.ndarray, r: float, s: int) -> tuple[np.ndarray, int, bool]:
        """Roll downhill over grain s from p until touching another grain (its index), the floor
        (-1), or reaching the height of s's centre (then False: the grain falls off)."""
        cs = self.x[s]
        big_r = r + self.r[s]
        rel = np.array([_periodic(p[0] - cs[0], self.L), p[1] - cs[1]])
        side = 1.0 if rel[0] >= 0 else -1.0
        phi0 = math.atan2(side * rel[0], rel[1])  # angle from the vertical, towards `side`
        best, hit = math.pi / 2, None
        if cs[1] - big_r < r:  # the floor is met before the side
            phi_floor = math.acos(np.clip((r - cs[1]) / big_r, -1.0, 1.0))
            if phi0 < phi_floor < best:
                best, hit = phi_floor, -1
        idx = self.near(cs[0], 2)
        idx = idx[idx != s]
        d = np.stack([_periodic(self.x[idx, 0] - cs[0], self.L), self.x[idx, 1] - cs[1]], axis=1)
        dist = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
        reach = r + self.r[idx]
        ok = (dist < big_r + reach) & (dist > np.abs(big_r - reach)) & (dist > 0)
        if ok.any():
            d, dist, reach, idx = d[ok], dist[ok], reach[ok], idx[ok]
            a = (big_r**2 - reach**2 + dist**2) / (2 * dist)
            h = np.sqrt(np.maximum(big_r**2 - a**2, 0.0))
            u = d / dist[:, None]
            for sign in (1.0, -1.0):  # the two points at distance big_r from s and reach from k
                q = a[:, None] * u + sign * h[:, None] * np.stack([-u[:, 1], u[:, 0]], axis=1)
                phi = np.array([math.atan2(side * qx, qy) for qx, qy in q])  # libm's, not numpy's vectorised one
                phi = np.where(phi > phi0 + 1e-9, phi, np.inf)
                k = int(np.argmin(phi))
                if phi[k] < best:
                    best, hit = float(phi[k]), int(idx[k])
        q = cs + big_r * np.array([side * math.sin(best), math.cos(best)])
        return q, (-1 if hit is None else hit), hit is not None

    def supported(self, p: np.ndarray, s: int, k: int) -> bool:
        """Frictionless static test: gravity balanced by pushes (>= 0) from s and k."""
        n = []
        for j in (s, k):
            v = np.array([_periodic(p[0] - self.x[j, 0], self.L), p[1] - self.x[j, 1]])
            n.append(v / math.hypot(v[0], v[1]))
        det = n[0][0] * n[1][1] - n[1][0] * n[0][1]
        if abs(det) < 1e-12:
            return False
        a = -n[1][0] / det  # solve a n_s + b n_k = (0, 1)
        b = n[0][0] / det
        return a >= 0.0 and b >= 0.0


def grain_capacity(length: float, height: float) -> int:
    """An upper bound on the grains a bed of length x height [d] holds: 1.2 times its area in
    sections of unit disks (a solid fraction of 0.94, above any random packing of these grains)."""
    return int(1.2 * length * height / (math.pi * 0.25)) + 16


def geometric_deposit(cfg: Config, height: float) -> tuple[np.ndarray, np.ndarray]:
    """Drop-and-roll deposit (Visscher & Bolsterli 1972) of polydisperse grains, periodic in x:
    each grain falls straight down from a random x, then rolls downhill over the grains it meets
    until two of them (or one and the floor) hold it against gravity. Grains are added until the
    surface is above `height` everywhere. Dense and nearly static: the dynamic relaxation that
    follows only has to load the contacts."""
    rng = np.random.default_rng(cfg.run.seed)
    L, p = cfg.bed.length, cfg.bed.polydispersity
    r_max = 0.5 * (1.0 + p)
    dep = _Deposit(L, r_max, grain_capacity(L, height))
    while dep.top.min() < height:
        r = float(grain_radii(1, p, rng)[0])
        pos, s = dep.fall(np.array([rng.uniform(0.0, L), np.inf]), r, skip=-1)
        for _ in range(100):  # a few rolls each; the cap only guards against a cycle
            if s < 0:
                break
            q, k, touched = dep.roll(pos, r, s)
            if not touched:
                pos, s = dep.fall(q, r, skip=s)
                continue
            pos = q
            if k < 0 or dep.supported(pos, s, k):
                break
            s = k
        dep.add(pos, r)
    return dep.x[:dep.n].copy(), dep.r[:dep.n].copy()


CLOUD_FRACTION = 0.45  # area fraction of the gravity deposit's initial cloud (RSA jams at ~0.55)
CLOUD_PACKING = 0.84  # a solid fraction above the settled deposit's (~0.81): the cloud holds enough grains


def random_cloud(cfg: Config, height: float) -> tuple[np.ndarray, np.ndarray]:
    """The initial cloud of a gravity deposit: polydisperse grains at random, non-overlapping
    positions (random sequential addition, as YADE's makeCloud), periodic in x, at an area
    fraction CLOUD_FRACTION above the floor. It holds the grains of a bed of `height` [d] at a
    solid fraction CLOUD_PACKING, so that once fallen its surface lies above `height`; at rest."""
    rng = np.random.default_rng(cfg.run.seed)
    L, p = cfg.bed.length, cfg.bed.polydispersity
    mean_area = 0.25 * math.pi * (1.0 + p * p / 3.0)  # of diameters uniform in 1 +- p
    n = int(math.ceil(CLOUD_PACKING * L * height / mean_area))
    r = grain_radii(n, p, rng)
    top = CLOUD_PACKING * height / CLOUD_FRACTION
    size = 2.0 * 0.5 * (1.0 + p)  # binning cells of the largest diameter: overlaps only with the 3 x 3 around
    ncol = max(1, int(L // size))
    cells: dict[tuple[int, int], list[int]] = {}
    x = np.empty((n, 2))
    for i in range(n):
        ri = float(r[i])
        for _ in range(10000):
            px, py = float(rng.uniform(0.0, L)), float(rng.uniform(ri, top - ri))
            cx, cy = int(px / L * ncol) % ncol, int(py // size)
            clear = True
            for j in (j for a in (-1, 0, 1) for b in (-1, 0, 1) for j in cells.get(((cx + a) % ncol, cy + b), ())):
                dx = px - x[j, 0]
                dx -= L * round(dx / L)
                dy = py - x[j, 1]
                if dx * dx + dy * dy < (ri + r[j]) ** 2:
                    clear = False
                    break
            if clear:
                break
        else:
            raise ValueError(f"random_cloud: no room for grain {i} of {n} at area fraction {CLOUD_FRACTION}")
        x[i] = px, py
        cells.setdefault((cx, cy), []).append(i)
    return x, r


def surface_low(x: np.ndarray, r: np.ndarray, box_length: float, width: float = 2.0) -> float:
    """The lowest point of the bed's surface [d]: the least, over columns of `width` [d], of the
    highest grain top in the column."""
    ncol = max(1, int(box_length // width))
    col = (x[:, 0] % box_length / box_length * ncol).astype(np.int64) % ncol
    tops = np.full(ncol, 0.0)
    np.maximum.at(tops, col, x[:, 1] + r)
    return float(tops.min())


def remove_overlapping(x: np.ndarray, r: np.ndarray, nodes: np.ndarray, r_f: float, box_length: float) -> np.ndarray:
    """Mask of the grains that do not overlap the capsule chain (radius r_f around the polyline)."""
    keep = np.ones(len(x), bool)
    segs = [(nodes[k], nodes[k + 1]) for k in range(len(nodes) - 1)]
    for p0, p1 in segs:
        seg = p1 - p0
        l2 = float(seg[0] * seg[0] + seg[1] * seg[1])  # elementwise: no dot product of the CPU's choosing
        d = x - p0
        d[:, 0] = _periodic(d[:, 0], box_length)
        t = np.clip((d[:, 0] * seg[0] + d[:, 1] * seg[1]) / l2, 0.0, 1.0) if l2 > 0 else np.zeros(len(x))
        gap = d - t[:, None] * seg
        keep &= np.sqrt(gap[:, 0] * gap[:, 0] + gap[:, 1] * gap[:, 1]) >= r + r_f
    return keep


def make_scene(cfg: Config, grain_x: np.ndarray, grain_r: np.ndarray, node_x: np.ndarray | None = None,
               kinematic: np.ndarray | None = None, bed_top: float | None = None) -> Scene:
    """Scene of one world from grain positions/radii and (optionally) fiber node positions. Without
    a fiber (bed preparation) a single kinematic point node far above the bed is used."""
    fc = fiber_constants(cfg)
    top = cfg.bed.height if bed_top is None else bed_top
    if node_x is None:
        node_x = np.array([[0.0, 10.0 * top + 100.0], [0.0, 10.0 * top + 100.0]])
        fc = dataclasses.replace(fc, k_axial=0.0, k_bend=0.0, rest_length=0.0, node_mass=np.ones(2))
        kinematic = np.ones(2, np.int32)
    wall_y = math.inf
    if cfg.bed.top_pressure > 0:
        wall_y = float((grain_x[:, 1] + grain_r).max())
    return Scene(
        box_length=cfg.bed.length, grain_x=grain_x, grain_radius=grain_r, grain_density=cfg.bed.density,
        node_x=node_x, node_mass=fc.node_mass, fiber_radius=fc.radius, rest_length=fc.rest_length,
        k_axial=fc.k_axial, k_bend=fc.k_bend, node_kinematic=kinematic,
        wall_y=wall_y, wall_mass=cfg.bed.length * cfg.bed.density * math.pi / 6.0, bed_top=top,
    )
