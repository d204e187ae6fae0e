"""FLAME / MANO loaders on small look-alike pickles (tests/model_pickles.py).

The loaded models' forward is compared with an independent numpy FLAME/MANO forward written
here from the file's own arrays (file layouts, not the loader's), and malformed files must fail
with a UserError that names the file and the key.
"""

from __future__ import annotations

import pickle
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, __file__.rsplit("/", 1)[0])
import model_pickles as mp  # noqa: E402

from warpavatar.errors import UserError  # noqa: E402
from warpavatar.models.flame import FLAME_JOINT_NAMES, load_flame  # noqa: E402
from warpavatar.models.mano import MANO_JOINT_NAMES, MANOModel, hand_keypoints, load_mano  # noqa: E402
from warpavatar.models.pickle_io import load_model_pickle, load_npy, load_pickle  # noqa: E402


# independent numpy reference -------------------------------------------------------------------
def _rodrigues(r):
    theta = np.linalg.norm(r)
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def _homog(R, t):
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R, t
    return m


def reference_forward(arrays, *, shape, expr, pose, expr_offset=300, scale=1.0, translation=(0, 0, 0)):
    """One sample, from the file's arrays in the file's layout: shape/expression blend, joint
    regression, Rodrigues, pose correctives from posedirs [V, 3, P], the kinematic chain and LBS."""
    T, S = arrays["v_template"], arrays["shapedirs"]
    v_shaped = T + S[:, :, : len(shape)] @ shape
    if len(expr):
        v_shaped = v_shaped + S[:, :, expr_offset : expr_offset + len(expr)] @ expr
    J = arrays["J_regressor"] @ v_shaped
    nj = J.shape[0]
    parents = [int(p) for p in arrays["kintree_table"][0]]
    R = [_rodrigues(pose[3 * j : 3 * j + 3]) for j in range(nj)]
    feat = np.concatenate([(R[j] - np.eye(3)).reshape(-1) for j in range(1, nj)])
    v_posed = v_shaped + arrays["posedirs"] @ feat
    G = [None] * nj
    for j in range(nj):
        G[j] = _homog(R[j], J[j]) if j == 0 else G[parents[j]] @ _homog(R[j], J[j] - J[parents[j]])
    A = np.stack([G[j] @ _homog(np.eye(3), -J[j]) for j in range(nj)])
    vh = np.concatenate([v_posed, np.ones((len(T), 1))], 1)
    blended = np.einsum("vj,jab->vab", arrays["weights"], A)
    verts = np.einsum("vab,vb->va", blended, vh)[:, :3]
    joints = np.stack([g[:3, 3] for g in G])
    return verts * scale + translation, joints * scale + translation


# FLAME -----------------------------------------------------------------------------------------
def test_fake_pickles_reference_the_real_module_paths(tmp_path):
    mp.write_fake_flame(tmp_path / "generic_model.pkl", n_vertices=42)
    raw = (tmp_path / "generic_model.pkl").read_bytes()
    for needle in (b"chumpy.ch\nCh\n", b"scipy.sparse.csc\ncsc_matrix\n", b"numpy.core.multiarray\n_reconstruct\n"):
        assert needle in raw


def test_loading_needs_neither_scipy_nor_chumpy(tmp_path, monkeypatch):
    path = tmp_path / "generic_model.pkl"
    arrays = mp.write_fake_flame(path, n_vertices=42)
    for name in [m for m in sys.modules if m == "scipy" or m.startswith(("scipy.", "chumpy"))]:
        monkeypatch.delitem(sys.modules, name)
    for name in ("scipy", "scipy.sparse", "scipy.sparse.csc", "scipy.sparse._csc", "chumpy", "chumpy.ch"):
        monkeypatch.setitem(sys.modules, name, None)  # any import of them now fails
    data = load_model_pickle(path)
    np.testing.assert_array_equal(data["shapedirs"], arrays["shapedirs"])
    np.testing.assert_array_equal(data["J_regressor"], arrays["J_regressor"])
    assert data["bs_style"] == "lbs"


