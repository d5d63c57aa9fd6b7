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

When the estimate carries the predictive uncertainty's parameter covariance (``meta['uncertainty']
['covariance']``, :mod:`cbc_ros.core.cbc.fit_quality`) and the sender asks for it, the cloud adds one point per
entry of that covariance's lower triangle: group 22 (``covariance``), thickness 0, ``entry`` uint8 the row,
``column`` uint8 the column (``column <= entry``), weight the value (Pa^2, Pa N/m or (N/m)^2).  Its rows
and columns are the cloud's own parameters, numbered: the padding points in the order they appear in the
cloud (0 .. k-1; base and covariance points not counted), then the base entries by ``entry`` (k + entry).
The estimator sends its padding points in the order of its basis' labels, so there the numbering is the
covariance's own.  At most 256 parameters; the field ``column`` (0 on the other points) is there only when
the cloud carries a covariance, so clouds without one keep the layout above.  The receiver refuses an
incomplete, repeated, upper-triangle, non-finite or not positive semi-definite covariance (its correlation
matrix's smallest eigenvalue below ``-PSD_TOL``), or one without the fields, naming the point and the value,
and puts it into ``meta['uncertainty']['covariance']`` in the order of its own basis' labels (the padding points
matched to its labels, rows and columns permuted alike), the base entries after them.  A cloud without
covariance points has no covariance.  With the covariance, the estimate's palpation model-error terms
(``meta['uncertainty']['palpation']``, :mod:`cbc_ros.core.cbc.uncertainty`) when it has them: group 23
(``palpation``), thickness 0, ``entry`` 0 the spread scale and 1 the interface relative error, ``column`` 0,
weight the value (>= 0, no unit).  The receiver refuses them without a covariance, repeated or incomplete.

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
from cbc_ros.core.cbc.uncertainty import palpation_terms
from cbc_ros.core.scene.surface import interface_surface
from .point_cloud import cloud_to_arrays, create_cloud
from .rules import FLOAT, INT, MessageError, check_frame, header_stamp

GROUPS = ("-x", "+x", "-y", "+y", "-z", "+z", "all", "free",
          "-x:y", "-x:z", "+x:y", "+x:z", "-y:x", "-y:z", "+y:x", "+y:z", "-z:x", "-z:y", "+z:x", "+z:y")
#: group label -> uint8 code of the ``group`` field (0 is no group: a zeroed field is refused).
GROUP_CODES = {g: k + 1 for k, g in enumerate(GROUPS)}
BASE_CODE = len(GROUPS) + 1                  # the group code of the series base's entries
COVARIANCE_CODE = BASE_CODE + 1              # the group code of the parameter covariance's entries
PALPATION_CODE = COVARIANCE_CODE + 1         # the group code of a palpation answer's two model-error terms
MAX_PARAMETERS = 256                         # rows of a covariance the uint8 fields entry and column can name
PSD_TOL = 1e-9                               # a covariance's correlation matrix may go this far below 0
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


def padding_to_cloud(header, comp: CoupledCompliance | None, labels=(), covariance: bool = True) -> object:
    """Padding compliance cloud: one point per basis label ``(H m, group)`` with its weight, the series base's
    entries, and (``covariance`` and the estimate carries one) the covariance's lower triangle (module
    docstring; the covariance in the order of ``labels``, as :func:`~cbc_ros.core.cbc.fit_quality.fit_quality`
    writes it for the estimator's basis); None: no points."""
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
    S = covariance_of(comp, entry.size) if covariance and comp is not None else None
    if S is not None:                   # the covariance's lower triangle, then the palpation terms if any
        row, col = np.tril_indices(len(S))
        code, value = np.full(row.size, COVARIANCE_CODE), S[row, col]
        pal = (comp.meta.get("uncertainty") or {}).get("palpation")
        if pal is not None:
            row, col = np.append(row, [0, 1]), np.append(col, [0, 0])
            code, value = np.append(code, [PALPATION_CODE] * 2), np.append(value, palpation_terms(pal))
        fields = {"thickness": np.concatenate([thickness, np.zeros(row.size)]),
                  "group": np.concatenate([group, code]),
                  "weight": np.concatenate([w, value]), "entry": np.concatenate([entry, row]),
                  "column": np.concatenate([np.zeros(entry.size, np.int64), col])}
    return create_cloud(header, fields, dtypes={"group": np.uint8, "entry": np.uint8, "column": np.uint8}
                        if S is not None else {"group": np.uint8, "entry": np.uint8})


