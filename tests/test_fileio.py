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


def test_write_video_reads_back_with_a_plain_files_mode(tmp_path):
    import os
    import stat

    import cv2

    from warpavatar.fileio import write_video

    frames = [np.full((32, 48, 3), 40 * i, dtype=np.uint8) for i in range(4)]
    path = tmp_path / "v.mp4"
    write_video(path, frames, fps=4)
    cap = cv2.VideoCapture(str(path))
    count = 0
    while cap.read()[0]:
        count += 1
    cap.release()
    assert count == 4 and not [p for p in tmp_path.iterdir() if ".tmp" in p.name]
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask  # not mkstemp's private 0600
