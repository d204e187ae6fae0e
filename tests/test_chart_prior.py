"""Contact-centred chart prior (warpavatar.prior.chart) on an analytic sphere 'head'.

References: Gaussian dents along the sphere's normals written in closed form, brute-force
nearest vertices, and the per-vertex PCA (warpavatar.prior.pca.build_pca) of the same events."""

import numpy as np
import pytest
import trimesh

from warpavatar.prior.chart import ChartPrior, ChartSurface, build_chart_prior, chart_reconstruction_by_kind, chart_reconstruction_curve, contact_frame, contact_points, contact_vertex
from warpavatar.errors import UserError
from warpavatar.prior.pca import build_pca, reconstruction_curve

R_HEAD = 0.09
SIGMA = 0.008


@pytest.fixture(scope="module")
def sphere():
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=R_HEAD)  # ~2.2 mm edges
    return mesh, ChartSurface(mesh.vertices, mesh.faces)


def dent(vertices, centre, depth, sigma=SIGMA):
    """Gaussian dent [V, 3] m along the inward normal, centred on vertex ``centre``."""
    n = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    r = np.linalg.norm(vertices - vertices[centre], axis=1)
    return -n * (depth * np.exp(-0.5 * (r / sigma) ** 2))[:, None]


def front_vertices(mesh, count, rng):
    """Vertex ids on the front cap (z > 0.6 R), as contact centres."""
    ids = np.nonzero(mesh.vertices[:, 2] > 0.6 * R_HEAD)[0]
    return rng.choice(ids, count, replace=False)


