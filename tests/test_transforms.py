"""Round trips and identities of cameras.transforms."""

import numpy as np
import pytest

from cameras.transforms import (
    RIGIDITY_TOL,
    R_to_euler_zyx,
    R_to_quat,
    T_from_vec6,
    adjoint,
    apply_T,
    check_rigid,
    euler_zyx_to_R,
    exp_se3,
    exp_so3,
    invert_T,
    kabsch,
    left_jacobian_so3,
    is_rigid,
    log_se3,
    log_so3,
    make_T,
    nearest_rotation,
    quat_conjugate,
    quat_left,
    quat_multiply,
    quat_right,
    quat_to_R,
    rotation_angle,
    skew,
    vec6_from_T,
)

R_TOL = 1e-12  # rotation-matrix elements
ANGLE_TOL = 1e-9  # rad (Euler extraction loses digits near the edges)
MM_TOL = 1e-9  # mm
BATCH_TOL = 1e-12  # batched vs one-at-a-time (same arithmetic, rounding only)
FD_STEP = 1e-6  # rad, central differences
FD_TOL = 1e-8  # left Jacobian vs finite differences


def random_T(rng, scale=500.0):
    return make_T(exp_so3(rng.normal(size=3)), rng.uniform(-scale, scale, 3))


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def Rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def Ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def Rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def test_invert_and_apply():
    rng = np.random.default_rng(40)
    for _ in range(10):
        T = random_T(rng)
        np.testing.assert_allclose(invert_T(T) @ T, np.eye(4), rtol=0, atol=R_TOL)
        p = rng.uniform(-100, 100, (20, 3))
        np.testing.assert_allclose(apply_T(invert_T(T), apply_T(T, p)), p, rtol=0, atol=MM_TOL)
        p_h = np.column_stack([p, np.ones(20)])
        np.testing.assert_allclose(apply_T(T, p), (p_h @ T.T)[:, :3], rtol=0, atol=MM_TOL)
        assert apply_T(T, p[0]).shape == (3,)


def test_names_cancel():
    rng = np.random.default_rng(41)
    T_a_b, T_b_c = random_T(rng), random_T(rng)
    p_c = rng.uniform(-50, 50, (5, 3))
    np.testing.assert_allclose(apply_T(T_a_b @ T_b_c, p_c), apply_T(T_a_b, apply_T(T_b_c, p_c)), rtol=0, atol=MM_TOL)


def test_euler_convention_is_Rz_Ry_Rx():
    phi, theta, psi = 0.3, -0.7, 1.1
    np.testing.assert_allclose(euler_zyx_to_R([phi, theta, psi]), Rz(phi) @ Ry(theta) @ Rx(psi), rtol=0, atol=R_TOL)
    # the paper's experiment [pi/9, 0, 0] is a rotation about z
    np.testing.assert_allclose(euler_zyx_to_R([np.pi / 9, 0, 0]), Rz(np.pi / 9), rtol=0, atol=R_TOL)


@pytest.mark.parametrize(
    "angles",
    [
        [0.0, 0.0, 0.0],
        [1e-12, -1e-12, 1e-12],
        [0.3, -0.2, 0.1],
        [np.pi - 1e-9, 0.1, -(np.pi - 1e-9)],
        [-np.pi + 1e-9, -0.4, np.pi - 1e-6],
        [np.pi, 0.2, np.pi],
        [2.0, np.pi / 2 - 1e-6, -1.0],
    ],
)
def test_euler_round_trip(angles):
    R = euler_zyx_to_R(angles)
    e = R_to_euler_zyx(R)
    assert -np.pi / 2 <= e[1] <= np.pi / 2
    np.testing.assert_allclose(euler_zyx_to_R(e), R, rtol=0, atol=R_TOL)
    np.testing.assert_allclose(wrap(e - np.asarray(angles)), 0.0, rtol=0, atol=ANGLE_TOL)


