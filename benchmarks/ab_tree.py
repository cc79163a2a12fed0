"""Make another commit importable beside this checkout, for side-by-side benchmarks (issue 19).

With the editable install (``pip install -e``, the tests' command) ``evade.formats``,
``evade.reports``, ``evade.cli`` and ``evade.samples`` are found through the install's package
mapping, which points at this checkout whatever ``PYTHONPATH`` says: a worktree of another commit
put first on ``PYTHONPATH`` swaps only the ``evade`` core. This script exports REV into
``DIR/src`` (``git archive``), lays out ``DIR/tree/evade`` as the installed package is laid out
(the core, with ``formats``, ``reports``, ``cli`` and ``sample_logs`` linked in as its
subpackages), checks that every part imports from the tree, and prints the environment to run a
benchmark against it, with a kernel cache of its own:

    python benchmarks/ab_tree.py 7dd5a6f /tmp/ab_base
    cd /tmp && env PYTHONPATH=/tmp/ab_base/tree EVADE_CACHE_DIR=/tmp/ab_base/cache \\
        python /path/to/benchmarks/bench_replay.py --minutes 60 --repeat 1

Run benchmarks from outside the repository: a child started with ``python -c`` has its working
directory first on ``sys.path`` and would import this checkout's ``evade`` from its root.
Alternate the two versions, several times: the machine's speed swings by 10-30 % within minutes.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
import tomllib
from pathlib import Path

PROBE = ("import evade, evade.formats.drive, evade.reports.report, evade.cli.main, json; "
         "print(json.dumps([m.__file__ for m in (evade, evade.formats.drive, evade.reports.report, evade.cli.main)]))")


def export(repo: Path, rev: str, dest: Path) -> None:
    """git archive of ``rev`` unpacked into ``dest``."""
    data = subprocess.run(["git", "-C", str(repo), "archive", "--format=tar", rev], check=True,
                          capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        if hasattr(tarfile, "data_filter"):      # Python >= 3.11.4 / 3.12: no links out of dest
            tar.extractall(dest, filter="data")
        else:
            tar.extractall(dest)


def subpackages(src: Path) -> dict[str, str]:
    """The installed package's layout as the commit's own pyproject.toml maps it ([tool.setuptools]
    package-dir): subpackage of evade -> its folder in the repository."""
    mapping = tomllib.loads((src / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    return {name.removeprefix("evade."): folder for name, folder in mapping.items() if name.startswith("evade.")}


def lay_out(src: Path, tree: Path) -> None:
    """``tree/evade``: the core's files, the other top-level folders linked in as subpackages."""
    pkg = tree / "evade"
    shutil.copytree(src / "evade", pkg, symlinks=True)
    for name, folder in subpackages(src).items():
        if (src / folder).is_dir():
            os.symlink(src / folder, pkg / name)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rev", help="the commit to lay out (anything git accepts)")
    ap.add_argument("dir", type=Path, help="an empty or absent folder for it")
    args = ap.parse_args(argv)
    repo = Path(__file__).resolve().parents[1]
    out = args.dir.resolve()
    if out.exists() and any(out.iterdir()):
        ap.error(f"{out} is not empty: give a new folder")
    src, tree = out / "src", out / "tree"
    try:
        subprocess.run(["git", "-C", str(repo), "rev-parse", "--verify", "--quiet", f"{args.rev}^{{commit}}"],
                       check=True, capture_output=True)
    except subprocess.CalledProcessError:
        ap.error(f"{args.rev}: not a commit of {repo}")
    src.mkdir(parents=True)
    export(repo, args.rev, src)
    lay_out(src, tree)
    env = {**os.environ, "PYTHONPATH": str(tree)}
    probe = subprocess.run([sys.executable, "-c", PROBE], cwd=out, env=env, capture_output=True, text=True)
    if probe.returncode != 0:
        print(probe.stderr[-2000:], file=sys.stderr)
        return 1
    files = [Path(f) for f in json.loads(probe.stdout)]
    stray = [str(f) for f in files if not f.resolve().is_relative_to(src.resolve())
             and not f.is_relative_to(tree)]
    if stray:
        print(f"imported from outside {tree}: {', '.join(stray)}", file=sys.stderr)
        return 1
    print(f"{args.rev} laid out in {tree} (the core, formats, reports and cli all import from it)")
    print(f"run from outside the repository: cd /tmp && env PYTHONPATH={tree} EVADE_CACHE_DIR={out / 'cache'} "
          f"{sys.executable} {repo / 'benchmarks' / 'bench_replay.py'} --minutes 60 --repeat 1")
    return 0


if __name__ == "__main__":
    sys.exit(main())
