"""A :class:`~warpavatar.avatar.rig.Rig` as files: binary glTF (pygltflib) and USD (usd-core's UsdSkel).

glTF 2.0 (``.glb``), laid out as skinned-mesh readers (Blender, three.js, game engines) expect:

* mesh ``head``: POSITION (the canonical vertices), NORMAL, COLOR_0, JOINTS_0/WEIGHTS_0 (and
  JOINTS_1/WEIGHTS_1 past four joints: every weight is kept), one morph target per blend shape,
  named in ``mesh.extras.targetNames``: ``expression_00 ...`` (E), ``pose_00 ...`` (P; weight
  pf_f = vec(R_j − I)_f of the frame's pose) and ``contact_00 ...`` (N; weight φ_k);
* nodes: ``avatar`` (the frame's global translation and scale) holding the joint chain of the
  head model (``global`` → ``neck`` → ``jaw`` / eyes; rest translations J_j − J_parent), and the
  mesh node at the scene's root (identity), skinned with inverse bind matrices translate(−J_j);
* one animation ``fitted``: per joint the rotation (quaternion), the ``avatar`` node's translation
  and scale, and the mesh's morph weights, one key per fitted frame at ``t / fps``;
* ``extras.warpavatar`` at the root: the rig format, fps, frame names, the axis-angle pose rows
  and the index of the accessor holding ∂J/∂ψ (the joints' motion with the expression, which
  glTF cannot express: viewers keep the rest joints, :func:`~warpavatar.avatar.rig.pose_rig`
  applies it).

USD (``.usd``/``.usda``/``.usdc``, or ``.usdz`` packed by UsdUtils): a SkelRoot ``/Avatar`` (its
transform animated with the global translation and scale) with a Skeleton (bind and rest
transforms from the rest joints), the Mesh ``Head`` bound to it (joint indices and weights, all
joints per vertex; display colours), one UsdSkel BlendShape per blend shape, and a SkelAnimation
with the joints' rotations and the blend-shape weights per time code (time codes per second =
fps). metersPerUnit is 1 and the axes are the head model's.

:func:`read_glb` reads a file this module wrote back into a Rig, numpy only past the parse.
"""

from __future__ import annotations

import json
import pathlib
import warnings

import numpy as np

from ..errors import UserError
from .rig import Rig, joint_transforms

__all__ = ["write_glb", "read_glb", "write_usd", "morph_target_names", "morph_weights", "RIG_FORMAT"]

RIG_FORMAT = "warpavatar.rig"


def morph_target_names(rig: Rig) -> list[str]:
    E, F, K = len(rig.expression_shapes), len(rig.pose_shapes), len(rig.contact_shapes)
    return [f"expression_{i:02d}" for i in range(E)] + [f"pose_{i:02d}" for i in range(F)] + [f"contact_{i:02d}" for i in range(K)]


def _morph_shapes(rig: Rig) -> np.ndarray:
    return np.concatenate([rig.expression_shapes, rig.pose_shapes, rig.contact_shapes], axis=0)


def morph_weights(rig: Rig) -> np.ndarray:
    """[T, E + F + K] the morph weights of every animation frame: ψ, pf(θ), φ."""
    J = rig.joint_count
    rows = []
    for t in range(len(rig.frame_names)):
        R, _ = joint_transforms(rig.pose[t], rig.rest_joints, rig.parents)
        rows.append(np.concatenate([rig.expression[t], (R[1:] - np.eye(3)).reshape(9 * (J - 1)), rig.contact[t]]))
    return np.stack(rows) if rows else np.zeros((0, len(morph_target_names(rig))))


def _quaternions_xyzw(axis_angle: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(axis_angle, dtype=np.float64).reshape(-1, 3)).as_quat()  # x, y, z, w


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    n = np.zeros_like(vertices)
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)


