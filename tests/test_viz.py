"""Pictures: colour map, the PNG writer (decoded back here), and the top beam drawn at the top for either row order."""
import struct
import zlib

import numpy as np

from flashsr.cli import main
from flashsr.viz import colorize, encode_png, save_range_png


def decode_png(data: bytes) -> np.ndarray:
    """The (H, W, 3) pixels of an unfiltered 8-bit RGB PNG as written by ``encode_png``."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, {}
    while pos < len(data):
        n = struct.unpack(">I", data[pos:pos + 4])[0]
        chunks[data[pos + 4:pos + 8]] = data[pos + 8:pos + 8 + n]
        pos += 12 + n
    w, h = struct.unpack(">II", chunks[b"IHDR"][:8])
    raw = np.frombuffer(zlib.decompress(chunks[b"IDAT"]), np.uint8).reshape(h, 1 + 3 * w)
    assert (raw[:, 0] == 0).all()  # filter type 0 on every line
    return raw[:, 1:].reshape(h, w, 3)


def test_colorize_and_png_round_trip(tmp_path):
    r = np.linspace(0, 80, 4 * 6, dtype=np.float32).reshape(4, 6)
    rgb = colorize(r, row0_bottom=False)
    assert (rgb[0, 0] == 0).all() and rgb.dtype == np.uint8  # empty pixel black
    assert np.array_equal(colorize(r, row0_bottom=True), rgb[::-1])
    assert np.array_equal(decode_png(encode_png(rgb)), rgb)
    path = save_range_png(tmp_path / "r.png", r, row_scale=3, row0_bottom=False)
    assert np.array_equal(decode_png(path.read_bytes()), np.repeat(rgb, 3, axis=0))


def test_project_draws_the_top_beam_at_the_top(tmp_path):
    """kitti-tulip stores the lowest beam in row 0, the Ouster sensors the highest: both pictures put the top
    beam on the first picture row."""
    for sensor, row0 in (("kitti-tulip", "bottom"), ("os1-64", "top")):
        image = np.full((64, 1024), 40.0, np.float32)
        top_beam = 0 if row0 == "top" else 63
        image[top_beam] = 5.0  # the top beam sees something close
        scan = tmp_path / f"{sensor}.npy"
        np.save(scan, image)
        out = tmp_path / f"{sensor}.png"
        assert main(["project", str(scan), "--sensor", sensor, "--out", str(out)]) == 0
        pixels = decode_png(out.read_bytes())
        assert np.array_equal(pixels[0, 0], colorize(np.array([[5.0]]))[0, 0])
        assert np.array_equal(pixels[-1, 0], colorize(np.array([[40.0]]))[0, 0])
