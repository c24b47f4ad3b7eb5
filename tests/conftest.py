"""Shared fixtures: where the real data lives, and small manifests built once per session."""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import os
import statistics
import subprocess
import sys
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")
# Bytecode is written during the test session even where the machine sets
# PYTHONDONTWRITEBYTECODE: the suite starts some 80 interpreters (xdist workers, pool workers,
# the CLI in subprocesses), and without cached bytecode each would compile every module it
# imports. setup.sh --dev compiles only what its import of the heavy libraries loads; the
# rest is compiled once, here, by the first process that imports it (into the venv and the
# git-ignored __pycache__ folders; .pyc writes are atomic, so parallel workers can share).
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
sys.dont_write_bytecode = False

REPO = Path(__file__).resolve().parent.parent
SHARED = Path(os.environ.get("CURATE_SHARED", REPO.parent / "shared")).resolve()
DATASETS = SHARED / "datasets"


DURATIONS = Path(__file__).with_name("durations.json")
"""Seconds per test file (setup, call and teardown of its tests), from ``pytest --store-durations``."""


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--store-durations", action="store_true",
                     help=f"write {DURATIONS.name}: the seconds each test file took in this run")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Heaviest files first, in collection order. Under ``--dist loadfile`` xdist then hands
    the files out by their number of tests (its default loadscope reorder), so this order
    decides only among files with as many tests, unless ``--no-loadscope-reorder`` is given.
    That forced order measured slower here (pyproject.toml says why). Within a file the order
    is unchanged."""
    try:
        weights = json.loads(DURATIONS.read_text())
    except (OSError, ValueError):
        return
    if not weights:
        return
    unknown = statistics.median(weights.values())  # a new file: assume a typical one
    items.sort(key=lambda it: -weights.get(it.nodeid.split("::")[0], unknown))


_file_seconds: defaultdict[str, float] = defaultdict(float)


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    _file_seconds[report.nodeid.split("::")[0]] += report.duration


def pytest_sessionfinish(session: pytest.Session) -> None:
    # Under xdist the controller receives every worker's reports; only it writes.
    # The files this run did not touch keep their old figures.
    if session.config.getoption("store_durations") and not hasattr(session.config, "workerinput"):
        try:
            old = json.loads(DURATIONS.read_text())
        except (OSError, ValueError):
            old = {}
        old.update({k: round(v, 2) for k, v in _file_seconds.items()})
        DURATIONS.write_text(json.dumps(dict(sorted(old.items())), indent=1) + "\n")


def run_cli(args: list[str]) -> subprocess.CompletedProcess:
    """``curate ARGS`` in this process, its stdout and stderr captured: the same CLI as in a
    subprocess, without an interpreter start-up (and a fork server's) per call. For the
    runs a test does not kill."""
    from curate.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(args)
    return subprocess.CompletedProcess(["curate", *args], rc, out.getvalue(), err.getvalue())


def start_cli(args: list[str], stderr: Path) -> Any:
    """``curate ARGS`` in a child process that a test may kill: a ``multiprocessing.Process``,
    already started, whose exit code is the CLI's; its stderr goes to the file ``stderr``.

    The child is forked from this test process, so it starts with everything this process
    has imported (torch, ``torch._dynamo``, pybullet, the env, the trainer): a fresh
    interpreter spends some 10 s of CPU on those imports before the CLI does anything. It
    inherits no OpenMP pool (this session runs with one OpenMP thread, set above before
    torch loads) and dies with this process. ``subprocess`` stays the way to test the
    ``curate`` entry point itself, a process group, or a fresh interpreter's start.
    """
    import multiprocessing as mp

    proc = mp.get_context("fork").Process(target=_cli_child, args=(list(args), str(stderr)), daemon=True)
    proc.start()
    return proc


def _cli_child(args: list[str], stderr: str) -> None:
    """The body of :func:`start_cli`'s child."""
    from curate.build.tasks import die_with_parent

    die_with_parent()
    fd = os.open(stderr, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 2)
    os.close(fd)
    sys.stderr = open(2, "w", closefd=False)  # noqa: SIM115 - fd 2 lives as long as the process
    from curate.cli import main

    sys.exit(main(args))


KILL_STARTS = ["fork", pytest.param("subprocess", marks=pytest.mark.slow)]
"""How a killed run starts: forked from the test process by default; as a fresh interpreter
(the same checks, some 10 s of imports dearer per start) with ``-m slow``."""


class Killable:
    """A ``curate`` run a test kills: a subprocess (a fresh interpreter), or a child forked
    from this process (``conftest.start_cli``: the same CLI without the start-up's imports)."""

    def __init__(self, start: str, args: list[str], tmp_path: Path):
        self.start, self.args, self.err = start, args, tmp_path / f"stderr-{start}.txt"
        if start == "subprocess":
            with self.err.open("w") as err:
                self.proc = subprocess.Popen(self._command(args), cwd=REPO, env=self._env(),
                                             stdout=subprocess.DEVNULL, stderr=err)
        else:
            self.proc = start_cli(args, self.err)

    @staticmethod
    def _command(args: list[str]) -> list[str]:
        return [sys.executable, "-m", "curate.cli", *args]

    @staticmethod
    def _env() -> dict[str, str]:
        return {**os.environ, "OMP_NUM_THREADS": "1"}

    def alive(self) -> bool:
        return (self.proc.poll() if self.start == "subprocess" else self.proc.exitcode) is None

    def kill(self) -> None:
        self.proc.kill()
        if self.start == "subprocess":
            self.proc.wait()
        else:
            self.proc.join()

    def failure(self, what: str) -> str:
        return f"{what}: {self.err.read_text()[-2000:]}"

    def resume(self) -> subprocess.CompletedProcess:
        """The same command with ``--resume``, run to its end: in a subprocess again, or in
        this process (``conftest.run_cli``)."""
        args = [*self.args, "--resume"]
        if self.start == "subprocess":
            return subprocess.run(self._command(args), cwd=REPO, env=self._env(), capture_output=True, text=True,
                                  timeout=600)
        return run_cli(args)


@pytest.fixture(scope="session")
def datasets_root() -> Path:
    """``../shared/datasets`` (real YCB, Thingi10K, ABC and KIT samples), or skip."""
    if not DATASETS.is_dir():
        pytest.skip(f"shared datasets not found at {DATASETS} (set CURATE_SHARED)")
    return DATASETS


@pytest.fixture(scope="session")
def pybullet_data_root() -> Path:
    """The installed pybullet_data folder (random_urdfs and named meshes), or skip."""
    try:
        import pybullet_data
    except ImportError:
        pytest.skip("pybullet_data not installed")
    p = Path(pybullet_data.getDataPath())
    if not (p / "random_urdfs").is_dir():
        pytest.skip(f"{p} has no random_urdfs")
    return p


def write_primitives(folder: Path) -> Path:
    """A folder of small synthetic solids made here: a box, a cylinder, a coin, a wedge (m)."""
    import numpy as np
    import trimesh

    folder.mkdir(parents=True, exist_ok=True)
    trimesh.creation.box(extents=(0.04, 0.03, 0.05)).export(folder / "box.stl")
    trimesh.creation.cylinder(radius=0.02, height=0.05, sections=48).export(folder / "cylinder.stl")
    trimesh.creation.cylinder(radius=0.025, height=0.004, sections=48).export(folder / "coin.stl")
    wedge = trimesh.Trimesh(
        vertices=np.array([[0, 0, 0], [0.05, 0, 0], [0, 0, 0.04], [0, 0.03, 0], [0.05, 0.03, 0], [0, 0.03, 0.04]], float),
        faces=np.array([[0, 2, 1], [3, 4, 5], [0, 1, 4], [0, 4, 3], [0, 3, 5], [0, 5, 2], [1, 2, 5], [1, 5, 4]]),
    )
    wedge.fix_normals()
    wedge.export(folder / "wedge.stl")
    return folder


@pytest.fixture(scope="session")
def primitives_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_primitives(tmp_path_factory.mktemp("primitives"))


@contextlib.contextmanager
def shared_once(tmp_path_factory: pytest.TempPathFactory, name: str) -> Iterator[tuple[Path, bool]]:
    """A folder all test workers share, held under a lock: yields (folder, ready).

    Under pytest-xdist every worker has its own base temp folder inside one common parent;
    the first worker to get here builds into ``<parent>/<name>`` and the others wait for the
    lock and reuse it (``ready`` is True once a ``.done`` marker says it was finished).
    """
    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    folder = root / name
    with open(root / f"{name}.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        marker = folder / ".done"
        yield folder, marker.is_file()
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.touch()


@pytest.fixture(scope="session")
def small_manifest(tmp_path_factory: pytest.TempPathFactory, pybullet_data_root: Path) -> Path:
    """A manifest built once per test run (shared by the xdist workers): 4 synthetic
    primitives and 3 pybullet objects (cube, the convex random_485, the non-convex
    random_000), store inside its folder. Tests must not modify it."""
    from curate.build.recipe import build
    from curate.config import recipe_from_dict

    with shared_once(tmp_path_factory, "small_manifest") as (root, ready):
        out = root / "small.manifest.json"
        if ready:
            return out
        primitives = write_primitives(root / "primitives")
        recipe = recipe_from_dict({
            "name": "small",
            "seed": 0,
            "sources": [
                {"kind": "folder", "path": str(primitives), "units": "m", "dataset": "primitives"},
                {"kind": "pybullet", "random": False, "include": ["cube.obj"]},
                {"kind": "pybullet", "named": False, "include": ["random_urdfs/000/*", "random_urdfs/485/*"]},
            ],
            "split": {"train": 4, "test": 3},
        })
        res = build(recipe, out=out, store=root / "store", workers=2)
        return res.manifest_path
