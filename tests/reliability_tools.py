"""Helpers of the issue-16 reliability tests: a child process measured (wall time, peak RSS,
exit status) and killed at a bound, and generators of hostile files (made at test time)."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

HERE = Path(__file__).resolve().parent


@dataclass
class Run:
    """A finished (or killed) child process."""

    status: Optional[int]   # exit status; negative: killed by that signal; None: we killed it
    seconds: float          # wall time from start (or from the signal, see run())
    peak_mb: float          # peak resident memory of the child, MiB
    out: str
    err: str
    killed: bool            # True when it was still running at the bound and we killed it

    def line(self) -> str:
        state = "killed at the bound" if self.killed else f"exit {self.status}"
        return f"{state}, {self.seconds:.2f} s, peak RSS {self.peak_mb:.0f} MB"


#: A small launcher between this (test-runner) process and the measured child. A child's
#: ru_maxrss on Linux includes the resident size of the process it was forked from (the
#: forked copy's high-water mark survives exec), so a child forked straight from a pytest
#: process that has grown to 600 MB reports 600 MB whatever it uses. The launcher (python -S,
#: a few MB) forks the real child, forwards SIGINT / SIGTERM to it, writes the child's own
#: ru_maxrss (KiB) to the fd given as its first argument and exits as the child did.
_LAUNCHER = """
import os, signal, sys
fd, args = int(sys.argv[1]), sys.argv[2:]
pid = os.fork()
if pid == 0:
    os.close(fd)
    os.execvp(args[0], args)
def forward(sig, frame):
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass
signal.signal(signal.SIGINT, forward)
signal.signal(signal.SIGTERM, forward)
_, st, ru = os.wait4(pid, 0)
os.write(fd, str(ru.ru_maxrss).encode())
os.close(fd)
code = os.waitstatus_to_exitcode(st)
if code < 0:
    signal.signal(-code, signal.SIG_DFL)
    os.kill(os.getpid(), -code)
