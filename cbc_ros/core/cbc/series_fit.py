"""The default fit: the padding, and a series floating base (:mod:`.series`) where the data need one.

The padding fit (:mod:`.padding_fit`) explains the observations of compact bodies; on slender ones (an ROI
on a neck, a column, a stalk) it cannot be stiff locally and soft against the interface's rigid motions at
once, and its force answers err by tens of percent.  :class:`SeriesPaddingEstimator` therefore

1. fits the plain padding, exactly as :class:`~.padding_fit.PaddingEstimator` does (same start, same
   iterations: on compact bodies the answer is the padding's);
2. scans one factor s (:data:`SCAN`): moduli ``s theta_pad`` on the base ``K_b = A s / (s - 1)``, ``A = R^T
   C_pad R``, which keeps the padding's rigid-mode stiffness and makes the local response s times stiffer
   (one residual each; the scan stops when the loss rises before any point passes the gate);
3. keeps the padding when every scan point's loss exceeds :data:`SCAN_GATE` times the padding's (a stiffer
   local response at the same global one only makes a compact body's fit worse: on the 3D phantom and the
   pelvis the first scan point's loss is 1.56-4.2 times the padding's), or :data:`SCAN_GATE_BLIND` times it
   where the observations leave no component to measure the noise floor on
   (:func:`~.fit_quality.noise_components` is 0);
4. else fits moduli and base jointly from the best scan point, and from the best point of the same scan
   at the padding fit's own start (equal moduli: the fitted padding can be degenerate, most moduli at the
   floor, and a joint fit from it alone can stop at a base orders of magnitude off), keeping the lower loss
   (Gauss-Newton with geodesic acceleration once
   the base is worth keeping: :func:`~cbc_ros.core.linalg.gauss_newton.geodesic_gauss_newton`), giving up
   early when the run cannot reach the selection threshold; under noise the run carries the base's weak
   prior centred on that start (:meth:`SeriesPaddingEstimator._anchored`), so that the base directions a
   few palpations leave open stay at the padding's rigid-mode stiffness;
5. keeps the base only if its loss above the noise floor is at most :data:`SELECT` times the padding's, and
   the base lowers the loss by at least :data:`MIN_GAIN` times the noise per parameter of the base (a
   significance test: fitting noise alone lowers it by about one noise per parameter).  The noise floor is
   what the displacement rows' noise alone leaves (:func:`~.fit_quality.noise_variance`: the part of the
   observed fields no compliance can explain, times their components); noise-free it is 0, and under noise
   the padding and the base are compared by the misfit the noise does not explain, as they are noise-free.
   The gate of step 3 and the give-up target of step 4 are taken above the same floor.

Probe reaction forces (``Group.GF``, ``HF``, ``ff``: :mod:`cbc_ros.core.observations.stats`), when observed,
add rows ``Phi Gh - H_f Gi`` per probe set, ``Phi = F0 - Psi (V0_a - V_a)`` the probe's reaction to unit
probe fields (``F0 = K_mf X0 + K_mm``, ``Psi = K_mf Z_a S_aa^-1``; probe nodes outside the compliance's
reach), with Jacobian ``-Psi T``; weighted by :func:`~.probe_force.force_factor` (the rule every estimator
that fits forces shares).
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.linalg as sla

from ..linalg.gauss_newton import bounded_gauss_newton, geodesic_gauss_newton
from ..linalg.solve import SolveError
from ..scene.surface import interface_surface
from .compliance import CoupledCompliance
from .fit_quality import fit_quality, noise_components, noise_variance
from .padding import label_key
from .padding_fit import _CEIL, _FLOOR, _RTOL, PaddingEstimator
from .probe_force import DEFAULT_FORCE_WEIGHT, force_factor, force_sums
from .series import SeriesBase, compliance_map, rigid_basis, series_matrix

log = logging.getLogger(__name__)

SCAN = (1.5, 3.0, 10.0, 30.0, 100.0)   # local stiffening factors tried at the padding's rigid-mode stiffness
SCAN_GATE = 1.2      # keep the padding when every scan point's loss is above this times the padding's: the compact
                     # 3D scenes' first scan point is 1.56-4.2x their padding's loss, and a 2D phantom's 1.045x where
                     # the joint fit then lowers the loss 60x (test_series_gate: the gate opens where the base helps)
SCAN_GATE_BLIND = 1.02   # the gate where no component measures the noise floor (a sparse partial layout): both
                     # losses then hold the noise, their ratio is pulled towards 1 (the pelvis seen at its surface or
                     # 30 markers at SNR 20: 1.03-1.14x), and a looser gate would only spend a joint fit that is refused
SELECT = 0.3         # keep the base only if its loss above the noise floor is at most this times the padding's
MIN_GAIN = 4.0       # ... and it lowers the loss by at least this many times the noise per parameter of the base
GIVE_UP = 5.0        # end the joint run when the gap to SELECT x the padding's loss exceeds this many last decreases
RTOL, ATOL = 1e-5, 1e-10   # the joint run's stopping rule (relative; absolute, in units of the normalised loss)
BASE_PRIOR = True    # the joint fit's weak prior on the base (:meth:`SeriesPaddingEstimator._anchored`)
BASE_BOUND = 40.0    # |log| of the base's diagonal factors
SERIES_CEIL = 1e2    # largest modulus with the base, in units of the ROI's mean E: a base makes bone-stiff paddings
                     # unnecessary, and the padding's ceiling (1e6) holds a local minimum with moduli at it


class SeriesPaddingEstimator(PaddingEstimator):
    """The package's default estimator (module docstring): :class:`PaddingEstimator` with a series floating
    base where the data need one.  force_weight: relative weight of the probe forces' misfit when the
    observations carry no sigma (0: forces ignored); base: False never tries the base (the paddings alone,
    with the forces and the quality report).  ``meta['selected']`` says which model was kept."""

    def __init__(self, roi, thicknesses=None, force_weight: float = DEFAULT_FORCE_WEIGHT, base: bool = True,
                 **kwargs):
        super().__init__(roi, **({} if thicknesses is None else {"thicknesses": thicknesses}), **kwargs)
        self.force_weight, self.base = float(force_weight), bool(base)
        self._with_base = False
        self.x = None

    # -- the model -----------------------------------------------------------------------------------
    def _k(self) -> int:
        return len(self._mats)

    def _model(self, x):
        """``(C, N, L)`` at parameters x (N, L None without the base)."""
        Cp = self._E * np.tensordot(x[:self._k()], self._mats, 1)
        if not self._with_base:
            return Cp, None, None
        L, Kb = self._base.stiffness(x[self._k():])
        C, N = series_matrix(Cp, self._base.R, Kb)
        return C, N, L

    def _dC_times(self, Y, N, L):
        """``(p, c, r)``: the derivative of C in each parameter applied to Y (c x r)."""
        if N is None:
            return self._E * (self._mats @ Y)
        R = self._base.R
        D = self._E * (self._mats @ (Y - R @ (N @ Y)))                 # C_k Pi Y
        D = D - N.T @ (R.T @ D)                                        # Pi^T C_k Pi Y
        dK = N.T @ self._base.dK_times(L, N @ Y)                       # N^T dK_b N Y
        return np.concatenate([D, dK])

    # -- residual and Jacobian -----------------------------------------------------------------------
    def _evaluate(self, x, jacobian: bool):
        key = x.tobytes() + bytes([self._with_base])
        if self._last is None or self._last[0] != key:
            try:
                C, N, L = self._model(x)
                solved = []
                for a, j, D, q, V0 in self._systems:
                    whole = j.size == 0
                    factor = sla.cho_factor(D + (C if whole else C[np.ix_(a, a)]), check_finite=False)
                    rhs = q if whole else q - C[np.ix_(a, j)] @ V0[j]
                    solved.append((factor, sla.cho_solve(factor, rhs, check_finite=False)))
            except (np.linalg.LinAlgError, SolveError):
                if self._n_res is None:
                    raise SolveError("K + C is not positive definite at the start") from None
                return np.full(self._n_res, 1e150), (np.zeros((self._n_res, x.size)) if jacobian else None)
            self._last = (key, solved, N, L)
        _, solved, N, L = self._last
        res, Ys = [], []
        for kind, s, scale, *rest in self._rows:
            factor, Va = solved[s]
            a, j, D, q, V0 = self._systems[s]
            if kind == "u":
                B, La, Gh = rest
                res.append(scale * (La - B @ ((V0[a] - Va) @ Gh)).ravel())
            else:
                Psi, F0, Gh, HGi = rest
                res.append(scale * ((F0 - Psi @ (V0[a] - Va)) @ Gh - HGi).ravel())
            if jacobian:
                V = V0.copy()
                V[a] = Va
                Ys.append(V @ Gh)
        if not jacobian:
            return np.concatenate(res), None
        CY_all = self._dC_times(np.hstack(Ys), N, L)                    # the dictionary read once
        jac, col = [], 0
        for (kind, s, scale, M, *_), Y in zip(self._rows, Ys):
            factor, _ = solved[s]
            a, j = self._systems[s][:2]
            CY = CY_all[:, :, col:col + Y.shape[1]]
            col += Y.shape[1]
            if j.size:
                CY = CY[:, a]
            p, c, r = CY.shape
            T = sla.cho_solve(factor, np.ascontiguousarray(CY.transpose(1, 0, 2)).reshape(c, p * r),
                              check_finite=False)
            jac.append(-scale * (M @ T).reshape(-1, p, r).transpose(0, 2, 1).reshape(-1, p))
        return np.concatenate(res), np.concatenate(jac)

    # -- the rows of the fit -------------------------------------------------------------------------
    def _prepare(self):
        """The per-probe-set systems, the residual rows (displacements, then forces) and their constants;
        ``_row_info`` holds ``(probe, constant, weighted yy, informative components)`` per row (the
        leave-one-probe-out split)."""
        basis = self.basis
        P = compliance_map(basis, self.roi.mesh.n_dofs, self.roi.dim)
        self._frame = interface_surface(self.roi)[0].frame
        R = rigid_basis(self.roi.mesh.points, P, self._frame)
        kappa = self._E * float(np.trace(R.T @ self._mats.mean(axis=0) @ R)) / R.shape[1]
        self._base = SeriesBase(R, kappa)
        self._norm = self._stats.norm()
        self._systems, self._rows, self._row_info, self._offset = [], [], [], 0.0
        self._forces_skipped = []
        forces = []
        for probe, groups in self._stats.by_probe().items():
            free, m, Za, X0, a, j, Dm, Sinv, q, V0 = self._geometry(probe)
            s = len(self._systems)
            self._systems.append((a, j, Dm, q, V0))
            for group in groups:
                *_, B, La, _, _, Gh, const = self._reduce(group)
                self._rows.append(("u", s, 1.0 / np.sqrt(self._norm), B, La, Gh))
                self._row_info.append((probe, const / self._norm, group.yy / self._norm,
                                       group.count * group.rows.size * self.roi.dim))
                self._offset += const / self._norm
            with_force = [g for g in groups if g.nf]
            if with_force:
                forces.append((probe, s, with_force))
        self._add_force_rows(forces)
        self._last, self._n_res, self._with_base = None, None, False      # a refit starts from the padding
        self._n_res = self._evaluate(np.full(self._k(), 1.0 / self._k()), False)[0].size
        return basis

    def _add_force_rows(self, forces) -> None:
        """The probe-force rows (module docstring), weighted by :func:`~.probe_force.force_factor`."""
        scale2 = force_factor(self._stats, self.force_weight) / self._norm
        if not forces or scale2 == 0:
            return
        K = self.roi.K
        for probe, s, groups in forces:
            free, m, Za, X0, a, j, Dm, Sinv, q, V0 = self._geometry(probe)
            if np.abs(self._P[:, m]).max() > 0:                         # the compliance acts at the probe
                self._forces_skipped.append(list(probe))
                continue
            G, Hf, ff = force_sums(groups)
            Kmf = K[m][:, free]
            Psi = np.asarray(Kmf @ Za) @ Sinv
            F0 = np.asarray(Kmf @ X0) + K[m][:, m].toarray()
            lam, U = np.linalg.eigh(G)
            keep = lam > 1e-12 * max(lam.max(), 1e-300)
            Gh, Gi = U[:, keep] * np.sqrt(lam[keep]), U[:, keep] / np.sqrt(lam[keep])
            HGi = Hf @ Gi
            const = scale2 * (ff - float(np.sum(HGi * HGi)))
            self._rows.append(("f", s, np.sqrt(scale2), Psi, F0, Gh, HGi))
            self._row_info.append((probe, const, scale2 * ff, sum(g.nf for g in groups) * Gh.shape[0]))
            self._offset += const

    def _loss(self, x) -> float:
        r, _ = self._evaluate(x, False)
        return float(r @ r) + self._offset

    # -- fitting -------------------------------------------------------------------------------------
    def _noise_floor(self) -> tuple:
        """``(s0, floor)``: the noise per weighted component (:func:`~.fit_quality.noise_variance`; the
        significance test of step 5 and the base's prior weigh by it) and the loss (normalised units) the
        displacement rows' noise alone leaves, s0 times their informative components; both 0 noise-free."""
        s0 = noise_variance(self)
        return s0, s0 * sum(info[3] for row, info in zip(self._rows, self._row_info) if row[0] == "u")

    def _anchored(self, anchor, k: int):
        """The joint fit's residual with the base's weak prior (the fit-quality covariance's, +-1 per
        log-parameter: :func:`~.uncertainty.prior_variances`) centred on its start: rows ``sqrt(s0) (x_b -
        anchor_b)`` at the noise per weighted component s0, so that base directions the data do not determine
        stay where the start put them (the padding's own rigid-mode stiffness) instead of wandering with the
        noise; noise-free (s0 = 0) the residual itself."""
        w = np.sqrt(self._floor_unit) if BASE_PRIOR else 0.0
        if w == 0.0:
            return self._evaluate
        a = np.asarray(anchor[k:], float)
        eye = w * np.eye(a.size)

        def evaluate(x, jacobian: bool):
            r, J = self._evaluate(x, jacobian)
            r = np.concatenate([r, w * (x[k:] - a)])
            if J is not None:
                J = np.vstack([J, np.hstack([np.zeros((a.size, k)), eye])])
            return r, J
        return evaluate

    def _bounds(self, k: int, ceil: float):
        nb = self._base.size if self._with_base else 0
        diag = self._base.diagonal[:nb] if nb else np.zeros(0, bool)
        lower = np.concatenate([np.full(k, _FLOOR), np.where(diag, -BASE_BOUND, -np.inf)])
        upper = np.concatenate([np.full(k, ceil), np.where(diag, BASE_BOUND, np.inf)])
        return lower, upper

    def ceiling(self) -> float:
        """The largest modulus (units of the ROI's mean E) of the model last fitted."""
        return SERIES_CEIL if self._with_base else _CEIL

    def _fit_padding(self):
        """Today's padding fit through these rows: ``(theta, loss, iterations, converged)``."""
        self._with_base, self._last = False, None
        k = self._k()
        lower, upper = self._bounds(k, _CEIL)
        theta, it, ok = bounded_gauss_newton(self._evaluate, self._start(k), lower, upper, _RTOL, self.max_iter,
                                             self._offset)
        return theta, self._loss(theta), it, ok

    def _scan(self, theta, gate: float):
        """``[(loss, s, x)]`` of the scan points, best first (empty when the padding's rigid-mode stiffness is
        singular: nothing to scan from).  The scan stops once the loss rises while no point is below ``gate``
        (a compact body: the loss grows with the local stiffening; one residual each spared)."""
        A = self._base.R.T @ self._model(theta)[0] @ self._base.R
        self._with_base, self._last = True, None
        out = []
        for s in SCAN:
            try:
                x = np.concatenate([np.minimum(s * theta, SERIES_CEIL), self._base.params_of(A * s / (s - 1.0))])
            except np.linalg.LinAlgError:
                return []
            out.append((self._loss(x), s, x))
            if len(out) > 1 and out[-1][0] > out[-2][0] and min(c[0] for c in out) > gate:
                break
        return sorted(out, key=lambda c: c[0])

    def _series_starts(self, theta, loss_pad):
        """Starts of the joint fit and whether the gate closed: the best scan point when it passes the gate
        (module docstring, step 3), and then the best point of the same scan at the padding fit's own start
        (step 4); with probe-force rows also the series fit of the displacements alone
        (the scan from a padding fitted to forces too can be flat: its moduli go stiff to match the probe),
        when that passes the gate on the displacements."""
        self._extra_iterations = 0
        floor = self._floor
        factor = SCAN_GATE if noise_components(self) > 0 else SCAN_GATE_BLIND
        gate = floor + factor * (loss_pad - floor)
        scan = self._scan(theta, gate)
        starts = [scan[0][2]] if scan and scan[0][0] <= gate else []
        if starts:                          # also from the padding fit's own start (the fitted padding can be
            self._with_base, self._last = False, None       # degenerate: most moduli at the floor)
            fresh = self._scan(self._start(self._k()), np.inf)
            if fresh:
                starts.append(fresh[0][2])
        if any(r[0] == "f" for r in self._rows):
            rows, info, offset = self._rows, self._row_info, self._offset
            keep = [i for i, r in enumerate(rows) if r[0] == "u"]
            self._rows, self._row_info = [rows[i] for i in keep], [info[i] for i in keep]
            self._offset = sum(info[i][1] for i in keep)
            try:
                th_u, loss_u, it, _ = self._fit_padding()
                gate_u = floor + factor * (loss_u - floor)
                scan_u = self._scan(th_u, gate_u)
                if scan_u and scan_u[0][0] <= gate_u:
                    lower, upper = self._bounds(self._k(), SERIES_CEIL)
                    xu, it_u, _ = geodesic_gauss_newton(self._evaluate, scan_u[0][2], lower, upper, RTOL,
                                                        self.max_iter, self._offset, ATOL,
                                                        geodesic_below=floor + SELECT * (loss_u - floor))
                    starts.append(xu)
                    it += it_u
                self._extra_iterations = it
            finally:
                self._rows, self._row_info, self._offset, self._last = rows, info, offset, None
        return starts, not starts

    def estimate(self) -> CoupledCompliance:
        """Fit (module docstring); raises ValueError with no probe observation."""
        if not self._stats.groups:
            raise ValueError("the padding estimator needs at least one observation with manipulated nodes")
        basis = self._prepare()
        k = self._k()
        theta, loss_pad, iterations, converged = self._fit_padding()
        self._floor_unit, self._floor = self._noise_floor()
        starts, gate_closed = self._series_starts(theta, loss_pad) if self.base else ([], True)
        x, loss, selected = theta, loss_pad, "padding"
        loss_s = None
        if starts:
            floor = self._floor
            target = floor + SELECT * (loss_pad - floor)
            self._with_base, self._last = True, None
            lower, upper = self._bounds(k, SERIES_CEIL)
            runs = []
            for start in starts:
                xs, it, ok = geodesic_gauss_newton(
                    self._anchored(start, k), start, lower, upper, RTOL, self.max_iter, self._offset, ATOL,
                    give_up=lambda i, f, fp: i >= 3 and f > target and f - target > GIVE_UP * (fp - f),
                    geodesic_below=target)
                iterations += it
                runs.append((self._loss(xs), ok, xs))
            loss_s, ok, xs = min(runs, key=lambda c: c[0])
            iterations += self._extra_iterations
            if loss_s <= target and loss_pad - loss_s >= MIN_GAIN * self._base.size * self._floor_unit:
                x, loss, selected, converged = xs, loss_s, "series", ok
        self._with_base, self._last = selected == "series", None
        self.x, self.selected = x, selected
        weights = self._E * x[:k]
        meta = {"estimator": "padding", "selected": selected, "n_observations": self.n_observations,
                "iterations": iterations, "converged": converged, "loss": loss, "loss_padding": loss_pad,
                "loss_series": loss_s, "noise_floor": self._floor,
                "scan_gate_closed": gate_closed,
                "weights_Pa": {label_key(lb): float(w) for lb, w in zip(basis.labels, weights)},
                "force_rows": sum(1 for r in self._rows if r[0] == "f"), "rank_deficient_nodes": []}
        if self._forces_skipped:
            meta["forces_ignored_at_probes"] = self._forces_skipped
        C, N, L = self._model(x)
        if N is not None:
            meta["series_base_N_per_m"] = self._base.stiffness(x[k:])[1].tolist()
        R = self._base.R
        meta["rigid_stiffness_N_per_m"] = np.linalg.eigvalsh(R.T @ C @ R).tolist()
        return CoupledCompliance(basis.nodes, C, self.roi.dim, meta, basis.restriction)

    def quality(self, comp: CoupledCompliance, lopo: bool = True) -> dict:
        """:func:`~.fit_quality.fit_quality` of ``comp`` (this estimator's last estimate), also kept in
        ``comp.meta['fit_quality']``."""
        if self.x is None:
            raise ValueError("fit quality needs an estimate first")
        comp.meta["fit_quality"] = report = fit_quality(self, comp, lopo)
        return report
