"""Formats: cam.txt, pair.txt, PFM, normal maps, PLY (DESIGN.md, "Formats and conventions")."""

import numpy as np
import pytest

from pipelines import io
from pipelines.errors import GomvsError


def _cam():
    R, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))
    R *= np.sign(np.linalg.det(R))
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = R, [0.1, -0.2, 3.0]
    K = np.array([[500.0, 0, 319.5], [0, 505.0, 239.5], [0, 0, 1]])
    return io.Camera(E, K, 425.0, 2.5, 192, 905.0)


def test_cam_roundtrip(tmp_path):
    cam = _cam()
    io.write_cam(tmp_path / "c.txt", cam)
    back = io.read_cam(tmp_path / "c.txt")
    np.testing.assert_allclose(back.extrinsic, cam.extrinsic, atol=1e-9)
    np.testing.assert_allclose(back.K, cam.K)
    assert (back.depth_min, back.depth_interval, back.depth_num, back.depth_max) == (425.0, 2.5, 192, 905.0)
    np.testing.assert_allclose(cam.R @ cam.center + cam.t, 0, atol=1e-12)


def test_cam_write_read_keeps_every_float64(tmp_path):
    # The depth stage builds its hypotheses from line 11 as the release does, so a cam written from a
    # read one (gomvs import) must hold exactly the same numbers; 10 significant digits did not.
    rng = np.random.default_rng(4)
    cam = _cam()
    cam.K = cam.K + np.triu(rng.uniform(0, 1e-3, (3, 3)), 1) * [[1, 0, 1], [0, 1, 1], [0, 0, 0]]
    cam.depth_min, cam.depth_interval, cam.depth_num, cam.depth_max = 2.0947470664978027, 0.023118019104003906, None, None
    io.write_cam(tmp_path / "c.txt", cam)
    back = io.read_cam(tmp_path / "c.txt")
    np.testing.assert_array_equal(back.extrinsic, cam.extrinsic)
    np.testing.assert_array_equal(back.K, cam.K)
    assert (back.depth_min, back.depth_interval) == (cam.depth_min, cam.depth_interval)
    assert back.depth_num is None and back.depth_max is None  # a 2-field line stays 2 fields
    io.write_cam(tmp_path / "d.txt", back)
    assert (tmp_path / "d.txt").read_text() == (tmp_path / "c.txt").read_text()


@pytest.mark.parametrize("text,msg", [
    ("extrinsic\n1 0 0\n", "extrinsic"),
    ("garbage", "missing"),
    ("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n1 0 0\n0 1 0\n0 0 1\n\nnan 1\n", "NaN"),
    ("extrinsic\n2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n1 0 0\n0 1 0\n0 0 1\n\n1 1\n", "rotation"),
    ("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n1 0 0\n0 1 0\n0 0 1\n\n1 x\n", "depth line"),
])
def test_cam_malformed(tmp_path, text, msg):
    p = tmp_path / "bad_cam.txt"
    p.write_text(text)
    with pytest.raises(GomvsError, match=msg) as e:
        io.read_cam(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)


def test_pair_roundtrip_and_malformed(tmp_path):
    pairs = {0: [(1, 10.5), (2, 3.0)], 1: [(0, 10.5)], 2: []}
    io.write_pair(tmp_path / "pair.txt", pairs)
    assert io.read_pair(tmp_path / "pair.txt") == pairs
    for bad in ["2\n0\n1 1 3.0\n", "1\n0\n1 x 2\n", "1\n0\n1 1 2 9\n"]:
        (tmp_path / "bad.txt").write_text(bad)
        with pytest.raises(GomvsError, match="pair file"):
            io.read_pair(tmp_path / "bad.txt")


def test_pfm_roundtrip_orientation(tmp_path):
    d = np.arange(12, dtype=np.float32).reshape(3, 4)
    io.write_pfm(tmp_path / "d.pfm", d)
    np.testing.assert_array_equal(io.read_pfm(tmp_path / "d.pfm"), d)
    raw = (tmp_path / "d.pfm").read_bytes()
    # PFM stores the bottom row first (as MVSNet writes it).
    body = np.frombuffer(raw[-48:], dtype="<f4")
    np.testing.assert_array_equal(body[:4], d[-1])
    (tmp_path / "t.pfm").write_bytes(raw[:-8])
    with pytest.raises(GomvsError, match="truncated"):
        io.read_pfm(tmp_path / "t.pfm")


def test_normal_format_and_released_names(tmp_path):
    rng = np.random.default_rng(1)
    n = rng.normal(size=(3, 5, 6)).astype(np.float32)
    n /= np.linalg.norm(n, axis=0)
    io.write_normal(tmp_path / "00000003.npy", n)
    stored = np.load(tmp_path / "00000003.npy")
    np.testing.assert_allclose(stored, (n + 1) / 2, atol=1e-7)
    np.testing.assert_allclose(io.read_normal(tmp_path / "00000003.npy"), n, atol=1e-6)
    np.save(tmp_path / "000007_normal.npy", (n + 1) / 2)
    assert io.find_normal_file(tmp_path, 7).name == "000007_normal.npy"
    assert io.find_normal_file(tmp_path, 3).name == "00000003.npy"
    assert io.find_normal_file(tmp_path, 4) is None


def test_orient_to_camera():
    K = np.array([[100.0, 0, 10], [0, 100, 10], [0, 0, 1]])
    n = np.zeros((3, 20, 20), np.float32)
    n[2] = 1.0  # pointing away from the camera everywhere
    out = io.orient_to_camera(n, K)
    assert (out[2] == -1).all()


def test_ply_roundtrip_and_double(tmp_path):
    from plyfile import PlyData, PlyElement

    xyz = np.random.default_rng(2).normal(size=(50, 3))
    rgb = np.random.default_rng(3).integers(0, 255, size=(50, 3))
    io.write_ply(tmp_path / "c.ply", xyz, rgb, xyz.astype(np.float32), extra={"views": np.arange(50)})
    back = io.read_ply(tmp_path / "c.ply")
    np.testing.assert_allclose(back["xyz"], xyz, rtol=1e-6)
    np.testing.assert_array_equal(back["rgb"], rgb)
    assert back["views"].tolist() == list(range(50))
    ply = PlyData.read(str(tmp_path / "c.ply"))
    assert ply["vertex"].data.dtype["x"] == np.dtype("<f4") and not ply.text
    # A double-precision file (an ETH3D pitfall) reads correctly.
    v = np.empty(50, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    v["x"], v["y"], v["z"] = xyz.T
    PlyData([PlyElement.describe(v, "vertex")]).write(str(tmp_path / "d.ply"))
    np.testing.assert_array_equal(io.read_ply(tmp_path / "d.ply")["xyz"], xyz)


def test_read_image_rejects_bad_files(tmp_path):
    import cv2

    img = (np.random.default_rng(0).random((40, 50, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "good.jpg"), img)
    assert io.read_image(tmp_path / "good.jpg").shape == (40, 50, 3)
    (tmp_path / "fake.jpg").write_text("not an image")
    with pytest.raises(GomvsError, match="not a readable image"):
        io.read_image(tmp_path / "fake.jpg")
    data = (tmp_path / "good.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(GomvsError):
        io.read_image(tmp_path / "cut.jpg")
