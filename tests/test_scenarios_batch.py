"""Batched hand placement of contact events (scenarios.scenario_hand_frames_many, offsets_for_depth).

References: trimesh's exact signed distance to the head mesh (positive inside), the single-event
entry point, and the depth search's dense path (every scan sample at the full search radius: the
plain scan-then-bisect algorithm) against the closed-surface path with its Lipschitz shortcuts.
"""

import sys

import numpy as np
import pytest
import torch
import trimesh
import warp as wp

from warpavatar.models.procedural_hand import build_procedural_hand
import warpavatar.ops.mesh_sdf as mesh_sdf_module
from warpavatar.ops.mesh_sdf import MeshSequence, is_closed_surface
from warpavatar.prior.scenarios import SCENARIO_KINDS, offset_for_depth, offsets_for_depth, pressed_vertex, sample_scenario, scenario_hand_frames, scenario_hand_frames_many

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from sphere_heads import R, sphere_head  # noqa: E402

wp.config.quiet = True


@pytest.fixture(scope="module")
def sphere():
    head = sphere_head(3, half_width=0.035, nose=False)
    assert all(len(r) for r in head.regions.values())
    return head


@pytest.fixture(scope="module")
def hand():
    return build_procedural_hand(side="right")


@pytest.fixture(scope="module")
def events(sphere, hand):
    return [sample_scenario(kind, sphere, hand, np.random.default_rng([11, k, i])) for k, kind in enumerate(SCENARIO_KINDS) for i in range(6)]


def _penetration_trimesh(points, mesh):
    """Deepest penetration [m] of points into the mesh by trimesh (exact, positive inside). The
    mesh lies inside the ball of radius R, so points beyond R + 1 cm are > 1 cm outside and
    cannot be the deepest of a set that reaches −gap (> −1 cm)."""
    near = points[np.linalg.norm(points, axis=1) < R + 0.01]
    assert len(near)
    return float(trimesh.proximity.signed_distance(mesh, near).max())


def test_batched_equals_single_and_reaches_the_depths(sphere, hand, events):
    batched, infos = scenario_hand_frames_many(events, sphere, hand, return_info=True)
    assert len(batched) == len(events)
    mesh = trimesh.Trimesh(sphere.vertices, sphere.faces, process=False)
    for p, frames, info in zip(events, batched, infos):
        assert frames.shape == (p.frames, hand.vertex_count, 3) and frames.dtype == np.float32
        single, single_info = scenario_hand_frames(p, sphere, hand, return_info=True)
        assert np.abs(single - frames).max() < 1e-6
        assert np.allclose(single_info["offsets"], info["offsets"], atol=1e-6)
        assert np.allclose(single_info["rotation"], info["rotation"], atol=1e-9)
        assert len(info["offsets"]) == p.frames
        # independent: the hover frame is gap outside, the press (and every slide) frame depth inside
        assert abs(_penetration_trimesh(frames[0].astype(np.float64), mesh) + p.gap) < 2e-5
        for k in range(p.press_frame, p.press_frame + p.slide_frames + 1):
            assert abs(_penetration_trimesh(frames[k].astype(np.float64), mesh) - p.depth) < 2e-5
        # the approach moves along the direction; the hold repeats the last frame
        step = frames[1] - frames[0]
        assert np.allclose(step, step.mean(0), atol=1e-6)
        assert np.allclose(step.mean(0) / np.linalg.norm(step.mean(0)), info["direction"], atol=1e-4)
        assert np.array_equal(frames[-1], frames[-1 - p.hold_frames])
    assert scenario_hand_frames_many([], sphere, hand) == []


def test_closed_surface_shortcuts_equal_the_dense_search(sphere, hand, events, monkeypatch):
    few = events[::3]  # two of every kind
    fast = scenario_hand_frames_many(few, sphere, hand)
    monkeypatch.setattr(mesh_sdf_module, "is_closed_surface", lambda faces: False)
    dense = scenario_hand_frames_many(few, sphere, hand)
    for a, b in zip(fast, dense):
        assert np.abs(a - b).max() < 1e-6


def test_is_closed_surface(sphere):
    f = sphere.faces
    assert is_closed_surface(f)
    assert not is_closed_surface(f[1:])  # a hole
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]
    assert not is_closed_surface(flipped)  # inconsistent orientation


def test_unplaceable_event_names_the_event_and_depth(sphere, hand, events):
    too_deep = [events[0], events[6], sample_scenario("index_poke", sphere, hand, 5)]
    too_deep[2].depth = 0.3  # deeper than the scan range reaches
    with pytest.raises(ValueError, match=r"event 2 \(index_poke, press\).*300\.00 mm"):
        scenario_hand_frames_many(too_deep, sphere, hand)
    far = sample_scenario("palm_cheek", sphere, hand, 6)
    far.gap = 0.2  # the hover lies beyond the scan's start
    with pytest.raises(ValueError, match=r"event 1 \(palm_cheek, hover\).*-200\.00 mm"):
        scenario_hand_frames_many([events[1], far], sphere, hand)
    with pytest.raises(ValueError, match=r"event 0 \(index_poke, press\).*300\.00 mm"):
        scenario_hand_frames(too_deep[2], sphere, hand)


