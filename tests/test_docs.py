"""Every code block in README.md and docs/ that a reader is meant to run, run.

Which blocks run
----------------
Every ```` ```python ```` and ```` ```bash ```` block of README.md and of the Markdown files
under docs/ runs, in document order within its file, unless its fence's info string marks it
in pytest-examples' ``key="value"`` syntax. The markers (docs/README.md lists them too):

- ``test="setup"``: the README's set-up commands (``bash setup.sh``, the first build, the whole
  suite). They install packages or build what this test's layout stands in for.
- ``test="long"``: needs a paper-scale build, a training run or a benchmark of minutes, or runs
  until stopped (``curate logs serve``).
- ``test="illustration"``: a synopsis with placeholders (``M``, ``DIR``, ``[--flag]``), to read,
  not to paste.
- ``test="cluster"``: needs a Ray cluster and a shared file system (docs/cluster.md).

Any other value of ``test`` fails, so that a typo cannot skip a block unnoticed. A fence with
no language (the synopses in docs/episodes.md and docs/metrics.md) is text; a shell block must
say ``bash`` (not ``sh``, ``shell`` or ``console``), so that none escapes this test.

Where they run
--------------
The snippets are written for a fresh clone after the README's first command, that is with
``manifests/default.manifest.json`` built. CI runs on a clean clone without it, so this file
builds one in the test session: the default recipe's own sources (``manifests/default.toml``)
limited to the two objects the snippets need, ``pybullet/random_012`` in ``test``
(docs/observation.md resets on it) and ``pybullet/cone`` in Chal-T (the README evaluates
``tag:chal-t``), shared by the xdist workers like ``conftest.small_manifest``. A snippet over
``all`` or ``test`` so runs its episodes on one or two objects, two of the cheapest to build
and to simulate, which keeps this file to seconds. Each Markdown file
gets its own folder laid out like the repository: ``manifests/`` with that manifest and links
to the recipes, links to ``policies/``, ``bench/`` and ``docs/``, and an empty ``logs/``. It is
the snippets' working directory, and the only thing that adapts them: no snippet's text is
changed at run time. ``CURATE_CACHE_DIR`` points into the session's folder, so that nothing
is written into the user's cache. ``CURATE_DOCS_MANIFEST=manifests/default.manifest.json``
runs them on a real default build instead, as a reader would (minutes: the README's evals
then run all 48 objects).

How they run
------------
Python blocks run with pytest-examples (``EvalExample.run``). The blocks of one file share
their globals in document order, as pytest-examples' grouping does: a block may use a name an
earlier one defined.

pytest-examples finds only Python, so :func:`find_bash_examples` finds the ``bash`` blocks
(as the same ``CodeExample`` records) and :func:`run_bash` runs them, one command at a time:
backslash continuations are joined, ``#`` comments dropped, words split as the shell does
(``shlex``), ``~`` and globs expanded (sorted, as bash does; a glob that matches nothing stays
as written), ``&&`` chains its commands, and leading ``NAME=value`` words set the command's
environment. ``curate`` and ``.venv/bin/curate`` run ``curate.cli.main`` in this process (a
fresh interpreter would spend seconds importing torch per command); ``python`` and
``.venv/bin/python`` run this interpreter in a subprocess. Anything else (pipes, redirections,
``$VAR``, other programs) fails with a message that says to mark the block or write it
another way: the runner never guesses.

A block that needs an earlier block's output (a log, an exported file) just comes after it:
asking for one block runs the file's earlier unmarked blocks first if they have not run yet,
so ``pytest -k`` on one block works too.
"""

from __future__ import annotations

import contextlib
import glob
import io
import os
import re
import shlex
import subprocess
import sys
import textwrap
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from conftest import REPO, shared_once
from pytest_examples import CodeExample, EvalExample, find_examples

DOC_FILES = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]
"""The Markdown files whose blocks run: the README and everything under docs/."""

MARKERS = {
    "setup": "the README's set-up: installs packages or builds what this test's layout stands in for",
    "long": "needs a paper-scale build, a training run or a long benchmark, or runs until stopped",
    "illustration": "a synopsis with placeholders, to read, not to paste",
    "cluster": "needs a Ray cluster and a shared file system",
}
"""``test="..."`` values a fence may carry, with the reason the block does not run."""

OTHER_SHELLS = ("sh", "shell", "console", "zsh")
"""Shell spellings a fence may not use: this file runs ``bash`` blocks only."""