def covariance_of(comp: CoupledCompliance, p: int) -> np.ndarray | None:
    """The estimate's parameter covariance (p x p, symmetrised), None without one; ValueError when it is not a
    finite p x p matrix or p exceeds :data:`MAX_PARAMETERS`."""
    cov = (comp.meta.get("uncertainty") or {}).get("covariance")
    if cov is None:
        return None
    S = np.asarray(cov, float)
    if S.shape != (p, p) or not np.isfinite(S).all():
        raise ValueError(f"the estimate's covariance must be a finite {p} x {p} matrix (its moduli and base "
                         f"entries), got shape {S.shape}")
    if p > MAX_PARAMETERS:
        raise ValueError(f"a covariance of {p} parameters cannot be sent: at most {MAX_PARAMETERS}")
    return 0.5 * (S + S.T)


@dataclass(frozen=True)
class PaddingEntries:
    """A checked padding cloud: ``thickness`` (k,) m, ``group`` (k,) labels, ``weight`` (k,) Pa, the
    thickness ``fractions`` of the ROI's median extent (distinct, ascending: the basis' key), ``stamp``, the
    series ``base`` K_b and the parameter ``covariance`` (None: none in the cloud)."""

    thickness: np.ndarray
    group: tuple
    weight: np.ndarray
    fractions: tuple
    stamp: list
    base: np.ndarray | None = None
    covariance: np.ndarray | None = None     # over the cloud's parameters, in its order (module docstring)
    palpation: tuple | None = None           # a palpation answer's model-error terms (module docstring)

    def compliance(self, roi) -> CoupledCompliance:
        """The coupled compliance on ``roi``'s padding basis (built here if new, seconds in 3D: call it off
        the query path); MessageError naming a point the basis lacks or a basis matrix no point gives."""
        basis = cached_basis(roi, self.fractions)
        w = np.full(len(basis.labels), np.nan)
        at = np.zeros(self.thickness.size, np.int64)          # the basis label of every padding point
        for i, (h, g) in enumerate(zip(self.thickness, self.group)):
            k = next((k for k, (H, G) in enumerate(basis.labels) if G == g and abs(H - h) <= RTOL * abs(H)), None)
            if k is None:
                raise MessageError(f"point {i}: thickness {float(h)!r} m, group {g!r} is not a matrix of this "
                                   f"ROI's padding basis {_names(basis.labels)}")
            w[k], at[i] = self.weight[i], k
        lack = [basis.labels[k] for k in np.flatnonzero(np.isnan(w))]
        if lack:
            raise MessageError(f"padding cloud lacks basis matrices {_names(lack)} of this ROI's basis")
        meta = {"stamp": list(self.stamp), "weights_Pa": {label_key(lb): float(x) for lb, x in zip(basis.labels, w)}}
        if self.base is not None:
            meta["series_base_N_per_m"] = self.base.tolist()
        if self.covariance is not None:                        # rows and columns into the basis' order
            order = np.concatenate([at, at.size + np.arange(len(self.covariance) - at.size)])
            S = np.empty_like(self.covariance)
            S[np.ix_(order, order)] = self.covariance
            meta["uncertainty"] = {"covariance": S.tolist()}
            if self.palpation is not None:
                meta["uncertainty"]["palpation"] = list(self.palpation)
        return series_compliance(basis, roi.mesh.points, w, self.base, roi.dim, meta,
                                 interface_surface(roi)[0].frame)


def _names(labels) -> list:
    return [(float(H), G) for H, G in labels]


def padding_from_cloud(msg, roi, frame_id: str, allow_empty: bool = False) -> PaddingEntries | None:
    """Checked :class:`PaddingEntries` of a padding compliance cloud (no basis is built: cheap).

    A cloud with the padding fields and no points means "no estimate": None if ``allow_empty``, else
    MessageError.  A malformed base or covariance (module docstring), a non-finite or negative weight, a
    thickness outside ``FRACTIONS`` of the ROI's median extent, an unknown group code, a repeated (thickness,
    group) pair or more than ``MAX_THICKNESSES`` distinct thicknesses raise MessageError naming the point and
    the value.
    """
    check_frame(msg, frame_id)
    cols = cloud_to_arrays(msg, {"thickness": FLOAT, "group": INT, "weight": FLOAT}, {"entry": INT, "column": INT},
                           allow_empty=allow_empty, check_finite=False)
    h, code, w = cols["thickness"], cols["group"], cols["weight"]
    if h.size == 0:
        return None
    on_base, on_cov, on_pal = code == BASE_CODE, code == COVARIANCE_CODE, code == PALPATION_CODE
    base = _base(cols.get("entry"), on_base, h, w, n_rigid(roi.dim)) if on_base.any() else None
    pal = _palpation(cols, on_pal, on_cov.any()) if on_pal.any() else None
    index = np.flatnonzero(~on_base & ~on_cov & ~on_pal)
    h, code, w = h[index], code[index], w[index]
    extent = median_extent(roi)
    lo, hi = FRACTIONS
    checks = (("group", code, (code < 1) | (code > len(GROUPS)), f"unknown group code (codes: {GROUP_CODES})"),
              ("weight", w, ~np.isfinite(w) | (w < 0), "a modulus must be finite and >= 0 Pa"),
              ("thickness", h, ~(h >= lo * extent) | ~(h <= hi * extent),
               f"must be {lo:g} to {hi:g} times the ROI's median extent {extent:.6g} m"))
    _refuse(checks, index)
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
        raise MessageError("padding cloud has base or covariance points but no padding point")
    cov = _covariance(cols, on_cov, h.size + int(on_base.sum())) if on_cov.any() else None
    return PaddingEntries(h, tuple(GROUPS[c - 1] for c in code), w, fractions, header_stamp(msg.header), base, cov,
                          pal)


