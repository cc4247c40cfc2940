"""Run mutmut on each module named, against that module's fast tests; print the survivors
(with the lines they change) and the score per module. Called by ``scripts/mutate``.

mutmut 3 copies the tree into a ``mutants/`` folder and runs the tests there. Each module
gets its own work folder, ``.mutate/<module>/``, holding a copy of server/, tests/ and
scenarios/ and a pyproject.toml whose ``[tool.mutmut]`` is the project's with the module
(``only_mutate``) and its tests (``pytest_add_cli_args_test_selection``, from
``[tool.hrn-mutate.tests]``, else ``tests/test_<module>.py``) filled in, and mutmut's
``timeout_multiplier`` and ``process_isolation`` when ``[tool.hrn-mutate.timeout]`` and
``[tool.hrn-mutate.isolation]`` name the module. The folder
stays, so a second run re-tests only the functions or tests that changed.
"""

from __future__ import annotations

import argparse
import ast
import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import tomli_w

ROOT = Path(__file__).resolve().parent.parent
#: What a mutant that the tests noticed is called; every other status is a survivor.
KILLED = {"killed", "timeout", "caught by type check", "segfault"}
#: Statuses that say nothing about the tests (the run was stopped before them).
UNCOUNTED = {"not checked", "skipped", "check was interrupted by user"}
COPIED = ("server", "tests", "scenarios", "studies", "docs")


def tests_for(module: str, table: dict[str, Any]) -> list[str]:
    """The fast test files of a module (paths relative to the repository)."""
    tests = table.get("tests", {}).get(module)
    if tests:
        return list(tests)
    default = f"tests/test_{Path(module).stem}.py"
    if not (ROOT / default).exists():
        sys.exit(
            f"error: {module} has no fast tests: expected {default}, or an entry "
            f'"{module}" = [...] in [tool.hrn-mutate.tests] of pyproject.toml'
        )
    return [default]


def timeout_for(module: str, table: dict[str, Any]) -> float | None:
    """The module's ``timeout_multiplier`` from ``[tool.hrn-mutate.timeout]``, else None
    (mutmut's own, 15). mutmut stops a mutant after (its tests' clean time + 1 s) times
    this many seconds: a module whose mutants can hang a test that waits on other processes
    (a process pool, a Dask cluster) wastes that long on each of them."""
    value = table.get("timeout", {}).get(module)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or value < 2:
        sys.exit(
            f"error: [tool.hrn-mutate.timeout] {module!r} = {value!r}: expected a number "
            "of at least 2 (times the clean run of the mutant's tests)"
        )
    return float(value)


#: mutmut's ways to start a mutant's process (its ``process_isolation``).
ISOLATIONS = ("fork", "forkserver", "spawn")


def isolation_for(module: str, table: dict[str, Any]) -> str | None:
    """The module's ``process_isolation`` from ``[tool.hrn-mutate.isolation]``, else None
    (mutmut's own: fork). mutmut forks each mutant from its main process, which has run the
    tests' clean run: after a test that started threads (a Dask LocalCluster's), a fork may
    inherit their locks held and hang; ``forkserver`` forks from a process that never ran
    a test."""
    value = table.get("isolation", {}).get(module)
    if value is None:
        return None
    if value not in ISOLATIONS:
        sys.exit(
            f"error: [tool.hrn-mutate.isolation] {module!r} = {value!r}: expected one of "
            f"{', '.join(ISOLATIONS)}"
        )
    return str(value)


def prepare(module: str, project: dict[str, Any]) -> Path:
    """The module's work folder, with fresh copies of the code, the tests and the config."""
    work = ROOT / ".mutate" / Path(module).stem
    work.mkdir(parents=True, exist_ok=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "browser")
    for name in COPIED:
        if (work / name).exists():
            shutil.rmtree(work / name)
        shutil.copytree(ROOT / name, work / name, ignore=ignore)
    config = dict(project["tool"]["mutmut"])
    config["only_mutate"] = [module]
    config["pytest_add_cli_args_test_selection"] = tests_for(module, project["tool"]["hrn-mutate"])
    multiplier = timeout_for(module, project["tool"]["hrn-mutate"])
    if multiplier is not None:
        config["timeout_multiplier"] = multiplier
    isolation = isolation_for(module, project["tool"]["hrn-mutate"])
    if isolation is not None:
        config["process_isolation"] = isolation
    data = {**project, "tool": {**project["tool"], "mutmut": config}}
    (work / "pyproject.toml").write_text(tomli_w.dumps(data))
    return work


