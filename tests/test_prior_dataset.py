"""The compact contact-event dataset (warpavatar.prior.dataset: sparse float16 mm storage, its
file, subsets, concatenation) and the streaming prior build (warpavatar.prior.pca.IncrementalPca).

References: the dense arrays the dataset was made from (float16 rounding bound), numpy's exact
PCA through build_pca on the whole array (the N × N Gram matrix), and numpy's eigvalsh of the
sample covariance."""

import subprocess
import sys

import numpy as np
import pytest

from warpavatar.errors import UserError
from warpavatar.prior.chart import ChartSurface, build_chart_prior, chart_reconstruction_curve
from warpavatar.prior.dataset import DATASET_FORMAT, DISPLACEMENT_ENERGY_TAIL, DISPLACEMENT_FLOOR, PriorDataset, concatenate_datasets, load_dataset, sparse_events
from warpavatar.prior.pca import IncrementalPca, build_pca, reconstruction_curve, site_reconstruction_curve


def _dents(rng, vertices, n, *, sigma=0.01, depth=0.004):
    """n Gaussian dents [n, V, 3] m at random vertices, along the outward direction, exactly zero
    beyond 4 sigma (as a simulated patch is)."""
    centre = vertices.mean(0)
    normal = (vertices - centre) / np.linalg.norm(vertices - centre, axis=1, keepdims=True)
    out = np.zeros((n, len(vertices), 3))
    sites = rng.integers(len(vertices), size=n)
    for i, c in enumerate(sites):
        r = np.linalg.norm(vertices - vertices[c], axis=1)
        amp = depth * rng.uniform(0.3, 1.0) * np.exp(-0.5 * (r / sigma) ** 2) * (r < 4 * sigma)
        out[i] = -normal * amp[:, None]
    return out.astype(np.float32), sites


def _meta(n, sites, kinds=("index_poke", "palm_cheek")):
    return {"kind": np.array([kinds[i % len(kinds)] for i in range(n)]), "region": np.array(["cheek_left"] * n),
            "target_vertex": sites.astype(np.int32), "contact_vertex": sites.astype(np.int32),
            "depth": np.full(n, 0.004, np.float32), "seed": np.arange(n, dtype=np.int64)}


@pytest.fixture(scope="module")
def sphere():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=4, radius=0.09)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_sparse_events_round_trip_within_float16(tmp_path, sphere):
    v, _ = sphere
    rng = np.random.default_rng(0)
    dense, sites = _dents(rng, v, 12)
    ds = PriorDataset.from_dense(dense, _meta(12, sites), {"seed": 3})
    back = ds.displacements
    kept = np.zeros(dense.shape[:2], dtype=bool)
    kept[np.repeat(np.arange(12), np.diff(ds.offsets)), ds.vertex_ids] = True
    # kept: float16's 11 significant bits, |error| <= 2^-11 |d| per component
    assert (np.abs(back[kept].astype(np.float64) - dense[kept]) <= 2.0**-11 * np.abs(dense[kept]) + 1e-12).all()
    # dropped: the rim, at most the energy tail of each event, and the largest kept one is the largest
    sq = (dense.astype(np.float64) ** 2).sum(2)
    assert ((sq * ~kept).sum(1) <= DISPLACEMENT_ENERGY_TAIL * sq.sum(1)).all()
    assert ((sq * ~kept).max(1) <= (sq * kept).min(1, initial=np.inf, where=kept)).all()
    # a Gaussian's |d|² holds all but 1e-4 within r = 3.03 σ: (3.03 / 4)² = 57 % of its 4 σ support
    assert 0.5 < kept.sum() / (sq >= DISPLACEMENT_FLOOR**2).sum() < 0.65
    offsets, ids, _ = sparse_events(dense, energy_tail=0.0)
    assert len(ids) == int((sq >= DISPLACEMENT_FLOOR**2).sum()) and offsets[-1] == len(ids)
    path = tmp_path / "d.npz"
    ds.save_dataset(path)
    loaded = load_dataset(path)
    np.testing.assert_array_equal(loaded.displacements, back)
    assert loaded.config == {"seed": 3} and list(loaded.meta["kind"]) == list(ds.meta["kind"])
    # far smaller than the dense float32 copy
    assert path.stat().st_size < 0.25 * dense.nbytes
    # chunks, subsets and concatenation are the same events
    idx = np.array([7, 2, 5])
    np.testing.assert_array_equal(ds.subset(idx).displacements, back[idx])
    np.testing.assert_array_equal(np.concatenate([d for _, d in ds.chunks(size=5)]), back)
    both = concatenate_datasets([ds.subset([0, 1]), ds.subset([2, 3, 4])])
    np.testing.assert_array_equal(both.displacements, back[:5])
    np.testing.assert_array_equal(both.meta["seed"], np.arange(5))


