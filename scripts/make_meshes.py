"""Regenerate the shipped meshes ``meshes/pelvis.vtu`` and ``meshes/phantom2d.vtu`` with gmsh.

Usage: ``python scripts/make_meshes.py [--out DIR]``.  Development only: needs gmsh (the package
reads the results with meshio).  gmsh runs single-threaded with a fixed seed, so a rerun writes the
same files.  Prints node/cell counts and quality figures for both meshes.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import make_pelvis_mesh
import make_phantom2d_mesh
from meshgen_common import ROOT


def _print(name: str, report: dict) -> None:
    print(f"{name}:")
    for key, value in report.items():
        print(f"  {key:30s} {value:.4g}" if isinstance(value, float) else f"  {key:30s} {value}")


def main(argv=None) -> None:
    """Write both meshes into ``--out`` (default: the repository's ``meshes/``) and print reports."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "meshes")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    _print("pelvis (synthetic)", make_pelvis_mesh.make(args.out / "pelvis.vtu"))
    _print("phantom2d", make_phantom2d_mesh.make(args.out / "phantom2d.vtu"))


if __name__ == "__main__":
    main()
