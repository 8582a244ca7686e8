"""Every snippet of README.md and docs/USER_GUIDE.md runs as pasted.

The fenced blocks are extracted: ```python blocks run in one namespace per document, in order;
shell blocks (```sh, ```shell, ```bash, or a fence without a language) run with bash, line by
line in order, each line a command that must exit 0. They run in a scratch folder holding the
files the documents name (``plant.ply`` with its ground truth, ``scan.ply``, ``scans/``,
``my_scans/``, ``run.bag`` ...), with this interpreter's ``fruitcluster`` first on PATH.

A block preceded by the line ``<!-- docs-test: skip: REASON -->`` is not run; REASON must
say why (e.g. it installs the package). ```text / ```console / ```csv / ```json blocks are
output examples and are not run. The defaults the guide states are compared with
``detect()``'s signature.
"""

from __future__ import annotations

import inspect
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "docs" / "USER_GUIDE.md"]
SHELL = {"", "sh", "shell", "bash"}
OUTPUT = {"text", "console", "csv", "json", "yaml", "toml", "markdown", "md"}
SKIP = re.compile(r"^<!--\s*docs-test:\s*skip:\s*(?P<reason>.*?)\s*-->\s*$")
FENCE = re.compile(r"^(?P<indent>\s*)```(?P<lang>[\w+-]*)\s*$")


@dataclass(frozen=True)
class Block:
    doc: Path
    line: int          # 1-based line of the opening fence
    lang: str
    text: str
    skip: Optional[str]

    @property
    def where(self) -> str:
        return f"{self.doc.relative_to(ROOT)}:{self.line}"


def blocks(doc: Path) -> List[Block]:
    """The fenced blocks of a Markdown file, with the skip reason of each (or None)."""
    out: List[Block] = []
    lines = doc.read_text(encoding="utf-8").splitlines()
    i = 0
    previous = ""
    while i < len(lines):
        m = FENCE.match(lines[i])
        if m is None:
            if lines[i].strip():
                previous = lines[i].strip()
            i += 1
            continue
        start, lang, indent = i, m.group("lang").lower(), len(m.group("indent"))
        body: List[str] = []
        i += 1
        while i < len(lines) and lines[i].strip() != "```":
            body.append(lines[i][indent:] if lines[i][:indent].strip() == "" else lines[i])
            i += 1
        sm = SKIP.match(previous)
        out.append(Block(doc, start + 1, lang, "\n".join(body) + "\n",
                         sm.group("reason") if sm else None))
        previous = ""
        i += 1
    return out


def _all_blocks() -> List[Block]:
    return [b for d in DOCS for b in blocks(d)]


def test_every_skip_states_a_reason() -> None:
    for doc in DOCS:
        for n, line in enumerate(doc.read_text(encoding="utf-8").splitlines(), start=1):
            if "docs-test:" in line:
                m = SKIP.match(line.strip())
                assert m is not None and len(m.group("reason")) >= 10, \
                    f"{doc.name}:{n}: a docs-test marker needs 'skip: REASON' ({line.strip()!r})"
    runnable = [b for b in _all_blocks() if b.skip is None and b.lang not in OUTPUT]
    assert len(runnable) >= 8  # the documents do have snippets, and most of them run


# ------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with the files the documents use."""
    from fruitcluster.io import write_cloud
    from fruitcluster.scenes import default_scene, save_scene

    d = tmp_path_factory.mktemp("docs")
    scene = default_scene()
    save_scene(scene, d / "plant.ply")
    save_scene(scene, d / "scan.ply")
    save_scene(scene, d / "row.ply")
    (d / "scans").mkdir()
    save_scene(scene, d / "scans" / "p1.ply")
    write_cloud(d / "scans" / "p2.pcd", scene.xyz, scene.rgb)
    write_cloud(d / "a.ply", scene.xyz, scene.rgb)
    write_cloud(d / "b.pcd", scene.xyz, scene.rgb)
    write_cloud(d / "scan.pcd", scene.xyz, scene.rgb)
    try:
        write_cloud(d / "c.laz", scene.xyz, scene.rgb)
    except ImportError:
        pass
    (d / "my_scans").mkdir()
    for name in ("p1", "p2"):
        save_scene(scene, d / "my_scans" / f"{name}.ply")
    try:
        _write_bag(d / "run", scene)
    except ImportError:
        pass
    return d


