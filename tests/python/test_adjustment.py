"""The Gauss-Helmert self-calibration (beamcal.adjustment) on small synthetic networks and on the
simulator's small site."""
import dataclasses
import math

import numpy as np
import pytest


from beamcal import adjustment as adj  # noqa: E402
from beamcal import datum as datum_mod  # noqa: E402
from beamcal import evaluation as ev  # noqa: E402
from beamcal import jacobians as jac  # noqa: E402


@pytest.fixture(scope="module")
def net():
    return ev.synthetic_network(points_per_scan=1500, n_lasers=8, n_planes=14, seed=3)


@pytest.fixture(scope="module")
def result(net):
    return adj.adjust(net.observations, net.factory_table, net.approx_poses, None, adj.AdjustmentOptions())


def _opts(**kw):
    return adj.AdjustmentOptions(**kw)


def test_converges_and_recovers_truth(net, result):
    assert result.converged and result.iterations <= 8
    assert 0.9 < result.variance_factor < 1.1
    check = ev.parameter_check(result, net.true_table, net.true_poses)
    assert check["laser_within"] >= 0.95
    before = ev.point_error(net.factory_table, net.true_table)["rms_m"]
    after = ev.point_error(result.table, net.true_table)["rms_m"]
    assert after < before / 5


def test_adjusted_observations_satisfy_the_conditions(net, result):
    """Gauss-Helmert: at the solution f(x̂, l + v̂) = 0 (not just the linearised conditions)."""
    o = net.observations
    u = result.used
    f = jac.condition(result.table.parameters(), result.poses, result.planes, o.laser[u], o.scan[u], o.plane[u],
                      o.range_m[u] + result.residual_range_m[u], o.encoder_rad[u] + result.residual_encoder_rad[u])
    assert np.max(np.abs(f)) < 1e-6
    # and Ω = vᵀQ⁻¹v with the a-priori σ (incidence weighting included) over r
    q_r = (0.015 ** 2) * np.maximum(1.0, math.cos(math.radians(65)) / np.cos(result.incidence_rad[u])) ** 2
    omega = np.sum(result.residual_range_m[u] ** 2 / q_r) + np.sum(result.residual_encoder_rad[u] ** 2 / math.radians(0.026) ** 2)
    assert omega / result.redundancy == pytest.approx(result.variance_factor, rel=0.02)


def test_invariant_to_joint_scaling_of_sigmas(net, result):
    """All a-priori σ (range, encoder and the baseline's) ×10: same estimates, same covariance."""
    o = net.observations
    o10 = dataclasses.replace(o, baselines=[dataclasses.replace(b, sigma_m=10 * b.sigma_m) for b in o.baselines])
    scaled = adj.adjust(o10, net.factory_table, net.approx_poses, None,
                        _opts(range_sigma_m=0.15, encoder_sigma_rad=math.radians(0.26)))
    assert np.allclose(scaled.table.parameters(), result.table.parameters(), rtol=0, atol=1e-9)
    assert np.allclose(scaled.poses, result.poses, atol=1e-9)
    assert scaled.variance_factor == pytest.approx(result.variance_factor / 100, rel=1e-6)
    assert np.allclose(scaled.covariance, result.covariance, rtol=1e-5, atol=1e-18)


