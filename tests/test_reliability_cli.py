"""Issue 16, finding 9 (command line): ``--out`` equal to an input is refused, ``--out -`` is
stdout, every verb answers a bad file or a bad option with one line on stderr and no traceback
(the traceback only behind ``--debug``), and every writer is atomic (a full disk leaves neither
a truncated file nor a temporary one).

Before: ``detect scan.ply --out scan.ply`` replaced the scan with the CSV (exit 0); ``--out -``
wrote a file named "-"; evaluate / report / scene / plot / convert printed 13-43-line tracebacks;
``scene`` wrote in place and left a truncated file on a full disk.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from reliability_tools import cli

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    from fruitcluster.scenes import default_scene, save_scene

    d = tmp_path_factory.mktemp("scan")
    path, _ = save_scene(default_scene(), d / "scene.ply")
    return path


def _one_line_error(r, *words: str) -> str:
    lines = [ln for ln in r.err.splitlines() if ln.strip()]
    print(f"\nexit {r.status}: {r.err.strip()[:300]!r}")
    assert not r.killed
    assert r.status not in (0, None), f"exit {r.status}"
    assert "Traceback" not in r.err, r.err[-3000:]
    assert len(lines) == 1, f"{len(lines)} lines on stderr:\n{r.err[-3000:]}"
    assert len(lines[0]) < 300, lines[0]
    for w in words:
        assert w in lines[0], f"{w!r} not in {lines[0]!r}"
    return lines[0]


def test_out_equal_to_the_input_is_refused(scan, tmp_path):
    before = scan.read_bytes()
    r = cli("detect", str(scan), "--out", str(scan), timeout=120)
    _one_line_error(r, "--out")
    assert scan.read_bytes() == before, "the scan was overwritten"
    # the same file under another spelling
    r = cli("detect", str(scan), "--out", str(scan.parent / "." / scan.name), timeout=120)
    _one_line_error(r)
    assert scan.read_bytes() == before
    r = cli("convert", str(scan), str(scan), timeout=120)
    _one_line_error(r)
    assert scan.read_bytes() == before


def test_out_dash_is_stdout(scan, tmp_path):
    r = cli("detect", str(scan), "--out", "-", timeout=120, cwd=str(tmp_path))
    assert r.status == 0, r.err[-2000:]
    assert r.out.startswith("x,y,z") and len(r.out.splitlines()) > 1
    assert not (tmp_path / "-").exists()


def _garbage(tmp_path, name: str) -> str:
    p = tmp_path / name
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 5\n"
                  b"property float x\nend_header\n\x00\x01")
    return str(p)


@pytest.mark.parametrize("argv", [
    ["evaluate", "{bad}"],
    ["report", "{bad}"],
    ["plot", "{bad}", "--out", "{tmp}/fig.png"],
    ["convert", "{bad}", "{tmp}/x.ply"],
    ["detect", "{bad}"],
    ["evaluate", "--seeds", "abc"],
    ["report", "--seeds", "1,x"],
    ["scene", "--resolution", "nan", "--out", "{tmp}/s.ply"],
    ["scene", "--resolution", "-1", "--out", "{tmp}/s.ply"],
    ["scene", "--out", "/nonexistent/dir/x.ply"],
    ["plot", "{scan}", "--out", "{tmp}/fig.png", "--dpi", "100000"],
    ["plot", "{scan}", "--out", "{tmp}/fig.png", "--dpi", "0"],
    ["convert", "{scan}", "{tmp}/x.unknown"],
    ["detect", "{scan}", "--k", "0"],
    ["detect", "{scan}", "--ra", "nan"],
    ["detect", "{scan}", "--jobs", "0"],
    ["detect", "{scan}", "--nonsense"],
    ["detect", "{tmp}/missing.ply"],
])
def test_every_verb_answers_bad_input_in_one_line(argv, scan, tmp_path):
    if argv[0] == "plot":
        pytest.importorskip("matplotlib")
    bad = _garbage(tmp_path, "bad.ply")
    args = [a.format(bad=bad, tmp=tmp_path, scan=scan) for a in argv]
    r = cli(*args, timeout=240)
    _one_line_error(r)
    left = [p.name for p in tmp_path.iterdir() if p.name != "bad.ply"]
    assert not left, f"output left behind: {left}"


def test_debug_shows_the_traceback(tmp_path):
    bad = _garbage(tmp_path, "bad.ply")
    r = cli("--debug", "convert", bad, str(tmp_path / "x.ply"), timeout=120)
    assert r.status not in (0, None)
    assert "Traceback" in r.err


@pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_FSIZE as a full disk")
@pytest.mark.parametrize("argv", [
    ["scene", "--out", "{tmp}/scene.ply", "--resolution", "0.5"],
    ["convert", "{scan}", "{tmp}/copy.ply", "--ascii"],
    ["detect", "{scan}", "--json", "--out", "{tmp}/d.json"],
])
def test_a_full_disk_leaves_no_partial_file(argv, scan, tmp_path):
    args = [a.format(tmp=tmp_path, scan=scan) for a in argv]
    # detect's JSON is small: give it less room than it needs
    room = 2_000 if argv[0] == "detect" else 100_000
    r = cli(*args, timeout=240, limit_fsize=room)
    _one_line_error(r)
    assert not list(tmp_path.iterdir()), f"left behind: {list(tmp_path.iterdir())}"


def test_scene_verb_still_writes_a_readable_scene(tmp_path):
    r = cli("scene", "--out", str(tmp_path / "s.ply"), "--resolution", "0.3", timeout=240)
    assert r.status == 0, r.err[-2000:]
    from fruitcluster.scenes import load_scene

    sc = load_scene(tmp_path / "s.ply")
    assert sc.xyz.shape[0] > 0 and np.isfinite(sc.xyz).all()


def test_a_work_guard_refusal_is_one_line_and_allow_large_reaches_detect(scan, tmp_path):
    """The work guards (issue 16, "Work guards") on the command line: the refusal is one line
    naming the parameter and the way out, ``--allow-large``, which reaches detect()."""
    r = cli("detect", str(scan), "--k", "1000000", "--voxel-size", "none",
            "--out", str(tmp_path / "x.csv"), timeout=120)
    line = _one_line_error(r, "k:", "--allow-large")
    assert "allow_large=True" not in line, line
    assert not (tmp_path / "x.csv").exists()
    out = tmp_path / "ok.json"
    r = cli("detect", str(scan), "--allow-large", "--json", "--out", str(out), timeout=120)
    assert r.status == 0, r.err[-2000:]
    import json

    assert json.loads(out.read_text())["params"]["allow_large"] is True
