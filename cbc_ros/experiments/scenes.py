"""The experiments' models: 2D and 3D phantoms, synthetic pelvis, slender bodies, with ROI faces and baselines.

An :class:`ExperimentScene` wraps a core :class:`~cbc_ros.core.scene.model.Scene` with what the experiments
need besides: the conventional boundary conditions of the paper (NOTES item 9) as keyword arguments of
:class:`~cbc_ros.core.cbc.roi.RoiSolver` (from :func:`~cbc_ros.core.scene.config.conventional_boundary`, under the
paper's labels ``BASELINES``), the probe surface, and ground truth from the full model through one
factorisation of ``K_full`` (palpation: prescribed displacement of a probe node via the solver's extra
DOFs, optionally with the probe's reaction force, what a force sensor on it measures; needle: nodal forces).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from cbc_ros.core.fem.materials import Material
from cbc_ros.core.fem.mesh import box_mesh
from cbc_ros.core.fem.mesh_io import load_mesh
from cbc_ros.core.fem.submodel import cells_in_box
from cbc_ros.core.linalg.solve import LinearSolver, node_dofs
from cbc_ros.core.scene.config import box_faces, conventional_boundary
from cbc_ros.core.scene.model import Scene
from cbc_ros.resources import resolve_mesh

log = logging.getLogger(__name__)



def _shipped(name: str):
    """A shipped mesh (share/cbc_ros/meshes of an install, else the source tree), or None."""
    try:
        return resolve_mesh(name)
    except FileNotFoundError:
        return None


PHANTOM_STRAIN = 0.003                     # palpation magnitude: 0.3 % of the full depth (NOTES item 6)
# The paper's baseline labels -> conventional_boundary names (NOTES item 9).
# The slender bodies' ROI meets the exterior on one face only (its side faces are free skin), so
# ``all_fix`` would be ``bottom`` again: their one baseline is that face held.
BASELINES = {"phantom": {"bottom": "bottom", "all fix": "all_fix"},
             "pelvis": {"only bone": "only_bone", "all": "all"},
             "slender": {"bottom": "bottom"}}


@dataclass
class ExperimentScene:
    """A full model with its ROI, the probe surface and the conventional baselines.

    baselines: name -> RoiSolver keyword arguments (``fixed``, ``normal``); probe_surface: ROI nodes
    where palpations may be applied (free skin, not interface); d0: palpation magnitude (m).
    """

    name: str
    scene: Scene
    baselines: dict
    probe_surface: np.ndarray
    d0: float
    meta: dict = field(default_factory=dict)

    @property
    def roi(self):
        """The ROI model (ROI node numbering)."""
        return self.scene.roi

    @property
    def dim(self) -> int:
        """Spatial dimension."""
        return self.scene.dim

    @cached_property
    def full_solver(self) -> LinearSolver:
        """The full model, factorised once with its fixed nodes held."""
        return LinearSolver(self.scene.K_full, node_dofs(self.scene.fixed, self.dim), points=self.scene.full.points)

    def palpate(self, roi_nodes, values, reactions: bool = False):
        """Full-model ROI displacements (q, n_roi, d) for prescribed displacements ``values`` (q, k, d)
        of the ROI nodes ``roi_nodes`` (k,).  ``reactions``: also return the probe's reaction force
        (q, k, d) N, the force the probe applies to the body at each of its nodes (the full model's nodal
        reaction ``K_full u`` at the prescribed DOFs; what a force sensor on the probe measures), as
        ``(u, force)``."""
        roi_nodes = np.asarray(roi_nodes, np.int64).ravel()
        values = np.asarray(values, float).reshape(-1, roi_nodes.size * self.dim)
        dofs = node_dofs(self.scene.sub.node_map[roi_nodes], self.dim)
        u, r = self.full_solver.solve(extra_dofs=dofs, extra_values=values.T)
        u = self.roi_part(u.T)
        return (u, r[dofs].T.reshape(-1, roi_nodes.size, self.dim)) if reactions else u

    def load(self, forces_full) -> np.ndarray:
        """Full-model displacements (q, n_full, d) for full-model nodal forces (q, n_full, d)."""
        n, d = self.scene.full.n_nodes, self.dim
        F = np.asarray(forces_full, float).reshape(-1, n * d)
        u, _ = self.full_solver.solve(F.T)
        return u.T.reshape(-1, n, d)

    def roi_part(self, u_full) -> np.ndarray:
        """The ROI nodes' rows of full-model displacements (..., n_full d or n_full, d) -> (..., n_roi, d)."""
        u = np.asarray(u_full).reshape(*np.shape(u_full)[:-1], -1, self.dim) if np.shape(u_full)[-1] != self.dim \
            else np.asarray(u_full)
        return u[..., self.scene.sub.node_map, :]