os._exit(code & 0xFF)
"""


def run(args: Sequence[str], *, timeout: float, signal_after: Optional[float] = None,
        wait_for: Optional[str] = None, group: bool = False, env: Optional[dict] = None,
        cwd: Optional[str] = None, limit_as: Optional[int] = None,
        limit_fsize: Optional[int] = None) -> Run:
    """Run ``args``; optionally send SIGINT ``signal_after`` seconds after the start (or after
    ``wait_for`` appears on stderr/stdout), then wait at most ``timeout`` seconds (counted from
    the signal when one is sent) and kill. ``seconds`` is measured from the signal when one is
    sent, else from the start. ``group=True`` sends SIGINT to the child's whole process group,
    as Ctrl-C in a terminal does (its worker processes get it too; the launcher forwards its
    own copy, so the child sees two)."""
    full_env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(HERE)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])))
    if env:
        full_env.update(env)

    def pre() -> None:
        # a test runner started in the background hands its children SIGINT ignored
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        if limit_as:
            import resource

            resource.setrlimit(resource.RLIMIT_AS, (limit_as, limit_as))
        if limit_fsize:
            import resource

            # a full disk: writes past the limit fail with EFBIG (Python ignores SIGXFSZ)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_fsize, limit_fsize))

    with tempfile.TemporaryFile("w+") as fo, tempfile.TemporaryFile("w+") as fe:
        t0 = time.perf_counter()
        rfd, wfd = os.pipe()
        try:
            proc = subprocess.Popen([sys.executable, "-S", "-c", _LAUNCHER, str(wfd), *args],
                                    stdout=fo, stderr=fe, env=full_env, cwd=cwd, preexec_fn=pre,
                                    pass_fds=(wfd,), start_new_session=True)
        finally:
            os.close(wfd)
        start = t0
        done = None  # (status word, rusage) once the launcher has been reaped

        def finished() -> bool:
            # (not proc.poll(): it would reap the launcher and lose its rusage)
            nonlocal done
            if done is None:
                pid, st, ru = os.wait4(proc.pid, os.WNOHANG)
                if pid:
                    done = (st, ru)
            return done is not None

        if signal_after is not None:
            deadline = time.perf_counter() + 120
            if wait_for is not None:
                while time.perf_counter() < deadline and not finished():
                    fe.seek(0)
                    fo.seek(0)
                    if wait_for in fe.read() or wait_for in fo.read():
                        break
                    time.sleep(0.05)
            time.sleep(signal_after)
            if not finished():
                if group:
                    os.killpg(proc.pid, signal.SIGINT)
                else:
                    proc.send_signal(signal.SIGINT)
            start = time.perf_counter()
        killed = False
        while not finished():
            if time.perf_counter() - start > timeout:
                os.killpg(proc.pid, signal.SIGKILL)  # the launcher and the measured child
                _, st, ru = os.wait4(proc.pid, 0)
                done = (st, ru)
                killed = True
                break
            time.sleep(0.01)
        assert done is not None
        st, rusage = done
        status: Optional[int] = None if killed else os.waitstatus_to_exitcode(st)
        seconds = time.perf_counter() - start
        proc.returncode = status if status is not None else -9
        fo.seek(0)
        fe.seek(0)
        out, err = fo.read(), fe.read()
    with os.fdopen(rfd, "rb") as report:
        child_kb = report.read().decode() or None
    if child_kb is not None:
        peak = int(child_kb) / 1024.0
    else:  # killed at the bound: the launcher's figure (an upper bound)
        peak = rusage.ru_maxrss / 1024.0 if rusage is not None else float("nan")
    return Run(status=status, seconds=seconds, peak_mb=peak, out=out, err=err, killed=killed)


def python(code: str, **kw) -> Run:
    """Run ``code`` in a fresh interpreter (see :func:`run`)."""
    return run([sys.executable, "-c", code], **kw)


def cli(*argv: str, **kw) -> Run:
    """Run the ``fruitcluster`` command (see :func:`run`)."""
    return run([sys.executable, "-m", "fruitcluster", *argv], **kw)


# ------------------------------------------------------------------------- hostile files


def las_with_vlr_count(path: Path, count: int = 2**32 - 1) -> Path:
    """A small valid LAS 1.2 whose header then claims ``count`` VLRs."""
    from fruitcluster.io import write_las

    xyz = np.random.default_rng(0).random((20, 3))
    write_las(path, xyz, np.full((20, 3), 200, np.uint8))
    raw = bytearray(path.read_bytes())
    raw[100:104] = struct.pack("<I", count)
    path.write_bytes(bytes(raw))
    return path


def las14_with_evlrs(path: Path, count: int = 2**32 - 1, start: Optional[int] = None) -> Path:
    """A LAS 1.4 file whose header claims ``count`` EVLRs at ``start`` (default: its end)."""
    import laspy

    header = laspy.LasHeader(point_format=6, version="1.4")
    las = laspy.LasData(header)
    xyz = np.random.default_rng(1).random((20, 3))
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.write(str(path))
    raw = bytearray(path.read_bytes())
    raw[235:243] = struct.pack("<Q", len(raw) if start is None else start)
    raw[243:247] = struct.pack("<I", count)
    path.write_bytes(bytes(raw))
    return path


def pcd_claiming(path: Path, usize: int = 4 * 2**30 - 4, csize: int = 10) -> Path:
    """A ~170-byte ``binary_compressed`` PCD whose sizes claim ``usize`` bytes uncompressed."""
    npoints = usize // 12
    header = ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
              f"WIDTH {npoints}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {npoints}\n"
              "DATA binary_compressed\n").encode()
    body = struct.pack("<II", csize, npoints * 12) + bytes([31]) + bytes(csize - 1)
    path.write_bytes(header + body)
    return path


def ply_with_empty_faces(path: Path, n_vertices: int = 1000, n_faces: int = 5_000_000,
                         faces_first: bool = False) -> Path:
    """A binary PLY with coloured vertices and ``n_faces`` empty face lists (1 byte each)."""
    rng = np.random.default_rng(2)
    vert = np.zeros(n_vertices, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                       ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vert["x"], vert["y"], vert["z"] = rng.random((3, n_vertices)).astype(np.float32)
    vert["red"] = 200
    velem = f"element vertex {n_vertices}\nproperty float x\nproperty float y\nproperty float z\n" \
            "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    felem = f"element face {n_faces}\nproperty list uchar int vertex_indices\n"
    header = "ply\nformat binary_little_endian 1.0\n" + \
        (felem + velem if faces_first else velem + felem) + "end_header\n"
    faces = bytes(n_faces)
    body = faces + vert.tobytes() if faces_first else vert.tobytes() + faces
    path.write_bytes(header.encode() + body)
    return path


def ascii_ply_claiming(path: Path, count: int = 10**12) -> Path:
    """An ASCII PLY header claiming ``count`` vertices with 3 lines of data."""
    path.write_text("ply\nformat ascii 1.0\n"
                    f"element vertex {count}\nproperty double x\nproperty double y\n"
                    "property double z\nproperty uchar red\nproperty uchar green\n"
                    "property uchar blue\nend_header\n" + "0 0 0 255 0 0\n" * 3)
    return path


def npz_bomb(path: Path, n: int = 175_000_000) -> Path:
    """A small NPZ whose 'xyz' member inflates to ``n`` x 3 float64 zeros (written in pieces,
    so making it costs little memory)."""
    import zipfile

    header = {"descr": "<f8", "fortran_order": False, "shape": (n, 3)}
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("xyz.npy", "w", force_zip64=True) as member:
            np.lib.format.write_array_header_1_0(member, header)
            block = bytes(1 << 24)
            left = n * 24
            while left > 0:
                take = min(left, len(block))
                member.write(block[:take])
                left -= take
    return path


class Poison:
    """An input that kills the process converting it to an array (a stand-in for a scan that
    crashes or exhausts its worker)."""

    shape = (1500, 3)

    def __array__(self, dtype=None, copy=None):
        os._exit(70)

    def __len__(self) -> int:
        return 1500
