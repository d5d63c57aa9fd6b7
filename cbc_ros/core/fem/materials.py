"""Isotropic linear-elastic materials: Lame parameters and elasticity matrices (Voigt notation)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Material:
    """Isotropic linear-elastic material: Young's modulus E (Pa) and Poisson's ratio nu."""

    E: float
    nu: float

    def __post_init__(self):
        if not np.isfinite(self.E) or self.E <= 0:
            raise ValueError(f"Young's modulus E must be finite and > 0 Pa, got {self.E}")
        if not np.isfinite(self.nu) or not -1.0 < self.nu < 0.5:
            raise ValueError(f"Poisson's ratio nu must lie in (-1, 0.5), got {self.nu}")


def lame_parameters(E: float, nu: float) -> tuple[float, float]:
    """Lame's first parameter lambda and the shear modulus mu (Pa)."""
    return E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu)), E / (2.0 * (1.0 + nu))


def elasticity_matrix(E: float, nu: float, dim: int, plane: str = "strain") -> np.ndarray:
    """Voigt elasticity matrix D with engineering shear strains.

    2D strain order (xx, yy, xy); 3D (xx, yy, zz, yz, xz, xy).  ``plane`` is 'strain' (eps_zz = 0)
    or 'stress' (sigma_zz = 0) and only matters in 2D.
    """
    lam, mu = lame_parameters(E, nu)
    if dim == 3:
        D = np.zeros((6, 6))
        D[:3, :3] = lam
        D[np.arange(3), np.arange(3)] += 2 * mu
        D[np.arange(3, 6), np.arange(3, 6)] = mu
        return D
    if dim != 2:
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    if plane == "stress":
        lam = 2 * lam * mu / (lam + 2 * mu)
    elif plane != "strain":
        raise ValueError(f"plane must be 'strain' or 'stress', got {plane!r}")
    return np.array([[lam + 2 * mu, lam, 0.0], [lam, lam + 2 * mu, 0.0], [0.0, 0.0, mu]])


def as_materials(spec) -> dict:
    """Normalise ``{label: Material | (E, nu) | {'E':.., 'nu':..}}`` to ``{int label: Material}``."""
    out = {}
    for label, m in dict(spec).items():
        if isinstance(m, Material):
            out[int(label)] = m
        elif isinstance(m, dict):
            out[int(label)] = Material(float(m["E"]), float(m["nu"]))
        else:
            E, nu = m
            out[int(label)] = Material(float(E), float(nu))
    return out
