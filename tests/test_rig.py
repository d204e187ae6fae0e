"""The rigged avatar (warpavatar.avatar.rig, .rig_files; `export --format`, `animate`).

References: the head model's own forward pass (a rig made of its arrays must pose exactly as it
does), USD's own skinning (UsdSkel's skinning and blend-shape queries) for the USD file, a reader
round trip and trimesh for the glTF, and a fitted avatar's per-frame marching-cubes meshes for
the rig sampled from its networks.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from warpavatar.errors import UserError

from cli_helpers import cli_in_process


def _model_rig(frames: int = 3, contact: int = 2, seed: int = 0):
    """A rig made of the procedural head's own arrays (template + shape, skinning weights,
    expression blend shapes, pose correctives, joint regressor), random contact shapes, and an
    animation of random parameters; with the model and the parameters."""
    from warpavatar.avatar.rig import Rig
    from warpavatar.models.procedural_head import build_procedural_head

    head = build_procedural_head().double()
    rng = np.random.default_rng(seed)
    beta = 0.5 * rng.standard_normal(head.shape_count)
    V, J, E = head.vertex_count, head.joint_count, head.expression_count
    shaped = head.v_template.numpy() + np.einsum("vkc,c->vk", head.shapedirs.numpy(), beta)
    jreg = head.j_regressor.numpy()
    psi = rng.normal(0, 1.0, (frames, E))
    pose = np.zeros((frames, 3 * J))
    pose[:, :3] = np.array([np.pi, 0, 0]) + rng.normal(0, 0.2, (frames, 3))
    pose[:, 3:9] = rng.normal(0, 0.15, (frames, 6))
    pose[:, 6] = np.abs(pose[:, 6])
    rig = Rig(vertices=shaped, faces=head.faces.numpy().astype(np.int64), colors=np.full((V, 3), 0.6), joint_names=list(head.joint_names),
              parents=head.parents.numpy().astype(np.int64), rest_joints=jreg @ shaped,
              joint_expression=np.einsum("jv,vce->ejc", jreg, head.exprdirs.numpy()), weights=head.lbs_weights.numpy(),
              expression_shapes=head.exprdirs.numpy().transpose(2, 0, 1), pose_shapes=head.posedirs.numpy().reshape(9 * (J - 1), V, 3),
              contact_shapes=rng.normal(0, 0.002, (contact, V, 3)), frame_names=[f"{t:05d}" for t in range(frames)], fps=30.0,
              expression=psi, pose=pose, translation=rng.normal(0, 0.02, (frames, 3)) + np.array([0, 0, 0.5]),
              scale=rng.uniform(0.9, 1.1, frames), contact=rng.normal(0, 1.0, (frames, contact)))
    rig.validate()
    return rig, head, beta


def test_a_rig_of_the_head_models_arrays_poses_as_the_model_does():
    from warpavatar.avatar.rig import pose_rig

    rig, head, beta = _model_rig(contact=0)
    for t in range(len(rig.frame_names)):
        with torch.no_grad():
            out = head(shape=torch.tensor(beta)[None], expression=torch.tensor(rig.expression[t])[None], pose=torch.tensor(rig.pose[t])[None],
                       translation=torch.tensor(rig.translation[t])[None], scale=torch.tensor([rig.scale[t]]), skinning="torch")
        assert np.abs(pose_rig(rig, **rig.frame(t)) - out.vertices[0].numpy()).max() < 1e-9
    # neutral: the canonical mesh itself; contact shapes add linearly
    assert np.allclose(pose_rig(rig), rig.vertices, rtol=0, atol=1e-8)  # the weights sum to 1 in float32
    with_contact, _, _ = _model_rig(contact=2)
    delta = pose_rig(with_contact, contact=[1.0, 0.0]) - pose_rig(with_contact)
    assert np.allclose(delta, with_contact.contact_shapes[0], atol=1e-12)
    with pytest.raises(ValueError, match="expression: expected"):
        pose_rig(rig, expression=np.zeros(3))


def test_glb_reads_back_to_the_same_rig(tmp_path):
    import pygltflib
    import trimesh

    from warpavatar.avatar.rig import pose_rig
    from warpavatar.avatar.rig_files import morph_target_names, read_glb, write_glb

    rig, _, _ = _model_rig()
    path = write_glb(rig, tmp_path / "avatar.glb")
    back = read_glb(path)
    for name in ("vertices", "weights", "expression_shapes", "pose_shapes", "contact_shapes", "rest_joints", "joint_expression", "colors"):
        assert np.allclose(getattr(back, name), getattr(rig, name), rtol=1e-6, atol=1e-7), name
    for name in ("expression", "contact", "translation", "scale"):
        assert np.allclose(getattr(back, name), getattr(rig, name), rtol=1e-5, atol=1e-6), name
    assert np.array_equal(back.faces, rig.faces) and back.joint_names == rig.joint_names and np.array_equal(back.parents, rig.parents)
    assert back.frame_names == rig.frame_names and back.fps == rig.fps
    assert np.abs(pose_rig(back, **back.frame(1)) - pose_rig(rig, **rig.frame(1))).max() < 1e-5
    # the file as a glTF reader sees it
    g = pygltflib.GLTF2().load_binary(str(path))
    prim = g.meshes[0].primitives[0]
    J, T = rig.joint_count, len(rig.frame_names)
    assert len(prim.targets) == len(morph_target_names(rig)) == 50 + 36 + 2 and g.meshes[0].extras["targetNames"][-1] == "contact_01"
    assert len(g.skins[0].joints) == J and g.accessors[g.skins[0].inverseBindMatrices].count == J
    channels = g.animations[0].channels
    assert len(channels) == J + 3 and {c.target.path for c in channels} == {"rotation", "translation", "scale", "weights"}
    assert all(g.accessors[s.input].count == T for s in g.animations[0].samplers)
    assert g.accessors[prim.attributes.POSITION].count == len(rig.vertices) and prim.attributes.JOINTS_1 is not None
    loaded = trimesh.load(path, force="mesh", process=False)
    assert len(loaded.vertices) == len(rig.vertices)
    # not a rig: one line
    trimesh.creation.box().export(tmp_path / "box.glb")
    with pytest.raises(UserError, match="not a warpavatar rig"):
        read_glb(tmp_path / "box.glb")
    # a rig file whose numbers are not finite: one line, not a mesh of NaNs
    bad = dataclasses.replace(rig, weights=np.where(np.arange(rig.weights.size).reshape(rig.weights.shape) == 7, np.nan, rig.weights))
    with pytest.raises(ValueError, match="weights: expected finite"):
        bad.validate()
    (tmp_path / "junk.glb").write_bytes(b"glTF-not-really")
    with pytest.raises(UserError, match="not a readable binary glTF"):
        read_glb(tmp_path / "junk.glb")


def _usd_skinned_points(path, t: int) -> np.ndarray:
    """World points of the USD mesh at time code ``t`` by UsdSkel's own blend-shape and skinning queries."""
    from pxr import Usd, UsdGeom, UsdSkel, Vt

    stage = Usd.Stage.Open(str(path))
    root = UsdSkel.Root(stage.GetPrimAtPath("/Avatar"))
    cache = UsdSkel.Cache()
    cache.Populate(root, Usd.TraverseInstanceProxies())
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath("/Avatar/Skeleton"))
    skel_query = cache.GetSkelQuery(skel)
    time = Usd.TimeCode(float(t))
    binding = cache.ComputeSkelBindings(root, Usd.TraverseInstanceProxies())[0]
    skinning = binding.GetSkinningTargets()[0]
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Avatar/Head"))
    points = Vt.Vec3fArray(mesh.GetPointsAttr().Get(time))
    weights = skel_query.GetAnimQuery().ComputeBlendShapeWeights(time)
    mapper = skinning.GetBlendShapeMapper()
    if mapper is not None and not mapper.IsIdentity():
        weights = mapper.Remap(weights)
    shapes = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(mesh.GetPrim()))
    sub, blend_ids, sub_ids = shapes.ComputeSubShapeWeights(weights)
    shapes.ComputeDeformedPoints(sub, blend_ids, sub_ids, shapes.ComputeBlendShapePointIndices(), shapes.ComputeSubShapePointOffsets(), points)
    skinning.ComputeSkinnedPoints(skel_query.ComputeSkinningTransforms(time), points, time)
    M = np.array(UsdGeom.Xformable(root.GetPrim()).ComputeLocalToWorldTransform(time))
    return np.array(points, dtype=np.float64) @ M[:3, :3] + M[3, :3]