@pytest.mark.parametrize("landmark_name", ["landmark_embedding.npy", "flame_static_embedding.pkl"])
def test_flame_forward_matches_numpy_reference(tmp_path, landmark_name):
    path = tmp_path / "generic_model.pkl"
    arrays = mp.write_fake_flame(path, n_vertices=162)
    lmk_faces, lmk_bary = mp.write_fake_flame_landmarks(tmp_path / landmark_name, n_faces=len(arrays["f"]))
    n_shape, n_expr = 20, 12
    model = load_flame(path, landmark_path=tmp_path / landmark_name, n_shape=n_shape, n_expr=n_expr)
    assert model.kind == "head" and model.joint_names == FLAME_JOINT_NAMES
    assert (model.shape_count, model.expression_count) == (n_shape, n_expr)
    assert model.landmark_faces.shape[0] == (68 if landmark_name.endswith(".npy") else 51)
    assert model.parents.tolist() == mp.FLAME_PARENTS

    rng = np.random.default_rng(1)
    B = 2
    shape = rng.normal(size=(B, n_shape))
    expr = rng.normal(size=(B, n_expr))
    pose = rng.normal(scale=0.4, size=(B, 15))
    scale = rng.uniform(0.8, 1.2, size=B)
    trans = rng.normal(scale=0.1, size=(B, 3))
    out = model(
        shape=torch.from_numpy(shape), expression=torch.from_numpy(expr), pose=torch.from_numpy(pose),
        scale=torch.from_numpy(scale), translation=torch.from_numpy(trans), skinning="torch",
    )
    faces = arrays["f"].astype(np.int64)
    for b in range(B):
        verts, joints = reference_forward(arrays, shape=shape[b], expr=expr[b], pose=pose[b],
                                          scale=scale[b], translation=trans[b])
        # buffers are float32: errors of ~1e-7 relative on 0.1 m coordinates
        np.testing.assert_allclose(out.vertices[b].numpy(), verts, atol=2e-6)
        np.testing.assert_allclose(out.joints[b].numpy(), joints, atol=2e-6)
        lmk = np.einsum("lk,lkc->lc", lmk_bary, verts[faces[lmk_faces]])
        np.testing.assert_allclose(out.landmarks[b].numpy(), lmk, atol=2e-6)
    # the forward really moved things (the test would not catch a no-op otherwise)
    assert np.abs(out.vertices[0].numpy() - arrays["v_template"]).max() > 1e-2


def test_flame_without_landmarks_has_empty_landmarks(tmp_path):
    mp.write_fake_flame(tmp_path / "m.pkl", n_vertices=42, n_expr=5)
    model = load_flame(tmp_path / "m.pkl", n_shape=300, n_expr=5)
    out = model(pose=torch.zeros(3, 15), skinning="torch")
    assert tuple(out.landmarks.shape) == (3, 0, 3)
    assert model.regions == {} and model.contact_regions == []


def test_flame_masks_map_to_regions_and_derive_contact_regions(tmp_path):
    arrays = mp.write_fake_flame(tmp_path / "m.pkl", n_vertices=642, n_expr=0)
    masks = mp.write_fake_flame_masks(tmp_path / "FLAME_masks.pkl", arrays["v_template"])
    model = load_flame(tmp_path / "m.pkl", masks_path=tmp_path / "FLAME_masks.pkl", n_shape=10, n_expr=0)
    renamed = {"left_ear": "ear_left", "right_ear": "ear_right", "left_eye_region": "eye_left",
               "right_eye_region": "eye_right"}
    for key, ids in masks.items():
        assert model.region(renamed.get(key, key)).tolist() == sorted(ids.tolist())
    assert model.contact_regions == ["cheeks", "chin", "nose"]

    v = arrays["v_template"]
    reg = {k: model.region(k).numpy() for k in model.regions}
    face = set(reg["face"].tolist())
    lips_bottom = v[reg["lips"], 1].min()
    for name in ("cheek_left", "cheek_right", "chin", "jaw"):
        assert len(reg[name]) > 0, name
        assert set(reg[name].tolist()) <= face
        for other in ("nose", "lips", "eye_left", "eye_right", "forehead"):
            assert not set(reg[name].tolist()) & set(reg[other].tolist()), (name, other)
    # the left cheek is on the left ear's side (+x here), the right one opposite
    assert np.all(v[reg["cheek_left"], 0] > 0) and np.all(v[reg["cheek_right"], 0] < 0)
    assert np.all(v[reg["chin"], 1] < lips_bottom) and np.all(v[reg["jaw"], 1] < lips_bottom)
    assert np.all(v[reg["cheeks"], 1] >= lips_bottom)
    assert sorted(reg["cheeks"].tolist()) == sorted(reg["cheek_left"].tolist() + reg["cheek_right"].tolist())
    # chin is nearer the midline than the jaw
    assert np.abs(v[reg["chin"], 0]).max() < np.abs(v[reg["jaw"], 0]).min()