def test_dataset_files_of_older_and_broken_layouts(tmp_path, sphere):
    v, _ = sphere
    dense, sites = _dents(np.random.default_rng(1), v, 4)
    old = tmp_path / "dense.npz"
    np.savez(old, displacements=dense, config_json="{}", **_meta(4, sites))
    ds = PriorDataset.from_dense(dense, _meta(4, sites))
    np.testing.assert_array_equal(load_dataset(old).displacements, ds.displacements)  # stored sparse on reading
    fields = dict(format=np.str_(DATASET_FORMAT), vertex_count=np.int64(len(v)), offsets=ds.offsets, vertex_ids=ds.vertex_ids,
                  values_mm=ds.values_mm, config_json="{}", **ds.meta)
    for name, change, message in [
        ("offsets.npz", dict(offsets=ds.offsets[::-1]), "inconsistent sparse events"),
        ("ids.npz", dict(vertex_ids=ds.vertex_ids + len(v)), "inconsistent sparse events"),
        ("format.npz", dict(format=np.str_("dense/9")), "dataset format 'dense/9'"),
        ("meta.npz", dict(depth=np.zeros(3, np.float32)), "per-event fields depth"),
        ("nan.npz", dict(values_mm=np.full_like(ds.values_mm, np.nan)), "values_mm holds NaN"),
    ]:
        np.savez(tmp_path / name, **dict(fields, **change))
        with pytest.raises(UserError, match=message):
            load_dataset(tmp_path / name)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(UserError, match="junk.npz: not a prior dataset"):
        load_dataset(tmp_path / "junk.npz")
    with pytest.raises(UserError, match="b: events of a 5-vertex head"):
        concatenate_datasets([ds, PriorDataset.from_dense(np.zeros((2, 5, 3)), {})], names=["a", "b"])


def test_incremental_pca_in_chunks_is_the_exact_pca():
    rng = np.random.default_rng(2)
    N, P = 45, 40
    data = rng.normal(size=(N, P, 3)) @ np.diag([3.0, 1.0, 0.2]) * 1e-3 + 0.02
    exact = build_pca(data, N - 1)
    acc = IncrementalPca(P)
    for s in range(0, N, 7):  # uneven chunks, the last one short
        acc.update(data[s : s + 7])
    merged = acc.prior(N - 1)
    cov = np.cov(data.reshape(N, -1).T)
    np.testing.assert_allclose(merged.explained_variance, np.sort(np.linalg.eigvalsh(cov))[::-1][: N - 1], rtol=1e-5)
    np.testing.assert_allclose(merged.explained_variance, exact.explained_variance, rtol=1e-5)
    np.testing.assert_allclose(merged.total_variance, np.trace(cov), rtol=1e-10)
    np.testing.assert_allclose(merged.mean, data.mean(0), atol=1e-7)
    a = merged.basis.reshape(N - 1, -1).astype(np.float64)
    b = exact.basis.reshape(N - 1, -1).astype(np.float64)
    np.testing.assert_allclose(np.abs((a * b).sum(1)), 1.0, atol=1e-4)  # the same directions, up to sign
    np.testing.assert_allclose(a @ a.T, np.eye(N - 1), atol=1e-5)