def test_usd_opens_and_skins_as_the_rig_poses(tmp_path):
    from pxr import Usd, UsdSkel

    from warpavatar.avatar.rig import pose_rig
    from warpavatar.avatar.rig_files import morph_target_names, write_usd

    rig, _, _ = _model_rig()
    for suffix in (".usda", ".usdz"):
        path = write_usd(rig, tmp_path / f"avatar{suffix}")
        stage = Usd.Stage.Open(str(path))
        skel = UsdSkel.Skeleton(stage.GetPrimAtPath("/Avatar/Skeleton"))
        assert [str(j).split("/")[-1] for j in skel.GetJointsAttr().Get()] == rig.joint_names
        assert list(UsdSkel.BindingAPI(stage.GetPrimAtPath("/Avatar/Head")).GetBlendShapesAttr().Get()) == morph_target_names(rig)
        anim = UsdSkel.Animation(stage.GetPrimAtPath("/Avatar/Skeleton/Fitted"))
        assert anim.GetRotationsAttr().GetTimeSamples() == [0.0, 1.0, 2.0] and stage.GetTimeCodesPerSecond() == rig.fps
    # USD has no joints that move with the expression: against the rig without that motion, exact
    # to float32; with it, the difference is the joints' motion (tens of micrometres here)
    still = dataclasses.replace(rig, joint_expression=np.zeros_like(rig.joint_expression))
    for t in range(3):
        got = _usd_skinned_points(tmp_path / "avatar.usda", t)
        assert np.abs(got - pose_rig(still, **still.frame(t))).max() < 2e-6, t
        assert np.abs(got - pose_rig(rig, **rig.frame(t))).max() > 1e-6  # the test would see a missing blend shape or joint
    with pytest.raises(UserError, match="expected a .usd"):
        write_usd(rig, tmp_path / "avatar.fbx")