def test_flame_masks_side_follows_the_ears(tmp_path):
    # mirror the template in x: the subject's left is now -x, the derived left cheek must follow
    arrays = mp.fake_flame_arrays(n_vertices=642, n_expr=0)
    mirrored = arrays["v_template"] * np.array([-1.0, 1.0, 1.0])
    arrays["v_template"] = mirrored
    mp.write_model_pickle(tmp_path / "m.pkl", arrays)
    masks = mp.fake_flame_masks(arrays["v_template"] * np.array([-1.0, 1.0, 1.0]))  # left_ear at -x
    mp.write_py2_pickle(tmp_path / "masks.pkl", masks)
    model = load_flame(tmp_path / "m.pkl", masks_path=tmp_path / "masks.pkl", n_shape=10, n_expr=0)
    assert np.all(mirrored[model.region("ear_left").numpy(), 0] < 0)
    assert np.all(mirrored[model.region("cheek_left").numpy(), 0] < 0)


# MANO ------------------------------------------------------------------------------------------
def test_mano_forward_and_keypoints_match_numpy_reference(tmp_path):
    path = tmp_path / "MANO_RIGHT.pkl"
    arrays = mp.write_fake_mano(path, n_vertices=162)
    model = load_mano(path, fingertip_vertices=arrays["_fingertips"])
    assert isinstance(model, MANOModel) and model.kind == "hand" and model.side == "right"
    assert model.joint_names == MANO_JOINT_NAMES and model.parents.tolist() == mp.MANO_PARENTS
    assert torch.all(model.pose_mean == 0)
    rng = np.random.default_rng(2)
    B = 2
    shape = rng.normal(size=(B, 10))
    pose = rng.normal(scale=0.3, size=(B, 48))
    out = model(shape=torch.from_numpy(shape), pose=torch.from_numpy(pose), skinning="torch")
    assert tuple(out.landmarks.shape) == (B, 21, 3)
    names = MANO_JOINT_NAMES
    for b in range(B):
        verts, joints = reference_forward(arrays, shape=shape[b], expr=np.zeros(0), pose=pose[b])
        np.testing.assert_allclose(out.vertices[b].numpy(), verts, atol=2e-6)
        np.testing.assert_allclose(out.joints[b].numpy(), joints, atol=2e-6)
        kp = [joints[0]]
        for finger, tip in zip(("thumb", "index", "middle", "ring", "pinky"), arrays["_fingertips"]):
            kp += [joints[names.index(f"{finger}{i}")] for i in (1, 2, 3)] + [verts[tip]]
        np.testing.assert_allclose(out.landmarks[b].numpy(), np.stack(kp), atol=2e-6)


def test_mano_official_size_uses_mano_fingertips_and_hands_mean(tmp_path):
    path = tmp_path / "MANO_LEFT.pkl"
    arrays = mp.write_fake_mano(path, n_vertices=778)
    model = load_mano(path, flat_hand_mean=False)
    assert model.side == "left" and model.fingertip_vertices.tolist() == [745, 317, 444, 556, 673]
    np.testing.assert_allclose(model.pose_mean.numpy(), arrays["hands_mean"], rtol=1e-6)
    np.testing.assert_allclose(model.pose_components.numpy(), arrays["hands_components"], atol=1e-6)


