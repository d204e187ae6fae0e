"""Head tissue fields, contact scenarios and the contact-deformation PCA prior.

Simulator-heavy checks run on a coarse sphere 'head' with fake regions; the real procedural head
is used only for cheap field checks. References: analytic sphere penetration (R − |x|), synthetic
low-rank data with known variances, subprocess runs of the CLI.
"""

import re
import subprocess
import sys

import numpy as np
import pytest
import trimesh
import warp as wp

from warpavatar.errors import UserError
from warpavatar.models.procedural_hand import build_procedural_hand
from warpavatar.prior.pca import PcaPrior, build_pca, event_sites, import_decaf_deforms, reconstruction_curve, site_reconstruction_curve
from warpavatar.prior.dataset import SimSettings, generate_prior_dataset, simulate_deformation
from warpavatar.prior.pca import deformation_error
from warpavatar.prior.scenarios import SCENARIO_KINDS, HeadSurface, sample_scenario, scenario_hand_frames
from warpavatar.sims.head_tissue import head_tissue_thickness, mesh_edges

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from sphere_heads import R, sphere_head  # noqa: E402

wp.config.quiet = True


@pytest.fixture(scope="module")
def sphere():
    return sphere_head(4, half_width=0.03, nose=True)


@pytest.fixture(scope="module")
def coarse_sphere():
    m = trimesh.creation.icosphere(subdivisions=2, radius=R)
    v = np.asarray(m.vertices)
    x, y, z = v.T
    reg = {"cheek_left": np.nonzero((z > 0.03) & (x > 0.02))[0], "cheek_right": np.nonzero((z > 0.03) & (x < -0.02))[0]}
    return HeadSurface(v, np.asarray(m.faces, dtype=np.int64), reg)


@pytest.fixture(scope="module")
def hand():
    return build_procedural_hand(side="right")


# -- tissue fields ------------------------------------------------------------------------------


def test_thickness_by_region_and_smooth():
    from warpavatar.models.procedural_head import build_procedural_head

    head = build_procedural_head()
    v, f = head.v_template.numpy(), head.faces.numpy()
    reg = {k: x.numpy() for k, x in head.regions.items()}
    t = head_tissue_thickness(v, reg, faces=f)
    med = {k: np.median(t[reg[k]]) * 1000 for k in ("forehead", "nose", "cheek_left", "cheek_right", "chin", "jaw", "scalp")}
    assert abs(med["forehead"] - 4) < 1 and abs(med["nose"] - 3) < 1.5 and abs(med["scalp"] - 5) < 1
    assert abs(med["cheek_left"] - 15) < 2 and abs(med["cheek_right"] - 15) < 2
    assert abs(med["chin"] - 8) < 1.5 and abs(med["jaw"] - 10) < 2
    e = mesh_edges(f)
    raw = head_tissue_thickness(v, reg)  # no faces: no blending
    assert np.abs(raw[e[:, 0]] - raw[e[:, 1]]).max() > 0.008  # region steps exist before blending
    face = np.zeros(len(v), bool)
    face[reg["face"]] = True
    fe = e[face[e[:, 0]] & face[e[:, 1]]]
    assert np.abs(raw[fe[:, 0]] - raw[fe[:, 1]]).max() > 0.008
    assert np.abs(t[fe[:, 0]] - t[fe[:, 1]]).max() < 0.004  # and blended after (on the face)
    # the clamp: the skull offset never exceeds half the convex radius of curvature
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.01)
    ts = head_tissue_thickness(sphere.vertices, {"cheeks": np.arange(len(sphere.vertices))}, faces=sphere.faces)
    assert ts.max() <= 0.5 * 0.01 * 1.05