DOCS_OBJECTS = {"named": ["racecar/meshes/cone.obj"], "random_urdfs": ["random_urdfs/012/012.obj"]}
"""The default recipe's two sources, each limited to the object the snippets need. The default
build puts random_012 in ``test`` and the cone in Chal-T, and so does this small one (a test
below checks it): Chal-T is a rule on each object's shape, and a split orders objects by a hash
of (seed, id), so a pool of test objects alone all go to ``test``."""

FENCE = re.compile(r"(^ *```)( *)(.*?)\n(.+?)\1", flags=re.M | re.S)
"""A fenced block: pytest-examples' own pattern (its ``find_examples`` keeps only Python)."""


def find_bash_examples(path: Path) -> list[CodeExample]:
    """The ```` ```bash ```` blocks of ``path`` as ``CodeExample`` records (source dedented,
    1-based line of the fence, the info string as ``prefix``), like ``find_examples`` gives
    the Python ones, so both kinds read their markers with ``prefix_settings``."""
    text = path.read_text("utf-8")
    out = []
    for m in FENCE.finditer(text):
        fence, gap, prefix, source = m.groups()
        if not prefix.lower().startswith("bash"):
            continue
        start = m.start() + len(fence) + len(gap) + len(prefix) + 1
        out.append(CodeExample.create(
            textwrap.dedent(source), path=path, start_line=text[: m.start()].count("\n") + 1,
            start_index=start, end_index=start + len(source), prefix=prefix.lower(),
            indent=len(fence) - 3))
    return out


def fence_languages(path: Path) -> list[tuple[int, str]]:
    """(line, first word of the info string) of every fenced block of ``path``."""
    text = path.read_text("utf-8")
    return [(text[: m.start()].count("\n") + 1, (m.group(3).split() or [""])[0].lower())
            for m in FENCE.finditer(text)]


def language(example: CodeExample) -> str:
    return "bash" if example.prefix.startswith("bash") else "python"


def marker(example: CodeExample) -> str | None:
    """The block's ``test="..."`` value, or None when it runs."""
    return example.prefix_settings().get("test")


def doc_examples() -> list[CodeExample]:
    """Every Python and bash block of :data:`DOC_FILES`, file by file in document order."""
    out = []
    for path in DOC_FILES:
        blocks = [e for e in find_examples(path) if e.prefix.split()[0] in ("py", "python")]
        blocks += find_bash_examples(path)
        out += sorted(blocks, key=lambda e: e.start_line)
    return out


def example_id(example: CodeExample) -> str:
    return f"{example.path.relative_to(REPO)}:{example.start_line}"


EXAMPLES = doc_examples()


# --------------------------------------------------------------------------- the layout


