import numpy as np
import pytest
import trimesh

from warpavatar.fileio import atomic_path, write_mesh_ply, write_png


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_writers_round_trip(tmp_path):
    box = trimesh.creation.box()
    write_mesh_ply(tmp_path / "box.ply", box.vertices, box.faces)
    back = trimesh.load(tmp_path / "box.ply", process=False)
    np.testing.assert_allclose(back.vertices, box.vertices)
    np.testing.assert_array_equal(back.faces, box.faces)
    img = np.zeros((4, 5, 3))
    img[1, 2] = (1.0, 0.5, 0.0)
    write_png(tmp_path / "a.png", img)
    import cv2

    back = cv2.cvtColor(cv2.imread(str(tmp_path / "a.png")), cv2.COLOR_BGR2RGB)
    assert back.shape == (4, 5, 3)
    assert tuple(back[1, 2]) == (255, 128, 0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "box.ply"]
