"""Datum of the self-calibration network: counts, the nine defects, singular datums (beamcal.datum)."""
import dataclasses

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
def minimal(net):
    return adj.adjust(net.observations, net.factory_table, net.approx_poses, None, adj.AdjustmentOptions())


def test_minimal_datum_counts(net, minimal):
    c = minimal.counts
    S, L, P, I = len(net.true_poses), c["lasers"], c["planes"], c["points"]
    assert c["u"] == 6 * (S - 1) + 6 * L - 2 + 4 * P
    assert c["c"] == P and c["m"] == I + 1 and c["n"] == 2 * I + 1
    assert c["r"] == I + 1 - c["u"] + P
    assert sorted(n for n in c["fixed_parameters"] if n.startswith("laser")) == \
        ["laser0.rot_correction_rad", "laser0.vert_offset_m"]
    assert sorted(n for n in c["fixed_parameters"] if n.startswith("scan")) == \
        sorted(f"scan0.{p}" for p in jac.POSE_COLUMNS)
    assert "baseline st1–st2" in minimal.datum and c["datum_scale"] == "baseline"
    free = np.diag(minimal.covariance) > 0
    fixed = [minimal.parameter_names.index(n) for n in c["fixed_parameters"]]
    assert not free[fixed].any() and free.sum() == c["u"] - 4 * P


def test_without_baseline_the_mean_scale_is_held_and_said(net):
    o = dataclasses.replace(net.observations, baselines=[])
    r = adj.adjust(o, net.factory_table, net.approx_poses, None, adj.AdjustmentOptions())
    assert r.counts["datum_scale"] == "mean_scale" and r.counts["c"] == r.counts["planes"] + 1
    assert any("no measured baseline" in line for line in r.log) and "no measured baseline" in r.datum
    assert r.table.dist_scale.mean() == pytest.approx(net.factory_table.dist_scale.mean(), abs=1e-12)


def test_paper_datum_reproduces_table2(net):
    r = adj.adjust(net.observations, net.factory_table, net.approx_poses, None, adj.AdjustmentOptions(datum="paper"))
    c = r.counts
    S, L, P, I = len(net.true_poses), c["lasers"], c["planes"], c["points"]
    assert c["u"] == c["u_table2"] == 6 * (S - 1) - 3 + 6 * (L - 1) + 2 + 4 * P
    assert c["c"] == P and c["r"] == I - c["u"] + P and c["m"] == I
    line = next(l for l in r.log if l.startswith("Table 2"))
    assert f"u = 6(S−1) − 3 + 6(L−1) + 2 + 4P" in line and f"= {c['u']}" in line and f"r = I − u + c = {c['r']}" in line
    second = c["datum_scan2"]
    assert net.observations.scans[second].station != net.observations.scans[0].station
    assert {f"scan{second}.x_m", f"scan{second}.y_m", f"scan{second}.z_m"} <= set(c["fixed_parameters"])
    assert {"laser0.vert_correction_rad", "laser0.rot_correction_rad", "laser0.horiz_offset_m",
            "laser0.vert_offset_m"} <= set(c["fixed_parameters"])


def test_nine_defects_found_and_named(minimal):
    d = minimal.datum_defects
    assert d[0].startswith("9 datum defect")
    for name in datum_mod.DEFECT_NAMES:
        assert f"defect: {name}" in d
    assert not any(line.startswith("undetermined") for line in d)


def test_defect_patterns_leave_the_conditions_unchanged():
    """Moving a noise-free network along any of the nine patterns does not change f (first order)."""
    net = ev.synthetic_network(points_per_scan=300, n_lasers=6, n_planes=14, seed=5, range_sigma_m=0.0,
                               encoder_sigma_rad=0.0)
    o = net.observations
    sel = o.plane >= 0
    params, poses, planes = net.true_table.parameters(), net.true_poses, net.true_planes
    pat = datum_mod.defect_patterns(params, poses)
    L = len(params)
    f0 = jac.condition(params, poses, planes, o.laser[sel], o.scan[sel], o.plane[sel], o.range_m[sel], o.encoder_rad[sel])
    assert np.max(np.abs(f0)) < 1e-9
    h = 1e-6
    for k, name in enumerate(datum_mod.DEFECT_NAMES):
        p2 = params + h * pat[:6 * L, k].reshape(L, 6)
        q2 = poses + h * pat[6 * L:, k].reshape(-1, 6)
        pts = adj.site_points(o, net.true_table.with_parameters(p2), q2, sel)
        refit = adj.fit_planes(pts, np.where(sel, o.plane, -1), len(planes))
        f = jac.condition(p2, q2, refit, o.laser[sel], o.scan[sel], o.plane[sel], o.range_m[sel], o.encoder_rad[sel])
        assert np.max(np.abs(f)) < 1e-3 * h, name