def _mesh_name(path) -> str:
    """A mesh file as results name it: ``meshes/<file>`` for the package's own meshes (no machine paths)."""
    name = Path(path).name
    return f"meshes/{name}" if _shipped(name) is not None else name


def paper_baselines(roi, kind: str) -> dict:
    """Paper label -> RoiSolver keyword arguments of the ``kind`` (a key of ``BASELINES``) baselines."""
    return {label: conventional_boundary(roi, name) for label, name in BASELINES[kind].items()}


def _phantom(name, full, roi_cells, fixed, materials, plane, thickness, meta) -> ExperimentScene:
    scene = Scene(full, materials, fixed, roi_cells, plane, thickness)
    pts = scene.roi.mesh.points
    up = scene.dim - 1
    top = box_faces(pts)[f"max{up}"]
    probe = np.intersect1d(top, scene.roi.classes["surface"])
    depth = float(np.ptp(full.points[:, up]))
    meta = dict(meta, full_nodes=full.n_nodes, roi_nodes=scene.roi.mesh.n_nodes,
                interface_nodes=int(scene.roi.interface.size), depth_m=depth)
    return ExperimentScene(name, scene, paper_baselines(scene.roi, "phantom"), probe, PHANTOM_STRAIN * depth, meta)


def phantom3d(lengths=(0.14, 0.14, 0.16), divisions=(14, 14, 16), roi_box=((0.04, 0.04, 0.08), (0.10, 0.10, 0.16)),
              E: float = 10e3, nu: float = 0.49) -> ExperimentScene:
    """The paper's 3D phantom: box of Kuhn-split tetrahedra, bottom (z = 0) fixed, ROI = cells in ``roi_box``."""
    full = box_mesh(lengths, divisions)
    mask = cells_in_box(full, *roi_box)
    meta = {"mesh": f"box_mesh {list(lengths)} m, {list(divisions)} divisions", "roi_box_m": np.asarray(roi_box).tolist(),
            "E_Pa": E, "nu": nu}
    return _phantom("3D", full, mask, full.node_sets["min2"], {1: Material(E, nu)}, "strain", 1.0, meta)


def phantom2d(mesh_path=None, lengths=(0.14, 0.16), divisions=(21, 24), roi_box=((0.04, 0.08), (0.10, 0.16)),
              E: float = 10e3, nu: float = 0.49, plane: str = "stress", thickness: float = 0.01) -> ExperimentScene:
    """The paper's 2D phantom: 140 x 160 mm, 10 mm thick, bottom fixed, 60 x 80 mm ROI at the top centre.

    mesh_path: a mesh file in mm with cell data ``roi`` and point data ``bottom`` (default
    ``meshes/phantom2d.vtu`` when it exists; ``"box"`` or a missing file: a structured ``box_mesh`` with
    ``divisions`` and ``roi_box``).  plane: 'stress' (default: a 10 mm slab loaded in its plane) or 'strain'.
    """
    path = (_shipped("phantom2d.vtu") or "box") if mesh_path is None else mesh_path
    if path != "box" and Path(path).is_file():
        full = load_mesh(path, scale=1e-3, label_key="material")
        roi_cells = load_mesh(path, scale=1e-3, label_key="roi").labels == 1
        fixed = full.node_sets["bottom"]
        desc = _mesh_name(path)
    else:
        if mesh_path not in (None, "box"):
            raise FileNotFoundError(f"2D phantom mesh {mesh_path} not found")
        full = box_mesh(lengths, divisions)
        roi_cells = cells_in_box(full, *roi_box)
        fixed = full.node_sets["min1"]
        desc = f"box_mesh {list(lengths)} m, {list(divisions)} divisions, ROI box {np.asarray(roi_box).tolist()} m"
    materials = {int(k): Material(E, nu) for k in np.unique(full.labels)}
    meta = {"mesh": desc, "E_Pa": E, "nu": nu, "plane": plane, "thickness_m": thickness}
    return _phantom("2D", full, roi_cells, fixed, materials, plane, thickness, meta)


def _shipped_body(name: str, mesh_path, moduli: dict, nu: float):
    """(path, full mesh in m, ROI cell mask, materials) of a gmsh body in mm with cell data ``material`` and
    ``roi`` (default ``meshes/<name>.vtu``); raises when the file is missing or a label has no modulus."""
    path = (_shipped(f"{name}.vtu") or Path(f"meshes/{name}.vtu")) if mesh_path is None else Path(mesh_path)
    if not path.is_file():
        raise FileNotFoundError(f"{name} mesh {path} not found (scripts/make_meshes.py writes it)")
    full = load_mesh(path, scale=1e-3, label_key="material")
    roi_cells = load_mesh(path, scale=1e-3, label_key="roi").labels == 1
    missing = sorted(set(np.unique(full.labels).tolist()) - set(moduli))
    if missing:
        raise ValueError(f"{name} material label(s) {missing} have no Young's modulus")
    return path, full, roi_cells, {int(k): Material(float(E), nu) for k, E in moduli.items()}