def test_mano_small_mesh_needs_fingertips(tmp_path):
    mp.write_fake_mano(tmp_path / "MANO_RIGHT.pkl", n_vertices=42)
    with pytest.raises(UserError, match="MANO_RIGHT.pkl.*42 vertices.*fingertip_vertices"):
        load_mano(tmp_path / "MANO_RIGHT.pkl")
    with pytest.raises(UserError, match="fingertip_vertices"):
        load_mano(tmp_path / "MANO_RIGHT.pkl", fingertip_vertices=[1, 2, 3, 4, 42])


def test_hand_keypoints_checks_shapes():
    with pytest.raises(ValueError, match=r"joints: expected shape \[B, 16, 3\]"):
        hand_keypoints(torch.zeros(1, 15, 3), torch.zeros(1, 20, 3), [0, 1, 2, 3, 4])
    with pytest.raises(ValueError, match="fingertip_vertices"):
        hand_keypoints(torch.zeros(1, 16, 3), torch.zeros(1, 20, 3), [0, 1, 2])


# malformed files -------------------------------------------------------------------------------
def _flame_with(tmp_path, name="generic_model.pkl", **changes):
    arrays = mp.fake_flame_arrays(n_vertices=42, n_expr=100)
    for k, v in changes.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    path = tmp_path / name
    mp.write_model_pickle(path, arrays)
    return path, arrays


def test_missing_key_is_named(tmp_path):
    path, _ = _flame_with(tmp_path, posedirs=None)
    with pytest.raises(UserError, match=r"generic_model\.pkl: missing key 'posedirs'"):
        load_flame(path)


def test_wrong_shapes_are_named_with_expected_and_actual(tmp_path):
    path, _ = _flame_with(tmp_path, shapedirs=np.zeros((42, 3, 10)))
    with pytest.raises(UserError) as err:
        load_flame(path)
    msg = str(err.value)
    assert "generic_model.pkl: 'shapedirs' has shape (42, 3, 10), expected (42, 3, >= 300+100)" in msg
    # fewer components are fine once the request fits
    assert load_flame(path, n_shape=10, n_expr=0).shape_count == 10

    path, _ = _flame_with(tmp_path, weights=np.full((41, 5), 0.2))
    with pytest.raises(UserError, match=r"'weights' has shape \(41, 5\), expected \(42, 5\)"):
        load_flame(path)
    path, _ = _flame_with(tmp_path, J_regressor=np.full((4, 42), 1 / 42))
    with pytest.raises(UserError, match=r"'J_regressor' has shape \(4, 42\), expected \(5, 42\)"):
        load_flame(path)
    path, _ = _flame_with(tmp_path, posedirs=np.zeros((42, 3, 35)))
    with pytest.raises(UserError, match=r"'posedirs' has shape \(42, 3, 35\), expected \(42, 3, 36\)"):
        load_flame(path)


def test_bad_structure_is_named(tmp_path):
    arrays = mp.fake_flame_arrays(n_vertices=42)
    kt = arrays["kintree_table"].copy()
    kt[0, 2] = 3  # jaw's parent after the jaw
    path, _ = _flame_with(tmp_path, kintree_table=kt)
    with pytest.raises(UserError, match="'kintree_table' joint 2 has parent 3"):
        load_flame(path)
    path, _ = _flame_with(tmp_path, weights=np.full((42, 5), 0.3))
    with pytest.raises(UserError, match="'weights' rows must sum to 1"):
        load_flame(path)
    f = arrays["f"].astype(np.int64)
    f[0, 0] = 42
    path, _ = _flame_with(tmp_path, f=f)
    with pytest.raises(UserError, match="'f' indexes vertices 0..42, but 'v_template' has 42 vertices"):
        load_flame(path)
    bad = arrays["v_template"].copy()
    bad[3, 1] = np.nan
    path, _ = _flame_with(tmp_path, v_template=bad)
    with pytest.raises(UserError, match="'v_template' holds NaN"):
        load_flame(path)


