"""Contact-centred chart prior (warpavatar.chart_prior) on an analytic sphere 'head'.

References: Gaussian dents along the sphere's normals written in closed form, brute-force
nearest vertices, and the per-vertex PCA (warpavatar.prior.build_pca) of the same events."""

import numpy as np
import pytest
import trimesh

from warpavatar.chart_prior import ChartPrior, ChartSurface, build_chart_prior, chart_reconstruction_curve, contact_frame, contact_points, contact_vertex
from warpavatar.errors import UserError
from warpavatar.prior import build_pca, reconstruction_curve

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