# -- scenarios ----------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", SCENARIO_KINDS)
def test_scenario_depth_and_approach(kind, sphere, hand):
    p = sample_scenario(kind, sphere, hand, np.random.default_rng(3))
    frames = scenario_hand_frames(p, sphere, hand)
    assert frames.shape == (p.frames, hand.vertex_count, 3)
    # analytic penetration into the sphere (faceting sag of this icosphere is < 0.05 mm)
    pen = (R - np.linalg.norm(frames, axis=2)).max(1)
    assert pen[0] < 0.0 and pen[0] > -0.01  # starts outside, a few mm away
    assert abs(pen[p.press_frame] - p.depth) < 5e-4
    assert 0.002 <= p.depth <= 0.015
    assert np.all(np.diff(pen[: p.press_frame + 1]) > 0)  # approaches monotonically
    if kind == "jaw_slide":
        assert np.all(np.abs(pen[p.press_frame :] - p.depth) < 5e-4)
        moved = np.linalg.norm(frames[-1].mean(0) - frames[p.press_frame].mean(0))
        assert moved > 0.5 * p.slide_length
    pose = np.array(p.pose)
    assert np.all(pose >= hand.pose_lower.numpy() - 1e-6) and np.all(pose <= hand.pose_upper.numpy() + 1e-6)


def test_depth_bound_caps_the_depth_and_keeps_the_rest_of_the_draw(sphere, hand):
    # generate_prior_dataset bounds each event's depth by a fraction of the tissue at its target;
    # the bound changes the depth only, so the other parameters of a seed's stream stay the same
    free = sample_scenario("index_poke", sphere, hand, np.random.default_rng(3))
    bound = np.full(len(sphere.vertices), 0.003)
    capped = sample_scenario("index_poke", sphere, hand, np.random.default_rng(3), max_depth=bound)
    assert 0.0015 <= capped.depth <= 0.003
    assert capped.target_vertex == free.target_vertex and capped.pose == free.pose and capped.tilt == free.tilt


def test_tissue_depth_ratio_is_the_deepest_press_over_the_tissue_under_it(sphere):
    # points inside the sphere head at known depths over a tissue field that differs by side:
    # the ratio is the largest depth / local thickness, not the deepest point's depth / its own
    from warpavatar.prior.scenarios import tissue_depth_ratio

    v = np.asarray(sphere.vertices)
    thickness = np.where(v[:, 0] > 0, 0.010, 0.004)  # thick on +x, thin on -x
    z_dir = np.array([0.0, 0.0, 1.0])
    left, right = np.array([-0.3, 0.0, 0.954]), np.array([0.3, 0.0, 0.954])
    left, right = left / np.linalg.norm(left), right / np.linalg.norm(right)
    frame = np.stack([right * (R - 0.005), left * (R - 0.003), z_dir * (R + 0.01)])  # 5 mm into 10, 3 mm into 4, one outside
    clear = frame + np.array([0.0, 0.0, 0.05])  # all outside
    got = tissue_depth_ratio(np.stack([frame, clear]), sphere, thickness)
    assert got[1] == 0.0
    # the thin side's 3 mm over 4 (0.75, less the facets' sag of up to ~0.15 mm), not the thick side's 5 over 10 (0.5)
    assert 0.71 < got[0] <= 0.75 + 1e-3


# -- PCA ------------------------------------------------------------------------------------------


def test_pca_recovers_low_rank_variance(tmp_path):
    rng = np.random.default_rng(0)
    V, N, k = 50, 400, 4
    q, _ = np.linalg.qr(rng.normal(size=(3 * V, k)))
    sd = np.array([5.0, 3.0, 2.0, 1.0]) * 1e-3
    coeff = rng.normal(size=(N, k)) * sd
    coeff -= coeff.mean(0)
    data = (coeff @ q.T).reshape(N, V, 3) + 0.01
    prior = build_pca(data, 6)
    assert prior.n_components == 4  # rank 4: the rest is rounding
    expected = np.sort(np.linalg.eigvalsh(np.cov(coeff.T)))[::-1]
    np.testing.assert_allclose(prior.explained_variance, expected, rtol=1e-4)
    np.testing.assert_allclose(prior.explained_variance_ratio.sum(), 1.0, rtol=1e-5)
    b = prior.basis.reshape(prior.n_components, -1).astype(np.float64)
    np.testing.assert_allclose(b @ b.T, np.eye(4), atol=1e-5)
    np.testing.assert_allclose(prior.reconstruct(prior.project(data)), data, atol=1e-6)
    path = tmp_path / "p.npz"
    prior.save(path)
    back = PcaPrior.load(path)
    np.testing.assert_array_equal(back.basis, prior.basis)
    np.testing.assert_array_equal(back.mean, prior.mean)
    np.testing.assert_allclose(back.explained_variance, prior.explained_variance)
    assert back.n_samples == N