@pytest.mark.parametrize("theta", [np.pi / 2, -np.pi / 2])
def test_euler_gimbal_lock_sets_psi_zero(theta):
    R = euler_zyx_to_R([0.4, theta, 0.3])
    e = R_to_euler_zyx(R)
    assert e[2] == 0.0
    assert e[1] == pytest.approx(theta, abs=ANGLE_TOL)
    np.testing.assert_allclose(euler_zyx_to_R(e), R, rtol=0, atol=R_TOL)
    # only phi - psi (theta = +pi/2) or phi + psi (theta = -pi/2) is defined
    expected_phi = 0.4 - 0.3 if theta > 0 else 0.4 + 0.3
    assert wrap(e[0] - expected_phi) == pytest.approx(0.0, abs=ANGLE_TOL)


def test_quaternion_round_trip_and_sign():
    rng = np.random.default_rng(42)
    for _ in range(20):
        R = exp_so3(rng.normal(size=3) * 2)
        q = R_to_quat(R)
        assert q[0] >= 0
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15 * 10)
        np.testing.assert_allclose(quat_to_R(q), R, rtol=0, atol=R_TOL)
        np.testing.assert_allclose(quat_to_R(-q), R, rtol=0, atol=R_TOL)  # q and -q: the same rotation
    np.testing.assert_allclose(R_to_quat(np.eye(3)), [1, 0, 0, 0], rtol=0, atol=R_TOL)
    np.testing.assert_allclose(R_to_quat(Rz(0.5)), [np.cos(0.25), 0, 0, np.sin(0.25)], rtol=0, atol=R_TOL)
    # a rotation of more than pi about z: the stored quaternion flips to w >= 0
    q = R_to_quat(Rz(1.5 * np.pi))
    assert q[0] >= 0 and q[3] < 0


def test_quaternion_product_is_hamilton_and_composes_rotations():
    rng = np.random.default_rng(43)
    q1, q2 = R_to_quat(exp_so3(rng.normal(size=3))), R_to_quat(exp_so3(rng.normal(size=3)))
    np.testing.assert_allclose(quat_to_R(quat_multiply(q1, q2)), quat_to_R(q1) @ quat_to_R(q2), rtol=0, atol=R_TOL)
    i, j, k = np.eye(4)[1], np.eye(4)[2], np.eye(4)[3]
    np.testing.assert_allclose(quat_multiply(i, j), k, rtol=0, atol=R_TOL)  # Hamilton: ij = k
    np.testing.assert_allclose(quat_multiply(q1, quat_conjugate(q1)), [1, 0, 0, 0], rtol=0, atol=R_TOL)


def test_vec6_round_trip():
    rng = np.random.default_rng(44)
    for _ in range(10):
        angles = [rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)]
        x = np.concatenate([rng.uniform(-500, 500, 3), angles])
        T = T_from_vec6(x)
        np.testing.assert_allclose(vec6_from_T(T), x, rtol=0, atol=ANGLE_TOL)
        np.testing.assert_allclose(T[:3, 3], x[:3], rtol=0, atol=MM_TOL)
    np.testing.assert_allclose(T_from_vec6([1, 2, 3, np.pi / 9, 0, 0])[:3, :3], Rz(np.pi / 9), rtol=0, atol=R_TOL)


