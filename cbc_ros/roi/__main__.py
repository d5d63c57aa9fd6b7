"""``python -m cbc_ros.roi cut FULL (--box LO.. HI.. | --halfspace N.. C | --labels L..) --out ROI.vtu [...]``.

Writes the ROI file and its parameter file (:mod:`.cut`) and prints what it wrote; a bad argument or file ends
with one ``error: ...`` line and exit code 2.  Coordinates are in metres after ``--scale`` (file units -> m), as
every selector of a scene; the ROI file keeps the file's units.
"""
from __future__ import annotations

import argparse
import logging
import sys

from .cut import cut


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m cbc_ros.roi", description=__doc__.split("\n\n")[1])
    sub = ap.add_subparsers(dest="command", required=True)
    c = sub.add_parser("cut", help="cut an ROI model out of a full mesh file")
    c.add_argument("full", help="the full mesh file (any format meshio reads)")
    c.add_argument("--box", nargs="+", type=float, metavar="X", help="lo.. hi.. (m): cells with every node inside")
    c.add_argument("--halfspace", nargs="+", type=float, action="append", default=[], metavar="X",
                   help="n.. c: cells with every node at n . x >= c (m); repeat to intersect")
    c.add_argument("--labels", nargs="+", type=int, metavar="L", help="cells with one of these material labels")
    c.add_argument("--out", required=True, help="the ROI file to write (.vtu)")
    c.add_argument("--params", help="the parameter file to write (default: OUT with .yaml)")
    c.add_argument("--scale", type=float, default=1.0, help="file units -> m (1e-3 for mm); default 1")
    c.add_argument("--label-field", default="", help="cell data with the material labels (default as scene)")
    c.add_argument("--fixed", nargs="+", default=[], metavar="SET", help="node sets held at zero (e.g. bone)")
    c.add_argument("--node-set", action="append", default=[], metavar="SPEC",
                   help="a node set as scene.node_sets writes it ('NAME: KIND ARGS...'); repeatable")
    c.add_argument("--material", nargs=3, action="append", default=[], metavar=("LABEL", "E", "NU"),
                   help="Young's modulus (Pa) and Poisson's ratio of a label; repeat per label (default: "
                   "placeholders 1e4 Pa, 0.49 for every ROI label, marked in the parameter file)")
    c.add_argument("--frame-id", default="roi", help="frame_id of the parameter file; default roi")
    return ap


def main(argv=None) -> int:
    """Run the command; returns the exit code."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="warning: %(message)s")
    if args.box is None and not args.halfspace and args.labels is None:
        print("error: give a selection: --box, --halfspace or --labels", file=sys.stderr)
        return 2
    try:
        materials = {int(k): (float(e), float(nu)) for k, e, nu in args.material} or None
    except ValueError:
        print(f"error: --material {args.material}: each is LABEL (integer) E (Pa) NU", file=sys.stderr)
        return 2
    select = {"box": args.box, "halfspaces": args.halfspace, "labels": args.labels}
    try:
        report = cut(args.full, args.out, select, args.scale, args.label_field, args.fixed, args.node_set,
                     materials, args.params, args.frame_id)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{report['out']}: {report['nodes']} nodes, {report['cells']} cells, {report['interface']} interface, "
          f"{report['fixed']} fixed, labels {report['labels']}; parameters in {report['params']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