def test_localized_prior_equals_pca_of_the_cut_data():
    # full-rank prior (K = N − 1 components): restricting it to a vertex set must give exactly
    # the PCA of the data cut to that set (an independent build_pca of the masked data)
    rng = np.random.default_rng(1)
    V, N = 30, 12
    data = rng.normal(size=(N, V, 3)) * 1e-3
    prior = build_pca(data, N - 1)
    mask = np.zeros(V, dtype=bool)
    mask[5:17] = True
    local = prior.localized(mask)
    cut = np.where(mask[None, :, None], data, 0.0)
    ref = build_pca(cut, N - 1)
    assert local.n_components == ref.n_components
    np.testing.assert_allclose(local.explained_variance, ref.explained_variance, rtol=1e-4)
    np.testing.assert_allclose(local.mean, ref.mean, atol=1e-7)
    # same subspace (signs of components are arbitrary): the projectors agree
    a = local.basis.reshape(local.n_components, -1).astype(np.float64)
    b = ref.basis.reshape(ref.n_components, -1).astype(np.float64)
    np.testing.assert_allclose(a.T @ a, b.T @ b, atol=1e-5)
    assert np.all(local.basis[:, ~mask] == 0.0)
    with pytest.raises(ValueError, match=r"mask: expected shape \[30\]"):
        prior.localized(np.ones(7, dtype=bool))


def test_event_sites_split_bilateral_regions():
    verts = np.array([[0.05, 0, 0], [-0.05, 0, 0], [0.0, 0, 0], [0.04, 0, 0]])
    sites = event_sites(["jaw", "jaw", "chin", "cheek_left"], [0, 1, 2, 3], verts)
    assert list(sites) == ["jaw_left", "jaw_right", "chin_centre", "cheek_left"]


def test_site_curve_equals_separate_pcas():
    # two sites whose events live on disjoint vertices, each rank 2: per-site priors with 2
    # components reconstruct every held-out event exactly, the global prior needs 4
    rng = np.random.default_rng(3)
    V = 40
    basis = np.zeros((4, V, 3))
    basis[0, :20], basis[1, :20] = rng.normal(size=(2, 20, 3))
    basis[2, 20:], basis[3, 20:] = rng.normal(size=(2, 20, 3))

    def draw(n, site):
        c = rng.normal(size=(n, 2)) * 1e-3
        return np.einsum("nk,kvc->nvc", c, basis[2 * site : 2 * site + 2])

    train = np.concatenate([draw(30, 0), draw(30, 1)])
    test = np.concatenate([draw(5, 0), draw(5, 1)])
    tr_sites = np.array(["a"] * 30 + ["b"] * 30)
    te_sites = np.array(["a"] * 5 + ["b"] * 5)
    site_rows = site_reconstruction_curve(train, tr_sites, test, te_sites, components=(1, 2))
    global_rows = reconstruction_curve(train, test, components=(2, 4))
    assert site_rows[1]["relative"] < 1e-4 and site_rows[0]["relative"] > 0.1
    assert global_rows[0]["relative"] > 0.3 and global_rows[1]["relative"] < 1e-4
    # an unseen site is reconstructed as zero: 100 % error for its events
    only = site_reconstruction_curve(train[:30], tr_sites[:30], test[5:], te_sites[5:], components=(2,))
    assert abs(only[0]["relative"] - 1.0) < 1e-9