@pytest.mark.parametrize("angle", [0.0, 1e-10, 0.5, 2.0, np.pi - 1e-6])
def test_exp_log_so3_round_trip(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    w = angle * axis
    R = exp_so3(w)
    np.testing.assert_allclose(log_so3(R), w, rtol=0, atol=1e-9)
    assert rotation_angle(R) == pytest.approx(angle, abs=1e-7)
    np.testing.assert_allclose(exp_so3(log_so3(R)), R, rtol=0, atol=R_TOL)


def test_log_so3_at_pi_gives_a_valid_rotation_vector():
    R = exp_so3([0.0, 0.0, np.pi])
    w = log_so3(R)
    assert np.linalg.norm(w) == pytest.approx(np.pi, abs=1e-12)
    np.testing.assert_allclose(exp_so3(w), R, rtol=0, atol=R_TOL)


def test_exp_se3_is_decoupled_and_log_inverts_it():
    rng = np.random.default_rng(45)
    xi = np.concatenate([rng.uniform(-50, 50, 3), rng.uniform(-1, 1, 3)])
    T = exp_se3(xi)
    np.testing.assert_allclose(T[:3, 3], xi[:3], rtol=0, atol=MM_TOL)
    np.testing.assert_allclose(T[:3, :3], exp_so3(xi[3:]), rtol=0, atol=R_TOL)
    np.testing.assert_allclose(log_se3(T), xi, rtol=0, atol=1e-12)


def test_adjoint_is_a_homomorphism():
    rng = np.random.default_rng(46)
    T1, T2 = random_T(rng), random_T(rng)
    np.testing.assert_allclose(adjoint(T1 @ T2), adjoint(T1) @ adjoint(T2), rtol=0, atol=1e-9)
    np.testing.assert_allclose(adjoint(invert_T(T1)), np.linalg.inv(adjoint(T1)), rtol=0, atol=1e-9)
    np.testing.assert_allclose(adjoint(np.eye(4)), np.eye(6), rtol=0, atol=0)


def test_adjoint_maps_twists():
    """Ad(T) [v; w] is the twist of T xi^ T^-1 (the adjoint action on se(3))."""
    rng = np.random.default_rng(47)
    T = random_T(rng, 100.0)
    v, w = rng.normal(size=3), rng.normal(size=3)
    xi_hat = np.zeros((4, 4))
    xi_hat[:3, :3], xi_hat[:3, 3] = skew(w), v
    conj = T @ xi_hat @ invert_T(T)
    twist = np.concatenate([conj[:3, 3], [conj[2, 1], conj[0, 2], conj[1, 0]]])
    np.testing.assert_allclose(adjoint(T) @ np.concatenate([v, w]), twist, rtol=0, atol=1e-9)


def test_skew():
    a, b = np.array([1.0, -2.0, 3.0]), np.array([0.5, 4.0, -1.0])
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), rtol=0, atol=1e-15)


def test_check_rigid_refusals():
    good = T_from_vec6([1, 2, 3, 0.1, 0.2, 0.3])
    assert is_rigid(good)
    np.testing.assert_array_equal(check_rigid(good), good)
    with pytest.raises(ValueError, match="4x4"):
        check_rigid(np.eye(3))
    bad = good.copy()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        check_rigid(bad)
    bad = good.copy()
    bad[:3, :3] *= 1.01
    with pytest.raises(ValueError, match="orthonormal"):
        check_rigid(bad, "T_planned_actual")
    with pytest.raises(ValueError, match="T_planned_actual"):
        check_rigid(bad, "T_planned_actual")
    bad = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="reflection"):
        check_rigid(bad)
    bad = good.copy()
    bad[3, 0] = 0.5
    with pytest.raises(ValueError, match="last row"):
        check_rigid(bad)
    assert not is_rigid(bad)
    # within tolerance is accepted
    nearly = good.copy()
    nearly[:3, :3] += RIGIDITY_TOL / 10
    assert is_rigid(nearly)