# ---- sampled from a fitted avatar ------------------------------------------------------------------
@pytest.fixture(scope="module")
def fitted_run(tmp_path_factory):
    from warpavatar.avatar.fit_config import FitConfig
    from warpavatar.data.sequence import save_sequence
    from warpavatar.data.subject import make_subject
    from warpavatar.data.synth import generate_sequence
    from warpavatar.pipeline import fit_sequence

    root = tmp_path_factory.mktemp("rig")
    save_sequence(generate_sequence(make_subject(0), "index_cheek", frames=3, resolution=32, seed=0), root / "seq")
    small = {"rays_per_frame": 64, "lbs_samples": 64, "contact_samples": 64, "eikonal_samples": 64, "march_steps": 16}
    # every frame deforms (no gate), so that the contact fields are not zero after a short fit
    cfg = FitConfig.tiny(iterations=20, progress=False, avatar_overrides=small, validation_size=24, contact_gate=None)
    fit_sequence(root / "seq", root / "run", cfg)
    return root / "run"


def test_export_writes_a_rig_that_reproduces_every_frame(fitted_run, tmp_path):
    import pygltflib

    from warpavatar.avatar.rig import pose_rig
    from warpavatar.avatar.rig_files import read_glb

    # 64 cells: the template-residual surface keeps the template's sharp features (ears, nose), where
    # the marching-cubes meshes of the canonical and of the deformed SDF differ by up to about half a
    # cell (max 2.4 mm at 48 cells, 1.3 at 64, 0.8 at 96 on this run; the mean 0.2 / 0.1 / 0.05 mm)
    proc = cli_in_process(["export", str(fitted_run), "--resolution", "64", "--no-video", "--format", "glb", "--format", "usdz"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    ex = fitted_run / "export"
    summary = json.loads((ex / "rig" / "rig.json").read_text())
    # posed with each frame's own parameters, the rig lies on that frame's mesh of the deformed SDF
    assert len(summary["round_trip"]) == 3 and summary["face_vertices"] > 200
    assert summary["round_trip_mean_mm"] < 0.5 and summary["round_trip_max_mm"] < 2.0, summary["round_trip"]
    assert summary["morph_targets"]["contact"] >= 1 and summary["landing_residual_mm"] < 0.01
    assert (ex / "avatar.usdz").stat().st_size > 0 and (ex / "rig" / "posed.png").exists()
    assert "rig:" in proc.stdout and json.loads((ex / "export.json").read_text())["rig"]["fps"] == 25.0
    rig = read_glb(ex / "avatar.glb")
    assert pygltflib.GLTF2().load_binary(str(ex / "avatar.glb")).animations[0].name == "fitted"
    # animate: a fitted frame as exported, then a new jaw and expression
    out = tmp_path / "posed.ply"
    proc = cli_in_process(["animate", str(ex / "avatar.glb"), "--frame", "1", "--out", str(out)], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    import trimesh

    mesh = trimesh.load(out, process=False)
    assert np.abs(mesh.vertices - pose_rig(rig, **rig.frame(1))).max() < 1e-6
    proc = cli_in_process(["animate", str(ex / "avatar.glb"), "--frame", "1", "--pose", "jaw=0.3,0,0", "--expression", "1.5,-1",
                           "--out", str(tmp_path / "new.ply")], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    moved = np.linalg.norm(trimesh.load(tmp_path / "new.ply", process=False).vertices - mesh.vertices, axis=1)
    assert moved.max() > 1e-3
    for args, needle in ((["--pose", "elbow=0,0,0"], "unknown joint 'elbow'"), (["--expression", ",".join(["1"] * 999)], "expression coefficients"),
                         (["--frame", "9"], "unknown frame"), (["--pose", "jaw=1,2"], "three axis-angle numbers")):
        proc = cli_in_process(["animate", str(ex / "avatar.glb"), *args, "--out", str(tmp_path / "x.ply")], tmp_path)
        assert proc.returncode == 2 and needle in proc.stderr, (args, proc.stderr)
        assert not (tmp_path / "x.ply").exists()
    proc = cli_in_process(["export", str(fitted_run), "--format", "fbx"], tmp_path)
    assert proc.returncode == 2 and "fbx" in proc.stderr