def test_decaf_importer(tmp_path):
    good = tmp_path / "deforms.npy"
    np.save(good, np.random.default_rng(0).normal(size=(3, 5023, 3)).astype(np.float32) * 1e-3)
    assert import_decaf_deforms(good).shape == (3, 5023, 3)
    bad = tmp_path / "wrong.npy"
    np.save(bad, np.zeros((3, 5000, 3), dtype=np.float32))
    with pytest.raises(UserError, match=r"wrong\.npy.*\[3, 5000, 3\]"):
        import_decaf_deforms(bad)


def test_deformation_error_values():
    sim = np.zeros((2, 4, 3))
    sim[:, :, 0] = 0.002
    pred = sim.copy()
    pred[0, 0, 0] += 0.001
    e = deformation_error(pred, sim)
    np.testing.assert_allclose(e["max_mm"], 1.0)
    np.testing.assert_allclose(e["rms_mm"], np.sqrt(1.0 / 8))
    np.testing.assert_allclose(e["relative"], np.sqrt(1.0 / 8) / 2.0)


# -- simulation -----------------------------------------------------------------------------------


def test_simulate_deformation_without_contact_is_zero(coarse_sphere, hand):
    far = hand.v_template.numpy()[None] + np.array([0.0, 0.0, 0.5])  # 0.5 m in front of the head
    d = simulate_deformation(coarse_sphere.vertices, coarse_sphere.faces, coarse_sphere.regions, np.repeat(far, 2, 0),
                             hand.faces.numpy(), active_radius=None, substeps=2, settle_steps=2, iterations=3)
    assert d.shape == (2, len(coarse_sphere.vertices), 3)
    assert np.abs(d).max() < 1e-6


_FAST = SimSettings(substeps=4, iterations=4, settle_steps=4, active_radius=0.02)


def test_resume_and_heldout(tmp_path, coarse_sphere, hand):
    kinds = ["index_poke", "palm_cheek"]
    kw = dict(events=8, seed=5, kinds=kinds, batch=4, settings=_FAST)
    ckpt = tmp_path / "run.partial.npz"
    part = generate_prior_dataset(coarse_sphere, hand, checkpoint=ckpt, max_batches=1, **kw)
    assert not part.config["complete"] and part.event_count == 4 and ckpt.exists()
    # a time limit already passed still simulates one batch: the same as max_batches=1
    timed = generate_prior_dataset(coarse_sphere, hand, checkpoint=tmp_path / "timed.partial.npz", time_limit=1e-9, **kw)
    assert not timed.config["complete"]
    np.testing.assert_array_equal(timed.displacements, part.displacements)
    resumed = generate_prior_dataset(coarse_sphere, hand, checkpoint=ckpt, **kw)
    assert resumed.config["complete"] and resumed.event_count == 8
    full = generate_prior_dataset(coarse_sphere, hand, **kw)
    np.testing.assert_array_equal(resumed.displacements, full.displacements)
    np.testing.assert_array_equal(resumed.meta["target_vertex"], full.meta["target_vertex"])
    mag = np.linalg.norm(full.displacements, axis=2).max(1)
    # most events dent the skin (on this 22 mm-edge sphere a finger tip can slip between vertices)
    assert (mag > 5e-4).sum() >= 4 and mag.max() > 3e-3
    # held-out: a PCA of 6 events reconstructs 2 unseen ones no worse than its mean alone
    rows = reconstruction_curve(full.displacements[:6], full.displacements[6:], components=(1, 5))
    assert rows[-1]["relative"] < 1.0
    assert rows[-1]["relative"] <= rows[0]["relative"] + 1e-9