# --------------------------------------------------------------------------- batches
def test_every_function_batched_equals_one_at_a_time():
    rng = np.random.default_rng(50)
    w = rng.normal(size=(4, 5, 3))
    w[0, 0] = 0.0
    w[0, 1] = [1e-9, 0, 0]
    w[0, 2] = [0, 0, np.pi - 1e-7]
    t = rng.uniform(-300, 300, (4, 5, 3))
    R = exp_so3(w)
    T = make_T(R, t)
    p = rng.uniform(-100, 100, (4, 5, 7, 3))
    x6 = vec6_from_T(T)
    q = R_to_quat(R)
    assert R.shape == (4, 5, 3, 3) and T.shape == (4, 5, 4, 4)
    for i in range(4):
        for j in range(5):
            Tij = make_T(exp_so3(w[i, j]), t[i, j])
            np.testing.assert_allclose(T[i, j], Tij, rtol=0, atol=BATCH_TOL)
            np.testing.assert_allclose(invert_T(T)[i, j], invert_T(Tij), rtol=0, atol=BATCH_TOL * 1e3)
            np.testing.assert_allclose(apply_T(T, p)[i, j], apply_T(Tij, p[i, j]), rtol=0, atol=BATCH_TOL * 1e3)
            np.testing.assert_allclose(apply_T(T, p[:, :, 0])[i, j], apply_T(Tij, p[i, j, 0]), rtol=0,
                                       atol=BATCH_TOL * 1e3)
            np.testing.assert_allclose(log_so3(R)[i, j], log_so3(R[i, j]), rtol=0, atol=BATCH_TOL)
            np.testing.assert_allclose(log_se3(T)[i, j], log_se3(Tij), rtol=0, atol=BATCH_TOL)
            np.testing.assert_allclose(exp_se3(log_se3(T))[i, j], Tij, rtol=0, atol=MM_TOL)
            np.testing.assert_allclose(adjoint(T)[i, j], adjoint(Tij), rtol=0, atol=BATCH_TOL * 1e3)
            np.testing.assert_allclose(skew(w)[i, j], skew(w[i, j]), rtol=0, atol=0)
            np.testing.assert_allclose(left_jacobian_so3(w)[i, j], left_jacobian_so3(w[i, j]), rtol=0, atol=BATCH_TOL)
            np.testing.assert_allclose(x6[i, j], vec6_from_T(Tij), rtol=0, atol=BATCH_TOL)
            np.testing.assert_allclose(T_from_vec6(x6)[i, j], T_from_vec6(x6[i, j]), rtol=0, atol=BATCH_TOL)
            np.testing.assert_allclose(q[i, j], R_to_quat(R[i, j]), rtol=0, atol=BATCH_TOL)
            np.testing.assert_allclose(quat_to_R(q)[i, j], R[i, j], rtol=0, atol=R_TOL)
            np.testing.assert_allclose(quat_multiply(q, q[::-1])[i, j], quat_multiply(q[i, j], q[::-1][i, j]),
                                       rtol=0, atol=BATCH_TOL)
            np.testing.assert_allclose(quat_conjugate(q)[i, j], quat_conjugate(q[i, j]), rtol=0, atol=0)
            assert rotation_angle(R)[i, j] == pytest.approx(rotation_angle(R[i, j]), abs=BATCH_TOL)
    # a batch broadcasts against a single transform
    np.testing.assert_allclose(apply_T(T[0, 0], p[0]), np.stack([apply_T(T[0, 0], pk) for pk in p[0]]),
                               rtol=0, atol=BATCH_TOL * 1e3)
    assert isinstance(rotation_angle(R[0, 3]), float)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-5, 1e-3, 1.0, np.pi - 1e-6, np.pi])
def test_exp_so3_batched_edge_angles_near_0_and_pi(angle):
    axes = np.random.default_rng(51).normal(size=(6, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    R = exp_so3(angle * axes)
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape), rtol=0, atol=R_TOL)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, rtol=0, atol=R_TOL)
    np.testing.assert_allclose(rotation_angle(R), angle, rtol=0, atol=1e-7)
    # against scipy's exponential
    from scipy.spatial.transform import Rotation

    np.testing.assert_allclose(R, Rotation.from_rotvec(angle * axes).as_matrix(), rtol=0, atol=R_TOL)


