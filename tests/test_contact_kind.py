"""classify_contact: which scenario kind a hand contact resembles.

Reference: the scenario library itself. Events drawn by sample_scenario (seeds unlike the ones
the rules were tuned on) and placed by scenario_hand_frames_many carry their true kind."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def models():
    from warpavatar.models.procedural_hand import build_procedural_hand
    from warpavatar.models.procedural_head import build_procedural_head
    from warpavatar.prior.scenarios import HeadSurface

    head = build_procedural_head()
    return HeadSurface.from_model(head), build_procedural_hand(side="right")


def test_library_events_are_recognised(models):
    from warpavatar.prior.scenarios import SCENARIO_KINDS, classify_contact, sample_scenario, scenario_hand_frames_many

    surf, hand = models
    n = 8
    params = [sample_scenario(k, surf, hand, np.random.default_rng([101, i, j])) for j, k in enumerate(SCENARIO_KINDS) for i in range(n)]
    frames = scenario_hand_frames_many(params, surf, hand)
    found = [classify_contact(surf, hand, f) for f in frames]
    right = {k: sum(c["kind"] == k for p, c in zip(params, found) if p.kind == k) for k in SCENARIO_KINDS}
    # fingertip presses are told apart without a miss; the flat-hand kinds (a palm, a thumb or
    # flat fingers on the cheek or jaw) can look alike, so those are allowed the odd miss
    assert right["index_poke"] == n and right["two_finger_press"] == n, right
    assert sum(right.values()) >= 0.9 * len(params), right
    for p, c in zip(params, found):
        assert c["depth_m"] == pytest.approx(p.depth, abs=1e-3) or p.kind == "jaw_slide"  # the deepest frame is the press
        assert abs(sum(c["shares"].values()) - 1.0) < 1e-9
        if p.kind == "index_poke":
            assert c["extended"] == ["index"] and c["shares"]["index"] > 0.9


def test_no_contact_and_bad_inputs(models):
    from warpavatar.prior.scenarios import classify_contact, sample_scenario, scenario_hand_frames

    surf, hand = models
    frames = scenario_hand_frames(sample_scenario("index_poke", surf, hand, 3), surf, hand)
    assert classify_contact(surf, hand, frames + np.array([0.0, 0.0, 0.5])) is None  # 50 cm in front of the face
    with pytest.raises(ValueError, match=r"hand_vertices: expected shape \[T, Vh, 3\]"):
        classify_contact(surf, hand, frames[0])
    with pytest.raises(ValueError, match="MANO-layout hand"):
        classify_contact(surf, hand, frames[:, :100])


def test_palm_events_press_the_cheek_they_name(models):
    """A flat palm set on a lateral cheek reaches the ear or the brow first; sample_scenario draws
    again until the press lands on the cheek. Reference: trimesh's signed distance of the placed
    hand at the press frame (not the Warp query the sampler uses), its deepest vertex's nearest
    head vertex. Without the check (PALM_ATTEMPTS = 1) 5 of these 6 draws fail: ears, scalp, brow."""
    import trimesh

    from warpavatar.prior.scenarios import sample_scenario, scenario_hand_frames_many

    surf, hand = models
    params = [sample_scenario("palm_cheek", surf, hand, np.random.default_rng([202, i])) for i in range(6)]
    frames = scenario_hand_frames_many(params, surf, hand)
    mesh = trimesh.Trimesh(surf.vertices, surf.faces, process=False)
    ears = set(np.concatenate([np.asarray(ids) for name, ids in surf.regions.items() if name.startswith("ear")]).tolist())
    for p, f in zip(params, frames):
        press = f[p.press_frame].astype(np.float64)
        inside = trimesh.proximity.signed_distance(mesh, press)  # > 0 inside
        deepest = press[int(np.argmax(inside))]
        assert float(inside.max()) == pytest.approx(p.depth, abs=5e-4)  # pressed to the drawn depth
        vertex = int(np.argmin(np.linalg.norm(surf.vertices - deepest, axis=1)))
        assert vertex in set(np.asarray(surf.regions[p.region]).tolist()) and vertex not in ears, (p.region, vertex)


def test_a_palm_on_the_ear_is_no_chin_rest(models):
    """An earlobe's underside faces down like the chin's, so the skin normal alone called a palm
    pressing the ear a chin rest; the touching hand then faces sideways, not up. Reference: palm
    events re-aimed at ear vertices whose normal points down (y < −0.3), placed by the library.
    Some of them must meet the old rule (palm-borne, contact normal down), or the test tests nothing."""
    import dataclasses

    from warpavatar.prior.scenarios import classify_contact, sample_scenario, scenario_hand_frames_many

    surf, hand = models
    params = []
    for side in ("ear_left", "ear_right"):
        ids = np.asarray(surf.regions[side])
        for i, v in enumerate(ids[surf.normals[ids, 1] < -0.3][::6]):
            base = sample_scenario("palm_cheek", surf, hand, np.random.default_rng([606, i]))
            params.append(dataclasses.replace(base, region=side, target_vertex=int(v), tilt=0.0))
    found = [classify_contact(surf, hand, f) for f in scenario_hand_frames_many(params, surf, hand)]
    old_rule = [c for c in found if c["shares"]["palm"] >= 0.5 and c["normal_y"] < -0.3]
    assert len(old_rule) >= 3, len(old_rule)
    assert all(c["kind"] != "chin_rest" for c in found), [(c["contact_vertex"], c["hand_facing"]) for c in found if c["kind"] == "chin_rest"]
    for c in old_rule:  # sideways: the lateral component of the hand's facing dominates
        assert abs(c["hand_facing"][0]) > c["hand_facing"][1]