def _refuse(checks, points) -> None:
    """MessageError naming the first bad value of ``checks`` ``(field name, values, bad mask, rule)``, the
    values those of the cloud's ``points``."""
    for name, col, bad, rule in checks:
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise MessageError(f"point {points[i]}: field {name!r} = {col[i].item()!r}: {rule}")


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


def _palpation(cols, on_pal, with_covariance: bool) -> tuple:
    """The two palpation terms of a cloud's palpation points (module docstring); MessageError naming what is wrong."""
    points = np.flatnonzero(on_pal)
    if not with_covariance:
        raise MessageError(f"point {points[0]}: group {PALPATION_CODE} (palpation) needs the covariance's points")
    if "entry" not in cols:
        raise MessageError(f"point {points[0]}: group {PALPATION_CODE} (palpation) needs the field 'entry'")
    e, v, t = cols["entry"][points], cols["weight"][points], cols["thickness"][points]
    checks = (("entry", e, (e < 0) | (e > 1), "a palpation term's entry must be 0 (spread scale) or 1 (interface "
                                              "relative error)"),
              ("thickness", t, t != 0, "palpation points carry thickness 0"),
              ("weight", v, ~np.isfinite(v) | (v < 0), "a palpation term must be finite and >= 0"))
    _refuse(checks, points)
    if sorted(e.tolist()) != [0, 1]:
        raise MessageError(f"the palpation terms need entries 0 and 1 once each, got entries {sorted(e.tolist())}")
    return float(v[e == 0][0]), float(v[e == 1][0])


def _covariance(cols, on_cov, p: int) -> np.ndarray:
    """The p x p covariance of a cloud's covariance points (module docstring); MessageError naming what is wrong."""
    points = np.flatnonzero(on_cov)
    for name in ("entry", "column"):
        if name not in cols:
            raise MessageError(f"point {points[0]}: group {COVARIANCE_CODE} (covariance) needs the field {name!r}")
    r, c, v, t = cols["entry"][points], cols["column"][points], cols["weight"][points], cols["thickness"][points]
    checks = (("entry", r, r >= p, f"a covariance row must be 0 to {p - 1} (the cloud has {p} parameters)"),
              ("column", c, (c < 0) | (c > r), "a covariance column must be 0 to the row's 'entry' (lower triangle)"),
              ("thickness", t, t != 0, "covariance points carry thickness 0"),
              ("weight", v, ~np.isfinite(v), "a covariance entry must be finite"))
    _refuse(checks, points)
    S = np.full((p, p), np.nan)
    S[r, c] = v
    seen = np.zeros((p, p), np.int64)
    np.add.at(seen, (r, c), 1)
    lower = np.tril(np.ones((p, p), bool))
    if (seen[lower] != 1).any():
        twice, lack = np.argwhere(seen > 1), np.argwhere(lower & (seen == 0))
        raise MessageError(f"the covariance needs each of its {p * (p + 1) // 2} lower-triangle entries once, got "
                           f"{points.size} points (repeated (entry, column): {twice[:3].tolist()}, missing: "
                           f"{lack[:3].tolist()})")
    S = np.where(lower, S, S.T)
    d = np.diag(S)
    if (d < 0).any():
        i = int(np.flatnonzero(d < 0)[0])
        at = points[np.flatnonzero((r == i) & (c == i))[0]]
        raise MessageError(f"point {at}: field 'weight' = {float(d[i])!r}: a variance (entry = column = {i}) "
                           "must be >= 0")
    s = 1.0 / np.sqrt(np.where(d > 0, d, 1.0))
    low = float(np.linalg.eigvalsh(s[:, None] * S * s[None, :]).min())
    if low < -PSD_TOL:
        raise MessageError(f"the covariance is not positive semi-definite: its correlation matrix has eigenvalue "
                           f"{low:.3g} (below -{PSD_TOL:g})")
    return S


def warm_up(roi, thicknesses=THICKNESSES) -> None:
    """Build (and cache on ``roi``) the padding basis the default estimator uses, before a cloud needs it."""
    cached_basis(roi, tuple(thicknesses))