def test_a_static_prior_event_reaches_equilibrium_and_records_it(hand):
    # an index poke on the procedural head, simulated as sim-prior does with the static solver:
    # each copy sits at the origin (sims.tissue.build_tissue_model's copy_offsets), so the float32
    # contact resolves the gap finely enough for the 1e-5 N tolerance (measured before: the same
    # event stopped at 2.3e-4 N after 200 Newton iterations); XPBD events record no residual
    from warpavatar.models.procedural_head import build_procedural_head
    from warpavatar.prior.dataset import PRESS_DEPTH_FRACTION, _head_fields

    head = build_procedural_head()
    kw = dict(events=1, seed=11, kinds=["index_poke"], batch=1)
    static = generate_prior_dataset(head, hand, settings=SimSettings(solver="static"), **kw)
    assert static.meta["residual"][0] <= SimSettings().force_tolerance, static.meta["residual"]
    assert static.config["max_depth_fraction"] == PRESS_DEPTH_FRACTION
    thickness = _head_fields(head.v_template.numpy(), head.faces.numpy(), {k: v.numpy() for k, v in head.regions.items()})["thickness"]
    assert static.meta["depth"][0] <= PRESS_DEPTH_FRACTION * thickness[static.meta["target_vertex"][0]] + 1e-9
    dent = np.linalg.norm(static.displacements[0], axis=1).max()
    assert 0.8 * static.meta["depth"][0] < dent < 1.5 * static.meta["depth"][0]  # pressed to about its depth
    xpbd = generate_prior_dataset(head, hand, settings=_FAST, **kw)
    assert np.isnan(xpbd.meta["residual"][0]) and xpbd.meta["depth"][0] == static.meta["depth"][0]


# -- CLI --------------------------------------------------------------------------------------------