@pytest.mark.parametrize("v_e", [0.0, 4e-3, 0.03])
def test_normal_matrix_equals_dense_AtWA(net, v_e):
    """The grouped moment accumulation equals the plain dense AᵀWA from jacobians.linearise, at
    the raw observations and at corrected encoder angles (a small turn of the starting sines, and
    one beyond the series, where the kernel takes sin θ itself)."""
    o = net.observations
    idx = np.flatnonzero(o.plane >= 0)[::7]
    params, poses = net.factory_table.parameters(), net.approx_poses.copy()
    planes = adj.initial_planes_from_points(o, net.factory_table, poses)
    d = datum_mod.build_datum("minimal", o, params, np.ones(len(params), bool))
    opt = _opts()
    s = adj._Solver(o, idx, params.copy(), poses, planes.copy(), d, opt, np.ones(len(o)))
    s.v_e[:] = v_e * np.sin(np.arange(len(s.idx)))
    m, rhs, _ = s.accumulate(False)
    nxx, nxp, npp = s.assemble(m)
    bx, bp = s.assemble_rhs(rhs)
    lin = jac.linearise(params, poses, planes, s.laser, s.scan, s.plane, s.range_m, s.enc + s.v_e, tangent=s.tangent)
    L, S, P = len(params), len(poses), len(planes)
    a = np.zeros((len(s.idx), 6 * L + 6 * S + 3 * P))
    rows = np.arange(len(s.idx))
    for k in range(6):
        a[rows, 6 * s.laser + k] = lin.a_laser[:, k]
        a[rows, 6 * L + 6 * s.scan + k] = lin.a_pose[:, k]
    for k in range(3):
        a[rows, 6 * L + 6 * S + 3 * s.plane + k] = lin.a_plane[:, k]
    w = 1.0 / (opt.range_sigma_m ** 2 * lin.b[:, 0] ** 2 + opt.encoder_sigma_rad ** 2 * lin.b[:, 1] ** 2)
    n = a.T @ (w[:, None] * a)
    q = 6 * L + 6 * S
    assert np.allclose(nxx, n[:q, :q], rtol=1e-9, atol=1e-6)
    assert np.allclose(nxp, n[:q, q:], rtol=1e-9, atol=1e-6)
    for k in range(P):
        assert np.allclose(npp[k], n[q + 3 * k:q + 3 * k + 3, q + 3 * k:q + 3 * k + 3], rtol=1e-9, atol=1e-6)
    b = a.T @ (w * (lin.f - lin.b[:, 1] * s.v_e))      # w = f(x, l + v) + B·(l − (l + v))
    assert np.allclose(bx, b[:q], rtol=1e-9, atol=1e-6)
    assert np.allclose(bp.ravel(), b[q:], rtol=1e-9, atol=1e-6)


def test_result_fields(net, result):
    n = len(net.observations)
    q = 6 * net.true_table.laser_count + 6 * len(net.true_poses)
    assert result.covariance.shape == (q, q) and result.correlation.shape == (q, q)
    assert len(result.parameter_names) == q
    free = np.diag(result.covariance) > 0
    assert np.allclose(np.diag(result.correlation)[free], 1.0)
    assert np.all(np.abs(result.correlation) <= 1 + 1e-9)
    for arr in (result.used, result.weight, result.residual_range_m, result.residual_encoder_rad,
                result.misclosure_before_m, result.misclosure_after_m, result.incidence_rad):
        assert arr.shape == (n,)
    c = result.counts
    assert c["r"] == c["m"] - c["u"] + c["c"] == result.redundancy
    assert np.nanstd(result.misclosure_after_m) < np.nanstd(result.misclosure_before_m) / 3
    assert result.datum_defects[0].startswith("9 datum defect")
    assert result.table.model == "eq1"


def test_variance_components_recover_wrong_sigmas():
    net = ev.synthetic_network(points_per_scan=1500, n_lasers=8, n_planes=14, seed=4, range_sigma_m=0.008,
                               encoder_sigma_rad=math.radians(0.08))
    r = adj.adjust(net.observations, net.factory_table, net.approx_poses, None,
                   _opts(estimate_variance_components=True))
    vc = r.variance_components
    assert vc["range_m"] == pytest.approx(0.008, rel=0.05)
    assert vc["encoder_rad"] == pytest.approx(math.radians(0.08), rel=0.1)
    assert r.variance_factor == pytest.approx(1.0, abs=0.03)
    assert vc["range_redundancy"] + vc["encoder_redundancy"] == pytest.approx(r.redundancy, rel=0.01)


def test_huber_downweights_outliers(net, result):
    o = net.observations
    rng = np.random.default_rng(9)
    bad = rng.random(len(o)) < 0.01
    spoiled = dataclasses.replace(o, range_m=np.where(bad, o.range_m + rng.choice([-1, 1], len(o)) * 0.5, o.range_m))
    plain = adj.adjust(spoiled, net.factory_table, net.approx_poses, None, _opts())
    robust = adj.adjust(spoiled, net.factory_table, net.approx_poses, None, _opts(robust="huber"))
    e_plain = ev.point_error(plain.table, net.true_table)["rms_m"]
    e_robust = ev.point_error(robust.table, net.true_table)["rms_m"]
    assert robust.counts["downweighted"] >= bad[o.plane >= 0].sum() * 0.9
    assert np.median(robust.weight[bad & (o.plane >= 0)]) < 0.1
    clean = ev.point_error(result.table, net.true_table)["rms_m"]
    assert e_robust < 1.5 * clean < e_plain


