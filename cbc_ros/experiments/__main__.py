"""``python -m cbc_ros.experiments {table1,fig3,all,coverage,tracking,forces,uncertainty} --out DIR [options]``: the experiments.

Prints markdown tables (the paper's figures in brackets), writes ``table1.json/.md/.png`` and
``fig3.json/.md/.png`` into DIR (``all``: both), and shows progress on stderr.  ``coverage`` (not part of
``all``) writes ``coverage.json/.md/.png``: the estimators with partial observations (:mod:`.coverage`);
``tracking`` (not part of ``all``) writes ``tracking.json/.md/.png``: change detection when the body
changes mid-stream (:mod:`.tracking`); ``forces`` (not part of ``all``) writes ``forces.json/.md/.png``: force
queries at unobserved sites on every shipped scene (:mod:`.forces`); ``uncertainty`` (not part of ``all``) writes
``uncertainty.json/.md/.png`` (calibration of the predictive uncertainty) and ``uncertainty_policy.json/.md/.png``
(error against the number of palpations for the grid, random and suggested probe policies) (:mod:`.uncertainty`,
:mod:`.probe_policy`).
"""
from __future__ import annotations

import os

# Parallelism is over worker processes (--jobs); multi-threaded BLAS on top of that only oversubscribes
# the cores (measured: 2-4x slower fits on small matrices).  Must be set before numpy is imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from cbc_ros.core.cbc.registry import DEFAULT, ESTIMATORS  # noqa: E402
from cbc_ros.core.scene.interactions import NOISE_MODES  # noqa: E402
from . import coverage, forces, probe_policy, report, scenes, tracking, uncertainty  # noqa: E402
from .fig3 import DEFAULT_MS, fig3  # noqa: E402
from .plots import plot_fig3, plot_table1  # noqa: E402
from .table1 import pelvis_table, phantom_table  # noqa: E402


def _ints(text: str) -> tuple:
    return tuple(int(v) for v in text.split(","))


def _floats(text: str) -> tuple:
    return tuple(float(v) for v in text.split(","))