# ---- glTF -------------------------------------------------------------------------------------------
class _Blob:
    """The glb's binary buffer: typed arrays appended with 4-byte alignment, one accessor each."""

    def __init__(self, gltf):
        self.gltf, self.data = gltf, bytearray()

    def add(self, array: np.ndarray, kind: str, *, target=None, bounds: bool = False) -> int:
        import pygltflib as g

        a = np.ascontiguousarray(array)
        component = {np.dtype(np.float32): g.FLOAT, np.dtype(np.uint16): g.UNSIGNED_SHORT, np.dtype(np.uint32): g.UNSIGNED_INT}[a.dtype]
        while len(self.data) % 4:
            self.data.append(0)
        offset = len(self.data)
        self.data.extend(a.tobytes())
        self.gltf.bufferViews.append(g.BufferView(buffer=0, byteOffset=offset, byteLength=a.nbytes, target=target))
        count = a.shape[0] if kind != "SCALAR" or a.ndim else 1
        acc = g.Accessor(bufferView=len(self.gltf.bufferViews) - 1, componentType=component, count=int(count), type=kind)
        if bounds:
            flat = a.reshape(a.shape[0], -1)
            acc.min, acc.max = flat.min(0).astype(float).tolist(), flat.max(0).astype(float).tolist()
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1


def write_glb(rig: Rig, path) -> pathlib.Path:
    """Write ``rig`` as binary glTF (see the module docstring); atomic. Returns the path."""
    import pygltflib as g

    from ..fileio import atomic_path

    rig.validate()
    path = pathlib.Path(path)
    V, J, T = len(rig.vertices), rig.joint_count, len(rig.frame_names)
    gltf = g.GLTF2(asset=g.Asset(version="2.0", generator="warpavatar"), scene=0, buffers=[], bufferViews=[], accessors=[])
    blob = _Blob(gltf)
    f32 = np.float32
    attrs = g.Attributes(
        POSITION=blob.add(rig.vertices.astype(f32), "VEC3", target=g.ARRAY_BUFFER, bounds=True),
        NORMAL=blob.add(_vertex_normals(rig.vertices, rig.faces).astype(f32), "VEC3", target=g.ARRAY_BUFFER),
        COLOR_0=blob.add(np.clip(rig.colors, 0, 1).astype(f32), "VEC3", target=g.ARRAY_BUFFER),
    )
    sets = (J + 3) // 4
    joints = np.zeros((V, 4 * sets), np.uint16)
    weights = np.zeros((V, 4 * sets), f32)
    joints[:, :J] = np.arange(J, dtype=np.uint16)
    weights[:, :J] = rig.weights
    for s in range(sets):
        setattr(attrs, f"JOINTS_{s}", blob.add(joints[:, 4 * s : 4 * s + 4], "VEC4", target=g.ARRAY_BUFFER))
        setattr(attrs, f"WEIGHTS_{s}", blob.add(weights[:, 4 * s : 4 * s + 4], "VEC4", target=g.ARRAY_BUFFER))
    names = morph_target_names(rig)
    targets = [g.Attributes(POSITION=blob.add(d.astype(f32), "VEC3", target=g.ARRAY_BUFFER, bounds=True)) for d in _morph_shapes(rig)]
    indices = blob.add(rig.faces.astype(np.uint32).reshape(-1), "SCALAR", target=g.ELEMENT_ARRAY_BUFFER)
    gltf.meshes = [g.Mesh(name="head", primitives=[g.Primitive(attributes=attrs, indices=indices, targets=targets or None)],
                          weights=[0.0] * len(names) or None, extras={"targetNames": names})]
    # nodes: 0 the mesh (scene root), 1 "avatar" (global placement), 2.. the joints
    joint_nodes = [2 + j for j in range(J)]
    nodes = [g.Node(name="head", mesh=0, skin=0), g.Node(name="avatar", children=[joint_nodes[0]])]
    for j in range(J):
        p = int(rig.parents[j])
        rel = rig.rest_joints[j] - (rig.rest_joints[p] if p >= 0 else 0.0)
        children = [joint_nodes[c] for c in range(J) if int(rig.parents[c]) == j]
        nodes.append(g.Node(name=rig.joint_names[j], translation=rel.tolist(), children=children or None))
    if T:
        nodes[1].translation = rig.translation[0].tolist()
        nodes[1].scale = [float(rig.scale[0])] * 3
    gltf.nodes = nodes
    ibm = np.tile(np.eye(4, dtype=f32), (J, 1, 1))
    ibm[:, :3, 3] = -rig.rest_joints
    # glTF matrices are column-major: a transposed row-major array has the same bytes
    gltf.skins = [g.Skin(name="head_skeleton", joints=joint_nodes, skeleton=joint_nodes[0],
                         inverseBindMatrices=blob.add(ibm.transpose(0, 2, 1).copy(), "MAT4"))]
    gltf.scenes = [g.Scene(name="avatar", nodes=[0, 1])]
    joint_expression = blob.add(rig.joint_expression.reshape(-1, 3).astype(f32), "VEC3")
    if T:
        times = blob.add(np.arange(T, dtype=f32) / np.float32(rig.fps), "SCALAR", bounds=True)
        samplers, channels = [], []

        def channel(node, path_, values, kind):
            samplers.append(g.AnimationSampler(input=times, output=blob.add(values.astype(f32), kind), interpolation="LINEAR"))
            channels.append(g.AnimationChannel(sampler=len(samplers) - 1, target=g.AnimationChannelTarget(node=node, path=path_)))

        quats = _quaternions_xyzw(rig.pose).reshape(T, J, 4)
        for j in range(J):
            channel(joint_nodes[j], "rotation", quats[:, j], "VEC4")
        channel(1, "translation", rig.translation, "VEC3")
        channel(1, "scale", np.repeat(rig.scale[:, None], 3, axis=1), "VEC3")
        if names:
            channel(0, "weights", morph_weights(rig).reshape(-1), "SCALAR")
        gltf.animations = [g.Animation(name="fitted", samplers=samplers, channels=channels)]
    gltf.extras = {"warpavatar": {"format": RIG_FORMAT, "version": 1, "fps": float(rig.fps), "frame_names": list(rig.frame_names),
                                  "pose": np.asarray(rig.pose, dtype=float).round(9).tolist(),
                                  "expression_count": len(rig.expression_shapes), "joint_expression_accessor": joint_expression}}
    gltf.buffers = [g.Buffer(byteLength=len(blob.data))]
    gltf.set_binary_blob(bytes(blob.data))
    with atomic_path(path) as tmp:
        gltf.save_binary(str(tmp))
    return path