@pytest.fixture(scope="session")
def docs_manifest(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``default.manifest.json`` from the default recipe, its sources limited to
    :data:`DOCS_OBJECTS`, built once per test run (shared by the xdist workers), its store
    beside it. Named ``default`` as the real one is, so log folders read ``logs/default-...``.
    ``CURATE_DOCS_MANIFEST=PATH`` runs the snippets on that manifest instead (a real default
    build: what a reader gets, in minutes rather than seconds)."""
    from curate.build.recipe import build
    from curate.config import recipe_from_dict

    if os.environ.get("CURATE_DOCS_MANIFEST"):
        return Path(os.environ["CURATE_DOCS_MANIFEST"]).resolve()
    with shared_once(tmp_path_factory, "docs_manifest") as (root, ready):
        out = root / "default.manifest.json"
        if ready:
            return out
        data = tomllib.loads((REPO / "manifests" / "default.toml").read_text())
        data.pop("limit", None)  # the default cut keeps 48; the includes below choose two
        named, random_urdfs = data["sources"]
        named["include"] = DOCS_OBJECTS["named"]
        random_urdfs["include"] = DOCS_OBJECTS["random_urdfs"]
        data["split"] = {"train": 0, "test": 1}
        res = build(recipe_from_dict(data), out=out, store=root / "store", workers=2)
        return res.manifest_path


@dataclass
class DocRun:
    """One Markdown file's run: its folder, its blocks, which have run, the Python globals
    its blocks share."""

    path: Path
    layout: Path
    blocks: list[CodeExample]
    ran: set[int] = field(default_factory=set)
    globals: dict[str, Any] = field(default_factory=dict)


def make_layout(folder: Path, manifest: Path) -> Path:
    """A folder laid out like the repository after the default build, for the snippets."""
    (folder / "manifests").mkdir(parents=True)
    (folder / "logs").mkdir()
    for recipe in sorted((REPO / "manifests").glob("*.toml")):
        (folder / "manifests" / recipe.name).symlink_to(recipe)
    (folder / "manifests" / "default.manifest.json").symlink_to(manifest)
    for name in ("policies", "bench", "docs"):
        (folder / name).symlink_to(REPO / name, target_is_directory=True)
    return folder


@pytest.fixture(scope="module")
def doc_runs(tmp_path_factory: pytest.TempPathFactory, docs_manifest: Path) -> Iterator[dict[Path, DocRun]]:
    """A :class:`DocRun` per Markdown file, its folder made on first use; the gripper and
    feature caches in a folder of this module's own."""
    runs: dict[Path, DocRun] = {}
    by_file: dict[Path, list[CodeExample]] = {}
    for e in EXAMPLES:
        by_file.setdefault(e.path, []).append(e)
    for path, blocks in by_file.items():
        name = re.sub(r"[^A-Za-z0-9]+", "-", str(path.relative_to(REPO)))
        runs[path] = DocRun(path, make_layout(tmp_path_factory.mktemp(f"docs-{name}"), docs_manifest), blocks)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CURATE_CACHE_DIR", str(tmp_path_factory.mktemp("docs-cache")))
        yield runs


# --------------------------------------------------------------------------- the bash runner


class NotRunnable(Exception):
    """A shell construct or program :func:`run_bash` does not run."""


CURATE = ("curate", ".venv/bin/curate")
PYTHON = ("python", "python3", ".venv/bin/python")
OPERATORS = {"|", "||", ";", "&", ">", ">>", "<", "2>", "2>&1", "&>"}
ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")


def bash_commands(source: str) -> list[list[str]]:
    """The commands of a bash block as argument lists, before expansion: continuations
    joined, comments dropped, ``&&`` splitting a line into its commands."""
    commands: list[list[str]] = []
    for line in source.replace("\\\n", " ").splitlines():
        words = shlex.split(line, comments=True)
        current: list[str] = []
        for w in words:
            if w == "&&":
                commands.append(current)
                current = []
            elif w in OPERATORS or "$" in w or "`" in w:
                raise NotRunnable(f"{line.strip()!r}: {w!r} needs a real shell")
            else:
                current.append(w)
        if current:
            commands.append(current)
    return commands


def expand(words: list[str], cwd: Path) -> list[str]:
    """``~`` and globs, as bash expands unquoted words (shlex has dropped the quotes, so a
    quoted ``*`` would be expanded too: no snippet quotes one)."""
    out = []
    for w in words:
        w = os.path.expanduser(w)
        if any(c in w for c in "*?["):
            hits = sorted(glob.glob(w, root_dir=cwd))
            out += hits or [w]
        else:
            out.append(w)
    return out


def run_command(words: list[str], cwd: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[int, str]:
    """Run one command in ``cwd``; (exit code, what it printed)."""
    env = {}
    while words and ASSIGNMENT.match(words[0]):
        name, _, value = words.pop(0).partition("=")
        env[name] = value
    if not words:
        raise NotRunnable("an assignment with no command")
    program, args = words[0], expand(words[1:], cwd)
    if program in CURATE:
        from curate.cli import main

        with monkeypatch.context() as mp:
            for k, v in env.items():
                mp.setenv(k, v)
            buf = io.StringIO()
            with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
                try:
                    rc = main(args)
                except SystemExit as e:  # argparse's errors and --help
                    rc = e.code if isinstance(e.code, int) else 1
            return rc, buf.getvalue()
    if program in PYTHON:
        res = subprocess.run([sys.executable, *args], cwd=cwd, env={**os.environ, **env},
                             capture_output=True, text=True, timeout=300)
        return res.returncode, res.stdout + res.stderr
    raise NotRunnable(f"{program!r} is not a program this runner starts (curate, python)")


def run_bash(example: CodeExample, cwd: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Run every command of a bash block in order; fail on the first non-zero exit."""
    try:
        commands = bash_commands(example.source)
    except NotRunnable as e:
        pytest.fail(f"{example_id(example)}: {e}; mark the block (tests/test_docs.py lists the markers)")
    for words in commands:
        try:
            rc, out = run_command(list(words), cwd, monkeypatch)
        except NotRunnable as e:
            pytest.fail(f"{example_id(example)}: {e}; mark the block (tests/test_docs.py lists the markers)")
        assert rc == 0, f"{example_id(example)}: `{shlex.join(words)}` exited {rc}:\n{out[-3000:]}"


# --------------------------------------------------------------------------- the tests


def run_block(example: CodeExample, run: DocRun, eval_example: EvalExample,
              monkeypatch: pytest.MonkeyPatch) -> None:
    """One block, in its file's folder; Python blocks see the names earlier ones defined."""
    run.ran.add(example.start_line)
    if language(example) == "bash":
        run_bash(example, run.layout, monkeypatch)
        return
    names = eval_example.run(example, module_globals=run.globals)
    run.globals.update({k: v for k, v in names.items() if not k.startswith("__")})


@pytest.mark.parametrize("example", EXAMPLES, ids=example_id)
def test_doc_block_runs(example: CodeExample, doc_runs: dict[Path, DocRun], eval_example: EvalExample,
                        monkeypatch: pytest.MonkeyPatch) -> None:
    """The block runs without an error (a shell command: exit 0) in a clone-like folder."""
    value = marker(example)
    if value is not None:
        assert value in MARKERS, f"{example_id(example)}: unknown marker test={value!r} (known: {sorted(MARKERS)})"
        pytest.skip(f'test="{value}": {MARKERS[value]}')
    run = doc_runs[example.path]
    monkeypatch.chdir(run.layout)
    for earlier in run.blocks:
        if earlier.start_line >= example.start_line:
            break
        if marker(earlier) is None and earlier.start_line not in run.ran:
            run_block(earlier, run, eval_example, monkeypatch)
    run_block(example, run, eval_example, monkeypatch)


def test_every_shell_block_says_bash_and_every_marker_is_documented() -> None:
    """No shell block hides from the runner under another name, and docs/README.md names
    every marker this file knows."""
    others = [f"{p.relative_to(REPO)}:{line} ({lang})" for p in DOC_FILES
              for line, lang in fence_languages(p) if lang in OTHER_SHELLS]
    assert not others, f"shell blocks that this test would not run; fence them as bash: {others}"
    # pytest-examples and find_bash_examples between them find every bash and Python fence.
    fences = [(p, line) for p in DOC_FILES for line, lang in fence_languages(p)
              if lang in ("bash", "python", "py")]
    assert [(e.path, e.start_line) for e in EXAMPLES] == fences
    guide = (REPO / "docs" / "README.md").read_text()
    assert all(f'test="{m}"' in guide for m in MARKERS), "docs/README.md must list every marker"


def test_docs_manifest_keeps_the_default_builds_splits(docs_manifest: Path) -> None:
    """The small manifest puts its objects where the default build puts them, so a snippet
    that works on one works on the other."""
    from curate.manifest import load_manifest

    if os.environ.get("CURATE_DOCS_MANIFEST"):
        pytest.skip("CURATE_DOCS_MANIFEST: the snippets run on that manifest, not the small one")

    objects = {o["id"]: (o["split"], o["tags"]) for o in load_manifest(docs_manifest)["objects"]}
    assert objects == {"pybullet/random_012": ("test", []), "pybullet/cone": ("challenge", ["chal-t"])}


def test_bash_runner_reads_a_block_as_the_shell_would(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Continuations, comments, ``&&``, globs and assignments; refusals for the rest."""
    (tmp_path / "logs").mkdir()
    for name in ("00001-b.mcap", "00000-a.mcap"):
        (tmp_path / "logs" / name).touch()
    block = ("A=1 curate eval --x 1 \\\n    --y 'two words'   # a comment\n"
             "curate logs metrics logs/*.mcap && curate logs info nothing/*.mcap\n")
    commands = bash_commands(block)
    assert commands == [["A=1", "curate", "eval", "--x", "1", "--y", "two words"],
                        ["curate", "logs", "metrics", "logs/*.mcap"],
                        ["curate", "logs", "info", "nothing/*.mcap"]]
    assert expand(commands[1], tmp_path)[3:] == ["logs/00000-a.mcap", "logs/00001-b.mcap"]
    assert expand(commands[2], tmp_path)[3:] == ["nothing/*.mcap"]
    for bad in ("curate info M | head", "ray start --num-cpus=$(nproc)", "curate info M > out.txt"):
        with pytest.raises(NotRunnable):
            bash_commands(bad)
    with pytest.raises(NotRunnable, match="not a program"):
        run_command(["pip", "install", "x"], tmp_path, monkeypatch)