def _box(text: str):
    v = _floats(text)
    if len(v) % 2:
        raise argparse.ArgumentTypeError(f"a box needs 2 x dim numbers (lo..., hi...), got {text!r}")
    return v[:len(v) // 2], v[len(v) // 2:]


def parser() -> argparse.ArgumentParser:
    """The command-line options (lengths in m)."""
    p = argparse.ArgumentParser(prog="python -m cbc_ros.experiments", description=__doc__.splitlines()[0])
    p.add_argument("what", choices=("table1", "fig3", "all", "coverage", "tracking", "forces", "uncertainty"))
    p.add_argument("--out", type=Path, default=Path("results"), help="output directory")
    p.add_argument("--estimators", type=lambda s: s.split(","), default=None,
                   help=f"comma-separated subset of {','.join(ESTIMATORS)} (default: all registered)")
    p.add_argument("--scenes", type=lambda s: s.split(","), default=None,
                   help="scenes: 2D,3D,pelvis (Table I, coverage, tracking; the default), and slender,stalk "
                        "(uncertainty; default all five)")
    p.add_argument("--snr", type=float, default=20.0)
    p.add_argument("--noise", choices=NOISE_MODES, default="max",
                   help="noise amplitude: max (a = max|u|/SNR, NOTES item 8), rms or node "
                        "(see core.scene.interactions)")
    p.add_argument("--trials", type=int, default=None, help="noise draws per noisy figure (default 10; uncertainty: 20)")
    p.add_argument("--snrs", type=_floats, default=(10.0, 20.0, 50.0), help="uncertainty calibration: SNRs")
    p.add_argument("--part", choices=("calibration", "policy", "all"), default="all", help="uncertainty: which part")
    p.add_argument("--palpations", type=int, default=12, help="uncertainty policy: palpations per sequence")
    p.add_argument("--merge", type=Path, nargs="+", default=None,
                   help="uncertainty: merge these uncertainty.json files of calibration runs split by scene or "
                        "SNR (same seed and trials), or these uncertainty_policy.json files of policy runs split by "
                        "scene (a later file's scene replaces an earlier one's), into --out, computing nothing")
    p.add_argument("--policy-draws", type=int, default=3,
                   help="uncertainty policy: noise draws at SNR 20")
    p.add_argument("--random-draws", type=int, default=3, help="uncertainty policy: site draws of the random policy")
    p.add_argument("--directions", choices=("grid", "ring", "both"), default="grid",
                   help="forces: observed palpation directions, the paper's grid, a ring round the up "
                        "axis and a push (writes forces_ring.*), or both (the grid's, then the ring's it lacks; "
                        "forces_both.*)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="worker processes")
    p.add_argument("--nu", type=float, default=0.49, help="Poisson's ratio (all scenes)")
    p.add_argument("--mesh2d", default=None, help="2D phantom mesh file (mm) or 'box' (default meshes/phantom2d.vtu)")
    p.add_argument("--div2d", type=_ints, default=(21, 24), help="2D box_mesh divisions (with --mesh2d box)")
    p.add_argument("--roi2d", type=_box, default=((0.04, 0.08), (0.10, 0.16)), help="2D ROI box (with box mesh)")
    p.add_argument("--plane", choices=("stress", "strain"), default="stress", help="2D plane model")
    p.add_argument("--div3d", type=_ints, default=(14, 14, 16), help="3D phantom divisions")
    p.add_argument("--roi3d", type=_box, default=((0.04, 0.04, 0.08), (0.10, 0.10, 0.16)), help="3D ROI box")
    p.add_argument("--pelvis-mesh", default=None, help="pelvis mesh file (mm; default meshes/pelvis.vtu)")
    p.add_argument("--M", type=int, default=3, help="2D observation directions for Table I")
    p.add_argument("--eval2d", type=int, default=7, help="2D evaluation directions")
    p.add_argument("--mn3d", type=_ints, default=(3, 3), help="3D observation/evaluation grid m,n")
    p.add_argument("--fig3-M", type=_ints, default=DEFAULT_MS, help="Fig. 3 values of M")
    p.add_argument("--layouts", type=lambda s: s.split(","), default=list(coverage.LAYOUTS),
                   help=f"coverage layouts (default {','.join(coverage.LAYOUTS)})")
    p.add_argument("--calibration", type=int, default=2000,
                   help="tracking: stationary observations of the false-alarm calibration (0: skip)")
    p.add_argument("--refit-every", type=int, default=50, help="tracking calibration: refit period")
    return p


def write_outputs(out: Path, name: str, text: str, doc, plot) -> None:
    """Print ``text`` and write ``name``.md (it), .json (``doc``) and .png (``plot(doc, path)``) into ``out``."""
    print(text, flush=True)
    (out / f"{name}.md").write_text(text, encoding="utf-8")
    report.write_json(out / f"{name}.json", doc)
    plot(doc, out / f"{name}.png")


def run_table1(a, est) -> dict:
    """Table I(A) on the chosen phantoms and Table I(B) on the pelvis; returns the JSON document."""
    tables, pelvis = {}, None
    if "2D" in a.scenes:
        exp = scenes.phantom2d(a.mesh2d, divisions=a.div2d, roi_box=a.roi2d, nu=a.nu, plane=a.plane)
        tables["2D"] = phantom_table(exp, est, a.snr, a.trials, a.seed, a.jobs, (a.M,), (a.eval2d,),
                                      noise=a.noise)
    if "3D" in a.scenes:
        exp = scenes.phantom3d(divisions=a.div3d, roi_box=a.roi3d, nu=a.nu)
        tables["3D"] = phantom_table(exp, est, a.snr, a.trials, a.seed, a.jobs, a.mn3d, a.mn3d, noise=a.noise)
    if "pelvis" in a.scenes:
        pelvis = pelvis_table(scenes.pelvis(a.pelvis_mesh, nu=a.nu), est, jobs=a.jobs)
    checks = report.acceptance(tables, pelvis)
    md = []
    if tables:
        md += ["### Table I(A): average error delta (%), ours (paper)", "", report.table_a_markdown(tables), ""]
    if pelvis:
        md += ["### Table I(B): synthetic male pelvis, ours (paper)", "", report.table_b_markdown(pelvis), ""]
    diffs = report.differences(tables, pelvis)
    md += [f"### Acceptance (default estimator: {DEFAULT})", "", report.acceptance_markdown(checks), ""]
    md += ["### Differences from the paper larger than a third of its figure", "", report.differences_markdown(diffs), ""]
    text = "\n".join(md)
    print(text, flush=True)
    (a.out / "table1.md").write_text(text, encoding="utf-8")
    doc = {"A": tables, "B": pelvis, "acceptance": checks, "differences": diffs, "default_estimator": DEFAULT}
    report.write_json(a.out / "table1.json", doc)
    plot_table1(tables, pelvis, a.out / "table1.png")
    return doc


def run_fig3(a, est) -> dict:
    """Fig. 3 on the 2D phantom; returns the JSON document."""
    exp = scenes.phantom2d(a.mesh2d, divisions=a.div2d, roi_box=a.roi2d, nu=a.nu, plane=a.plane)
    res = fig3(exp, a.fig3_M, est, a.snr, a.trials, a.seed, a.jobs, (a.eval2d,), noise=a.noise)
    text = "### Fig. 3: 2D error delta (%) against the number of observations M\n\n" + report.fig3_markdown(res)
    write_outputs(a.out, "fig3", text, res, plot_fig3)
    return res


def run_coverage(a, est) -> dict:
    """The coverage experiment on the chosen scenes; returns the JSON document."""
    p2 = scenes.phantom2d(a.mesh2d, divisions=a.div2d, roi_box=a.roi2d, nu=a.nu, plane=a.plane) \
        if "2D" in a.scenes else None
    p3 = scenes.phantom3d(divisions=a.div3d, roi_box=a.roi3d, nu=a.nu) if "3D" in a.scenes else None
    pv = scenes.pelvis(a.pelvis_mesh, nu=a.nu) if "pelvis" in a.scenes else None
    doc = coverage.coverage(coverage.cases(p2, p3, pv), est, a.layouts, a.snr, a.trials, a.seed, a.jobs)
    text = ("### Coverage: error (% of d0, noise-free / SNR mean) against the observed layout\n\n"
            + coverage.markdown(doc))
    write_outputs(a.out, "coverage", text, doc, coverage.plot)
    return doc


def run_tracking(a, est) -> dict:
    """The tracking experiment on the 3D phantom and the pelvis (default estimator); the JSON document."""
    sc = {}
    if "3D" in a.scenes:
        sc["3D"] = scenes.phantom3d(divisions=a.div3d, roi_box=a.roi3d, nu=a.nu)
    if "pelvis" in a.scenes:
        sc["pelvis"] = scenes.pelvis(a.pelvis_mesh, nu=a.nu)
    doc = tracking.tracking(sc, a.snr, a.seed, a.jobs)
    if a.calibration and "3D" in sc:
        doc["calibration"] = tracking.calibrate(sc["3D"], a.calibration, a.refit_every, a.snr, a.seed)
    text = "### Tracking: recovery after a change of the body, SNR %g\n\n" % a.snr + tracking.markdown(doc)
    write_outputs(a.out, "tracking", text, doc, tracking.plot)
    return doc


def run_forces(a, est) -> dict:
    """Force queries at unobserved sites on every shipped scene (:mod:`.forces`); the JSON document."""
    names = est or list(ESTIMATORS)
    results = []
    for factory in forces_scenes(a):
        exp = factory()
        print(f"forces: {exp.name} ...", file=sys.stderr, flush=True)
        results.append(forces.run(exp, names, a.snr, min(a.trials, 3), a.seed, directions=a.directions))
    text = forces.markdown(results, a.directions)
    write_outputs(a.out, "forces" if a.directions == "grid" else f"forces_{a.directions}", text, results,
                  forces.plot)
    return results


def run_uncertainty(a, est) -> dict:
    """Calibration of the predictive uncertainty and the probe policies on the chosen scenes
    (:mod:`.uncertainty`); the JSON documents (written after every scene)."""
    if a.merge:
        docs = [json.loads(f.read_text(encoding="utf-8")) for f in a.merge]
        if all("checks" in d for d in docs):                 # probe-policy documents
            pol = probe_policy.merge(docs)
            write_outputs(a.out, "uncertainty_policy", probe_policy.policy_markdown(pol), pol, probe_policy.policy_plot)
            return {"policy": pol}
        if any("checks" in d for d in docs):
            raise SystemExit("--merge takes calibration documents or policy documents, not both")
        cal = uncertainty.merge(docs)
        write_outputs(a.out, "uncertainty", uncertainty.calibration_markdown(cal), cal, uncertainty.calibration_plot)
        return {"calibration": cal}
    factories = dict(zip(SHIPPED, forces_scenes(a)))
    unknown = sorted(set(a.scenes) - set(factories))
    if unknown:
        raise SystemExit(f"unknown scene(s) {unknown}; choose from {list(factories)}")
    cal = {"k_grid": uncertainty.K_GRID, "snr_keys": ["noise-free"] + [f"SNR {v:g}" for v in a.snrs],
           "trials": a.trials, "seed": a.seed, "scenes": []}
    pol = {"count": a.palpations, "draws": a.policy_draws, "random_draws": a.random_draws, "seed": a.seed,
           "scenes": [], "checks": []}
    for name in a.scenes:
        exp = factories[name]()
        if a.part in ("calibration", "all"):
            uncertainty.log(f"uncertainty calibration: {exp.name} ...")
            done = list(cal["scenes"])

            def partial(res, done=done):
                cal["scenes"] = done + [res]
                write_outputs(a.out, "uncertainty", uncertainty.calibration_markdown(cal), cal,
                              uncertainty.calibration_plot)
            partial(uncertainty.calibration(exp, a.snrs, a.trials, a.seed, jobs=a.jobs, partial=partial))
        if a.part in ("policy", "all"):
            uncertainty.log(f"uncertainty policy: {exp.name} ...")
            pol["scenes"].append(probe_policy.policy(exp, a.palpations, (None, 20.0), a.policy_draws,
                                                    a.random_draws, a.seed, a.jobs))
            pol["checks"] = probe_policy.policy_checks(pol)
            write_outputs(a.out, "uncertainty_policy", probe_policy.policy_markdown(pol), pol, probe_policy.policy_plot)
    return {"calibration": cal, "policy": pol}


SHIPPED = ("2D", "3D", "pelvis", "slender", "stalk")             # the order of forces_scenes


def forces_scenes(a) -> list:
    """Factories of every shipped scene (the options' meshes and sizes)."""
    return [lambda: scenes.phantom2d(a.mesh2d, divisions=a.div2d, roi_box=a.roi2d, nu=a.nu, plane=a.plane),
            lambda: scenes.phantom3d(divisions=a.div3d, roi_box=a.roi3d, nu=a.nu),
            lambda: scenes.pelvis(a.pelvis_mesh, nu=a.nu), scenes.slender, scenes.stalk]


def main(argv=None) -> int:
    """Run the chosen experiments; returns the process exit code."""
    a = parser().parse_args(argv)
    est = a.estimators
    if est is not None:
        unknown = sorted(set(est) - set(ESTIMATORS))
        if unknown:
            print(f"unknown estimator(s) {unknown}; choose from {sorted(ESTIMATORS)}", file=sys.stderr)
            return 2
    if a.scenes is None:
        a.scenes = list(SHIPPED) if a.what == "uncertainty" else ["2D", "3D", "pelvis"]
    if a.trials is None:
        a.trials = 20 if a.what == "uncertainty" else 10
    a.out.mkdir(parents=True, exist_ok=True)
    timings = {}
    for name, fn in (("table1", run_table1), ("fig3", run_fig3), ("coverage", run_coverage),
                     ("tracking", run_tracking), ("forces", run_forces), ("uncertainty", run_uncertainty)):
        if a.what == name or (a.what == "all" and name not in ("coverage", "tracking", "forces", "uncertainty")):
            start = time.perf_counter()
            print(f"{name}: running ...", file=sys.stderr, flush=True)
            fn(a, est)
            timings[name] = time.perf_counter() - start
            print(f"{name}: done in {timings[name]:.1f} s", file=sys.stderr, flush=True)
    if not a.merge:                                     # a merge times nothing, and its argv names input files
        report.write_json(a.out / "timings.json", {"seconds": timings, "jobs": a.jobs, "argv": sys.argv[1:]})
    return 0


if __name__ == "__main__":
    sys.exit(main())
