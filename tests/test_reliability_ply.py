"""Issue 6, untrusted files: a corpus of malformed PLY files, generated at test time into
tmp_path (nothing binary is committed), for `fruitcluster.io.read_ply` and for
`fruitcluster detect FILE.ply`.

read_ply must raise a clear ValueError (one line, not a MemoryError, not a crash); a
header claiming 1e12 vertices must fail at once without a big allocation; the CLI exits
non-zero with exactly one line on stderr and writes no partial output file.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import cli_cmd, run_python

PROPS = [("x", "float"), ("y", "float"), ("z", "float"),
         ("red", "uchar"), ("green", "uchar"), ("blue", "uchar")]
NP_TYPES = {"float": "f4", "double": "f8", "uchar": "u1", "int": "i4", "ushort": "u2"}


def header(fmt: str, count, props=PROPS, extra: str = "", end: bool = True) -> bytes:
    lines = ["ply", f"format {fmt} 1.0", "comment made by tests/test_reliability_ply.py",
             f"element vertex {count}"]
    lines += [f"property {t} {n}" for n, t in props]
    if extra:
        lines.append(extra)
    if end:
        lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def rows(n: int = 20, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rec = np.empty(n, dtype=[(nm, NP_TYPES[t]) for nm, t in PROPS])
    for c in "xyz":
        rec[c] = rng.random(n).astype(np.float32) * 0.3
    rec["red"] = rng.integers(150, 256, n)
    rec["green"] = rng.integers(0, 60, n)
    rec["blue"] = rng.integers(0, 60, n)
    return rec


def ascii_body(rec: np.ndarray) -> bytes:
    return "".join(" ".join(repr(v.item()) if isinstance(v, np.floating) else str(v)
                            for v in r) + "\n" for r in rec).encode("ascii")


def binary_body(rec: np.ndarray, order: str, props=PROPS) -> bytes:
    dt = np.dtype([(nm, order + NP_TYPES[t]) for nm, t in props])
    return rec.astype(dt).tobytes()


def good_files() -> dict[str, tuple[bytes, np.ndarray]]:
    rec = rows()
    return {
        "ascii": (header("ascii", len(rec)) + ascii_body(rec), rec),
        "binary_le": (header("binary_little_endian", len(rec)) + binary_body(rec, "<"), rec),
        "binary_be": (header("binary_big_endian", len(rec)) + binary_body(rec, ">"), rec),
        "binary_le_double": (header("binary_little_endian", len(rec),
                                    [(n, "double" if n in "xyz" else t) for n, t in PROPS])
                             + binary_body(rec, "<", [(n, "double" if n in "xyz" else t)
                                                      for n, t in PROPS]), rec),
    }


def bad_files() -> dict[str, bytes]:
    rec = rows()
    n = len(rec)
    le = binary_body(rec, "<")
    be = binary_body(rec, ">")
    asc = ascii_body(rec)
    asc_lines = asc.splitlines(keepends=True)
    return {
        "empty": b"",
        "not_ply": b"hello, I am not a point cloud\n",
        "magic_only": b"ply\n",
        "no_end_header": header("ascii", n, end=False) + asc,
        "no_format": header("ascii", n).replace(b"format ascii 1.0\n", b""),
        "unknown_format": header("binary_middle_endian", n) + le,
        "bad_version": header("ascii", n).replace(b"ascii 1.0", b"ascii 2.0") + asc,
        "count_not_integer": header("ascii", "twenty") + asc,
        "count_negative": header("ascii", -5) + asc,
        "unknown_keyword": header("ascii", n, extra="colour_space sRGB") + asc,
        "unknown_property_type": header("ascii", n).replace(b"property float x", b"property float128 x") + asc,
        "property_before_element": b"ply\nformat ascii 1.0\nproperty float x\nelement vertex 1\nend_header\n1\n",
        "non_ascii_header": header("ascii", n).replace(b"made by", b"made \xff\xfe by") + asc,
        "no_vertex_element": header("ascii", n).replace(b"element vertex", b"element face") + asc,
        "missing_x": header("ascii", n, [p for p in PROPS if p[0] != "x"])
                     + b"".join(b" ".join(ln.split()[1:]) + b"\n" for ln in asc_lines),
        "ascii_too_few_rows": header("ascii", n) + b"".join(asc_lines[: n // 2]),
        "ascii_short_row": header("ascii", n) + b"".join(asc_lines[:5]) + b"0.1 0.2 0.3 255\n"
                           + b"".join(asc_lines[6:]),
        "ascii_non_numeric": header("ascii", n) + b"".join(asc_lines[:3]) + b"0.1 abc 0.3 1 2 3\n"
                             + b"".join(asc_lines[4:]),
        "ascii_empty_body": header("ascii", n),
        "binary_le_truncated": header("binary_little_endian", n) + le[: len(le) // 2],
        "binary_be_truncated": header("binary_big_endian", n) + be[: len(be) // 2],
        "binary_le_cut_mid_record": header("binary_little_endian", n) + le[:-7],
        "binary_be_cut_mid_record": header("binary_big_endian", n) + be[:-7],
        "binary_count_too_large": header("binary_little_endian", n * 3) + le,
        "claims_1e12_binary": header("binary_little_endian", 10**12) + le,
        "claims_1e12_ascii": header("ascii", 10**12) + asc,
        "claims_1e12_binary_be": header("binary_big_endian", 10**12) + be,
    }


BAD = bad_files()


def write(tmp_path: Path, name: str, data: bytes) -> Path:
    p = tmp_path / f"{name}.ply"
    p.write_bytes(data)
    return p


# ------------------------------------------------------------------ the corpus is sound
@pytest.mark.parametrize("name", list(good_files()))
def test_good_files_read(tmp_path, name):
    from fruitcluster.io import read_ply

    data, rec = good_files()[name]
    cloud = read_ply(write(tmp_path, name, data))
    xyz = np.stack([rec[c].astype(np.float64) for c in "xyz"], axis=1)
    np.testing.assert_array_equal(cloud.xyz, xyz)
    np.testing.assert_array_equal(cloud.rgb, np.stack([rec[c] for c in ("red", "green", "blue")], 1))


def test_corpus_size():
    print(f"\n{len(BAD)} malformed PLY files in the corpus")
    assert len(BAD) >= 25


# ------------------------------------------------------------------ read_ply
@pytest.mark.timeout(20)
@pytest.mark.parametrize("name", list(BAD))
def test_read_ply_rejects_malformed_file(tmp_path, name):
    from fruitcluster.io import read_ply

    path = write(tmp_path, name, BAD[name])
    t = time.perf_counter()
    with pytest.raises(ValueError) as info:
        read_ply(path)
    assert time.perf_counter() - t < 5.0
    assert not isinstance(info.value, MemoryError)
    msg = str(info.value)
    assert msg and "\n" not in msg, f"want one line, got {msg!r}"
    assert path.name in msg, f"message should name the file: {msg!r}"


def test_read_ply_missing_colour(tmp_path):
    """A PLY without red/green/blue is readable as geometry, but asking for colour (as
    detect does) is a clear ValueError; raising at read time is acceptable too."""
    from fruitcluster.io import read_ply

    rec = rows()
    props = PROPS[:3]
    path = write(tmp_path, "no_colour", header("binary_little_endian", len(rec), props)
                 + binary_body(rec[["x", "y", "z"]], "<", props))
    try:
        cloud = read_ply(path)
    except ValueError as e:
        assert "\n" not in str(e)
        return
    assert cloud.rgb is None
    with pytest.raises(ValueError, match="colou?r"):
        cloud.require_rgb()


LIMITED = r"""
import resource, sys, time
from fruitcluster.io import read_ply
resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))   # 3 GiB address space
t = time.perf_counter()
try:
    read_ply(sys.argv[1])
