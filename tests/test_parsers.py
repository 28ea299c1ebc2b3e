"""Every reader of a file a user can hand us: garbage gives one GomvsError naming the file, never
another exception (the CLI would print "internal error"). The named cases come from issue #13's
fuzzing; the fuzz tests mutate valid files with a fixed seed, so a failure reproduces."""

from __future__ import annotations

import random
import struct
from pathlib import Path

import numpy as np
import pytest

from pipelines import io
from pipelines.errors import GomvsError

CAM = """extrinsic
1 0 0 0.1
0 1 0 -0.2
0 0 1 0.3
0 0 0 1

intrinsic
500 0 320
0 505 240
0 0 1

425 2.5 192 905
"""
PAIR = "3\n0\n2 1 10.5 2 3.25\n1\n2 0 10.5 2 1.0\n2\n1 0 3.25\n"
WEIRD = ["nan", "inf", "-inf", "-1", "0", "1e-320", "1e308", "1e20", "-160", "x", "", "1 2", "99999999999"]


def _mutate_text(text: str, rng: random.Random) -> str:
    tokens = text.split(" ") if rng.random() < 0.5 else text.split("\n")
    sep = " " if len(tokens) > 1 and " " in text and tokens != text.split("\n") else "\n"
    for _ in range(rng.randint(1, 3)):
        i = rng.randrange(len(tokens))
        op = rng.random()
        if op < 0.6:
            tokens[i] = rng.choice(WEIRD)
        elif op < 0.8:
            del tokens[i]
            if not tokens:
                tokens = [""]
        else:
            tokens.insert(i, rng.choice(WEIRD))
    out = sep.join(tokens)
    if rng.random() < 0.2:
        out = out[: rng.randrange(len(out) + 1)]
    return out


def _mutate_bytes(data: bytes, rng: random.Random, header: int = 64) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.random()
        i = rng.randrange(min(len(b), header)) if b else 0
        if op < 0.5 and b:
            b[i] = rng.randrange(256)
        elif op < 0.7:
            b = b[: rng.randrange(len(b) + 1)]
        elif op < 0.85:
            b[i:i] = rng.choice([b"-", b"9", b"\n", b"\x00", b"nan", b"100000"])
        elif b:
            del b[i]
    return bytes(b)


def _only_gomvs_errors(reader, path: Path, payloads) -> int:
    """Feed each payload to ``reader``; return how many were rejected (all with a GomvsError)."""
    rejected = 0
    for data in payloads:
        path.write_bytes(data if isinstance(data, bytes) else data.encode("latin-1"))
        try:
            reader(path)
        except GomvsError as e:
            assert str(path) in str(e), f"the error does not name the file: {e}"
            assert "\n" not in str(e).strip()
            rejected += 1
    return rejected


# ------------------------------------------------------------------------------------ named cases
def _cam(tmp_path, text):
    p = tmp_path / "00000000_cam.txt"
    p.write_text(text)
    return p


@pytest.mark.parametrize("old,new,what", [
    ("0 0 1\n", "0.5 0 1\n", "not a camera matrix"),        # K third row other than 0 0 1
    ("500 0 320", "-500 0 320", "focal length must be positive"),
    ("500 0 320", "500 1e20 320", "implausible intrinsic"),  # skew 1e20
    ("425 2.5 192 905", "0 2.5 192 905", "depth_min > 0"),
    ("425 2.5 192 905", "425 -2.5", "depth_interval > 0"),
    ("425 2.5 192 905", "425 0", "depth_interval > 0"),
])
def test_cam_garbage_is_rejected(tmp_path, old, new, what):
    assert io.read_cam(_cam(tmp_path, CAM)).K[0, 0] == 500
    with pytest.raises(GomvsError, match=what):
        io.read_cam(_cam(tmp_path, CAM.replace(old, new)))


def test_all_zero_depth_line_means_no_range(tmp_path):
    cam = io.read_cam(_cam(tmp_path, CAM.replace("425 2.5 192 905", "0 0 0 0")))
    assert cam.depth_min == 0 and cam.depth_interval == 0


def test_pair_with_a_view_as_its_own_source(tmp_path):
    p = tmp_path / "pair.txt"
    p.write_text(PAIR)
    assert io.read_pair(p)[0] == [(1, 10.5), (2, 3.25)]
    p.write_text(PAIR.replace("2 1 10.5 2 3.25", "2 0 10.5 2 3.25"))
    with pytest.raises(GomvsError, match="its own source"):
        io.read_pair(p)


def test_pfm_negative_dimensions(tmp_path):
    p = tmp_path / "d.pfm"
    p.write_bytes(b"Pf\n-160 -120\n-1\n" + np.ones(160 * 120, "<f4").tobytes())
    with pytest.raises(GomvsError, match="not a readable PFM"):
        io.read_pfm(p)


@pytest.mark.parametrize("value,ok", [(np.nan, False), (np.inf, False), (-1.0, False), (0.0, True), (2.5, True)])
def test_depth_values_are_checked(tmp_path, value, ok):
    d = np.full((4, 5), 3.0, np.float32)
    d[1, 2] = value
    io.write_pfm(tmp_path / "d.pfm", d)
    if ok:
        assert io.read_depth(tmp_path / "d.pfm")[1, 2] == value
    else:
        with pytest.raises(GomvsError, match="NaN, inf or negative"):
            io.read_depth(tmp_path / "d.pfm")


def test_confidence_out_of_range(tmp_path):
    c = np.full((4, 5), 0.5, np.float32)
    c[0, 0] = 1e30
    io.write_pfm(tmp_path / "c.pfm", c)
    with pytest.raises(GomvsError, match=r"\[0, 1\]"):
        io.read_confidence(tmp_path / "c.pfm")