def test_offsets_for_depth_ragged_sets(sphere):
    rng = np.random.default_rng(0)
    mesh = trimesh.Trimesh(sphere.vertices, sphere.faces, process=False)
    V = torch.as_tensor(sphere.vertices, dtype=torch.float32)
    F = torch.as_tensor(sphere.faces)
    meshes = MeshSequence(V, F)
    # small clouds just outside the sphere, each pushed toward the centre
    centres = [np.array([0.0, 0.0, R + 0.02]), np.array([R + 0.01, 0.03, 0.0]), np.array([0.0, -R - 0.005, 0.0])]
    sets = [c + rng.normal(scale=0.004, size=(n, 3)) for c, n in zip(centres, (20, 5, 1))]
    dirs = np.stack([-c / np.linalg.norm(c) for c in centres])
    depths = np.array([[0.002, 0.006], [-0.003, 0.004], [0.001, 0.010]])
    s = offsets_for_depth(sets, dirs, depths, V, F, meshes)
    assert s.shape == (3, 2)
    for e in range(3):
        for k in range(2):
            moved = sets[e] + s[e, k] * dirs[e]
            assert abs(trimesh.proximity.signed_distance(mesh, moved).max() - depths[e, k]) < 2e-5
            assert abs(offset_for_depth(sets[e], dirs[e], depths[e, k], V, F, meshes) - s[e, k]) < 1e-6
    one = offsets_for_depth(np.stack([sets[1][:1], sets[2]]), dirs[1:], depths[1:, 0], V, F, meshes)
    assert one.shape == (2,)
    with pytest.raises(ValueError, match=r"point set 1: could not place the hand at depth 500\.00 mm"):
        offsets_for_depth(sets, dirs, np.array([0.002, 0.5, 0.002]), V, F, meshes)
    with pytest.raises(ValueError, match="depths"):
        offsets_for_depth(sets, dirs, np.zeros(2), V, F, meshes)


def test_a_filmed_event_turns_the_hand_toward_the_camera(sphere, hand):
    # with a camera position, pokes and presses turn the back of the hand (+y of the hand frame)
    # toward the camera, where without one it faces up; a filmed chin rest comes up from in front,
    # so its palm (-y) faces away from the camera; every event still reaches its depth
    camera = np.array([0.0, 0.0, 0.62])
    for kind in ("index_poke", "two_finger_press", "chin_rest"):
        for i in range(4):
            plain = sample_scenario(kind, sphere, hand, np.random.default_rng([21, i]))
            filmed = sample_scenario(kind, sphere, hand, np.random.default_rng([21, i]), camera_position=camera)
            assert plain.view is None
            if kind != "chin_rest":  # the view draws nothing (a filmed chin rest is redrawn until it presses the chin)
                assert filmed.target_vertex == plain.target_vertex and filmed.depth == plain.depth
            else:
                assert pressed_vertex(filmed, sphere, hand) in set(sphere.regions["chin"].tolist())
            view = np.asarray(filmed.view)
            target = sphere.vertices[filmed.target_vertex]
            assert np.allclose(view, (camera - target) / np.linalg.norm(camera - target))
            (_, info_plain), (frames, info) = (scenario_hand_frames(p, sphere, hand, return_info=True) for p in (plain, filmed))
            back, back_plain = info["rotation"] @ [0.0, 1.0, 0.0], info_plain["rotation"] @ [0.0, 1.0, 0.0]
            if kind == "chin_rest":
                assert back @ view > back_plain @ view + 0.3, (back @ view, back_plain @ view)
            else:
                # the back stays perpendicular to the approach d: it faces the camera as far as d allows,
                # turned by the event's roll about d (the hand's own axes are orthogonal only to ~0.15)
                def facing(direction, d, roll):  # how far the back can face ``direction``, less the tolerance
                    return np.cos(roll) * np.linalg.norm(direction - (direction @ d) * d) - 0.15

                up = np.array([0.0, 1.0, 0.0])
                assert back @ view > facing(view, info["direction"], filmed.roll), (back @ view, filmed.roll)
                assert back_plain @ up > facing(up, info_plain["direction"], plain.roll), (back_plain @ up, plain.roll)
            surf_mesh = trimesh.Trimesh(sphere.vertices, sphere.faces, process=False)
            assert abs(_penetration_trimesh(frames[filmed.press_frame].astype(np.float64), surf_mesh) - filmed.depth) < 2e-4