def test_contact_frame_is_orthonormal_and_continuous():
    for n in ([0, 0, 1], [0.3, 0.2, 0.9], [0, -1, 0], [0.1, 0.95, 0.2], [0, 0.75, 0.66]):
        f = contact_frame(n)
        np.testing.assert_allclose(f @ f.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(f[2], np.asarray(n) / np.linalg.norm(n), atol=1e-12)
        assert np.linalg.det(f) > 0
    # no jump where the reference axis starts to blend (|n_y| = 0.6) or ends (0.9)
    for ny in (0.6, 0.9):
        a = contact_frame([0.0, ny - 1e-4, np.sqrt(1 - (ny - 1e-4) ** 2)])
        b = contact_frame([0.0, ny + 1e-4, np.sqrt(1 - (ny + 1e-4) ** 2)])
        assert np.abs(a - b).max() < 1e-2


def test_chart_round_trip_of_a_smooth_dent(sphere):
    mesh, surf = sphere
    c = int(np.argmax(mesh.vertices[:, 2]))
    d = dent(mesh.vertices, c, 0.006)
    chart = surf.chart(c, 0.04, 81)  # 1 mm grid
    g = chart.encode(d)
    # at the centre the dent is purely normal (−depth along n) in the chart frame
    mid = g[40, 40]
    np.testing.assert_allclose(mid, [0.0, 0.0, -0.006], atol=2e-4)
    back = chart.decode(g, len(mesh.vertices))
    err = np.linalg.norm(back - d, axis=1)
    assert err.max() < 3e-4  # of a 6 mm dent
    # vertices off the chart get zero; chart vertices are the front ones within the square
    off = np.setdiff1d(np.arange(len(mesh.vertices)), chart.vertex_ids)
    assert np.all(back[off] == 0.0)
    assert np.all(mesh.vertices[chart.vertex_ids, 2] > 0)


def test_chart_prior_generalises_to_new_contact_sites(sphere):
    # the same dent shape (random depth and width) at random front vertices: the chart prior
    # reconstructs held-out events at NEW sites with 3 components; the per-vertex PCA cannot
    mesh, surf = sphere
    rng = np.random.default_rng(0)
    centres = front_vertices(mesh, 70, rng)
    depths = rng.uniform(0.003, 0.01, len(centres))
    sigmas = rng.uniform(0.006, 0.01, len(centres))
    events = np.stack([dent(mesh.vertices, c, d, s) for c, d, s in zip(centres, depths, sigmas)])
    train, test = slice(0, 55), slice(55, None)
    rows = chart_reconstruction_curve(events[train], centres[train], events[test], centres[test], surf, components=(3, 10),
                                      radius=0.04, resolution=41)
    flat = reconstruction_curve(events[train], events[test], components=(3, 10))
    assert rows[0]["chart_only"] < 0.05
    assert rows[0]["relative"] < 0.12
    assert flat[1]["relative"] > 0.5  # vertex-space PCA with 10 components: most of it lost


def test_prior_per_kind_spans_what_one_prior_cannot(sphere):
    # two kinds of event, each a one-parameter family (depth) of a fixed dent shape: a narrow
    # dent and a wide one. One component per kind reconstructs each kind up to the chart's
    # sampling; one component for the mixture cannot hold both shapes
    mesh, surf = sphere
    rng = np.random.default_rng(3)
    centres = front_vertices(mesh, 60, rng)
    kinds = np.array(["narrow", "wide"] * 30)
    depths = rng.uniform(0.003, 0.01, len(centres))
    # the wide dents shallower by the width ratio: both kinds carry about the same energy, so the
    # mixture's one component cannot serve one kind at the other's expense unnoticed
    shape = {"narrow": (1.0, 0.005), "wide": (0.005 / 0.012, 0.012)}
    events = np.stack([dent(mesh.vertices, c, d * shape[k][0], shape[k][1]) for c, d, k in zip(centres, depths, kinds)])
    train, test = slice(0, 44), slice(44, None)
    kw = dict(components=(1,), radius=0.05, resolution=51)
    by_kind = chart_reconstruction_by_kind(events[train], centres[train], kinds[train], events[test], centres[test], kinds[test],
                                           surf, **kw)
    mixed = chart_reconstruction_curve(events[train], centres[train], events[test], centres[test], surf, **kw)
    assert sorted(by_kind["kinds"]) == ["narrow", "wide"] and by_kind["skipped"] == []
    per = [rows[0]["relative"] for rows in by_kind["kinds"].values()]
    pooled = by_kind["pooled"][0]["relative"]
    assert max(per) < 0.08 and min(per) <= pooled <= max(per)
    assert mixed[0]["relative"] > 0.15 and mixed[0]["relative"] > 3 * pooled
    # a kind without training events is skipped, not a crash
    lone = kinds[test].copy()
    lone[0] = "palm"
    assert chart_reconstruction_by_kind(events[train], centres[train], kinds[train], events[test], centres[test], lone, surf,
                                        **kw)["skipped"] == ["palm"]


def test_at_vertex_places_the_prior(sphere, tmp_path):
    mesh, surf = sphere
    rng = np.random.default_rng(1)
    centres = front_vertices(mesh, 30, rng)
    events = np.stack([dent(mesh.vertices, c, d) for c, d in zip(centres, rng.uniform(0.003, 0.01, 30))])
    prior = build_chart_prior(events, centres, surf, n_components=4, radius=0.04, resolution=41, source="test")
    path = tmp_path / "chart.npz"
    prior.save(path)
    back = ChartPrior.load(path)
    np.testing.assert_array_equal(back.basis, prior.basis.astype(np.float32))
    assert back.radius == prior.radius and back.resolution == prior.resolution
    # placed at a new vertex: per-vertex prior, orthonormal, zero off its chart, and a dent at
    # that vertex lies (almost) in its span
    c = int(front_vertices(mesh, 1, np.random.default_rng(7))[0])
    placed = back.at_vertex(surf, c, n_components=3)
    B = placed.basis.reshape(placed.n_components, -1).astype(np.float64)
    np.testing.assert_allclose(B @ B.T, np.eye(placed.n_components), atol=1e-5)
    chart = surf.chart(c, back.radius, back.resolution)
    off = np.setdiff1d(np.arange(len(mesh.vertices)), chart.vertex_ids)
    assert np.all(placed.basis[:, off] == 0.0) and np.all(placed.mean[off] == 0.0)
    target = dent(mesh.vertices, c, 0.007)
    rec = placed.reconstruct(placed.project(target))
    assert np.linalg.norm(rec - target) < 0.15 * np.linalg.norm(target)


def test_contact_vertex_of_a_pressing_sphere(sphere):
    mesh, _ = sphere
    c = 123
    n = mesh.vertices[c] / R_HEAD
    finger = trimesh.creation.icosphere(subdivisions=2, radius=0.008)
    pressed = finger.vertices + mesh.vertices[c] + n * (0.008 - 0.004)  # 4 mm in
    assert contact_vertex(mesh.vertices, mesh.faces, pressed) == c
    hovering = finger.vertices + mesh.vertices[c] + n * (0.008 + 0.003)  # 3 mm outside
    assert contact_vertex(mesh.vertices, mesh.faces, hovering) == c
    # both poses in one query: the same vertex, and the finger's depth (4 mm in, 3 mm out; the
    # 2.2 mm facets of the sphere put its surface up to ~0.02 mm inside the true radius)
    ids, depth = contact_points(mesh.vertices, mesh.faces, np.stack([pressed, hovering]))
    assert list(ids) == [c, c]
    np.testing.assert_allclose(depth, [0.004, -0.003], atol=1e-4)


def test_bad_inputs(sphere, tmp_path):
    mesh, surf = sphere
    with pytest.raises(ValueError, match="centre"):
        surf.chart(len(mesh.vertices), 0.04, 41)
    with pytest.raises(UserError, match=r"displacements: expected shape \[N, "):
        build_chart_prior(np.zeros((3, 5, 3)), [0, 1, 2], surf, n_components=2)
    with pytest.raises(UserError, match="centres"):
        build_chart_prior(np.zeros((3, len(mesh.vertices), 3)), [0, 1], surf, n_components=2)
    other = tmp_path / "pca.npz"
    build_pca(np.random.default_rng(0).normal(size=(4, 10, 3)), 2).save(other)
    with pytest.raises(UserError, match="not a chart prior"):
        ChartPrior.load(other)


# --- discrete exponential map charts --------------------------------------------------------

R_SMALL = 0.035  # a head-sized radius of curvature at the chin or jaw


def great_circle_uv(points, centre_point, frame, radius):
    """Analytic exponential map of a sphere (centre at the origin) at ``centre_point``: the
    great-circle distance [m] along the direction of each point's projection on the tangent
    plane, in the (t1, t2) axes of ``frame``. Returns (uv [N, 2], distance [N])."""
    n0 = centre_point / np.linalg.norm(centre_point)
    dist = radius * np.arccos(np.clip(points @ n0 / np.linalg.norm(points, axis=1), -1.0, 1.0))
    tangent = points @ frame[:2].T
    direction = tangent / np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-15)
    return dist[:, None] * direction, dist