def test_chumpy_expression_is_rejected_by_key(tmp_path):
    arrays = mp.fake_flame_arrays(n_vertices=42)
    expr = mp.FakeChumpyExpression(arrays["shapedirs"], arrays["shapedirs"])
    path, _ = _flame_with(tmp_path, shapedirs=expr)
    with pytest.raises(UserError, match=r"'shapedirs' is a chumpy expression \(chumpy.ch_ops.add\)"):
        load_flame(path)


def _unicode_arg(text: str) -> bytes:
    data = text.encode()
    return b"X" + len(data).to_bytes(4, "little") + data


# each payload runs its command when given to a plain pickle.load (checked by hand)
PAYLOADS = {
    "os.system": lambda m: f"cos\nsystem\n(S'touch {m}'\ntR.".encode(),
    "posix.system": lambda m: f"cposix\nsystem\n(S'touch {m}'\ntR.".encode(),
    "builtins.eval": lambda m: (
        b"\x80\x04\x8c\x08builtins\x8c\x04eval\x93" + _unicode_arg(f"open('{m}','w')") + b"\x85R."
    ),
    "__builtin__.getattr": lambda m: b"\x80\x02}q\x00(U\x01aq\x01c__builtin__\ngetattr\nq\x02u.",
}


@pytest.mark.parametrize("forbidden", sorted(PAYLOADS))
def test_forbidden_globals_are_never_called(tmp_path, forbidden):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(PAYLOADS[forbidden](marker))
    with pytest.raises(UserError, match=f"evil.pkl: refusing to load {forbidden}"):
        load_model_pickle(path)
    assert not marker.exists()


def test_forbidden_class_inside_a_model_file(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("executed",))

    arrays = mp.fake_flame_arrays(n_vertices=42)
    arrays["J"] = Evil()
    path = tmp_path / "generic_model.pkl"
    mp.write_model_pickle(path, arrays)
    with pytest.raises(UserError, match=r"generic_model.pkl: refusing to load (__builtin__|builtins)\.print"):
        load_flame(path)


def test_truncated_and_missing_files(tmp_path):
    path = tmp_path / "MANO_RIGHT.pkl"
    mp.write_fake_mano(path, n_vertices=42)
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 1, 10):
        path.write_bytes(data[:cut])
        with pytest.raises(UserError, match="MANO_RIGHT.pkl"):
            load_mano(path, fingertip_vertices=[0, 1, 2, 3, 4])
    path.write_bytes(b"")
    with pytest.raises(UserError, match="MANO_RIGHT.pkl: the pickle ends early"):
        load_model_pickle(path)
    with pytest.raises(UserError, match="nope.pkl: model file not found"):
        load_model_pickle(tmp_path / "nope.pkl")
    path.write_bytes(pickle.dumps([1, 2, 3], protocol=2))
    with pytest.raises(UserError, match="expected a pickled dict"):
        load_model_pickle(path)


# the pickle reader itself ----------------------------------------------------------------------
@pytest.mark.parametrize("protocol", [0, 2, 3, 4, 5])
def test_plain_numpy_pickles_of_every_protocol(tmp_path, protocol):
    rng = np.random.default_rng(protocol)
    obj = {"a": rng.normal(size=(4, 3)), "i": np.arange(5, dtype=np.uint32), "s": np.float32(2.5),
           "t": (1, "x", [2.0, None]), "set": {1, 2}, "fortran": np.asfortranarray(rng.normal(size=(3, 2)))}
    path = tmp_path / "p.pkl"
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    back = load_pickle(path)
    for k in ("a", "i", "fortran"):
        np.testing.assert_array_equal(back[k], obj[k])
        assert back[k].dtype == obj[k].dtype
    assert back["s"] == obj["s"] and back["t"] == obj["t"] and back["set"] == obj["set"]


