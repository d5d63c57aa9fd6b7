"""Compliance clouds of the coupled padding model (``model: padding``) <-> core objects; no Node.

A padding estimate (:class:`~cbc_ros.core.cbc.padding_fit.PaddingEstimator`) is ``C = sum_k w_k C_k`` over the
condensed virtual paddings of :mod:`cbc_ros.core.cbc.padding`; the dense ``C`` (``(d m)^2`` entries for m
interface nodes) is never sent.  The ``compliance`` cloud carries the moduli only, one point per basis matrix:

- thickness float64 (m): the padding's thickness ``H`` (a fraction of the ROI's median extent times it)
- group uint8: the far-face group held, by :data:`GROUP_CODES`: 1 ``-x``, 2 ``+x``, 3 ``-y``, 4 ``+y``,
  5 ``-z``, 6 ``+z``, 7 ``all`` (held everywhere), 8 ``free`` (held only where the ROI is fixed), and
  the shear-held variants 9..20 ``-x:y``, ``-x:z``, ``+x:y``, ``+x:z``, ``-y:x``, ``-y:z``, ``+y:x``,
  ``+y:z``, ``-z:x``, ``-z:y``, ``+z:x``, ``+z:y`` (group held in that one component); 0 and codes above
  20 are refused
- weight float64 (Pa): the modulus ``w_k >= 0``

and, when the estimate rests on a series floating base (:mod:`cbc_ros.core.cbc.series`), one point per entry
of the lower triangle of ``K_b`` (21 in 3D, 6 in 2D, row by row as ``numpy.tril_indices``): group 21
(``base``), thickness 0, ``entry`` uint8 the entry's index, weight its value (N/m; off-diagonal entries may be
negative).  ``entry`` is 0 on the padding points; a cloud without the field has no base.  The receiver
rebuilds the rigid modes from its own ROI (:func:`~cbc_ros.core.cbc.series.rigid_basis`) and refuses a base
that is not complete, finite, symmetric PSD.

Header: frame_id = the ROI frame (checked), stamp = the newest observation in the estimate.  The same
fields with zero points: "no estimate" (the estimator was reset).  The receiver rebuilds the basis from
its own ROI (:func:`~cbc_ros.core.cbc.padding.cached_basis`, fractions = thickness / median ROI extent), so
both ends must build the same ROI; a thickness or group the rebuilt basis lacks, a basis matrix without
a point, a repeated one, a negative or non-finite weight: :class:`MessageError` naming it.
Parsing is split: :func:`padding_from_cloud` checks the message alone (cheap, in the callback);
:meth:`PaddingEntries.compliance` builds the basis (seconds in 3D) and matches it (on a worker).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbc_ros.core.cbc.compliance import CoupledCompliance
from cbc_ros.core.cbc.padding import THICKNESSES, cached_basis, label_key, median_extent
from cbc_ros.core.cbc.series import base_of, n_rigid, series_compliance
from cbc_ros.core.scene.surface import interface_surface
from .point_cloud import cloud_to_arrays, create_cloud
from .rules import FLOAT, INT, MessageError, check_frame, header_stamp

GROUPS = ("-x", "+x", "-y", "+y", "-z", "+z", "all", "free",
          "-x:y", "-x:z", "+x:y", "+x:z", "-y:x", "-y:z", "+y:x", "+y:z", "-z:x", "-z:y", "+z:x", "+z:y")
#: group label -> uint8 code of the ``group`` field (0 is no group: a zeroed field is refused).
GROUP_CODES = {g: k + 1 for k, g in enumerate(GROUPS)}
BASE_CODE = len(GROUPS) + 1                  # the group code of the series base's entries
RTOL = 1e-9                                  # thicknesses match the rebuilt basis' to this, relative
FRACTIONS = (1e-3, 10.0)                     # accepted thickness / median ROI extent
MAX_THICKNESSES = 4                          # distinct thicknesses per cloud (one basis build each)


def weights_of(comp: CoupledCompliance, labels) -> np.ndarray:
    """The moduli (Pa) of an estimate, in the order of its basis' ``labels``; ValueError if the estimate's
    ``meta['weights_Pa']`` does not name exactly those basis matrices."""
    named = comp.meta.get("weights_Pa")
    keys = [label_key(lb) for lb in labels]
    if not isinstance(named, dict) or sorted(named) != sorted(keys) or len(set(keys)) != len(keys):
        raise ValueError(f"the estimate's weights_Pa ({sorted(named or {})}) do not name the basis matrices "
                         f"{keys} one to one")
    return np.array([named[k] for k in keys], float)


def padding_to_cloud(header, comp: CoupledCompliance | None, labels=()) -> object:
    """Padding compliance cloud: one point per basis label ``(H m, group)`` with its weight; None: no points."""
    Kb = None
    if comp is None:
        labels, w = [], np.zeros(0)
    else:
        if not isinstance(comp, CoupledCompliance):
            raise ValueError(f"a padding cloud needs a coupled compliance, got model {comp.model!r}")
        w = weights_of(comp, labels)
        Kb = base_of(comp.meta, n_rigid(comp.dim))
    thickness = np.array([lb[0] for lb in labels], float)
    group = np.array([GROUP_CODES[lb[1]] for lb in labels], np.int64)
    entry = np.zeros(len(labels), np.int64)
    if Kb is not None:
        tril = Kb[np.tril_indices(len(Kb))]
        thickness, w = np.concatenate([thickness, np.zeros(tril.size)]), np.concatenate([w, tril])
        group = np.concatenate([group, np.full(tril.size, BASE_CODE)])
        entry = np.concatenate([entry, np.arange(tril.size)])
    fields = {"thickness": thickness, "group": group, "weight": w, "entry": entry}
    return create_cloud(header, fields, dtypes={"group": np.uint8, "entry": np.uint8})


@dataclass(frozen=True)
class PaddingEntries:
    """A checked padding cloud: ``thickness`` (k,) m, ``group`` (k,) labels, ``weight`` (k,) Pa, the
    thickness ``fractions`` of the ROI's median extent (distinct, ascending: the basis' key), ``stamp``."""

    thickness: np.ndarray
    group: tuple
    weight: np.ndarray
    fractions: tuple
    stamp: list
    base: np.ndarray | None = None

    def compliance(self, roi) -> CoupledCompliance:
        """The coupled compliance on ``roi``'s padding basis (built here if new, seconds in 3D: call it off
        the query path); MessageError naming a point the basis lacks or a basis matrix no point gives."""
        basis = cached_basis(roi, self.fractions)
        w = np.full(len(basis.labels), np.nan)
        for i, (h, g) in enumerate(zip(self.thickness, self.group)):
            k = next((k for k, (H, G) in enumerate(basis.labels) if G == g and abs(H - h) <= RTOL * abs(H)), None)
            if k is None:
                raise MessageError(f"point {i}: thickness {float(h)!r} m, group {g!r} is not a matrix of this "
                                   f"ROI's padding basis {_names(basis.labels)}")
            w[k] = self.weight[i]
        lack = [basis.labels[k] for k in np.flatnonzero(np.isnan(w))]
        if lack:
            raise MessageError(f"padding cloud lacks basis matrices {_names(lack)} of this ROI's basis")
        meta = {"stamp": list(self.stamp), "weights_Pa": {label_key(lb): float(x) for lb, x in zip(basis.labels, w)}}
        if self.base is not None:
            meta["series_base_N_per_m"] = self.base.tolist()
        return series_compliance(basis, roi.mesh.points, w, self.base, roi.dim, meta,
                                 interface_surface(roi)[0].frame)


def _names(labels) -> list:
    return [(float(H), G) for H, G in labels]


def padding_from_cloud(msg, roi, frame_id: str, allow_empty: bool = False) -> PaddingEntries | None:
    """Checked :class:`PaddingEntries` of a padding compliance cloud (no basis is built: cheap).

    A cloud with the padding fields and no points means "no estimate": None if ``allow_empty``, else
    MessageError.  A non-finite or negative weight, a thickness outside ``FRACTIONS`` of the ROI's median
    extent, an unknown group code, a repeated (thickness, group) pair or more than ``MAX_THICKNESSES``
    distinct thicknesses raise MessageError naming the point and the value.
    """
    check_frame(msg, frame_id)
    cols = cloud_to_arrays(msg, {"thickness": FLOAT, "group": INT, "weight": FLOAT}, {"entry": INT},
                           allow_empty=allow_empty, check_finite=False)
    h, code, w = cols["thickness"], cols["group"], cols["weight"]
    if h.size == 0:
        return None
    on_base = code == BASE_CODE
    base = _base(cols.get("entry"), on_base, h, w, n_rigid(roi.dim)) if on_base.any() else None
    index = np.flatnonzero(~on_base)
    h, code, w = h[index], code[index], w[index]
    extent = median_extent(roi)
    lo, hi = FRACTIONS
    checks = (("group", code, (code < 1) | (code > len(GROUPS)), f"unknown group code (codes: {GROUP_CODES})"),
              ("weight", w, ~np.isfinite(w) | (w < 0), "a modulus must be finite and >= 0 Pa"),
              ("thickness", h, ~(h >= lo * extent) | ~(h <= hi * extent),
               f"must be {lo:g} to {hi:g} times the ROI's median extent {extent:.6g} m"))
    for name, col, bad, rule in checks:
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise MessageError(f"point {index[i]}: field {name!r} = {col[i].item()!r}: {rule}")
    order = np.lexsort((h, code))
    same = (np.diff(code[order]) == 0) & (np.abs(np.diff(h[order])) <= RTOL * h[order][1:])
    if same.any():
        j, i = sorted(index[order[[int(np.flatnonzero(same)[0]), int(np.flatnonzero(same)[0]) + 1]]])
        raise MessageError(f"point {i} repeats point {j}: thickness {cols['thickness'][i].item()!r} m, "
                           f"group {GROUPS[cols['group'][i] - 1]!r}")
    fractions = tuple(sorted({float(f"{x / extent:.12g}") for x in h}))         # 12 digits: 0.5 stays 0.5
    if len(fractions) > MAX_THICKNESSES:
        raise MessageError(f"padding cloud has {len(fractions)} distinct thicknesses; at most {MAX_THICKNESSES} "
                           f"are accepted (each is a basis build)")
    if h.size == 0:
        raise MessageError("padding cloud has base points but no padding point")
    return PaddingEntries(h, tuple(GROUPS[c - 1] for c in code), w, fractions, header_stamp(msg.header), base)


def _base(entry, on_base, thickness, weight, nr: int) -> np.ndarray:
    """The base stiffness K_b of a cloud's base points (module docstring); MessageError naming what is wrong."""
    points = np.flatnonzero(on_base)
    if entry is None:
        raise MessageError(f"point {points[0]}: group {BASE_CODE} (base) needs the field 'entry'")
    size = nr * (nr + 1) // 2
    e, v = entry[points], weight[points]
    for i, x, t in zip(points, e, thickness[points]):
        if not 0 <= x < size:
            raise MessageError(f"point {i}: field 'entry' = {int(x)}: a base entry index must be 0 to {size - 1}")
        if t != 0:
            raise MessageError(f"point {i}: field 'thickness' = {float(t)!r}: base points carry thickness 0")
    if np.unique(e).size != e.size or e.size != size:
        raise MessageError(f"the base needs each of its {size} entries once, got entries {sorted(e.tolist())}")
    if not np.isfinite(v).all():
        i = int(points[np.flatnonzero(~np.isfinite(v))[0]])
        raise MessageError(f"point {i}: field 'weight' = {float(weight[i])!r}: a base entry must be finite")
    Kb = np.zeros((nr, nr))
    Kb[tuple(t[e] for t in np.tril_indices(nr))] = v
    Kb = Kb + np.tril(Kb, -1).T
    try:
        return base_of({"series_base_N_per_m": Kb}, nr)
    except ValueError as exc:
        raise MessageError(f"base: {exc}") from None


def warm_up(roi, thicknesses=THICKNESSES) -> None:
    """Build (and cache on ``roi``) the padding basis the default estimator uses, before a cloud needs it."""
    cached_basis(roi, tuple(thicknesses))