@pytest.mark.parametrize("angle", [0.0, 1e-6, 1e-3, 0.7, 3.0])
def test_left_jacobian_matches_finite_differences(angle):
    w = angle * np.array([0.2, -0.6, 0.77]) / np.linalg.norm([0.2, -0.6, 0.77])
    J = left_jacobian_so3(w)
    R = exp_so3(w)
    for k in range(3):
        d = np.zeros(3)
        d[k] = FD_STEP
        # exp(w + d) R^T = exp(J_l d): the rotation vector of the left increment, by central differences
        col = (log_so3(exp_so3(w + d) @ R.T) - log_so3(exp_so3(w - d) @ R.T)) / (2 * FD_STEP)
        np.testing.assert_allclose(J[:, k], col, rtol=0, atol=FD_TOL)


def test_quat_left_right_matrices():
    rng = np.random.default_rng(52)
    a, b = rng.normal(size=(2, 5, 4))
    np.testing.assert_allclose(quat_left(a) @ b[..., None], quat_multiply(a, b)[..., None], rtol=0, atol=1e-14)
    np.testing.assert_allclose(quat_right(b) @ a[..., None], quat_multiply(a, b)[..., None], rtol=0, atol=1e-14)
    np.testing.assert_allclose(quat_left(a[0]) @ b[0], quat_multiply(a[0], b[0]), rtol=0, atol=1e-14)


# --------------------------------------------------------------------------- Kabsch
def test_kabsch_recovers_a_known_transform_weighted_and_batched():
    rng = np.random.default_rng(53)
    T = np.stack([random_T(rng) for _ in range(4)])
    p_b = rng.uniform(-200, 200, (4, 12, 3))
    p_a = apply_T(T, p_b)
    R, t, s = kabsch(p_a, p_b)
    np.testing.assert_allclose(R, T[:, :3, :3], rtol=0, atol=R_TOL)
    np.testing.assert_allclose(t, T[:, :3, 3], rtol=0, atol=MM_TOL)
    assert s.shape == (4, 3) and np.all(s[:, 2] > 0)
    # weights: a corrupted point with zero weight changes nothing; batch == loop
    p_bad = p_a.copy()
    p_bad[:, 0] += 50.0
    w = np.ones((4, 12))
    w[:, 0] = 0.0
    Rw, tw, _ = kabsch(p_bad, p_b, w)
    np.testing.assert_allclose(Rw, T[:, :3, :3], rtol=0, atol=R_TOL)
    np.testing.assert_allclose(tw, T[:, :3, 3], rtol=0, atol=MM_TOL)
    for m in range(4):
        Rm, tm, sm = kabsch(p_bad[m], p_b[m], w[m] * 3.0)  # only the ratios of the weights matter
        np.testing.assert_allclose(Rm, Rw[m], rtol=0, atol=R_TOL)
        np.testing.assert_allclose(tm, tw[m], rtol=0, atol=MM_TOL)


@pytest.mark.parametrize("angle", [0.0, 1e-9, np.pi - 1e-9, np.pi])
def test_kabsch_edge_rotations_near_0_and_pi(angle):
    rng = np.random.default_rng(54)
    R_true = exp_so3(angle * np.array([0.6, 0.0, 0.8]))
    p_b = rng.uniform(-100, 100, (10, 3))
    p_a = p_b @ R_true.T + [5.0, -7.0, 2.0]
    R, t, _ = kabsch(p_a, p_b)
    np.testing.assert_allclose(R, R_true, rtol=0, atol=1e-10)
    np.testing.assert_allclose(t, [5.0, -7.0, 2.0], rtol=0, atol=1e-9)


def test_kabsch_gives_a_rotation_not_a_reflection():
    """Planar points mirrored by noise: the best orthogonal fit is a reflection; kabsch returns
    the best proper rotation (det +1), which the plain SVD solution is not."""
    rng = np.random.default_rng(55)
    p_b = np.c_[rng.uniform(-100, 100, (8, 2)), np.zeros(8)]
    p_a = p_b * [1.0, 1.0, -1.0] + rng.normal(0, 1e-3, (8, 3))  # a mirror image through the plane
    R, _, s = kabsch(p_a, p_b)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R.T @ R, np.eye(3), rtol=0, atol=R_TOL)
    assert s[2] < 1e-2 * s[1]  # the plane: rank 2, still determined
    # collinear points: rank 1, which the caller sees in the singular values
    line = np.outer(np.linspace(-1, 1, 5), [1.0, 2.0, 3.0])
    _, _, s = kabsch(line, line)
    assert s[1] < 1e-12 * s[0]