def geodesic_dent(vertices, radius, dent_centre, depth, sigma):
    """Gaussian dent [V, 3] m of a sphere along its inward normals, in great-circle distance
    from the unit direction ``dent_centre``."""
    n = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    dist = radius * np.arccos(np.clip(n @ dent_centre, -1.0, 1.0))
    return -n * (depth * np.exp(-0.5 * (dist / sigma) ** 2))[:, None]


@pytest.fixture(scope="module")
def small_sphere():
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=R_SMALL)  # ~0.9 mm edges
    return mesh, ChartSurface(mesh.vertices, mesh.faces)


def test_dem_coordinates_match_the_sphere_exponential_map(sphere):
    mesh, _ = sphere
    surf = ChartSurface(mesh.vertices, mesh.faces)
    # the exact normals: the smoothed facet normals of the icosphere tilt by up to 0.006 rad,
    # which moves the whole chart by R_HEAD × tilt (~0.4 mm) against the analytic map
    surf.normals = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
    R = 0.04
    for c in (int(np.argmax(mesh.vertices[:, 2])), 123, 5000):
        chart = surf.chart(c, R, 41)
        np.testing.assert_allclose(chart.frame, contact_frame(surf.normals[c]), atol=1e-12)
        ref, dist = great_circle_uv(mesh.vertices[chart.vertex_ids], mesh.vertices[c], chart.frame, R_HEAD)
        near = dist <= R
        assert near.sum() > 400
        err = np.linalg.norm(chart.vertex_uv - ref, axis=1)
        # within 3 % of the distance (1e-6 m: rounding at the centre itself)
        assert np.all(err[near] <= 0.03 * dist[near] + 1e-6), np.max(err[near] / np.maximum(dist[near], 1e-9))
        radial = np.abs(np.linalg.norm(chart.vertex_uv, axis=1) - dist)
        assert np.all(radial[near] <= 0.01 * dist[near] + 1e-6)
        # the chart holds the vertices inside the square by the analytic map (up to its 3 %),
        # and no other (the antipode, where the analytic direction is undefined, left out)
        all_uv, all_dist = great_circle_uv(mesh.vertices, mesh.vertices[c], chart.frame, R_HEAD)
        inside = np.nonzero(np.all(np.abs(all_uv) <= R * 0.97, 1) & (all_dist < 2 * R))[0]
        assert set(inside) <= set(chart.vertex_ids)
        assert np.all(np.abs(ref) <= 1.03 * R)
        # frames: orthonormal, right-handed, n = the smoothed normal
        F = chart.vertex_frames
        np.testing.assert_allclose(np.einsum("mij,mkj->mik", F, F), np.broadcast_to(np.eye(3), F.shape), atol=1e-9)
        assert np.all(np.linalg.det(F) > 0)
        np.testing.assert_allclose(F[:, 2], surf.normals[chart.vertex_ids], atol=1e-9)