def test_ply_without_z(tmp_path):
    p = tmp_path / "c.ply"
    p.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nend_header\n"
                  b"0 0\n1 1\n")
    with pytest.raises(GomvsError, match="no z property"):
        io.read_ply(p)


def test_png_claiming_100000_square(tmp_path):
    import zlib

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", 100000, 100000, 8, 2, 0, 0, 0)
    p = tmp_path / "huge.png"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64))
                  + chunk(b"IEND", b""))
    with pytest.raises(GomvsError, match="not a readable image"):
        io.read_image(p)


def test_mlp_matrix_with_nan(tmp_path):
    from pipelines.evaluate.eth3d import parse_mlp

    (tmp_path / "scan1.ply").write_bytes(b"")
    mat = "1 0 0 0 0 nan 0 0 0 0 1 0 0 0 0 1"
    p = tmp_path / "scan_alignment.mlp"
    p.write_text(f'<MeshLabProject><MeshGroup><MLMesh filename="scan1.ply" label="s">'
                 f"<MLMatrix44>{mat}</MLMatrix44></MLMesh></MeshGroup></MeshLabProject>")
    with pytest.raises(GomvsError, match="NaN or inf"):
        parse_mlp(p)


def test_import_with_a_denormal_principal_point(tmp_path):
    """K rescaling in `gomvs import` divided by cx = 1e-320 and overflowed."""
    from click.testing import CliRunner

    from gomvs_cli.main import cli

    scene = tmp_path / "scene"
    (scene / "cams").mkdir(parents=True)
    (scene / "images").mkdir()
    rng = np.random.default_rng(0)
    for v in range(2):
        io.write_image(scene / "images" / f"{io.view_name(v)}.png", rng.integers(0, 255, (48, 64, 3), np.uint8))
        (scene / "cams" / f"{io.view_name(v)}_cam.txt").write_text(
            CAM.replace("500 0 320", "50 0 1e-320").replace("0 505 240", "0 50 24"))
    r = CliRunner().invoke(cli, ["import", str(scene), "-w", str(tmp_path / "ws")])
    assert "internal error" not in r.output, r.output
    assert r.exit_code == 0 or r.output.startswith("error: "), r.output


# ------------------------------------------------------------------------------------ fuzzing
N = 150


def test_fuzz_read_cam(tmp_path):
    rng = random.Random(1)
    rejected = _only_gomvs_errors(io.read_cam, tmp_path / "c_cam.txt", [_mutate_text(CAM, rng) for _ in range(N)])
    assert rejected > N // 3  # the mutations do hit the checks


def test_fuzz_read_pair(tmp_path):
    rng = random.Random(2)
    rejected = _only_gomvs_errors(io.read_pair, tmp_path / "pair.txt", [_mutate_text(PAIR, rng) for _ in range(N)])
    assert rejected > N // 3


def test_fuzz_read_pfm_depth_confidence(tmp_path):
    rng = random.Random(3)
    io.write_pfm(tmp_path / "ok.pfm", np.random.default_rng(0).random((6, 7)).astype(np.float32))
    good = (tmp_path / "ok.pfm").read_bytes()
    payloads = [_mutate_bytes(good, rng, header=24) for _ in range(N)]
    for reader in (io.read_pfm, io.read_depth, io.read_confidence):
        assert _only_gomvs_errors(reader, tmp_path / "f.pfm", payloads) > N // 4


def test_fuzz_read_ply(tmp_path):
    rng = random.Random(4)
    xyz = np.random.default_rng(0).random((20, 3))
    io.write_ply(tmp_path / "ok.ply", xyz, rgb=np.zeros((20, 3), np.uint8), extra={"confidence": np.ones(20)})
    binary = (tmp_path / "ok.ply").read_bytes()
    head = binary.split(b"end_header\n")[0]
    payloads = [_mutate_bytes(binary, rng, header=len(head)) for _ in range(N // 2)]
    ascii_ = (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
              b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    payloads += [_mutate_text(ascii_.decode(), rng).encode() for _ in range(N // 2)]
    assert _only_gomvs_errors(io.read_ply, tmp_path / "f.ply", payloads) > N // 4


def test_fuzz_read_image_and_normal(tmp_path):
    rng = random.Random(5)
    img = np.random.default_rng(0).integers(0, 255, (12, 16, 3), np.uint8)
    for ext in (".png", ".jpg"):
        io.write_image(tmp_path / f"ok{ext}", img)
        good = (tmp_path / f"ok{ext}").read_bytes()
        payloads = [_mutate_bytes(good, rng, header=40) for _ in range(N // 2)]
        _only_gomvs_errors(io.read_image, tmp_path / f"f{ext}", payloads)
    io.write_normal(tmp_path / "ok.npy", np.zeros((3, 4, 5), np.float32))
    good = (tmp_path / "ok.npy").read_bytes()
    _only_gomvs_errors(io.read_normal, tmp_path / "f.npy", [_mutate_bytes(good, rng, header=80) for _ in range(N)])


def test_fuzz_parse_mlp(tmp_path):
    from pipelines.evaluate.eth3d import parse_mlp

    rng = random.Random(6)
    (tmp_path / "scan1.ply").write_bytes(b"")
    good = ('<MeshLabProject><MeshGroup><MLMesh filename="scan1.ply" label="s"><MLMatrix44>'
            "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1</MLMatrix44></MLMesh></MeshGroup></MeshLabProject>")
    assert _only_gomvs_errors(parse_mlp, tmp_path / "a.mlp", [_mutate_text(good, rng) for _ in range(N)]) > N // 4