def _write_bag(path: Path, scene: object) -> None:
    """A ROS 2 bag (sqlite3) with two PointCloud2 messages of the scene on /camera/points."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    from fruitcluster import ros

    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Writer(path, version=9) as w:
        con = w.add_connection("/camera/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        for i in range(2):
            stamp = 1_700_000_000_000_000_000 + i * 100_000_000
            msg = ros.to_pointcloud2(scene.xyz, scene.rgb, frame_id="camera_color_optical_frame",  # type: ignore[attr-defined]
                                     stamp=stamp, typestore=ts)
            w.write(con, stamp, ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))


def _env() -> dict:
    env = dict(os.environ)
    env["PATH"] = os.path.dirname(sys.executable) + os.pathsep + env.get("PATH", "")
    if shutil.which("fruitcluster", path=os.path.dirname(sys.executable)) is None:
        # no console script next to this interpreter (e.g. the package run from a source tree):
        # the same command through python -m
        shim = Path(os.environ.get("TMPDIR", "/tmp")) / f"fruitcluster-docs-bin-{os.getpid()}"
        shim.mkdir(exist_ok=True)
        exe = shim / "fruitcluster"
        exe.write_text(f'#!/bin/sh\nexec "{sys.executable}" -m fruitcluster "$@"\n')
        exe.chmod(0o755)
        env["PATH"] = str(shim) + os.pathsep + env["PATH"]
    env["MPLBACKEND"] = "Agg"
    env.setdefault("PYTHONHASHSEED", "0")
    return env


# ------------------------------------------------------------------------------ running


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def _needs_the_test_extras() -> None:
    """The snippets use the extras the test extra installs (ROS bags, LAS, Dask, plots)."""
    for module in ("matplotlib", "rosbags", "laspy", "distributed", "sklearn"):
        pytest.importorskip(module)


def test_python_snippets_run(doc: Path, workdir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _needs_the_test_extras()
    monkeypatch.chdir(workdir)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace: dict = {"__name__": "docs"}
    ran = 0
    for b in blocks(doc):
        if b.lang != "python" or b.skip is not None:
            continue
        if 'if __name__ == "__main__":' in b.text:
            # a script (it starts worker processes): run as the guide says, as a file
            script = workdir / f"snippet_{b.line}.py"
            script.write_text(b.text, encoding="utf-8")
            proc = subprocess.run([sys.executable, str(script)], cwd=workdir, env=_env(),
                                  capture_output=True, text=True, timeout=600)
            assert proc.returncode == 0, f"{b.where}: the script fails:\n{proc.stderr[-2000:]}"
        else:
            try:
                exec(compile(b.text, b.where, "exec"), namespace)  # noqa: S102 - our own docs
            except Exception as exc:  # pragma: no cover - the failure message is the point
                pytest.fail(f"{b.where}: the python block fails: {type(exc).__name__}: {exc}")
        ran += 1
    assert ran >= 1


@pytest.mark.timeout(900)
@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_shell_snippets_run(doc: Path, workdir: Path) -> None:
    _needs_the_test_extras()
    ran = 0
    for b in blocks(doc):
        if b.lang not in SHELL or b.skip is not None:
            continue
        for n, line in enumerate(b.text.splitlines()):
            cmd = line.strip()
            if not cmd or cmd.startswith("#"):
                continue
            proc = subprocess.run(["bash", "-c", f"set -o pipefail; {cmd}"], cwd=workdir,
                                  env=_env(), capture_output=True, text=True, timeout=600)
            assert proc.returncode == 0, (
                f"{b.where}+{n + 1}: `{cmd}` exited {proc.returncode}:\n"
                f"{proc.stderr[-2000:]}")
            ran += 1
    assert ran >= 1


def test_defaults_table_is_generated_from_the_signature() -> None:
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import gen_docs
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    text = (ROOT / "docs" / "USER_GUIDE.md").read_text(encoding="utf-8")
    assert gen_docs.render(text) == text, "run python scripts/gen_docs.py"


def test_stated_defaults_match_the_signature() -> None:
    """The guide's "(default X)" for a detect() parameter is detect()'s default."""
    from fruitcluster import detect

    defaults = {n: p.default for n, p in inspect.signature(detect).parameters.items()
                if p.kind is inspect.Parameter.KEYWORD_ONLY}
    text = (ROOT / "docs" / "USER_GUIDE.md").read_text(encoding="utf-8")
    checked = 0
    for m in re.finditer(r"\*\*`(?P<name>\w+)`\*\* \(default (?P<value>[^,)]+)", text):
        name, value = m.group("name"), m.group("value").strip()
        if name not in defaults:
            continue
        want = defaults[name]
        number = re.match(r"[-+0-9.e]+", value)
        if isinstance(want, float) and number:
            assert float(number.group(0)) == pytest.approx(want), f"{name}: guide says {value}"
        else:
            assert value.strip("`\"'") in (str(want), repr(want)), f"{name}: guide says {value}"
        checked += 1
    assert checked >= 4