def test_incremental_pca_with_a_bounded_rank_keeps_the_leading_directions():
    # 600 samples of a spectrum decaying as 1/k^1.5 over 300 directions: kept to 40 directions
    # between chunks of 50, the first 10 variances and directions stay those of the exact PCA
    # (measured: variances within 0.08 %, projectors 0.35 % apart; at rank 20: 0.42 %, 1.2 %)
    rng = np.random.default_rng(4)
    N, P, K = 600, 100, 300
    q, _ = np.linalg.qr(rng.normal(size=(3 * P, K)))
    sd = 1e-3 * np.arange(1, K + 1) ** -0.75
    data = ((rng.normal(size=(N, K)) * sd) @ q.T).reshape(N, P, 3)
    exact = build_pca(data, 10)
    acc = IncrementalPca(P, rank=40)
    for s in range(0, N, 50):
        acc.update(data[s : s + 50])
    approx = acc.prior(10)
    assert acc.directions.shape == (40, 3 * P)
    np.testing.assert_allclose(approx.explained_variance, exact.explained_variance, rtol=2e-3)
    a = approx.basis.reshape(10, -1).astype(np.float64)
    b = exact.basis.reshape(10, -1).astype(np.float64)
    # the 10-dimensional subspaces: projector difference small against its norm √(2·10)
    assert np.linalg.norm(a.T @ a - b.T @ b) < 0.01 * np.sqrt(20)
    np.testing.assert_allclose(approx.total_variance, exact.total_variance, rtol=1e-10)


def test_curves_and_chart_prior_read_a_dataset_as_the_array(sphere):
    # the held-out curves and the chart prior from the sparse dataset, read in chunks, equal those
    # of its dense array (fewer events than the streaming rank: the merge is exact)
    v, f = sphere
    rng = np.random.default_rng(5)
    dense, sites = _dents(rng, v, 40)
    ds = PriorDataset.from_dense(dense, _meta(40, sites))
    arr = ds.displacements
    train, test = np.arange(30), np.arange(30, 40)
    for a, b in zip(reconstruction_curve(ds.subset(train), ds.subset(test), (2, 8)), reconstruction_curve(arr[train], arr[test], (2, 8))):
        assert a["used"] == b["used"] and abs(a["relative"] - b["relative"]) < 1e-6
    s_tr, s_te = np.array(["a", "b"] * 15), np.array(["a", "b"] * 5)
    for a, b in zip(site_reconstruction_curve(ds.subset(train), s_tr, ds.subset(test), s_te, (3,)),
                    site_reconstruction_curve(arr[train], s_tr, arr[test], s_te, (3,))):
        assert abs(a["relative"] - b["relative"]) < 1e-6
    surf = ChartSurface(v, f)
    kw = dict(radius=0.03, resolution=15)
    one = build_chart_prior(ds, sites, surf, n_components=5, **kw)
    other = build_chart_prior(arr, sites, surf, n_components=5, **kw)
    np.testing.assert_allclose(one.pca.explained_variance, other.pca.explained_variance, rtol=1e-5)
    a = chart_reconstruction_curve(ds.subset(train), sites[train], ds.subset(test), sites[test], surf, components=(4,), **kw)
    b = chart_reconstruction_curve(arr[train], sites[train], arr[test], sites[test], surf, components=(4,), **kw)
    assert abs(a[0]["relative"] - b[0]["relative"]) < 1e-6 and abs(a[0]["chart_only"] - b[0]["chart_only"]) < 1e-6


