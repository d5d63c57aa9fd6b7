"""Regenerate the shipped meshes in ``meshes/`` with gmsh.

Usage: ``python scripts/make_meshes.py [--out DIR]`` writes ``pelvis.vtu``, ``pelvis_fine.vtu`` (the same
anatomy at about 3x the nodes), ``phantom2d.vtu``, the slender bodies ``slender.vtu`` and ``stalk.vtu``
(:mod:`make_body_meshes`) and the ROI models of the shipped scenes as files of
their own (``*_roi.vtu``, :mod:`make_roi_meshes`); ``--pelvis-size MM`` writes only a pelvis at that
largest element size, as ``pelvis_<MM>mm.vtu``; ``--bodies`` only the slender bodies and their ROI files.  Development only: needs gmsh (the package reads the
results with meshio).  gmsh runs single-threaded with a fixed seed, so a rerun writes the same files.
Prints node/cell counts and quality figures for every mesh.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import make_body_meshes
import make_pelvis_mesh
import make_phantom2d_mesh
import make_roi_meshes
from meshgen_common import ROOT


def _print(name: str, report: dict) -> None:
    print(f"{name}:")
    for key, value in report.items():
        print(f"  {key:30s} {value:.4g}" if isinstance(value, float) else f"  {key:30s} {value}")


def shipped(out: Path) -> None:
    """Write every shipped mesh into ``out`` and print the reports."""
    _print("pelvis (synthetic)", make_pelvis_mesh.make(out / "pelvis.vtu"))
    _print("pelvis_fine (synthetic)", make_pelvis_mesh.make(out / "pelvis_fine.vtu", make_pelvis_mesh.FINE_MESH_SIZE))
    _print("phantom2d", make_phantom2d_mesh.make(out / "phantom2d.vtu"))
    bodies(out, with_roi=False)
    for name, report in make_roi_meshes.make(out, out).items():
        _print(f"{name} (ROI model alone)", report)


def bodies(out: Path, with_roi: bool = True) -> None:
    """Write the slender bodies (and, with ``with_roi``, their ROI files) into ``out``; print the reports."""
    for name in make_body_meshes.BODIES:
        _print(f"{name} (slender body)", make_body_meshes.make(name, out / f"{name}.vtu"))
    if with_roi:
        roi_files = [f"{name}_roi.vtu" for name in make_body_meshes.BODIES]
        for name, report in make_roi_meshes.make(out, out, roi_files).items():
            _print(f"{name} (ROI model alone)", report)


def main(argv=None) -> None:
    """Write the meshes into ``--out`` (default: the repository's ``meshes/``) and print reports."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "meshes")
    parser.add_argument("--pelvis-size", type=float, metavar="MM",
                        help=f"only a pelvis with this largest element size (shipped: {make_pelvis_mesh.MESH_SIZE} "
                             f"and {make_pelvis_mesh.FINE_MESH_SIZE} mm)")
    parser.add_argument("--bodies", action="store_true", help="only the slender bodies and their ROI files")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.bodies:
        bodies(args.out)
    elif args.pelvis_size:
        name = f"pelvis_{args.pelvis_size:g}mm.vtu"
        _print(f"{name} (synthetic)", make_pelvis_mesh.make(args.out / name, args.pelvis_size))
    else:
        shipped(args.out)


if __name__ == "__main__":
    main()