def test_incidence_rejection(net):
    r = adj.adjust(net.observations, net.factory_table, net.approx_poses, None,
                   _opts(max_incidence_deg=60.0, incidence_weighting=False))
    lab = net.observations.plane >= 0
    assert r.counts["rejected_incidence"] > 0
    assert not np.any(r.used & (r.incidence_rad > math.radians(61)))
    assert np.all(np.isnan(r.residual_range_m[lab & ~r.used]))
    assert r.counts["points"] == r.used.sum()


def _relabel(obs, plane):
    return dataclasses.replace(obs, plane=plane)


def test_plane_seen_by_one_scan_is_refused(net):
    o = net.observations
    k = int(np.bincount(o.plane[o.plane >= 0]).argmax())
    plane = o.plane.copy()
    plane[(o.plane == k) & (o.scan != 3)] = -1
    with pytest.raises(adj.AdjustmentError, match=rf"plane {k} is seen by scan 3 .* only"):
        adj.adjust(_relabel(o, plane), net.factory_table, net.approx_poses, None, _opts())


def test_plane_with_too_few_points_is_refused(net):
    o = net.observations
    plane = o.plane.copy()
    sel = np.flatnonzero(o.plane == 0)
    plane[sel[10:]] = -1
    with pytest.raises(adj.AdjustmentError, match=r"plane 0 has only 10 usable points"):
        adj.adjust(_relabel(o, plane), net.factory_table, net.approx_poses, None, _opts())


def test_scan_with_too_few_points_is_refused(net):
    o = net.observations
    plane = o.plane.copy()
    sel = np.flatnonzero((o.scan == 5) & (o.plane >= 0))
    plane[sel[40:]] = -1
    with pytest.raises(adj.AdjustmentError, match=r"scan 5 \('st1_az090_t30'\) has only 40 usable planar points"):
        adj.adjust(_relabel(o, plane), net.factory_table, net.approx_poses, None, _opts())


def test_nonconvergence_is_an_error(net):
    with pytest.raises(adj.AdjustmentError, match="did not converge in 1 iterations") as info:
        adj.adjust(net.observations, net.factory_table, net.approx_poses, None, _opts(max_iterations=1))
    assert info.value.result is not None and not info.value.result.converged


def test_missing_poses_and_bad_options(net):
    with pytest.raises(adj.AdjustmentError, match="initial poses"):
        adj.adjust(net.observations, net.factory_table, None, None, _opts())
    with pytest.raises(adj.AdjustmentError, match="unknown datum"):
        adj.adjust(net.observations, net.factory_table, net.approx_poses, None, _opts(datum="nope"))
    with pytest.raises(adj.AdjustmentError, match="initial poses for"):
        adj.adjust(net.observations, net.factory_table, net.approx_poses[:3], None, _opts())


def test_initial_planes_from_points(net):
    planes = adj.initial_planes_from_points(net.observations, net.true_table, net.true_poses)
    seen = np.isfinite(planes[:, 0])
    true = net.true_planes[:len(planes)][seen]
    cosang = np.abs(np.sum(planes[seen, :3] * true[:, :3], axis=1))
    assert np.all(cosang > 0.9999)
    sign = np.sign(np.sum(planes[seen, :3] * true[:, :3], axis=1))
    assert np.allclose(planes[seen, 3] * sign, true[:, 3], atol=0.01)