def _accessor(gltf, blob: bytes, index: int) -> np.ndarray:
    import pygltflib as g

    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    dtype = {g.FLOAT: np.float32, g.UNSIGNED_SHORT: np.uint16, g.UNSIGNED_INT: np.uint32, g.UNSIGNED_BYTE: np.uint8}[acc.componentType]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    a = np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=start)
    return a.reshape(acc.count, width) if width > 1 else a.copy()


def read_glb(path) -> Rig:
    """The :class:`Rig` of a ``.glb`` that :func:`write_glb` wrote (one-line errors otherwise)."""
    import pygltflib as g

    path = pathlib.Path(path)
    try:
        with warnings.catch_warnings():  # pygltflib warns before it fails on a wrong header: one line, ours
            warnings.simplefilter("ignore")
            gltf = g.GLTF2().load_binary(str(path))
    except Exception as exc:  # pygltflib raises a variety of parse errors
        raise UserError(f"{path}: not a readable binary glTF ({type(exc).__name__})") from None
    meta = (gltf.extras or {}).get("warpavatar") if isinstance(gltf.extras, dict) else None
    if not isinstance(meta, dict) or meta.get("format") != RIG_FORMAT:
        raise UserError(f"{path}: not a warpavatar rig (no extras.warpavatar.format = {RIG_FORMAT!r})")
    blob = gltf.binary_blob()
    try:
        prim = gltf.meshes[0].primitives[0]
        A = prim.attributes
        vertices = _accessor(gltf, blob, A.POSITION).astype(np.float64)
        colors = _accessor(gltf, blob, A.COLOR_0).astype(np.float64)
        faces = _accessor(gltf, blob, prim.indices).astype(np.int64).reshape(-1, 3)
        skin = gltf.skins[0]
        J = len(skin.joints)
        weights = np.concatenate([_accessor(gltf, blob, getattr(A, f"WEIGHTS_{s}")) for s in range((J + 3) // 4)], axis=1)[:, :J]
        node_of = {n: j for j, n in enumerate(skin.joints)}
        parents = np.full(J, -1, np.int64)
        for j, n in enumerate(skin.joints):
            for c in gltf.nodes[n].children or []:
                if c in node_of:
                    parents[node_of[c]] = j
        ibm = _accessor(gltf, blob, skin.inverseBindMatrices).reshape(J, 4, 4).transpose(0, 2, 1)
        rest_joints = -ibm[:, :3, 3].astype(np.float64)
        names = list(gltf.meshes[0].extras["targetNames"])
        shapes = np.stack([_accessor(gltf, blob, t['POSITION'] if isinstance(t, dict) else t.POSITION) for t in prim.targets]).astype(np.float64) if prim.targets else np.zeros((0, len(vertices), 3))
        E = int(meta["expression_count"])
        F = 9 * (J - 1)  # pose correctives; the rest of the targets are contact shapes
        joint_expression = _accessor(gltf, blob, int(meta["joint_expression_accessor"])).astype(np.float64).reshape(E, J, 3)
        frame_names = list(meta["frame_names"])
        T = len(frame_names)
        pose = np.asarray(meta["pose"], dtype=np.float64).reshape(T, 3 * J)
        translation, scale, weights_t = np.zeros((T, 3)), np.ones(T), np.zeros((T, len(names)))
        if T and gltf.animations:
            anim = gltf.animations[0]
            for ch in anim.channels:
                out = _accessor(gltf, blob, anim.samplers[ch.sampler].output).astype(np.float64)
                if ch.target.path == "translation" and ch.target.node == 1:
                    translation = out.reshape(T, 3)
                elif ch.target.path == "scale" and ch.target.node == 1:
                    scale = out.reshape(T, 3)[:, 0]
                elif ch.target.path == "weights":
                    weights_t = out.reshape(T, len(names))
        rig = Rig(vertices=vertices, faces=faces, colors=colors, joint_names=[gltf.nodes[n].name for n in skin.joints], parents=parents,
                  rest_joints=rest_joints, joint_expression=joint_expression, weights=weights.astype(np.float64),
                  expression_shapes=shapes[:E], pose_shapes=shapes[E : E + F], contact_shapes=shapes[E + F :], frame_names=frame_names,
                  fps=float(meta["fps"]), expression=weights_t[:, :E], pose=pose, translation=translation, scale=scale,
                  contact=weights_t[:, E + F :])
        rig.validate()
    except UserError:
        raise
    except (AttributeError, IndexError, KeyError, TypeError, ValueError) as exc:
        raise UserError(f"{path}: a warpavatar rig with a broken layout ({type(exc).__name__}: {exc})") from None
    return rig


# ---- USD --------------------------------------------------------------------------------------------
def write_usd(rig: Rig, path) -> pathlib.Path:
    """Write ``rig`` as USD (``.usd``, ``.usda``, ``.usdc``) or a ``.usdz`` package; atomic."""
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, UsdUtils, Vt

    from ..fileio import atomic_path

    rig.validate()
    path = pathlib.Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".usd", ".usda", ".usdc", ".usdz"):
        raise UserError(f"{path}: expected a .usd, .usda, .usdc or .usdz file name")
    V, J, T = len(rig.vertices), rig.joint_count, len(rig.frame_names)
    with atomic_path(path) as tmp:
        layer_path = tmp.with_suffix(".usdc") if suffix == ".usdz" else tmp.with_suffix(suffix)
        stage = Usd.Stage.CreateNew(str(layer_path))
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        stage.SetTimeCodesPerSecond(float(rig.fps))
        stage.SetStartTimeCode(0)
        stage.SetEndTimeCode(max(T - 1, 0))
        root = UsdSkel.Root.Define(stage, "/Avatar")
        stage.SetDefaultPrim(root.GetPrim())
        # joint paths: each joint's path below its parent's, as UsdSkel names a hierarchy
        paths = []
        for j in range(J):
            p = int(rig.parents[j])
            paths.append(rig.joint_names[j] if p < 0 else f"{paths[p]}/{rig.joint_names[j]}")
        skel = UsdSkel.Skeleton.Define(stage, "/Avatar/Skeleton")
        skel.CreateJointsAttr(Vt.TokenArray(paths))
        skel.CreateJointNamesAttr(Vt.TokenArray(list(rig.joint_names)))

        def translation_matrix(x):
            m = Gf.Matrix4d(1.0)
            m.SetTranslateOnly(Gf.Vec3d(*map(float, x)))
            return m

        skel.CreateBindTransformsAttr(Vt.Matrix4dArray([translation_matrix(rig.rest_joints[j]) for j in range(J)]))
        rel = [rig.rest_joints[j] - (rig.rest_joints[int(rig.parents[j])] if rig.parents[j] >= 0 else 0.0) for j in range(J)]
        skel.CreateRestTransformsAttr(Vt.Matrix4dArray([translation_matrix(r) for r in rel]))

        mesh = UsdGeom.Mesh.Define(stage, "/Avatar/Head")
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(rig.vertices.astype(np.float32)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(rig.faces)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(rig.faces.reshape(-1).astype(np.int32)))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        # the marching-cubes faces wind outward with the head model's axes (right-handed)
        mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(Vt.Vec3fArray.FromNumpy(np.clip(rig.colors, 0, 1).astype(np.float32)))
        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
        binding.CreateJointIndicesPrimvar(False, J).Set(Vt.IntArray.FromNumpy(np.tile(np.arange(J, dtype=np.int32), V)))
        binding.CreateJointWeightsPrimvar(False, J).Set(Vt.FloatArray.FromNumpy(rig.weights.astype(np.float32).reshape(-1)))
        binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
        names = morph_target_names(rig)
        shape_paths = []
        for name, offsets in zip(names, _morph_shapes(rig)):
            shape = UsdSkel.BlendShape.Define(stage, f"/Avatar/Head/{name}")
            shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(offsets.astype(np.float32)))
            shape_paths.append(shape.GetPath())
        binding.CreateBlendShapesAttr(Vt.TokenArray(names))
        binding.CreateBlendShapeTargetsRel().SetTargets(shape_paths)

        anim = UsdSkel.Animation.Define(stage, "/Avatar/Skeleton/Fitted")
        anim.CreateJointsAttr(Vt.TokenArray(paths))
        anim.CreateBlendShapesAttr(Vt.TokenArray(names))
        UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
        translations = Vt.Vec3fArray.FromNumpy(np.asarray(rel, dtype=np.float32))
        scales = Vt.Vec3hArray([Gf.Vec3h(1.0, 1.0, 1.0)] * J)
        xf = UsdGeom.Xformable(root.GetPrim())
        move, grow = xf.AddTranslateOp(), xf.AddScaleOp()
        weights = morph_weights(rig)
        quats = _quaternions_xyzw(rig.pose).reshape(T, J, 4) if T else np.zeros((0, J, 4))
        for t in range(T):
            code = Usd.TimeCode(float(t))
            anim.CreateTranslationsAttr().Set(translations, code)
            anim.CreateScalesAttr().Set(scales, code)
            anim.CreateRotationsAttr().Set(Vt.QuatfArray([Gf.Quatf(float(q[3]), float(q[0]), float(q[1]), float(q[2])) for q in quats[t]]), code)
            anim.CreateBlendShapeWeightsAttr().Set(Vt.FloatArray.FromNumpy(weights[t].astype(np.float32)), code)
            move.Set(Gf.Vec3d(*map(float, rig.translation[t])), code)
            grow.Set(Gf.Vec3f(*([float(rig.scale[t])] * 3)), code)
        root.GetPrim().SetCustomDataByKey("warpavatar", {"format": RIG_FORMAT, "version": 1, "frame_names": json.dumps(rig.frame_names),
                                                          "joint_expression": json.dumps(np.round(rig.joint_expression, 9).tolist())})
        stage.GetRootLayer().Save()
        del stage
        if suffix == ".usdz":
            if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(layer_path)), str(tmp)):
                raise UserError(f"{path}: UsdUtils could not package the USD layer")
            layer_path.unlink()
        elif layer_path != tmp:
            layer_path.replace(tmp)
    return path