# Synthetic pelvis (meshes/README.md): Young's moduli per material label, and the suggested needle (mm).
PELVIS_MODULI = {1: 15e3, 2: 20e3, 3: 10e3}          # soft tissue, prostate, bladder (Pa)
NEEDLE_MM = ((65.5, 85.0, 0.0), (65.5, 85.0, 60.0))  # skin entry, tip inside the prostate


def pelvis(mesh_path=None, nu: float = 0.49, moduli=None, needle_mm=NEEDLE_MM) -> ExperimentScene:
    """The synthetic male pelvis (``meshes/pelvis.vtu``): bone fixed, ROI from the perineal skin to the prostate.

    Baselines (NOTES item 9): ``only bone`` (the ROI's bone nodes, always held) and ``all`` (every ROI
    boundary node held except the inferior skin).  Probe surface: ROI skin nodes off the interface.
    """
    moduli = dict(PELVIS_MODULI if moduli is None else moduli)
    path, full, roi_cells, materials = _shipped_body("pelvis", mesh_path, moduli, nu)
    scene = Scene(full, materials, full.node_sets["bone"], roi_cells)
    roi = scene.roi
    skin = roi.mesh.node_sets["skin"]
    probe = np.intersect1d(skin, roi.classes["surface"])
    depth = float(np.ptp(full.points[:, 2]))
    meta = {"mesh": _mesh_name(path), "nu": nu, "E_Pa": {int(k): float(v) for k, v in moduli.items()},
            "full_nodes": full.n_nodes, "roi_nodes": roi.mesh.n_nodes, "interface_nodes": int(roi.interface.size),
            "roi_bone_nodes": int(roi.fixed.size), "roi_skin_nodes": int(skin.size), "depth_m": depth,
            "needle_m": (np.asarray(needle_mm, float) * 1e-3).tolist()}
    return ExperimentScene("pelvis", scene, paper_baselines(roi, "pelvis"), probe, PHANTOM_STRAIN * depth, meta)


# Slender bodies (issue 20, meshes/README.md): Young's moduli per material label (Pa) and Poisson's ratio.
SLENDER_MODULI = {1: 15e3}                  # column and ROI alike
STALK_MODULI = {1: 15e3, 2: 5e3}            # ROI block, stalk
SLENDER_NU = 0.45


def slender(mesh_path=None, nu: float = SLENDER_NU, moduli=None) -> ExperimentScene:
    """A 40 x 40 x 300 mm column (``meshes/slender.vtu``), foot fixed, ROI its top 60 mm block."""
    return _slender_body("slender", mesh_path, nu, SLENDER_MODULI if moduli is None else moduli)


def stalk(mesh_path=None, nu: float = SLENDER_NU, moduli=None) -> ExperimentScene:
    """A 60 mm cube on a soft 20 x 20 x 100 mm stalk (``meshes/stalk.vtu``), the stalk's foot fixed, ROI the cube."""
    return _slender_body("stalk", mesh_path, nu, STALK_MODULI if moduli is None else moduli)


def _slender_body(name, mesh_path, nu, moduli) -> ExperimentScene:
    """A slender body from its mesh (mm; cell data ``material``, ``roi``; point data ``bottom``, ``top``):
    ``bottom`` fixed; probe surface: the free skin nodes of the ROI top; d0 0.3 % of the full height;
    baseline ``bottom``: the ROI's face where the column or stalk attaches, held."""
    path, full, roi_cells, materials = _shipped_body(name, mesh_path, moduli, nu)
    scene = Scene(full, materials, full.node_sets["bottom"], roi_cells)
    roi = scene.roi
    probe = np.intersect1d(roi.mesh.node_sets["top"], roi.classes["surface"])
    height = float(np.ptp(full.points[:, 2]))
    meta = {"mesh": _mesh_name(path), "nu": nu, "E_Pa": {int(k): float(v) for k, v in moduli.items()},
            "full_nodes": full.n_nodes, "roi_nodes": roi.mesh.n_nodes, "interface_nodes": int(roi.interface.size),
            "depth_m": height}
    return ExperimentScene(name, scene, paper_baselines(roi, "slender"), probe, PHANTOM_STRAIN * height, meta)