def test_site_points_misclosures_and_incidence_in_any_row_order(net):
    """The helpers go scan by scan over runs of rows; rows out of scan order (a shuffled copy)
    give the same values per row as the plain per-point formulas (geometry.transform, Eq. (2))."""
    from beamcal import geometry
    from beamcal.model import table_points
    o = net.observations
    rng = np.random.default_rng(11)
    perm = rng.permutation(len(o))
    shuffled = o.subset(perm)
    mask = (shuffled.plane >= 0) & (rng.random(len(o)) < 0.7)
    pts = adj.site_points(shuffled, net.true_table, net.true_poses, mask)
    assert np.all(np.isnan(pts[~mask]))
    for j in range(len(net.true_poses)):
        rows = np.flatnonzero(mask & (shuffled.scan == j))
        l = table_points(net.true_table, shuffled.laser[rows], shuffled.range_m[rows], shuffled.encoder_rad[rows])
        np.testing.assert_allclose(pts[rows], geometry.transform(net.true_poses[j], l), rtol=0, atol=1e-12)
    planes = net.true_planes[:int(o.plane.max()) + 1]
    mis = adj.misclosures(shuffled, net.true_table, net.true_poses, planes, mask)
    rows = np.flatnonzero(mask)
    want = np.einsum("ni,ni->n", pts[rows], planes[shuffled.plane[rows], :3]) + planes[shuffled.plane[rows], 3]
    np.testing.assert_allclose(mis[rows], want, rtol=0, atol=1e-12)
    assert np.all(np.isnan(mis[~mask]))
    # refitted planes: the same in any row order
    in_order = adj.misclosures(o, net.true_table, net.true_poses, None, mask[np.argsort(perm)])
    np.testing.assert_allclose(adj.misclosures(shuffled, net.true_table, net.true_poses, None, mask),
                               in_order[perm], rtol=0, atol=1e-10, equal_nan=True)
    inc = adj.incidence_angles(shuffled, net.true_table, net.true_poses, planes, mask)
    theta = shuffled.encoder_rad[rows] - net.true_table.rot_correction_rad[shuffled.laser[rows]]
    delta = net.true_table.vert_correction_rad[shuffled.laser[rows]]
    u = np.c_[np.cos(delta) * np.sin(theta), np.cos(delta) * np.cos(theta), np.sin(delta)]
    rot = np.stack([geometry.rotation_matrix(*p[:3]) for p in net.true_poses])
    u_site = np.einsum("nij,nj->ni", rot[shuffled.scan[rows]], u)
    cos_inc = np.abs(np.einsum("ni,ni->n", u_site, planes[shuffled.plane[rows], :3]))
    np.testing.assert_allclose(inc[rows], np.arccos(np.clip(cos_inc, 0, 1)), rtol=0, atol=1e-7)
    assert np.all(np.isnan(inc[~mask]))


def test_turned_sines_match_numpy_and_refuse_large_turns():
    """The kernel turns the starting sin θ, cos θ by v_ε − Δβ with a series: float64-exact up to
    TURN_SERIES_MAX_RAD, and it declines (the caller then takes sin θ itself) beyond."""
    rng = np.random.default_rng(4)
    theta = rng.uniform(-7.0, 7.0, 100000)
    turn = rng.uniform(-1, 1, len(theta)) * adj.TURN_SERIES_MAX_RAD
    s, c = adj._turned(np.sin(theta), np.cos(theta), turn)
    np.testing.assert_allclose(s, np.sin(theta + turn), rtol=0, atol=2e-15)
    np.testing.assert_allclose(c, np.cos(theta + turn), rtol=0, atol=2e-15)
    assert adj._turned(np.sin(theta), np.cos(theta), 1.01 * turn / np.max(np.abs(turn))
                       * adj.TURN_SERIES_MAX_RAD) == (None, None)


def test_fit_planes_over_several_chunks_equals_one_fit_per_plane():
    """fit_planes sums its moments over chunks of rows (adj.CHUNK_ROWS): with more rows than one
    chunk, each plane is still the least-squares plane of its own points (smallest principal axis
    through the centroid), labels interleaved, NaN rows and unlabelled rows left out."""
    rng = np.random.default_rng(6)
    n = 2 * adj.CHUNK_ROWS + 1000
    label = rng.integers(-1, 3, n)
    normals = np.array([[0.0, 0.0, 1.0], [0.6, 0.8, 0.0], [0.0, 0.6, -0.8]])
    uv = rng.uniform(-20, 20, (n, 2))
    base = np.stack([jac.tangent_basis(normals)[k] for k in range(3)])      # (3, 2, 3)
    lab = np.maximum(label, 0)
    pts = (np.einsum("na,nai->ni", uv, base[lab]) + normals[lab] * (np.array([1.5, -4.0, 7.0])[lab]
                                                                    + rng.normal(0, 0.01, n))[:, None])
    pts[5] = np.nan
    planes = adj.fit_planes(pts, label, 4)
    assert np.all(np.isnan(planes[3]))
    for k in range(3):
        rows = (label == k) & np.all(np.isfinite(pts), axis=1)
        p = pts[rows]
        c = p.mean(axis=0)
        normal = np.linalg.svd(p - c, full_matrices=False)[2][-1]
        sign = np.sign(normal @ planes[k, :3])
        np.testing.assert_allclose(planes[k, :3] * sign, normal, rtol=0, atol=1e-10)
        assert planes[k, 3] * sign == pytest.approx(-normal @ c, abs=1e-9)