def test_sparse_stand_ins_densify(tmp_path):
    rng = np.random.default_rng(3)
    dense = rng.normal(size=(4, 7)) * (rng.uniform(size=(4, 7)) < 0.4)
    dense[1, 2] = 0.7  # at least one entry
    mp.write_py2_pickle(tmp_path / "s.pkl", {"csc": mp.FakeCSC(dense), "dup": mp.FakeCSC(dense, duplicate_first=True),
                                              "csr": mp.FakeCSR(dense)})
    back = load_pickle(tmp_path / "s.pkl")
    for k in ("csc", "dup", "csr"):
        np.testing.assert_allclose(back[k], dense, atol=1e-15, err_msg=k)
    bad = mp.FakeCSC(dense)
    bad.state["indptr"] = bad.state["indptr"][:-1]
    mp.write_py2_pickle(tmp_path / "bad.pkl", {"m": bad})
    with pytest.raises(UserError, match="bad.pkl: sparse indptr"):
        load_pickle(tmp_path / "bad.pkl")


def test_npy_object_arrays_go_through_the_restricted_reader(tmp_path):
    faces, bary = mp.write_fake_flame_landmarks(tmp_path / "landmark_embedding.npy", n_faces=50)
    d = load_npy(tmp_path / "landmark_embedding.npy").item()
    np.testing.assert_array_equal(d["full_lmk_faces_idx"][0], faces)
    np.testing.assert_allclose(d["full_lmk_bary_coords"][0], bary)
    np.save(tmp_path / "plain.npy", np.arange(6.0).reshape(2, 3))
    np.testing.assert_array_equal(load_npy(tmp_path / "plain.npy"), np.arange(6.0).reshape(2, 3))

    class Evil:
        def __reduce__(self):
            return (print, ("executed",))

    np.save(tmp_path / "evil.npy", np.array([Evil()], dtype=object), allow_pickle=True)
    with pytest.raises(UserError, match="evil.npy: refusing to load builtins.print"):
        load_npy(tmp_path / "evil.npy")


def test_landmark_file_checks(tmp_path):
    mp.write_fake_flame(tmp_path / "m.pkl", n_vertices=42, n_expr=0)
    mp.write_fake_flame_landmarks(tmp_path / "lmk.pkl", n_faces=200)  # faces beyond the model's 80
    with pytest.raises(UserError, match="lmk.pkl: 'lmk_face_idx' indexes triangles .* model has 80 triangles"):
        load_flame(tmp_path / "m.pkl", landmark_path=tmp_path / "lmk.pkl", n_shape=5, n_expr=0)
    mp.write_py2_pickle(tmp_path / "other.pkl", {"foo": np.zeros(3)})
    with pytest.raises(UserError, match="other.pkl: no landmark embedding found"):
        load_flame(tmp_path / "m.pkl", landmark_path=tmp_path / "other.pkl", n_shape=5, n_expr=0)


def test_the_eval_payload_is_live_under_plain_pickle(tmp_path):
    # control for the test above: the same bytes do run code under an unrestricted unpickler
    marker = tmp_path / "pwned"
    pickle.loads(PAYLOADS["builtins.eval"](marker)).close()
    assert marker.exists()


def test_loaded_models_run_on_device(tmp_path, device):
    arrays = mp.write_fake_mano(tmp_path / "MANO_RIGHT.pkl", n_vertices=42)
    model = load_mano(tmp_path / "MANO_RIGHT.pkl", fingertip_vertices=arrays["_fingertips"])
    pose = torch.randn(2, 48) * 0.3
    want = model(pose=pose, skinning="torch")
    got = model.to(device)(pose=pose.to(device), skinning="torch")
    torch.testing.assert_close(got.vertices.cpu(), want.vertices, atol=1e-6, rtol=0)
    torch.testing.assert_close(got.landmarks.cpu(), want.landmarks, atol=1e-6, rtol=0)