def statuses(mutmut: Path, work: Path) -> dict[str, str]:
    """mutant name -> status, from ``mutmut results --all true``."""
    out = subprocess.run(
        [str(mutmut), "results", "--all", "true"],
        cwd=work,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    result = {}
    for line in out.splitlines():
        name, sep, status = line.strip().rpartition(": ")
        if sep and "__mutmut_" in name:
            result[name] = status
    return result


def spans(path: Path) -> dict[str, tuple[int, int]]:
    """Qualified function name (``Class.method``) -> its first and last line in the file."""
    found: dict[str, tuple[int, int]] = {}

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                name = prefix + child.name
                if not isinstance(child, ast.ClassDef):
                    found[name] = (child.lineno, child.end_lineno or child.lineno)
                visit(child, name + ".")

    visit(ast.parse(path.read_text()), "")
    return found


def function_of(name: str) -> str:
    """``server.metrics.xǁMetricsǁupdate__mutmut_7`` -> ``Metrics.update``."""
    func = name.rpartition("__mutmut_")[0].rpartition(".")[2]
    if func.startswith("xǁ"):
        return ".".join(func[2:].split("ǁ"))
    return func.removeprefix("x_")


#: Prints the diff of every mutant named on stdin, in one process (``mutmut show`` per
#: mutant costs a second each): {name: diff} as JSON.
DIFFS = """
import json, sys
from mutmut.mutation.diff_apply import get_diff_for_mutant
names, path = json.load(sys.stdin)
print(json.dumps({n: get_diff_for_mutant(n, path=path) for n in names}))
"""


def diffs(mutmut: Path, work: Path, names: list[str], module: str) -> dict[str, str]:
    """name -> diff of each mutant, in one process if mutmut's API allows, else one
    ``mutmut show`` each."""
    run = subprocess.run(
        [sys.executable, "-c", DIFFS],
        cwd=work,
        input=json.dumps([names, module]),
        capture_output=True,
        text=True,
    )
    if run.returncode == 0:
        found: dict[str, str] = json.loads(run.stdout.strip().splitlines()[-1])
        return found
    return {
        n: subprocess.run([str(mutmut), "show", n], cwd=work, capture_output=True, text=True).stdout
        for n in names
    }


def show(diff: str, name: str, source: Path) -> str:
    """The lines a mutant changes, as ``line N: - old`` / ``+ new`` (N in the module).

    mutmut's diff is of the function alone (as libcst prints it): the hunk headers give
    where in the function, and the line with the same text nearest to that place is the
    one reported (a line that appears twice, such as ``continue``, is not always the
    first)."""
    lines = source.read_text().splitlines()
    first, last = spans(source).get(function_of(name), (1, len(lines)))
    out = []
    old = first
    for line in diff.splitlines():
        if line.startswith(("---", "+++")):
            continue
        if line.startswith("@@"):
            start = int(line.split()[1].lstrip("-").split(",")[0])
            old = first + start - 1
            continue
        if line.startswith("-"):
            text = line[1:].strip()
            at = old
            same = [i for i in range(first, last + 1) if lines[i - 1].strip() == text]
            if same:  # the line with that text nearest to where the header puts it
                at = min(same, key=lambda i: abs(i - at))
            out.append(f"        line {at}: - {text}")
            old += 1
        elif line.startswith("+"):
            out.append(f"        {' ' * len(str(first))}       + {line[1:].strip()}")
        else:
            old += 1
    return "\n".join(out)


def main() -> int:
    parser = argparse.ArgumentParser(prog="scripts/mutate", description=__doc__)
    parser.add_argument("modules", nargs="+", help="e.g. server/simulation.py")
    parser.add_argument("-j", "--jobs", type=int, default=1, help="parallel workers (1)")
    parser.add_argument("--quiet", action="store_true", help="scores only, no diffs")
    args = parser.parse_args()
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    mutmut = Path(sys.executable).parent / "mutmut"
    if not mutmut.exists():
        sys.exit(f"error: expected mutmut at {mutmut}: pip install -e '.[test]'")
    scores: list[tuple[str, int, int]] = []
    for module in args.modules:
        module = str(Path(module).as_posix())
        if not (ROOT / module).is_file():
            sys.exit(f"error: {module}: no such module (expected a path like server/channel.py)")
        work = prepare(module, project)
        table = project["tool"]["hrn-mutate"]
        told = timeout_for(module, table)
        extra = f", timeout {told:g} x its tests' time" if told is not None else ""
        if isolation_for(module, table) is not None:
            extra += f", mutants from a {isolation_for(module, table)}"
        print(f"== {module}: tests {tests_for(module, table)}{extra}", flush=True)
        run = subprocess.run([str(mutmut), "run", "--max-children", str(args.jobs)], cwd=work)
        if run.returncode != 0:
            print(f"error: mutmut run failed for {module} (exit {run.returncode})")
            return run.returncode
        found = statuses(mutmut, work)
        counted = {k: v for k, v in found.items() if v not in UNCOUNTED}
        survivors = sorted(k for k, v in counted.items() if v not in KILLED)
        killed = len(counted) - len(survivors)
        print(f"\n== {module}: {len(survivors)} survivors")
        shown = {} if args.quiet else diffs(mutmut, work, survivors, module)
        for name in survivors:
            print(f"    {name}: {counted[name]}")
            if name in shown:
                print(show(shown[name], name, ROOT / module))
        scores.append((module, killed, len(counted)))
    print("\n== scores (killed / tested)")
    for module, killed, total in scores:
        pct = 100.0 * killed / total if total else 100.0
        print(f"    {module:28s} {killed:4d} / {total:4d}  {pct:5.1f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