def test_dent_wrapping_past_the_silhouette_round_trips(small_sphere):
    # a dent 4.5 cm (74°) from the contact along the chart's diagonal on a 3.5 cm sphere: it
    # reaches past 90°, where the skin faces away from the contact (a ray along −n never sees it)
    mesh, surf = small_sphere
    c = int(np.argmax(mesh.vertices[:, 2]))
    R, G = 0.06, 121  # 1 mm grid
    chart = surf.chart(c, R, G)
    f = chart.frame
    angle = 0.045 / R_SMALL
    dent_dir = np.cos(angle) * f[2] + np.sin(angle) * (f[0] + f[1]) / np.sqrt(2.0)
    d = geodesic_dent(mesh.vertices, R_SMALL, dent_dir, 0.005, 0.01)
    n0 = mesh.vertices[c] / R_SMALL
    behind = mesh.vertices @ n0 < 0.0
    assert np.sum(d[behind] ** 2) > 0.05 * np.sum(d**2)  # the test means something (7 % of it)
    g = chart.encode(d)
    # the chart sees the dent along each vertex's own normal: (0, 0, −depth) at its centre
    i = int(np.rint((0.045 / np.sqrt(2.0) + R) / (2 * R) * (G - 1)))
    np.testing.assert_allclose(g[i, i], [0.0, 0.0, -0.005], atol=2e-4)
    back = chart.decode(g, len(mesh.vertices))
    err = np.linalg.norm(back - d, axis=1)
    assert np.linalg.norm(back - d) < 0.05 * np.linalg.norm(d)  # a height-field chart: 35 %
    assert err[chart.vertex_ids].max() < 2.5e-4  # of a 5 mm dent
    # the skin behind the silhouette is in the chart (but for the dent's tail past |u|, |v| = R)
    # and round-trips as well as the rest
    in_chart = np.zeros(len(d), dtype=bool)
    in_chart[chart.vertex_ids] = True
    assert np.linalg.norm(d[behind & in_chart]) > 0.9 * np.linalg.norm(d[behind])
    assert np.linalg.norm((back - d)[behind & in_chart]) < 0.03 * np.linalg.norm(d[behind])


def test_dem_chart_is_equivariant_under_rotation_about_up(small_sphere):
    # jittered so no two Dijkstra distances tie (ties could settle in a different order)
    mesh, _ = small_sphere
    rng = np.random.default_rng(3)
    v = mesh.vertices * (1.0 + 0.003 * rng.uniform(-1, 1, (len(mesh.vertices), 1)))
    a = 0.7
    rot = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    c = int(np.argmax(v[:, 2] - 0.3 * v[:, 1]))  # normal off the up axis: contact_frame follows up
    dent_dir = v[c] / np.linalg.norm(v[c]) + np.array([0.3, 0.2, 0.0])
    d = geodesic_dent(v, R_SMALL, dent_dir / np.linalg.norm(dent_dir), 0.004, 0.008)
    charts = []
    for verts, disp in ((v, d), (v @ rot.T, d @ rot.T)):
        chart = ChartSurface(verts, mesh.faces).chart(c, 0.04, 41)
        charts.append((chart, chart.encode(disp)))
    (c0, g0), (c1, g1) = charts
    np.testing.assert_allclose(c1.frame, c0.frame @ rot.T, atol=1e-9)
    np.testing.assert_array_equal(c0.vertex_ids, c1.vertex_ids)
    np.testing.assert_allclose(c0.vertex_uv, c1.vertex_uv, atol=1e-9)
    assert np.abs(g0).max() > 1e-3
    np.testing.assert_allclose(g0, g1, atol=1e-9)


def test_load_refuses_a_prior_of_another_parametrisation(sphere, tmp_path):
    mesh, surf = sphere
    rng = np.random.default_rng(2)
    centres = front_vertices(mesh, 6, rng)
    events = np.stack([dent(mesh.vertices, c, 0.005) for c in centres])
    prior = build_chart_prior(events, centres, surf, n_components=2, radius=0.03, resolution=21)
    path = tmp_path / "chart.npz"
    prior.save(path)
    with np.load(path) as z:
        fields = {k: z[k] for k in z.files}
    assert str(fields.pop("parametrisation")) == "dem"
    untagged = tmp_path / "old_chart.npz"
    np.savez(untagged, **fields)
    with pytest.raises(UserError, match=r"old_chart\.npz.*rebuild it with `warpavatar prior-build`"):
        ChartPrior.load(untagged)
    other = tmp_path / "height_field_chart.npz"
    np.savez(other, parametrisation=np.str_("height_field"), **fields)
    with pytest.raises(UserError, match=r"height_field_chart\.npz.*'height_field'.*prior-build"):
        ChartPrior.load(other)