def test_nearest_rotation():
    rng = np.random.default_rng(56)
    R = exp_so3(rng.normal(size=(5, 3)))
    np.testing.assert_allclose(nearest_rotation(R), R, rtol=0, atol=1e-14)  # a rotation is its own
    M = R + rng.normal(0, 1e-3, R.shape)  # rounded entries
    Rn = nearest_rotation(M)
    np.testing.assert_allclose(np.swapaxes(Rn, 1, 2) @ Rn, np.broadcast_to(np.eye(3), Rn.shape), rtol=0, atol=R_TOL)
    np.testing.assert_allclose(np.linalg.det(Rn), 1.0, rtol=0, atol=R_TOL)
    assert np.all(np.linalg.norm(Rn - M, axis=(1, 2)) <= np.linalg.norm(R - M, axis=(1, 2)) + 1e-15)
    # a reflection goes to the nearest proper rotation
    assert np.linalg.det(nearest_rotation(np.diag([1.0, 1.0, -1.0]))) == pytest.approx(1.0)


def test_kabsch_batch_polar_path_equals_the_svd():
    """A batch takes Newton's polar iteration (and the raw moments for its cross-covariance); the trials it
    cannot trust (reflections, rank < 3, equal singular values, clouds far from the origin) take the SVD
    and centred points: every trial equals the SVD path of one problem to rounding."""
    import cameras.transforms as tf

    rng = np.random.default_rng(57)
    M = 60
    T = np.stack([make_T(exp_so3(rng.normal(0, 1.5, 3)), rng.normal(0, 50, 3)) for _ in range(M)])
    p_b = rng.uniform(-100, 100, (M, 15, 3)) + rng.normal(0, 300, (M, 1, 3))
    p_b[0, :, 2] = 0.0  # planar
    p_b[1] = np.outer(np.linspace(-1, 1, 15), [1.0, 2.0, 3.0])  # collinear
    p_b[2] = np.r_[np.eye(3), -np.eye(3), np.eye(3), -np.eye(3), np.zeros((3, 3))] * 50.0  # equal singular values
    p_b[3] += 1e7  # far from the origin
    p_a = apply_T(T, p_b) + rng.normal(0, 0.01, p_b.shape)
    p_a[4, :, 2] *= -1.0  # a reflection
    w = rng.uniform(0.2, 1.0, (M, 15))
    for weights in (None, w):
        R, t, s = kabsch(p_a, p_b, weights)
        for m in range(M):
            Rm, tm, sm = kabsch(p_a[m], p_b[m], None if weights is None else weights[m])  # one: the SVD
            np.testing.assert_allclose(s[m], sm, rtol=0, atol=1e-10 * sm[0])
            if m == 1:
                continue  # rank 1: the rotation is not determined (the caller sees it in s)
            np.testing.assert_allclose(R[m], Rm, rtol=0, atol=1e-11)
            np.testing.assert_allclose(t[m], tm, rtol=0, atol=1e-6 if m == 3 else MM_TOL)
    Rp, Sp, good = tf._kabsch_polar(np.stack([np.diag([3.0, 2.0, 1.0]), np.diag([3.0, 2.0, -1.0])]))
    assert good.tolist() == [True, False]
    np.testing.assert_allclose(Rp[0], np.eye(3), rtol=0, atol=R_TOL)
    np.testing.assert_allclose(Sp[0], [3.0, 2.0, 1.0], rtol=1e-13)