def test_a_datum_that_leaves_defects_is_refused_and_explained(net, monkeypatch):
    real = datum_mod.build_datum

    def only_scan0(*args, **kwargs):
        d = real(*args, **kwargs)
        ref = d.info["datum_laser"]
        d.fixed[6 * ref + 3] = d.fixed[6 * ref + 5] = False
        return d

    monkeypatch.setattr(datum_mod, "build_datum", only_scan0)
    with pytest.raises(adj.AdjustmentError, match="leaves the network singular") as info:
        adj.adjust(net.observations, net.factory_table, net.approx_poses, None, adj.AdjustmentOptions())
    assert "common β of all lasers" in str(info.value) and "common V of all lasers" in str(info.value)


def test_unknown_baseline_station(net):
    bad = dataclasses.replace(net.observations.baselines[0], station_b="X")
    o = dataclasses.replace(net.observations, baselines=[bad])
    with pytest.raises(adj.AdjustmentError, match="no scan is at station 'X'"):
        adj.adjust(o, net.factory_table, net.approx_poses, None, adj.AdjustmentOptions())


def test_null_space_describes_an_undetermined_parameter():
    n = np.diag([4.0, 1.0, 0.0, 2.0])
    n[0, 1] = n[1, 0] = 1.0
    names = ["laser0.dist_scale", "laser0.dist_offset_m", "scan0.z_m", "scan0.x_m"]
    ns = datum_mod.null_space(n, np.ones(4, bool), names)
    assert ns.vectors.shape[1] == 1 and ns.unexplained == 1
    assert "scan0.z_m" in ns.descriptions[0]


def test_paper_datum_correlations_on_the_small_site():
    """δ–V and β–H are the strongest per-laser correlations with the paper's datum (Table 5)."""
    from beamcal import simulation as sim
    site = sim.simulate_site(sim.SimulationConfig.small(), seed=3)
    r = adj.adjust(site.observations, site.factory_table, site.true_poses, None, adj.AdjustmentOptions(datum="paper"))
    c = np.abs(r.correlation)
    mean = np.zeros((6, 6))
    lasers = [l for l in range(64) if np.all(np.diag(r.covariance)[6 * l:6 * l + 6] > 0)]
    for l in lasers:
        mean += c[6 * l:6 * l + 6, 6 * l:6 * l + 6]
    mean /= len(lasers)
    pairs = sorted(((mean[i, j], (i, j)) for i in range(6) for j in range(i + 1, 6)), reverse=True)
    top = [p for _, p in pairs[:4]]
    assert (2, 5) in top[:2] and (3, 4) in top[:3]          # δ–V, β–H
    assert (0, 1) in top                                    # D–s
    assert mean[2, 5] > 0.7 and mean[3, 4] > 0.6


def test_a_station_without_level_scans_loses_its_baselines(net):
    """Tilted scans turn about a hinge below the origin, so their origins are not the surveyed
    point: once a station's level scans are gone, its baselines are not used, and the datum says so."""
    o = net.observations
    scans = [dataclasses.replace(s, tilt_deg=30.0) if s.station == "st2" else s for s in o.scans]
    built = datum_mod.build_datum("minimal", dataclasses.replace(o, scans=scans), net.factory_table.parameters(),
                                  np.ones(net.factory_table.laser_count, bool))
    assert built.baselines == [] and built.info["datum_scale"] == "mean_scale"
    assert any("baseline st1–st2 not used: station st2 has no level scan" in n for n in built.notes)
    kept = datum_mod.build_datum("minimal", o, net.factory_table.parameters(), np.ones(net.factory_table.laser_count, bool))
    assert len(kept.baselines) == 1 and list(kept.baselines[0][1]) == [8, 9, 10, 11]