def test_cli_errors_are_one_line(tmp_path):
    for argv in (["sim-prior", "--out", str(tmp_path / "x.npz"), "--events", "-1"],
                 ["sim-prior", "--out", str(tmp_path / "x.npz"), "--events", "4", "--time-limit", "0"],
                 ["sim-prior", "--out", str(tmp_path / "x.npz"), "--events", "4", "--solver", "static", "--force-tolerance", "0"],
                 ["prior-from-decaf", str(tmp_path / "missing.npy"), "--out", str(tmp_path / "p.npz")]):
        r = subprocess.run([sys.executable, "-m", "warpavatar.cli", *argv], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_cli_prior_from_decaf(tmp_path):
    deforms = tmp_path / "deforms.npy"
    np.save(deforms, np.random.default_rng(1).normal(size=(6, 5023, 3)).astype(np.float32) * 1e-3)
    out = tmp_path / "flame_prior.npz"
    r = subprocess.run([sys.executable, "-m", "warpavatar.cli", "prior-from-decaf", str(deforms), "--out", str(out), "--components", "3"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    p = PcaPrior.load(out)
    assert p.basis.shape == (3, 5023, 3) and p.basis.dtype == np.float32


def test_cli_sim_prior_static_time_limited_dataset_only(tmp_path):
    # the static solver through the command, stopped by its time limit after one batch, the
    # dataset alone (--no-build): the events done, their residuals within the tolerance, the
    # checkpoint kept for the rest
    out = tmp_path / "s.npz"
    r = subprocess.run([sys.executable, "-m", "warpavatar.cli", "sim-prior", "--out", str(out), "--events", "4", "--batch", "2",
                        "--kinds", "index_poke", "--solver", "static", "--force-tolerance", "1e-4", "--time-limit", "1e-9",
                        "--no-build"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "--time-limit reached after 2 of 4 events" in r.stderr
    from warpavatar.prior.dataset import load_dataset

    ds = load_dataset(out)
    assert ds.event_count == 2 and not ds.config["complete"] and ds.config["settings"]["solver"] == "static"
    assert np.all(ds.meta["residual"] <= 1e-4) and np.abs(ds.displacements).max() > 1e-3
    assert (tmp_path / "s.partial.npz").exists() and not (tmp_path / "s_pca.npz").exists()


def test_cli_sim_prior_end_to_end(tmp_path):
    # the whole command on the procedural head, tiny: every output, the report's three curves
    out = tmp_path / "p.npz"
    r = subprocess.run([sys.executable, "-m", "warpavatar.cli", "sim-prior", "--out", str(out), "--events", "4", "--batch", "2",
                        "--kinds", "index_poke", "--components", "2", "--holdout", "0.5", "--chart-radius", "0.05",
                        "--chart-resolution", "21"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    for suffix in (".npz", "_pca.npz", "_chart.npz", "_variance.png", "_components.png", "_report.md"):
        assert (tmp_path / f"p{suffix}").stat().st_size > 0
    assert not (tmp_path / "p.partial.npz").exists()
    from warpavatar.prior.dataset import load_dataset

    ds = load_dataset(out)
    assert np.all(ds.meta["contact_vertex"] >= 0) and np.abs(ds.displacements).max() > 1e-3
    report = (tmp_path / "p_report.md").read_text()
    assert "Held-out reconstruction" in report and "per site" in report and "chart prior" in report
    from warpavatar.prior.chart import ChartPrior

    chart = ChartPrior.load(tmp_path / "p_chart.npz")
    assert chart.resolution == 21 and chart.radius == 0.05 and chart.n_components >= 1
    # prior-build rebuilds the priors of the dataset without simulating: same chart prior
    (tmp_path / "p_chart.npz").unlink()
    r = subprocess.run([sys.executable, "-m", "warpavatar.cli", "prior-build", str(out), "--components", "2", "--holdout", "0.5",
                        "--chart-radius", "0.05", "--chart-resolution", "21"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    again = ChartPrior.load(tmp_path / "p_chart.npz")
    np.testing.assert_allclose(again.basis, chart.basis, atol=1e-6)
    r = subprocess.run([sys.executable, "-m", "warpavatar.cli", "prior-build", str(tmp_path / "p_pca.npz")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not a prior dataset" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_shipped_prior_loads():
    from warpavatar.prior.pca import DEFAULT_PRIOR_PATH, load_default_prior

    p = load_default_prior()
    assert p.vertex_count == 8666 and p.basis.dtype == np.float32
    b = p.basis.reshape(p.n_components, -1).astype(np.float64)
    np.testing.assert_allclose(b @ b.T, np.eye(p.n_components), atol=1e-4)
    assert np.all(np.diff(p.explained_variance) <= 1e-12) and DEFAULT_PRIOR_PATH.stat().st_size <= 5 * 2**20


def test_shipped_chart_prior_loads_and_places():
    from warpavatar.prior.chart import DEFAULT_CHART_PRIOR_PATH, ChartSurface, load_default_chart_prior
    from warpavatar.models.procedural_head import build_procedural_head

    chart = load_default_chart_prior()
    assert chart.n_components >= 20 and chart.basis.dtype == np.float32 and DEFAULT_CHART_PRIOR_PATH.stat().st_size <= 5 * 2**20
    b = chart.basis.reshape(chart.n_components, -1).astype(np.float64)
    np.testing.assert_allclose(b @ b.T, np.eye(chart.n_components), atol=1e-4)
    head = build_procedural_head()
    surface = ChartSurface(head.v_template.numpy(), head.faces.numpy())
    cheek = int(head.regions["cheek_left"][0])
    placed = chart.at_vertex(surface, cheek, n_components=10)
    assert placed.vertex_count == head.vertex_count and placed.n_components == 10
    # the leading component dents the skin near the cheek vertex, not elsewhere
    mag = np.linalg.norm(placed.basis[0], axis=1)
    dist = np.linalg.norm(head.v_template.numpy() - head.v_template.numpy()[cheek], axis=1)
    assert (mag[dist < 0.03] ** 2).sum() > 0.5 * (mag**2).sum()


def test_shipped_chart_priors_per_kind():
    # a companion per scenario kind beside the pooled asset (what the fit picks from the tracked
    # contact); the fingertip kind's leading components sit closer to the contact than the pooled
    # prior's, which the wide palm and jaw fields dominate
    from warpavatar.prior.chart import DEFAULT_CHART_PRIOR_PATH, ChartPrior, load_default_chart_prior
    from warpavatar.prior.scenarios import SCENARIO_KINDS

    def spread(p, k=4):
        G = p.resolution
        uv = (np.stack(np.meshgrid(np.arange(G), np.arange(G), indexing="ij"), -1) / (G - 1) * 2 - 1) * p.radius
        w = (p.basis[:k] ** 2).sum(-1).sum(0)
        return float(np.sqrt((w * (uv**2).sum(-1)).sum() / w.sum()))

    pooled = load_default_chart_prior()
    for kind in SCENARIO_KINDS:
        path = DEFAULT_CHART_PRIOR_PATH.with_name(f"{DEFAULT_CHART_PRIOR_PATH.stem}_{kind}.npz")
        p = ChartPrior.load(path)
        assert p.n_components >= 20 and p.basis.dtype == np.float32 and path.stat().st_size <= 2 * 2**20
        assert (p.radius, p.resolution) == (pooled.radius, pooled.resolution) and f"kind {kind}" in p.pca.source
        b = p.basis.reshape(p.n_components, -1).astype(np.float64)
        np.testing.assert_allclose(b @ b.T, np.eye(p.n_components), atol=1e-4)
        if kind == "index_poke":
            assert spread(p) < 0.5 * spread(pooled), (spread(p), spread(pooled))


def test_prior_build_reports_a_prior_per_kind(tmp_path):
    # a dataset of two kinds of analytic dents on the procedural head (no simulation): the report
    # gives the per-kind chart-prior table, each kind better served by its own prior than the
    # mixture by one
    from warpavatar.models.procedural_head import build_procedural_head
    from warpavatar.prior.dataset import PriorDataset

    head = build_procedural_head()
    v = head.v_template.numpy().astype(np.float64)
    cheek = head.regions["cheek_left"].numpy()
    rng = np.random.default_rng(0)
    N = 24
    centres = rng.choice(cheek, N, replace=False)
    kinds = np.array(["index_poke", "palm_cheek"] * (N // 2))
    normals = v - v.mean(0)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    disp = np.zeros((N, len(v), 3), dtype=np.float32)
    for i, (c, k) in enumerate(zip(centres, kinds)):
        sigma, depth = (0.006, 0.006) if k == "index_poke" else (0.02, 0.006 * 0.006 / 0.02)
        r = np.linalg.norm(v - v[c], axis=1)
        disp[i] = -normals * (depth * rng.uniform(0.5, 1.5) * np.exp(-0.5 * (r / sigma) ** 2))[:, None]
    meta = {"kind": kinds, "region": np.array(["cheek_left"] * N), "target_vertex": centres.astype(np.int32),
            "contact_vertex": centres.astype(np.int32)}
    PriorDataset.from_dense(disp, meta, {"seed": 0}).save_dataset(tmp_path / "d.npz")
    r = subprocess.run([sys.executable, "-m", "warpavatar.cli", "prior-build", str(tmp_path / "d.npz"), "--components", "3",
                        "--holdout", "0.25", "--chart-radius", "0.06", "--chart-resolution", "31"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    report = (tmp_path / "d_report.md").read_text()
    table = report[report.index("each kind reconstructed by a chart prior of its own kind"):]
    assert "| components | index_poke | palm_cheek | pooled |" in table
    one = [line for line in table.splitlines() if line.startswith("| 1 |") or line.startswith("| 5 |")]
    assert one, table
    chart = report[report.index("contact-centred chart prior"):report.index("each kind reconstructed")]
    mixed = float(re.search(r"\| \d+ \| [\d.]+ \| ([\d.]+) % \|", chart).group(1))
    pooled = float(one[0].split("|")[-2].strip().split()[0])
    assert pooled < mixed
    # one chart prior per kind beside the pooled one, from that kind's events: the fingertip
    # kind's leading component is as narrow as its dents (σ 6 mm), the palm's as wide (σ 20 mm)
    from warpavatar.prior.chart import ChartPrior

    width = {}
    for kind in ("index_poke", "palm_cheek"):
        p = ChartPrior.load(tmp_path / f"d_chart_{kind}.npz")
        assert 1 <= p.n_components <= 12 and f"kind {kind}: 12 events" in p.pca.source
        G = p.resolution
        uv = (np.stack(np.meshgrid(np.arange(G), np.arange(G), indexing="ij"), -1) / (G - 1) * 2 - 1) * p.radius
        w = (p.basis[0] ** 2).sum(-1)
        width[kind] = float(np.sqrt((w * (uv**2).sum(-1)).sum() / w.sum()))
    assert width["index_poke"] < 0.6 * width["palm_cheek"], width