except MemoryError:
    print("MemoryError"); sys.exit(3)
except ValueError as e:
    print("ValueError", time.perf_counter() - t); sys.exit(0)
print("NO ERROR"); sys.exit(4)
"""


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", ["claims_1e12_binary", "claims_1e12_ascii", "claims_1e12_binary_be"])
def test_lying_header_fails_fast_without_allocating(tmp_path, name):
    path = write(tmp_path, name, BAD[name])
    proc = run_python(LIMITED.replace("sys.argv[1]", repr(str(path))), timeout=50)
    assert proc.returncode == 0, f"{proc.stdout} {proc.stderr[-2000:]}"
    assert float(proc.stdout.split()[1]) < 2.0


# ------------------------------------------------------------------ the command line
def run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(cli_cmd() + list(args), cwd=cwd, capture_output=True, text=True, timeout=60)


@pytest.mark.timeout(90)
@pytest.mark.parametrize("name", list(BAD) + ["missing_colour", "does_not_exist"])
def test_cli_detect_bad_file(tmp_path, name):
    if name == "missing_colour":
        rec = rows()
        path = write(tmp_path, name, header("ascii", len(rec), PROPS[:3])
                     + ascii_body(rec[["x", "y", "z"]]))
    elif name == "does_not_exist":
        path = tmp_path / "nope.ply"
    else:
        path = write(tmp_path, name, BAD[name])
    out = tmp_path / "centers.csv"
    proc = run_cli("detect", str(path), "--out", str(out), cwd=tmp_path)
    assert proc.returncode != 0, f"exit 0 on a bad file; stdout={proc.stdout!r}"
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, f"want one line on stderr, got {len(lines)}:\n{proc.stderr[-2000:]}"
    assert "Traceback" not in proc.stderr
    assert not out.exists(), "a partial output file was left behind"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [path.name] if path.exists() else []), "stray files left in the working directory"


@pytest.mark.timeout(90)
def test_cli_detect_good_file(tmp_path):
    data, rec = good_files()["binary_le"]
    path = write(tmp_path, "good", data)
    out = tmp_path / "centers.csv"
    proc = run_cli("detect", str(path), "--out", str(out), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert out.read_text().splitlines()[0].strip().split(",")[:3] == ["x", "y", "z"]
    proc = run_cli("detect", str(path), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[0].strip().split(",")[:3] == ["x", "y", "z"]