def test_prior_build_reads_several_datasets(tmp_path):
    # two files of analytic dents on the procedural head are built as one: the report counts both
    from warpavatar.models.procedural_head import build_procedural_head

    head = build_procedural_head()
    v = head.v_template.numpy().astype(np.float64)
    cheek = head.regions["cheek_left"].numpy()
    rng = np.random.default_rng(6)
    paths = []
    for part in range(2):
        sites = rng.choice(cheek, 8, replace=False)
        dense = np.zeros((8, len(v), 3), np.float32)
        for i, c in enumerate(sites):
            r = np.linalg.norm(v - v[c], axis=1)
            dense[i, :, 2] = -0.004 * np.exp(-0.5 * (r / 0.008) ** 2) * (r < 0.03)
        meta = _meta(8, sites)
        paths.append(tmp_path / f"part{part}.npz")
        PriorDataset.from_dense(dense, meta, {"seed": part, "batch": 8}).save_dataset(paths[-1])
    r = subprocess.run([sys.executable, "-m", "warpavatar.cli", "prior-build", *map(str, paths), "--components", "3",
                        "--kind-components", "2", "--holdout", "0.25", "--chart-radius", "0.04", "--chart-resolution", "21",
                        "--kind-mixtures", "2"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    report = (tmp_path / "part0_report.md").read_text()
    assert "- events: 16 (seed 0, 1," in report and "from 2 datasets" in report
    assert "Held-out reconstruction (4 events" in report
    # the mixtures: one file per kind, and their held-out table beside the single priors
    from warpavatar.prior.mixture import ChartMixture

    for kind in ("index_poke", "palm_cheek"):
        assert len(ChartMixture.load(tmp_path / f"part0_chart_{kind}_mixture.npz").components) == 2
    assert "by its mixture of 2" in report
    r = subprocess.run([sys.executable, "-m", "warpavatar.cli", "prior-build", str(paths[0]), str(tmp_path / "missing.npz")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1 and "missing.npz" in r.stderr


def test_two_pass_build_equals_the_in_memory_priors_and_curves(sphere):
    # build_dataset_priors (prior-build's streaming two passes) against the in-memory functions on
    # the dense array, the same held-out split: every prior and every curve
    from warpavatar.prior.build import build_dataset_priors
    from warpavatar.prior.chart import chart_reconstruction_by_kind
    from warpavatar.prior.pca import event_sites

    v, f = sphere
    rng = np.random.default_rng(7)
    dense, sites = _dents(rng, v, 48)
    meta = _meta(48, sites, kinds=("index_poke", "palm_cheek", "chin_rest"))
    meta["region"] = np.array(["cheek_left", "jaw", "chin"] * 16)
    ds = PriorDataset.from_dense(dense, meta)
    surf = ChartSurface(v, f)
    kw = dict(radius=0.03, resolution=15)
    built = build_dataset_priors(ds, surf, components=6, kind_components=4, holdout=0.25, seed=1, chunk=10,
                                 progress=lambda *a: None, **kw)
    arr, test, kinds = ds.displacements, built.test, meta["kind"]
    assert test.sum() == 12
    np.testing.assert_allclose(built.pca.explained_variance, build_pca(arr, 6).explained_variance, rtol=1e-5)
    np.testing.assert_allclose(built.chart.pca.explained_variance, build_chart_prior(arr, sites, surf, n_components=6, **kw).pca.explained_variance, rtol=1e-5)
    for k in ("index_poke", "palm_cheek", "chin_rest"):
        sel = kinds == k
        ref = build_chart_prior(arr[sel], sites[sel], surf, n_components=4, **kw)
        np.testing.assert_allclose(built.kind_charts[k].pca.explained_variance, ref.pca.explained_variance, rtol=1e-5)
    ks = [r["components"] for r in built.curve]
    tr, te = arr[~test], arr[test]
    s = event_sites(meta["region"], meta["target_vertex"], v)
    refs = [(built.curve, reconstruction_curve(tr, te, ks)),
            (built.site_curve, site_reconstruction_curve(tr, s[~test], te, s[test], ks)),
            (built.chart_curve, chart_reconstruction_curve(tr, sites[~test], te, sites[test], surf, components=ks, **kw))]
    by_kind = chart_reconstruction_by_kind(tr, sites[~test], kinds[~test], te, sites[test], kinds[test], surf, components=ks, **kw)
    refs += [(built.by_kind["kinds"][k], by_kind["kinds"][k]) for k in by_kind["kinds"]] + [(built.by_kind["pooled"], by_kind["pooled"])]
    assert sorted(built.by_kind["kinds"]) == sorted(by_kind["kinds"]) and built.by_kind["skipped"] == by_kind["skipped"]
    for mine, ref in refs:
        assert len(mine) == len(ref)
        for a, b in zip(mine, ref):
            assert a.keys() == b.keys() and a.get("used") == b.get("used")
            for key in ("relative", "rms_mm", "chart_only"):
                if key in a:
                    assert abs(a[key] - b[key]) <= 1e-6 * max(1.0, abs(b[key])), (key, a, b)


def test_prior_build_bench_at_a_small_size(tmp_path):
    # the bench's streaming and in-memory builds agree on its analytic events, and it writes its report
    from warpavatar.bench.prior_build import main

    assert main(["--events", "24", "--components", "3", "--kind-components", "2", "--chart-resolution", "15",
                 "--out", str(tmp_path)]) == 0
    import json

    row = json.loads((tmp_path / "results.json").read_text())["rows"][0]
    assert row["events"] == 24 and row["curve_diff"] < 1e-6 and row["pca_variance_diff"] < 1e-5 and row["chart_variance_diff"] < 1e-5
    assert "| 24 |" in (tmp_path / "report.md").read_text()


def test_kind_mixtures_split_a_kind_by_where_it_presses(tmp_path, sphere):
    # one kind whose events press narrow dents on one side of the sphere and wide ones on the
    # other: a mixture of 2 clusters by contact position separates them (each cluster's prior is
    # that cluster's chart PCA) and reconstructs held-out events better than the kind's single
    # prior with as many components; the mixture file round-trips
    from warpavatar.prior.build import build_dataset_priors
    from warpavatar.prior.mixture import ChartMixture, cluster_conditions, contact_conditions

    v, f = sphere
    rng = np.random.default_rng(8)
    left = np.nonzero((v[:, 0] > 0.06) & (v[:, 2] > 0))[0]
    right = np.nonzero((v[:, 0] < -0.06) & (v[:, 2] > 0))[0]
    n = 40
    centre = v.mean(0)
    normal = (v - centre) / np.linalg.norm(v - centre, axis=1, keepdims=True)
    dense = np.zeros((n, len(v), 3), np.float32)
    sites = np.zeros(n, np.int64)
    for i in range(n):
        wide = i % 2 == 1
        c = rng.choice(right if wide else left)
        sigma = 0.02 if wide else 0.008
        r = np.linalg.norm(v - v[c], axis=1)
        t1 = np.cross(normal, [0.0, 1.0, 0.0])
        t2 = np.cross(normal, t1)
        g = 0.004 * np.exp(-0.5 * (r / sigma) ** 2)
        # four shapes per side in random mix (a dent, two drags, a rim): rank 4 per side, 8 in all
        a = rng.uniform(-1, 1, 4) + [2, 0, 0, 0]
        dense[i] = (-normal * a[0] + t1 * a[1] + t2 * a[2] + normal * (a[3] * (r / sigma) ** 2)[:, None]) * g[:, None]
        sites[i] = c
    meta = _meta(n, sites, kinds=("palm_cheek",))
    meta["depth"] = rng.uniform(0.003, 0.005, n).astype(np.float32)
    ds = PriorDataset.from_dense(dense, meta)
    surf = ChartSurface(v, f)
    kw = dict(radius=0.04, resolution=31)
    built = build_dataset_priors(ds, surf, components=4, kind_components=2, holdout=0.25, seed=2, kind_mixtures=2,
                                 progress=lambda *a: None, **kw)
    mixture = built.kind_mixtures["palm_cheek"]
    cond = contact_conditions(v, sites, meta["depth"])
    _, _, labels = cluster_conditions(cond, 2, seed=2)
    assert set(labels[0::2]) != set(labels[1::2]) and len(set(labels[0::2])) == 1  # the sides are the clusters
    for j, comp in enumerate(mixture.components):
        sel = labels == j
        ref = build_chart_prior(ds.displacements[sel], sites[sel], surf, n_components=2, **kw)
        np.testing.assert_allclose(comp.pca.explained_variance, ref.pca.explained_variance, rtol=1e-3)
        assert mixture.choose(cond[np.nonzero(sel)[0][0]])[0] == j
    # 5 components: each cluster's prior spans its side's 4 shapes, the kind's single one not all 8
    mixed, single = built.by_kind_mixture["palm_cheek"][0], built.chart_curve[0]  # one kind: the pooled chart prior is the kind's
    assert mixed["components"] == single["components"] == 5
    # the error beyond the chart's own round trip (which the wide dents, cut at 4 cm, set at ~14 %;
    # measured: mixture 2 %, single prior 10 %)
    beyond = [np.sqrt(max(r["relative"] ** 2 - r["chart_only"] ** 2, 0.0)) for r in (mixed, single)]
    assert beyond[0] < 0.4 * beyond[1], (mixed, single)
    mixture.save(tmp_path / "m.npz")
    back = ChartMixture.load(tmp_path / "m.npz")
    np.testing.assert_array_equal(back.centroids, mixture.centroids)
    np.testing.assert_array_equal(back.components[1].basis, mixture.components[1].basis)
    assert back.kind == "palm_cheek"
    np.savez(tmp_path / "bad.npz", kind=np.str_("chart"))
    with pytest.raises(UserError, match="not a chart-prior mixture"):
        ChartMixture.load(tmp_path / "bad.npz")
    ChartMixture(mixture.components, mixture.centroids, np.zeros_like(mixture.scale), "palm_cheek").save(tmp_path / "zero.npz")
    with pytest.raises(UserError, match="scale > 0"):
        ChartMixture.load(tmp_path / "zero.npz")
