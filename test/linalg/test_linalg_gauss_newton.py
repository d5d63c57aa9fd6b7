"""The bounded Gauss-Newton: exact on linear problems with active bounds, converges on a nonlinear one."""
import numpy as np
import scipy.optimize as so

from cbc_ros.core.linalg.gauss_newton import bounded_gauss_newton


def test_linear_problem_with_active_bounds_is_solved_exactly():
    rng = np.random.default_rng(0)
    A, b = rng.standard_normal((40, 6)), rng.standard_normal(40)
    lower, upper = np.zeros(6), np.full(6, 0.3)
    x, iterations, converged = bounded_gauss_newton(lambda x, jac: (A @ x - b, A if jac else None),
                                                    np.full(6, 0.1), lower, upper, 1e-12, 50)
    ref = so.lsq_linear(A, b, bounds=(lower, upper), method="bvls").x
    assert converged and np.allclose(x, ref, atol=1e-10)
    assert np.all(x >= lower) and np.all(x <= upper) and np.any(x == 0.0)


def test_nonlinear_fit_of_decay_rates_converges_to_the_truth():
    t = np.linspace(0.0, 3.0, 30)
    truth = np.array([1.5, 0.4])
    y = np.exp(-truth[0] * t) + np.exp(-truth[1] * t)

    def evaluate(x, jac):
        r = np.exp(-x[0] * t) + np.exp(-x[1] * t) - y
        J = np.stack([-t * np.exp(-x[0] * t), -t * np.exp(-x[1] * t)], axis=1) if jac else None
        return r, J

    x, iterations, converged = bounded_gauss_newton(evaluate, np.array([3.0, 0.1]), np.zeros(2), np.full(2, 10.0),
                                                    1e-14, 100)
    assert converged and iterations < 100 and np.allclose(x, truth, rtol=1e-6)


def test_the_iteration_bound_is_reported_as_not_converged():
    t = np.linspace(0.0, 3.0, 30)
    evaluate = lambda x, jac: (np.exp(-x[0] * t) - np.exp(-2.0 * t), (-t * np.exp(-x[0] * t))[:, None] if jac else None)
    x, iterations, converged = bounded_gauss_newton(evaluate, np.array([0.01]), np.zeros(1), np.full(1, 10.0),
                                                    0.0, 1)
    assert iterations == 1 and not converged