def _rotation_cases():
    """Random rotations and the edges: angles near 0, 1e-3 (the series' switch), pi/2 and pi, exact
    half turns about the axes, and the Euler angles' gimbal lock (theta = +-pi/2) and wrap (+-pi)."""
    from scipy.spatial.transform import Rotation

    cases = list(Rotation.random(400, random_state=46).as_matrix())
    for ang in [0.0, 1e-12, 1e-8, 1e-4, 9.99e-4, 1e-3, 1.001e-3, 0.5, np.pi / 2, np.pi - 1e-9, np.pi - 1e-6, np.pi]:
        for ax in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [0.3, -0.5, 0.8], [-1, 2, 0.1]):
            cases.append(Rotation.from_rotvec(ang * np.asarray(ax) / np.linalg.norm(ax)).as_matrix())
    for e in ([0.3, np.pi / 2, 0.2], [0.3, -np.pi / 2, 0.2], [1.0, np.pi / 2 - 1e-8, -2.0], [3.1, 0, -3.1],
              [np.pi, 0, 0], [-np.pi, 1e-9, np.pi]):
        cases.append(Rotation.from_euler("ZYX", e).as_matrix())
    return cases + [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]), np.eye(3)]


def test_one_rotation_log_and_euler_are_scipys_without_importing_it():
    """One matrix takes a float form of scipy's arithmetic (basecal run converts a handful: scipy.spatial
    is 0.1-0.3 s to import): the same values as scipy's ``from_matrix(R).as_rotvec()``,
    ``as_euler("ZYX")`` and ``as_quat()`` (w >= 0), and as the batched form (scipy's), to rounding."""
    import warnings

    from scipy.spatial.transform import Rotation

    cases = _rotation_cases()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scipy's gimbal-lock warning
        for R in cases:
            r = Rotation.from_matrix(R)
            np.testing.assert_allclose(log_so3(R), r.as_rotvec(), rtol=0, atol=BATCH_TOL)
            np.testing.assert_allclose(R_to_euler_zyx(R), r.as_euler("ZYX"), rtol=0, atol=BATCH_TOL)
            q = r.as_quat()[[3, 0, 1, 2]]
            np.testing.assert_allclose(R_to_quat(R), -q if q[0] < 0 else q, rtol=0, atol=BATCH_TOL)
    B = np.stack(cases)
    np.testing.assert_allclose(np.stack([R_to_quat(R) for R in cases]), R_to_quat(B), rtol=0, atol=BATCH_TOL)
    np.testing.assert_allclose(np.stack([log_so3(R) for R in cases]), log_so3(B), rtol=0, atol=BATCH_TOL)
    np.testing.assert_allclose(np.stack([R_to_euler_zyx(R) for R in cases]), R_to_euler_zyx(B), rtol=0, atol=BATCH_TOL)
    from cli_helpers import packages_loaded_by

    code = ("from cameras.transforms import R_to_euler_zyx, R_to_quat, log_so3, exp_so3\n"
            "R = exp_so3([0.1, -0.2, 0.3]); log_so3(R); R_to_euler_zyx(R); R_to_quat(R)")
    assert packages_loaded_by(code, ["scipy.spatial"]) == []


def test_one_matrix_that_is_not_a_rotation_is_scipys_to_handle():
    """Off SO(3) by more than scipy's 1e-12: scipy's projection (the same result as the batch);
    a reflection or a singular matrix: scipy's refusal."""
    from scipy.spatial.transform import Rotation

    R = exp_so3([0.4, 0.1, -0.7]) * (1.0 + 1e-6)
    np.testing.assert_allclose(log_so3(R), Rotation.from_matrix(R).as_rotvec(), rtol=0, atol=BATCH_TOL)
    np.testing.assert_allclose(R_to_euler_zyx(R), R_to_euler_zyx(R[None])[0], rtol=0, atol=BATCH_TOL)
    for bad in (np.diag([1.0, 1.0, -1.0]), np.zeros((3, 3))):
        with pytest.raises(ValueError, match="determinant"):
            log_so3(bad)
        with pytest.raises(ValueError, match="determinant"):
            R_to_euler_zyx(bad)
        with pytest.raises(ValueError, match="determinant"):
            R_to_quat(bad)