# --- the simulator's small site --------------------------------------------------------------

@pytest.fixture(scope="module")
def site():
    from beamcal import simulation as sim
    return sim.simulate_site(sim.SimulationConfig.small(), seed=2)


def _rough_poses(site, seed=5):
    rng = np.random.default_rng(seed)
    p0 = site.true_poses.copy()
    p0[:, 3:] += rng.normal(0, 0.05, (len(p0), 3))
    p0[:, :3] += rng.normal(0, math.radians(0.5), (len(p0), 3))
    return p0


def test_simulated_small_site(site):
    r = adj.adjust(site.observations, site.factory_table, _rough_poses(site), None, _opts())
    assert r.converged
    assert 0.95 <= r.variance_factor <= 1.05
    check = ev.parameter_check(r, site.true_table, site.true_poses)
    assert check["laser_within"] >= 0.97
    factory = ev.point_error(site.factory_table, site.true_table)["rms_m"]
    after = ev.point_error(r.table, site.true_table)["rms_m"]
    assert after <= 0.015 and factory / after >= 10      # the small preset has only ≈ 85 k points
    floor = ev.misclosure_floor(site.observations, site.true_table, site.true_poses, site.true_planes, r.used)
    after_rmse = np.sqrt(np.nanmean(r.misclosure_after_m[r.used] ** 2))
    assert after_rmse <= 1.02 * floor


def test_a_scan_height_left_free_is_explained(site):
    """A level scan that keeps only points on vertical planes: its height is free."""
    o = site.observations
    tilted = np.abs(site.true_planes[:, 2]) > 0.05
    plane = np.where((o.scan == 1) & tilted[np.maximum(o.plane, 0)], -1, o.plane)
    with pytest.raises(adj.AdjustmentError, match=r"does not determine .*scan 1 \('A_az090_tilt00'\) z_m"):
        adj.adjust(dataclasses.replace(o, plane=plane), site.factory_table, _rough_poses(site), None, _opts())


def test_default_65_degree_rejection_on_the_site_is_refused_clearly(site):
    with pytest.raises(adj.AdjustmentError, match=r"(does not determine|rejected by incidence > 65)"):
        adj.adjust(site.observations, site.factory_table, _rough_poses(site), None,
                   _opts(max_incidence_deg=65.0, incidence_weighting=False))


def test_gauss_helmert_is_scale_invariant_but_plain_weighted_lsq_is_not(site):
    """The issue's prototype finding: weighted LSQ on the conditions without the observation
    corrections changes its answer when the a-priori σ are scaled jointly (against a fixed
    baseline σ); the Gauss-Helmert iteration does not. The baseline is held at a 1 mm σ: the
    plain method's drift shrinks with the baseline's σ, the Gauss-Helmert answer does not move."""
    p0 = _rough_poses(site)
    obs = dataclasses.replace(site.observations, baselines=[dataclasses.replace(b, sigma_m=0.001)
                                                            for b in site.observations.baselines])
    means = {}
    for gh in (True, False):
        for k in (1.0, 10.0):
            r = adj.adjust(obs, site.factory_table, p0, None,
                           _opts(observation_corrections=gh, range_sigma_m=0.015 * k,
                                 encoder_sigma_rad=math.radians(0.026) * k))
            means[gh, k] = r.table.dist_scale.mean()
    assert abs(means[True, 1.0] - means[True, 10.0]) < 1e-8
    assert abs(means[False, 1.0] - means[False, 10.0]) > 3e-5


def test_a_warm_start_from_its_own_solution_takes_no_step(net):
    """Started at its converged solution (warm_start), the adjustment starts from that solution's
    observation corrections too, so its first step is a small fraction of σ and the second is
    below the tolerance; from v = 0 the first step went 2.4σ away here (tens of σ on the hall's
    millions of returns) and the second came back."""
    options = adj.AdjustmentOptions(robust=None)
    first = adj.adjust(net.observations, net.factory_table, net.approx_poses, None, options)
    lines = []
    again = adj.adjust(net.observations, first.table, first.poses, first.planes,
                       dataclasses.replace(options, warm_start=True, progress=lines.append))
    steps = [float(line.split("max step ")[1].split("σ")[0]) for line in lines if line.startswith("iteration")]
    assert again.converged and again.iterations <= 2, steps
    assert steps[0] < 0.1
    assert abs(again.variance_factor - first.variance_factor) < 0.01   # points selected at its incidences
