"""Materials: Lame parameters and Voigt elasticity matrices against the engineering-constant formulas."""
import numpy as np
import pytest

from cbc_ros.core.fem.materials import Material, as_materials, elasticity_matrix, lame_parameters

CASES = [(1.0e4, 0.3), (2.5e9, 0.0), (7.0e3, 0.49), (1.0, -0.5)]


def compliance_3d(E, nu):
    """Voigt compliance (xx, yy, zz, yz, xz, xy) with engineering shear strains."""
    S = np.full((3, 3), -nu / E)
    np.fill_diagonal(S, 1.0 / E)
    G = E / (2 * (1 + nu))
    return np.block([[S, np.zeros((3, 3))], [np.zeros((3, 3)), np.eye(3) / G]])


@pytest.mark.parametrize("E,nu", CASES)
def test_lame_parameters_reproduce_engineering_constants(E, nu):
    lam, mu = lame_parameters(E, nu)
    assert mu * (3 * lam + 2 * mu) / (lam + mu) == pytest.approx(E, rel=1e-12)   # E from (lambda, mu)
    assert lam / (2 * (lam + mu)) == pytest.approx(nu, rel=1e-12, abs=1e-15)    # nu from (lambda, mu)


@pytest.mark.parametrize("E,nu", CASES)
def test_3d_elasticity_inverts_the_compliance(E, nu):
    D = elasticity_matrix(E, nu, 3)
    assert np.allclose(D @ compliance_3d(E, nu), np.eye(6), rtol=0, atol=1e-12)
    assert np.array_equal(D, D.T)


@pytest.mark.parametrize("E,nu", CASES)
def test_plane_strain_is_the_in_plane_block_of_3d(E, nu):
    # eps_zz = eps_yz = eps_xz = 0: sigma_(xx, yy, xy) = D3[(0, 1, 5), (0, 1, 5)] eps_(xx, yy, xy).
    idx = [0, 1, 5]
    assert np.allclose(elasticity_matrix(E, nu, 2, "strain"), elasticity_matrix(E, nu, 3)[np.ix_(idx, idx)],
                       rtol=1e-13, atol=0)


@pytest.mark.parametrize("E,nu", CASES)
def test_plane_stress_inverts_the_in_plane_compliance(E, nu):
    # sigma_zz = sigma_yz = sigma_xz = 0: eps_(xx, yy, xy) = S3[(0, 1, 5), (0, 1, 5)] sigma_(xx, yy, xy).
    idx = [0, 1, 5]
    S = compliance_3d(E, nu)[np.ix_(idx, idx)]
    D = elasticity_matrix(E, nu, 2, "stress")
    assert np.allclose(D @ S, np.eye(3), rtol=0, atol=1e-12)
    textbook = E / (1 - nu ** 2) * np.array([[1, nu, 0], [nu, 1, 0], [0, 0, (1 - nu) / 2]])
    assert np.allclose(D, textbook, rtol=1e-13, atol=0)


@pytest.mark.parametrize("E,nu", CASES)
def test_plane_strain_equals_plane_stress_with_effective_constants(E, nu):
    # Plane strain with (E, nu) is plane stress with E* = E / (1 - nu^2), nu* = nu / (1 - nu).
    E_star, nu_star = E / (1 - nu ** 2), nu / (1 - nu)
    assert np.allclose(elasticity_matrix(E, nu, 2, "strain"), elasticity_matrix(E_star, nu_star, 2, "stress"),
                       rtol=1e-12, atol=0)


def test_2d_plane_modes_differ_unless_nu_is_zero():
    assert not np.allclose(elasticity_matrix(1.0, 0.3, 2, "strain"), elasticity_matrix(1.0, 0.3, 2, "stress"))
    assert np.allclose(elasticity_matrix(1.0, 0.0, 2, "strain"), elasticity_matrix(1.0, 0.0, 2, "stress"))


@pytest.mark.parametrize("E,nu,word", [(0.0, 0.3, "E"), (-1.0, 0.3, "E"), (np.nan, 0.3, "E"), (np.inf, 0.3, "E"),
                                       (1.0, 0.5, "nu"), (1.0, -1.0, "nu"), (1.0, np.nan, "nu")])
def test_material_rejects_unphysical_constants(E, nu, word):
    with pytest.raises(ValueError, match=rf"{word}\b.*got {E if word == 'E' else nu}"):
        Material(E, nu)


def test_elasticity_matrix_rejects_bad_dim_and_plane():
    with pytest.raises(ValueError, match="dim must be 2 or 3, got 4"):
        elasticity_matrix(1.0, 0.3, 4)
    with pytest.raises(ValueError, match="plane must be 'strain' or 'stress', got 'strian'"):
        elasticity_matrix(1.0, 0.3, 2, "strian")


def test_as_materials_accepts_the_three_spellings():
    mats = as_materials({1: Material(1.0, 0.1), "2": (2.0, 0.2), 3: {"E": 3.0, "nu": 0.3}})
    assert mats == {1: Material(1.0, 0.1), 2: Material(2.0, 0.2), 3: Material(3.0, 0.3)}
    with pytest.raises(ValueError, match="nu"):
        as_materials({1: (1.0, 0.7)})
