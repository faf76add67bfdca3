"""Primitive solids (sphere, cylinder, box, capsule, ellipsoid) in their own frame O, and segment
intersection tests used to decide which markers an object or a body segment hides from which camera.

Shapes are centred at O's origin; a cylinder's and a capsule's axis is O's z axis. Poses are given as
``R_WO`` (..., 3, 3) and ``p_WO`` (..., 3); lengths in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Sphere:
    radius: float

    def segment_entry(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Smallest t in [0, 1] where a + t (b - a) enters the sphere (inf if it never does).
        a, b: (..., 3) in the shape's frame."""
        d = b - a
        A = np.einsum("...i,...i", d, d)
        B = 2.0 * np.einsum("...i,...i", a, d)
        C = np.einsum("...i,...i", a, a) - self.radius**2
        return _first_root_in_unit(A, B, C, start_inside=C <= 0)


@dataclass(frozen=True)
class Cylinder:
    radius: float
    height: float

    def segment_entry(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Smallest t in [0, 1] inside the finite cylinder |z| <= height/2, x^2 + y^2 <= r^2."""
        d = b - a
        half = 0.5 * self.height
        # Side: intersection of the infinite cylinder with the slab of the caps.
        A = d[..., 0] ** 2 + d[..., 1] ** 2
        B = 2.0 * (a[..., 0] * d[..., 0] + a[..., 1] * d[..., 1])
        C = a[..., 0] ** 2 + a[..., 1] ** 2 - self.radius**2
        with np.errstate(divide="ignore", invalid="ignore"):
            disc = B * B - 4 * A * C
            sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
            t_in = np.where(A > 0, (-B - sq) / (2 * A), np.where(C <= 0, -np.inf, np.inf))
            t_out = np.where(A > 0, (-B + sq) / (2 * A), np.where(C <= 0, np.inf, -np.inf))
            misses = (A > 0) & ~(disc >= 0)  # the line passes beside the infinite cylinder
            t_in = np.where(misses, np.inf, t_in)
            t_out = np.where(misses, -np.inf, t_out)
            # z slab
            tz1 = np.where(d[..., 2] != 0, (-half - a[..., 2]) / d[..., 2], -np.inf)
            tz2 = np.where(d[..., 2] != 0, (half - a[..., 2]) / d[..., 2], np.inf)
            inside_slab = np.abs(a[..., 2]) <= half
            z_in = np.where(d[..., 2] != 0, np.minimum(tz1, tz2), np.where(inside_slab, -np.inf, np.inf))
            z_out = np.where(d[..., 2] != 0, np.maximum(tz1, tz2), np.where(inside_slab, np.inf, -np.inf))
        return _interval_entry(np.maximum(t_in, z_in), np.minimum(t_out, z_out))


@dataclass(frozen=True)
class Box:
    half_extents: tuple[float, float, float]

    def segment_entry(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Smallest t in [0, 1] inside the box |x_i| <= half_extents[i] (slab method)."""
        d = b - a
        h = np.asarray(self.half_extents, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-h - a) / d
            t2 = (h - a) / d
            parallel = d == 0
            inside = np.abs(a) <= h
            lo = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
            hi = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
        return _interval_entry(lo.max(axis=-1), hi.min(axis=-1))


@dataclass(frozen=True)
class Capsule:
    """A cylinder of ``length`` along z with hemispherical caps of its ``radius``."""

    radius: float
    length: float

    def segment_entry(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Smallest t in [0, 1] inside the capsule: the first entry into its cylinder or caps."""
        cap = np.array([0.0, 0.0, 0.5 * self.length])
        sphere = Sphere(self.radius)
        return np.minimum.reduce([Cylinder(self.radius, self.length).segment_entry(a, b),
                                  sphere.segment_entry(a - cap, b - cap),
                                  sphere.segment_entry(a + cap, b + cap)])


@dataclass(frozen=True)
class Ellipsoid:
    radii: tuple[float, float, float]

    def segment_entry(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Smallest t in [0, 1] inside the ellipsoid (a unit sphere once each axis is divided by
        its radius: the map is linear, so t is unchanged)."""
        r = np.asarray(self.radii, float)
        return Sphere(1.0).segment_entry(a / r, b / r)


def segment_entry_world(shape, R_WO: np.ndarray, p_WO: np.ndarray, a_W: np.ndarray,
                        b_W: np.ndarray) -> np.ndarray:
    """Entry parameter t of segments a_W -> b_W (..., 3) into a posed shape (broadcasting)."""
    a_O = np.einsum("...ji,...j->...i", R_WO, a_W - p_WO)
    b_O = np.einsum("...ji,...j->...i", R_WO, b_W - p_WO)
    return shape.segment_entry(a_O, b_O)


def _interval_entry(t_in: np.ndarray, t_out: np.ndarray) -> np.ndarray:
    """First t of [t_in, t_out] ∩ [0, 1], inf when empty."""
    lo = np.maximum(t_in, 0.0)
    hi = np.minimum(t_out, 1.0)
    with np.errstate(invalid="ignore"):
        hit = (lo <= hi) & np.isfinite(lo)
    return np.where(hit, lo, np.inf)


def _first_root_in_unit(A, B, C, start_inside) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        disc = B * B - 4 * A * C
        sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
        t_in = (-B - sq) / (2 * A)
        t_out = (-B + sq) / (2 * A)
    t_in = np.where(start_inside, -np.inf, np.where(np.isnan(t_in), np.inf, t_in))
    return _interval_entry(t_in, np.where(np.isnan(t_out), -np.inf, t_out))
