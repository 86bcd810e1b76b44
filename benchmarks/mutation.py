"""Mutation testing (issue 25): cosmic-ray over the safety layer, the smoother, the controller and the score.

For each module of :data:`MODULES` (in priority order) this makes cosmic-ray's mutants of its files, one at a
time: cosmic-ray writes the mutated file into a private copy of the checkout, runs the module's targeted tests
there (``pytest -x``, one process, ``nice -n 19``) and puts the file back. A mutant is *killed* when a test
fails (or the run passes its timeout), *survives* when every test passes. The scores, every survivor (file,
line, function, operator, diff, and the verdict where one is judged equivalent: :data:`JUDGED`) and the
machine, load and code state go to ``benchmarks/results/mutation.json``. Not part of CI.

**Why cosmic-ray.** The safety layer's arithmetic lives in numba kernels (``@kernel``, ``ippo_ctrl/safety/_jit.py``);
they are the code that runs. mutmut 3 mutates through trampolines and skips every decorated function
(``mutmut/mutation/file_mutation.py``: "ignore decorated functions"), so it would never mutate a kernel.
cosmic-ray mutates the file on disk and the tests import it normally, so numba compiles the mutated kernel.

**The copy.** ``--work`` (default ``/tmp/ippo-mutation``) holds ``tree/``, the checkout's tracked and untracked
(not ignored) files, made once (``--fresh`` remakes it from the checkout as it is then); later runs refresh only
the tests the modules run and the test helpers, so that a run after new tests keeps the library code its
sessions were made on. The tests run with ``PYTHONPATH=tree`` (checked: ``ippo_ctrl`` imports from the copy,
not the editable install) and numba's cache in ``numba-cache/`` (never the checkout's). Each mutated file has
its own session, a cosmic-ray database in ``sessions/`` (``cr-report sessions/<file>.sqlite`` reads one) made for
that file's content: after ``--fresh`` a file that changed gets a new session, one that did not keeps its
results. A run resumes the mutants not yet run.

**Cost of a kernel.** ``_jit`` stamps every kernel with a hash of the whole safety package, so any change to a
safety file recompiles every kernel the tests call (~20 s here). The run recompiles only what a mutant can
change: the plugin this script writes (:data:`PLUGIN`) gives each kernel the unmutated package's stamp, except
the mutated kernel and every kernel that calls it (directly or not: :func:`kernel_callers`, from the sources),
which keep their own stamp and recompile, in a scratch copy of the unmutated kernels' cache. A mutant in a
plain function recompiles nothing (every kernel's source is the unmutated one); one at module or class level
of a safety file, or in ``_jit.py`` itself, runs without the plugin's stamps and recompiles everything. The
plugin also runs the tests fastest first (their durations from the module's unmutated run), so that a killed
mutant fails early.

**Operators** (:data:`OPERATORS`): number +-1 (limits, clearances, constants), ``+``/``-`` and ``*``/``/``
swapped and ``**`` to ``*`` (signs, scales, the integration step), every comparison to its boundary twin, its
mirror and ``==``/``!=`` (and ``is``/``is not``), unary minus and ``not`` removed, ``not`` added to a
condition, ``True``/``False`` and ``and``/``or`` swapped, a loop that runs zero times, ``continue`` to
``break`` and an exception handler that catches nothing. Left out: bitwise, ``//``, ``%`` and ``**``
replacements of arithmetic (type errors in numba or nonsense), comparisons to ``is``, unary ``+``/``~`` for
``-`` (as removing it, or a type error) and removing a decorator (``@kernel`` removed runs the same code in
Python).

**Time.** About 5-25 s a mutant here (2 shared cores, niced): pytest starts in ~3 s, the safety tests run in
~8 s, a kernel mutant adds the recompilation, a controller mutant runs ~40 s of controller tests unless it is
killed early. ``--count`` prints the mutants per module and operator without running any; ``--budget-min``
(default 90) stops starting mutants after that many minutes, leaving the rest ``not_run`` for the next run.

    python benchmarks/mutation.py --count                          # how many mutants, nothing run
    python benchmarks/mutation.py                                  # every module, in order, 90 minutes at most
    python benchmarks/mutation.py --modules smoothing evaluate     # some modules
    python benchmarks/mutation.py --rerun-survivors                # after new tests: survivors again (before/after)
    python benchmarks/mutation.py --report                         # rewrite mutation.json from the sessions
    nohup nice -n 19 .venv/bin/python benchmarks/mutation.py > /tmp/mutation.log 2>&1 &   # in the background
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import importlib.metadata
import json
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from _report import code_state, load_average, machine  # benchmarks/_report.py (this script's folder is on sys.path)
from cosmic_ray.commands.init import init as cosmic_ray_init
from cosmic_ray.mutating import mutate_and_test
from cosmic_ray.work_db import WorkDB, WorkResultStorage, use_db
from cosmic_ray.work_item import TestOutcome, WorkerOutcome, WorkResult

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "mutation.json"
PYTHON = sys.executable

#: The operators run (cosmic-ray names, matched from the start); every other operator's mutants are skipped.
OPERATORS = re.compile(
    r"core/(NumberReplacer"
    r"|ReplaceBinaryOperator_(Add_Sub|Sub_Add|Mul_Div|Div_Mul|Pow_Mul)"
    r"|ReplaceComparisonOperator_(Lt_LtE|LtE_Lt|Gt_GtE|GtE_Gt|Lt_Gt|Gt_Lt|LtE_GtE|GtE_LtE|Eq_NotEq|NotEq_Eq"
    r"|Is_IsNot|IsNot_Is)"
    r"|ReplaceUnaryOperator_Delete_(USub|Not|Invert)"
    r"|AddNot|ReplaceTrueWithFalse|ReplaceFalseWithTrue|ReplaceAndWithOr|ReplaceOrWithAnd"
    r"|ZeroIterationForLoop|ReplaceContinueWithBreak|ExceptionReplacer)$"
)

#: The constraints: the shared blocks and one module each.
SAFETY_FILES = (
    "ippo_ctrl/safety/constraint.py",
    *(
        f"ippo_ctrl/safety/constraints/{name}.py"
        for name in ("acceleration", "jerk", "obstacle", "pairs", "position", "position_lead", "self_collision")
    ),
    "ippo_ctrl/safety/constraints/table.py",
    "ippo_ctrl/safety/constraints/velocity.py",
)
SAFETY_TESTS = ("tests/test_mutants_safety.py", "tests/test_safety_constraints.py", "tests/test_safety_filter.py")


@dataclass(frozen=True)
class Module:
    """One entry of the run: its files, the tests that exercise them, and the functions left unmutated.

    Attributes:
        name: Its key in ``mutation.json``.
        files: The files mutated (relative to the repository).
        tests: The test files run on each mutant (those missing from the checkout are left out).
        skip: ``(function, reason)``: functions whose mutants are not run (``function`` as ``Class.method``).
        env: Extra environment of its test runs.
        stamps: Recompile only the kernels a mutant changes (see the module docstring); False: every kernel.
        first: Functions whose mutants run first, in this order (the others after, in source order): where a
            budget ends the run, the cycle's limits and checks have been run.
    """

    name: str
    files: tuple[str, ...]
    tests: tuple[str, ...]
    skip: tuple[tuple[str, str], ...] = ()
    env: tuple[tuple[str, str], ...] = ()
    stamps: bool = True
    first: tuple[str, ...] = ()


#: The modules, in priority order (the brief's: safety constraints and filter, qp, smoothing, controller,
#: evaluate; the safety package's helpers after qp).
MODULES = (
    # pairs.closing_rates is the policy side's (the clearance layer, the observation's distance gradients)
    Module(
        "safety.constraints",
        SAFETY_FILES,
        (*SAFETY_TESTS, "tests/test_clearance_layer.py", "tests/test_features.py"),
    ),
    Module("safety.filter", ("ippo_ctrl/safety/filter.py",), (*SAFETY_TESTS, "tests/test_moving_world.py")),
    Module("safety.qp", ("ippo_ctrl/safety/qp.py",), (*SAFETY_TESTS, "tests/test_moving_world.py")),
    Module(
        "safety.kernels",
        ("ippo_ctrl/safety/_kernels.py",),
        ("tests/test_mutants_safety.py", "tests/test_controller.py", "tests/test_moving_world.py"),
    ),
    Module("safety.jit", ("ippo_ctrl/safety/_jit.py",), ("tests/test_safety_jit.py",), stamps=False),
    Module(
        "smoothing", ("ippo_ctrl/control/smoothing.py",), ("tests/test_mutants_control.py", "tests/test_smoothing.py")
    ),
    Module(
        "controller",
        ("ippo_ctrl/control/controller.py", "ippo_ctrl/control/task.py"),
        ("tests/test_mutants_control.py", "tests/test_controller.py", "tests/test_controller_properties.py"),
        env=(("IPPO_CTRL_PROPERTY_EXAMPLES", "3"),),
        first=(
            "Controller._guard",
            "Controller._limit_failure",
            "Controller._clearance_problem",
            "_next",
            "Controller._brake",
            "Controller._run",
            "Controller.step",
            "task_term",
            "task_velocity",
            "Controller._scene_problem",
        ),
    ),
    Module(
        "evaluate",
        ("ippo_ctrl/training/rl/evaluate.py",),
        ("tests/test_mutants_evaluate.py", "tests/test_evaluate_score.py"),
        skip=(("plot", "draws the figure (matplotlib): nothing a test could assert but pixels"),),
    ),
)

#: Per file, the 1-D arrays (shape (nq,), (nv,) or (k,)) whose ``x.shape[0]`` a mutant turns into ``x.shape[-1]``:
#: the same number, an equivalent mutant.
ONE_D = {
    "ippo_ctrl/safety/constraint.py": ("lo",),
    "ippo_ctrl/safety/constraints/acceleration.py": ("qd",),
    "ippo_ctrl/safety/constraints/jerk.py": ("qd",),
    "ippo_ctrl/safety/constraints/position.py": ("q",),
    "ippo_ctrl/safety/constraints/position_lead.py": ("q",),
    "ippo_ctrl/safety/constraints/velocity.py": ("qd",),
    "ippo_ctrl/safety/constraints/pairs.py": ("g", "distance"),
    "ippo_ctrl/safety/filter.py": ("yields", "row_group"),
}
#: Verdicts on survivors: ``(file, original line, mutated line) -> (verdict, reason)``, the lines stripped as the
#: mutant's diff shows them. ``equivalent``: no input the library can give changes the behaviour (left out of
#: ``score_without_equivalent``). ``undefined``: an out-of-bounds access in a compiled kernel, which numba does
#: not check (no bounds check in the shipped build): what it reads or overwrites is undefined, so no test can
#: fail on it deterministically; a run with ``NUMBA_BOUNDSCHECK=1`` turns it into an IndexError.
JUDGED: dict[tuple[str, str, str], tuple[str, str]] = {
    ("ippo_ctrl/safety/constraint.py", "@lru_cache(maxsize=32)", "@lru_cache(maxsize= 33)"): (
        "equivalent",
        "the size matters only past 32 distinct (n, signs) keys; the filter asks for one, (nq, (1.0, -1.0))",
    ),
    ("ippo_ctrl/safety/constraint.py", "@lru_cache(maxsize=32)", "@lru_cache(maxsize= 31)"): (
        "equivalent",
        "the size matters only past 31 distinct (n, signs) keys; the filter asks for one, (nq, (1.0, -1.0))",
    ),
    (
        "ippo_ctrl/safety/filter.py",
        "low, high, first = -np.inf, np.inf, True",
        "low, high, first = -np.inf, np.inf, False",
    ): (
        "equivalent",
        "starting from (-inf, inf) instead of the first limit's bounds gives the same max and min for finite bounds; "
        "they differ only when the first limit's (the position limit's) bound is NaN, which needs a NaN joint "
        "position, refused before (CollisionModel.near_set checks q)",
    ),
    ("ippo_ctrl/safety/filter.py", "if first:", "if not first:"): (
        "equivalent",
        "as with first = False: every limit is then intersected into (-inf, inf), the same box for finite bounds",
    ),
    (
        "ippo_ctrl/safety/filter.py",
        "worst, _ = binding(x, self.lo, self.hi, self.G, self.h, self.row_group, 0.0)",
        "worst, _ = binding(x, self.lo, self.hi, self.G, self.h, self.row_group, 1.0)",
    ): ("equivalent", "the tolerance only sets the flags, and admits reads only the worst violation"),
    (
        "ippo_ctrl/safety/filter.py",
        "worst, _ = binding(x, self.lo, self.hi, self.G, self.h, self.row_group, 0.0)",
        "worst, _ = binding(x, self.lo, self.hi, self.G, self.h, self.row_group, -1.0)",
    ): ("equivalent", "the tolerance only sets the flags, and admits reads only the worst violation"),
    (
        "ippo_ctrl/safety/filter.py",
        "self._rows_per_pair = self._params[False].rows_per_pair",
        "self._rows_per_pair = self._params[True].rows_per_pair",
    ): ("equivalent", "both parameter sets have the same lead time (reaction_s), which alone sets rows_per_pair"),
    ("ippo_ctrl/safety/constraints/velocity.py", "if gap <= 0.0:", "if gap < 0.0:"): (
        "equivalent",
        "at gap = 0 the formula gives 2 * 0 / (1 + sqrt(1 + 0)) = 0 = gap: both branches return 0",
    ),
    ("ippo_ctrl/safety/constraints/pairs.py", "if support[j] != 0.0:", "if support[j] != -1.0:"): (
        "equivalent",
        "frame_support holds only 0 and 1, and a 0 entry adds sign * value * 0 = 0 to g either way (the test only "
        "skips the arithmetic; Pinocchio's Jacobian is finite)",
    ),
    (
        "ippo_ctrl/safety/constraints/pairs.py",
        "g[j] += sign * value * support[j]",
        "g[j] += sign * value / support[j]",
    ): (
        "equivalent",
        "the line runs only where support[j] != 0, and frame_support holds only 0 and 1: * 1 and / 1 agree",
    ),
    ("ippo_ctrl/safety/constraints/pairs.py", "n = np.empty(3)", "n = np.empty( 4)"): (
        "equivalent",
        "a fourth slot that nothing reads or writes (the normal is n[0..2])",
    ),
    ("ippo_ctrl/safety/constraints/pairs.py", "n = np.empty(3)", "n = np.empty( 2)"): (
        "undefined",
        "unit_normal writes n[2] past the 2-element buffer and the closing rate reads it back",
    ),
    ("ippo_ctrl/safety/constraints/pairs.py", "g = np.empty(jac.shape[1])", "g = np.empty(jac.shape[ 0])"): (
        "equivalent",
        "for every robot the library ships: the spatial Jacobian has 6 rows and the UR5e 6 joints (6 columns); a "
        "robot with another joint count would expose it (no such model exists to test with)",
    ),
    (
        "ippo_ctrl/safety/constraints/position_lead.py",
        "ahead_up = max(p.upper_m[i] - q[i], 0.0) - lead_s * max(qd[i], 0.0)",
        "ahead_up = max(p.upper_m[i] - q[i], -1.0) - lead_s * max(qd[i], 0.0)",
    ): (
        "equivalent",
        "the two differ only for a room below 0, where both give ahead_up <= 0 and approach_bound floors its gap at "
        "0: the bound is 0 either way",
    ),
    (
        "ippo_ctrl/safety/constraints/position_lead.py",
        "ahead_lo = max(q[i] - p.lower_m[i], 0.0) - lead_s * max(-qd[i], 0.0)",
        "ahead_lo = max(q[i] - p.lower_m[i], -1.0) - lead_s * max(-qd[i], 0.0)",
    ): (
        "equivalent",
        "the two differ only for a room below 0, where both give ahead_lo <= 0 and approach_bound floors its gap at "
        "0: the bound is 0 either way",
    ),
}


def verdict(file: str, diff: str) -> tuple[str, str] | None:
    """The :data:`JUDGED` (or :data:`ONE_D`) verdict on a survivor, or None."""
    before, after = changed_lines(diff)
    found = JUDGED.get((file, before, after))
    if found is not None:
        return found
    for name in ONE_D.get(file, ()):
        if f"{name}.shape[0]" in before and before.replace(f"{name}.shape[0]", f"{name}.shape[ -1]", 1) == after:
            return "equivalent", f"{name} is 1-D: its last axis is its first"
    return None


#: The pytest plugin of the mutants' runs (written to ``<work>/harness``; see the module docstring).
PLUGIN = '''"""benchmarks/mutation.py's pytest plugin: the stamp of a mutant outside kernels; fastest tests first."""

import json
import os

_SPEC = os.environ.get("IPPO_MUTATION_STAMPS")
if _SPEC:  # {"root", "pristine", "recompile": [[file, first line], ...]}: see benchmarks/mutation.py
    from numba.core import caching  # not ippo_ctrl: its kernels must be made after this patch

    _spec = json.loads(_SPEC)
    _recompile = {(file, line) for file, line in _spec["recompile"]}
    _init = caching.Cache.__init__

    def _stamped(self, py_func):
        _init(self, py_func)
        locator = self._impl.locator
        if type(locator).__module__ == "ippo_ctrl.safety._jit":  # a kernel of the safety layer
            key = (os.path.relpath(locator._py_file, _spec["root"]), locator._lineno)
            if key not in _recompile:
                self._cache_file._source_stamp = _spec["pristine"]

    caching.Cache.__init__ = _stamped
_DURATIONS: dict = {}


def pytest_collection_modifyitems(session, config, items):
    path = os.environ.get("IPPO_MUTATION_ORDER")
    if path and os.path.exists(path):
        with open(path) as f:
            durations = json.load(f)
        items.sort(key=lambda item: durations.get(item.nodeid, 0.0))


def pytest_runtest_logreport(report):
    _DURATIONS[report.nodeid] = _DURATIONS.get(report.nodeid, 0.0) + report.duration


def pytest_sessionfinish(session, exitstatus):
    path = os.environ.get("IPPO_MUTATION_RECORD")
    if path:
        with open(path, "w") as f:
            json.dump(_DURATIONS, f)
'''


class Paths:
    """The work folder's layout."""

    def __init__(self, work: Path) -> None:
        self.work = work
        self.tree = work / "tree"
        self.pristine = work / "pristine"
        self.sessions = work / "sessions"
        self.harness = work / "harness"
        self.cache = work / "numba-cache"
        self.scratch = work / "numba-scratch"
        self.state = work / "tree_state.json"


def checkout_files() -> list[str]:
    """The checkout's tracked and untracked, not ignored, files that exist."""
    out = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO, capture_output=True, check=True
    ).stdout.decode()
    return [name for name in out.split("\0") if name and (REPO / name).is_file()]


def copy_in(names: list[str], dest: Path) -> None:
    """Copy ``names`` (relative) from the checkout into ``dest``."""
    for name in names:
        target = dest / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, target)


def present(module: Module, paths: Paths) -> tuple[str, ...]:
    """The module's files that the copy was made with (a file can be gone from the checkout)."""
    return tuple(f for f in module.files if (paths.pristine / f).is_file())


def file_digest(path: Path) -> str:
    """SHA-256 of one file."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def prepare(paths: Paths, fresh: bool, fresh_sessions: bool = False) -> dict[str, Any]:
    """Make (or refresh) the copy and the harness; returns the code state the copy was made from."""
    if fresh:
        paths.state.unlink(missing_ok=True)
    if fresh_sessions:
        shutil.rmtree(paths.sessions, ignore_errors=True)
    if not paths.state.exists():  # written last: without it the copy is incomplete
        shutil.rmtree(paths.tree, ignore_errors=True)
        shutil.rmtree(paths.pristine, ignore_errors=True)
        names = checkout_files()
        copy_in(names, paths.tree)
        copy_in([n for m in MODULES for n in m.files if n in names], paths.pristine)
        paths.state.parent.mkdir(parents=True, exist_ok=True)
        paths.state.write_text(json.dumps({**code_state(), "made": time.strftime("%Y-%m-%dT%H:%M:%S")}, indent=2))
    else:  # the tests the modules run and every test helper, as they are now; the library code stays
        wanted = {t for m in MODULES for t in m.tests}
        copy_in([n for n in checkout_files() if n in wanted or re.fullmatch(r"tests/(?!test_)\w+\.py", n)], paths.tree)
    for name in (n for m in MODULES for n in present(m, paths)):  # undo a mutant left by a run that was killed
        if file_digest(paths.tree / name) != file_digest(paths.pristine / name):
            shutil.copy2(paths.pristine / name, paths.tree / name)
    for cache in paths.tree.rglob("__pycache__"):
        shutil.rmtree(cache)
    paths.harness.mkdir(parents=True, exist_ok=True)
    (paths.harness / "ippo_mutation_plugin.py").write_text(PLUGIN)
    paths.sessions.mkdir(parents=True, exist_ok=True)
    env = base_env(paths)
    where = subprocess.run(
        [PYTHON, "-c", "import ippo_ctrl; print(ippo_ctrl.__file__)"], cwd=paths.tree, env=env, capture_output=True,
        text=True, check=True,
    ).stdout.strip()  # fmt: skip
    if not Path(where).resolve().is_relative_to(paths.tree.resolve()):
        raise SystemExit(f"the copy's tests would import {where}, not the copy in {paths.tree}")
    return json.loads(paths.state.read_text())


def base_env(paths: Paths) -> dict[str, str]:
    """The environment of every test run in the copy."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("IPPO_MUTATION", "NUMBA_"))}
    env.update(PYTHONPATH=f"{paths.tree}{os.pathsep}{paths.harness}", NUMBA_CACHE_DIR=str(paths.cache))
    env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")
    return env


#: The test files written to kill this run's survivors (``--existing-tests-only`` leaves them out: the "before").
NEW_TESTS = re.compile(r"tests/test_mutants_\w+\.py")


def test_command(module: Module, paths: Paths, existing_only: bool = False) -> str:
    """The module's pytest command (its test files present in the copy; without :data:`NEW_TESTS` if
    ``existing_only``)."""
    tests = [t for t in module.tests if (paths.tree / t).exists() and not (existing_only and NEW_TESTS.fullmatch(t))]
    return f"nice -n 19 {PYTHON} -m pytest -x -q -p no:cacheprovider -p ippo_mutation_plugin {' '.join(tests)}"


def definitions(source: str) -> list[tuple[int, int, str, bool]]:
    """``(first line, last line, qualified name, compiled)`` of every function; compiled: it or a function
    around it is decorated with ``kernel`` or ``njit``."""
    out: list[tuple[int, int, str, bool]] = []

    def visit(node: ast.AST, prefix: str, compiled: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                name = f"{prefix}{child.name}"
                jit = compiled or any(
                    isinstance(d, ast.Name) and d.id in ("kernel", "njit") for d in child.decorator_list
                )
                if not isinstance(child, ast.ClassDef):
                    first = min([child.lineno, *(d.lineno for d in child.decorator_list)])
                    out.append((first, child.end_lineno or child.lineno, name, jit))
                visit(child, f"{name}.", jit)

    visit(ast.parse(source), "", False)
    return out


def where(defs: list[tuple[int, int, str, bool]], line: int) -> tuple[str, bool | None]:
    """The innermost function around ``line`` and whether it is compiled (``None``: module or class level)."""
    best: tuple[int, str, bool] | None = None
    for first, last, name, jit in defs:
        if first <= line <= last and (best is None or first >= best[0]):
            best = (first, name, jit)
    return ("<module>", None) if best is None else (best[1], best[2])


def session_path(paths: Paths, file: str) -> Path:
    """The cosmic-ray session of one mutated file (its meta beside it, ``.json``)."""
    return paths.sessions / (file.replace("/", "__").removesuffix(".py") + ".sqlite")


def module_meta(paths: Paths, module: Module) -> Path:
    """The record of a module's runs: each run's test command and its unmutated run."""
    return paths.sessions / f"{module.name}.runs.json"


MutantKey = tuple[str, str, str, int, int, int, int, int]


def mutant_keys(source: str, items: list[Any]) -> dict[MutantKey, Any]:
    """Each mutant of ``items`` by what it changes: its operator, the function it is in and that function's
    source, its position within that function, and its rank among the mutants of the same operator there (a
    number gets two, +1 and -1). Mutants outside a function get none."""
    lines, defs = source.split("\n"), definitions(source)
    keys: dict[MutantKey, Any] = {}
    for item in sorted(items, key=lambda it: it.mutations[0].occurrence):
        m = item.mutations[0]
        around = [d for d in defs if d[0] <= m.start_pos[0] <= d[1]]
        if not around:
            continue
        first, last, name, _ = max(around, key=lambda d: d[0])
        text = "\n".join(lines[first - 1 : last])
        at = (m.start_pos[0] - first, m.start_pos[1], m.end_pos[0] - first, m.end_pos[1])
        rank = 0
        while (m.operator_name, name, text, *at, rank) in keys:
            rank += 1
        keys[(m.operator_name, name, text, *at, rank)] = item
    return keys


def open_session(paths: Paths, module: Module, file: str, tree_state: dict[str, Any]) -> None:
    """Create ``file``'s session (all of cosmic-ray's mutants; those not run marked skipped) unless it exists
    for this very content. A session for an earlier content of the file hands its results on to the mutants of
    the functions that did not change (mutmut keeps results per function in the same way); the others run."""
    db_path, meta_path = session_path(paths, file), session_path(paths, file).with_suffix(".json")
    source = (paths.pristine / file).read_text()
    digest = file_digest(paths.pristine / file)
    old_meta = json.loads(meta_path.read_text()) if db_path.exists() and meta_path.exists() else None
    if old_meta is not None and old_meta["file_hash"] == digest:
        return
    earlier: dict[MutantKey, tuple[Any, list[Any]]] = {}
    if old_meta is not None and "source" in old_meta:
        with use_db(str(db_path), WorkDB.Mode.open) as db:
            results = dict(db.results)
            for key, item in mutant_keys(old_meta["source"], list(db.work_items)).items():
                result = results.get(item.job_id)
                if result is not None and result.worker_outcome == WorkerOutcome.NORMAL:
                    earlier[key] = (result, old_meta["times"].get(item.job_id))
    db_path.unlink(missing_ok=True)
    skip = dict(module.skip)
    defs = definitions(source)
    times: dict[str, Any] = {}
    with use_db(str(db_path), WorkDB.Mode.create) as db:
        cosmic_ray_init([Path(file)], db, {})
        pending = list(db.pending_work_items)
        keys = {item.job_id: key for key, item in mutant_keys(source, pending).items()}
        for item in pending:
            m = item.mutations[0]
            function, _ = where(defs, m.start_pos[0])
            reason = ""
            if not OPERATORS.match(m.operator_name):
                reason = "operator not run"
            elif function in skip:
                reason = f"function not run: {skip[function]}"
            if reason:
                db.set_result(item.job_id, WorkResult(output=reason, worker_outcome=WorkerOutcome.SKIPPED))
            elif keys.get(item.job_id) in earlier:
                result, spent = earlier[keys[item.job_id]]
                db.set_result(item.job_id, result)
                times[item.job_id] = [*(spent or [0.0, "none"])[:2], "carried over"]
    code = {"commit": tree_state.get("commit"), "copy_made": tree_state.get("made")}
    if old_meta is not None:
        code["carried_over_from"] = old_meta["code"]
    meta = {"file_hash": digest, "code": code, "times": times, "source": source}
    meta_path.write_text(json.dumps(meta, indent=2))


Kernel = tuple[str, int]  # (file relative to the repository, first line: its decorator's, as numba's cache keys it)


def kernel_callers(tree: Path) -> dict[Kernel, set[Kernel]]:
    """Per kernel of the safety package, itself and every kernel that calls it, directly or through others.

    Read from the sources: a call in a kernel's body to a name that is a kernel of its own file, or imported
    from another safety file (``from ippo_ctrl.safety.constraint import approach_bound``, or a module:
    ``position.bounds``)."""
    root = tree / "ippo_ctrl" / "safety"
    files = {path.relative_to(tree).as_posix(): path for path in sorted(root.rglob("*.py"))}
    kernels: dict[str, dict[str, int]] = {}  # file -> kernel name -> first line
    trees = {name: ast.parse(path.read_text()) for name, path in files.items()}
    for name, module in trees.items():
        kernels[name] = {
            node.name: min([node.lineno, *(d.lineno for d in node.decorator_list)])
            for node in module.body
            if isinstance(node, ast.FunctionDef)
            and any(isinstance(d, ast.Name) and d.id == "kernel" for d in node.decorator_list)
        }

    def module_file(dotted: str) -> str | None:
        base = dotted.replace(".", "/")
        return next((f for f in (f"{base}.py", f"{base}/__init__.py") if f in files), None)

    callees: dict[Kernel, set[Kernel]] = {}
    for name, module in trees.items():
        names: dict[str, Kernel] = {k: (name, line) for k, line in kernels[name].items()}
        modules: dict[str, str] = {}
        for node in module.body:
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("ippo_ctrl.safety"):
                for alias in node.names:
                    sub = module_file(f"{node.module}.{alias.name}")
                    source = module_file(node.module)
                    if sub is not None:
                        modules[alias.asname or alias.name] = sub
                    elif source is not None and alias.name in kernels[source]:
                        names[alias.asname or alias.name] = (source, kernels[source][alias.name])
        for node in module.body:
            if isinstance(node, ast.FunctionDef) and node.name in kernels[name]:
                found = set()
                for call in (c for c in ast.walk(node) if isinstance(c, ast.Call)):
                    func = call.func
                    if isinstance(func, ast.Name) and func.id in names:
                        found.add(names[func.id])
                    elif isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name):
                        target = modules.get(func.value.id)
                        if target is not None and func.attr in kernels[target]:
                            found.add((target, kernels[target][func.attr]))
                callees[(name, kernels[name][node.name])] = found
    callers: dict[Kernel, set[Kernel]] = {k: {k} for k in callees}
    changed = True
    while changed:  # the transitive closure, small: a few dozen kernels
        changed = False
        for caller, called in callees.items():
            for callee in called:
                for users in callers.values():
                    if callee in users and caller not in users:
                        users.add(caller)
                        changed = True
    return callers


def mutant_env(
    paths: Paths, module: Module, file: str, line: int, defs: list[tuple[int, int, str, bool]], stamps: dict[str, Any]
) -> tuple[dict[str, str], str]:
    """The kernel cache and stamps of one mutant's run, and what it recompiles (``none``, ``kernels``, ``all``)."""
    if not file.startswith("ippo_ctrl/safety/"):
        return {}, "none"
    _, compiled = where(defs, line)
    if compiled is None or not module.stamps:  # module or class level (a constant or class a kernel may read), or
        # the stamps themselves (_jit.py): recompile everything
        shutil.rmtree(paths.scratch, ignore_errors=True)
        return {"NUMBA_CACHE_DIR": str(paths.scratch)}, "all"
    spec = {"root": str(paths.tree), "pristine": stamps["pristine"], "recompile": []}
    if not compiled:
        return {"IPPO_MUTATION_STAMPS": json.dumps(spec)}, "none"
    compiled_defs = [d for d in defs if d[0] <= line <= d[1] and d[3]]
    kernel = (file, min(d[0] for d in compiled_defs))  # the outermost compiled function: the one numba caches
    spec["recompile"] = sorted(stamps["callers"].get(kernel, {kernel}))
    shutil.rmtree(paths.scratch, ignore_errors=True)
    shutil.copytree(paths.cache, paths.scratch)
    return {"NUMBA_CACHE_DIR": str(paths.scratch), "IPPO_MUTATION_STAMPS": json.dumps(spec)}, "kernels"


def first_rank(module: Module, defs: list[tuple[int, int, str, bool]], item: Any) -> tuple[int, tuple[int, int]]:
    """Where a mutant comes in its file's run: those in ``module.first`` first, in that order, then by position."""
    m = item.mutations[0]
    function, _ = where(defs, m.start_pos[0])
    return module.first.index(function) if function in module.first else len(module.first), m.start_pos


def run_module(
    module: Module,
    paths: Paths,
    deadline: float,
    stamps: dict[str, Any],
    tree_state: dict[str, Any],
    existing_only: bool = False,
) -> bool:
    """Run the module's pending mutants until ``deadline`` (``time.monotonic``); False when it ran out."""
    files = present(module, paths)
    for file in files:
        open_session(paths, module, file, tree_state)
    runs_path = module_meta(paths, module)
    runs = json.loads(runs_path.read_text()) if runs_path.exists() else []
    command = test_command(module, paths, existing_only)
    env = {**base_env(paths), **dict(module.env)}
    order = paths.sessions / f"{module.name}.durations.json"
    start = time.monotonic()
    done = subprocess.run(
        command.split(), cwd=paths.tree, env={**env, "IPPO_MUTATION_RECORD": str(order)}, capture_output=True, text=True
    )
    run = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "command": command, "rc": done.returncode}
    run.update(unmutated_s=round(time.monotonic() - start, 1), mutants_run=0, load_average_1_5_15=load_average())
    runs.append(run)
    runs_path.write_text(json.dumps(runs, indent=2))
    if done.returncode != 0:
        print(f"{module.name}: the unmutated tests fail, no mutant run\n{done.stdout[-3000:]}", flush=True)
        return True
    timeout = 3 * run["unmutated_s"] + 60.0
    sources = {f: definitions((paths.pristine / f).read_text()) for f in files}
    os.chdir(paths.tree)
    for file in files:
        meta_path = session_path(paths, file).with_suffix(".json")
        meta = json.loads(meta_path.read_text())
        with use_db(str(session_path(paths, file)), WorkDB.Mode.open) as db:
            pending = sorted(db.pending_work_items, key=lambda item: first_rank(module, sources[file], item))
            print(f"{module.name} {file}: {len(pending)} mutants to run, unmutated {run['unmutated_s']} s", flush=True)
            for n, item in enumerate(pending):
                if time.monotonic() > deadline:
                    return False
                m = item.mutations[0]
                line = m.start_pos[0]
                extra, recompiles = mutant_env(paths, module, file, line, sources[file], stamps)
                os.environ.clear()  # cosmic-ray's test run inherits this process's environment
                os.environ.update({**env, "IPPO_MUTATION_ORDER": str(order), **extra})
                began = time.monotonic()
                result = mutate_and_test(item.mutations, command, timeout)
                spent = round(time.monotonic() - began, 1)
                db.set_result(item.job_id, result)
                meta["times"][item.job_id] = [spent, recompiles, len(runs) - 1]
                meta_path.write_text(json.dumps(meta, indent=2))
                run["mutants_run"] += 1
                runs_path.write_text(json.dumps(runs, indent=2))
                outcome = "timeout" if result.output == "timeout" else getattr(result.test_outcome, "value", "-")
                print(f"{module.name} {n + 1}/{len(pending)} {file}:{line} {m.operator_name} {outcome} "
                      f"{spent} s (recompiles {recompiles})", flush=True)  # fmt: skip
    return True


def kernel_stamps(paths: Paths) -> dict[str, Any]:
    """The unmutated safety package's kernel stamp (``ippo_ctrl.safety._jit.package_stamp``, from the copy)
    and :func:`kernel_callers`."""
    pristine = subprocess.run(
        [PYTHON, "-c", "from ippo_ctrl.safety import _jit; print(_jit.package_stamp())"], cwd=paths.tree,
        env=base_env(paths), capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    return {"pristine": pristine, "callers": kernel_callers(paths.tree)}


def changed_lines(diff: str) -> tuple[str, str]:
    """The original and the mutated line of a one-line mutant's diff, stripped."""
    lines = diff.split("\n")
    before = [d[1:].strip() for d in lines if d.startswith("-") and not d.startswith("---")]
    after = [d[1:].strip() for d in lines if d.startswith("+") and not d.startswith("+++")]
    return " / ".join(before), " / ".join(after)


def equivalent_verdict(survivor: dict[str, Any]) -> bool:
    """Whether a survivor is judged equivalent."""
    return survivor["verdict"] is not None and survivor["verdict"][0] == "equivalent"


def _figures(counts: dict[str, int], equivalent: int) -> dict[str, Any]:
    """Run, score (killed and timeouts over run) and the score without the survivors judged equivalent."""
    run = counts["killed"] + counts["timeouts"] + counts["survived"]
    killed = counts["killed"] + counts["timeouts"]
    return {
        "run": run,
        "score": round(killed / run, 4) if run else None,
        "score_without_equivalent": round(killed / (run - equivalent), 4) if run - equivalent else None,
    }


def summarise(module: Module, paths: Paths) -> dict[str, Any] | None:
    """The module's figures and survivors from its files' sessions, or None when it has none yet."""
    files = present(module, paths)
    if not files:
        return {"files": list(module.files), "missing": "none of its files is in the checkout the copy was made of"}
    if not any(session_path(paths, f).exists() for f in files):
        return None
    runs_path = module_meta(paths, module)
    counts = dict.fromkeys(("killed", "timeouts", "survived", "incompetent", "not_run"), 0)
    generated, skipped_operator, skipped_function, survivors = 0, 0, 0, []
    per_file, times, code = {}, [], []
    for file in files:
        if not session_path(paths, file).exists():
            continue
        meta = json.loads(session_path(paths, file).with_suffix(".json").read_text())
        times += meta["times"].values()
        code.append({"file": file, **meta["code"]})
        defs = definitions((paths.pristine / file).read_text())
        mine = dict.fromkeys(counts, 0)
        with use_db(str(session_path(paths, file)), WorkDB.Mode.open) as db:
            results = dict(db.results)
            for item in db.work_items:
                generated += 1
                result = results.get(item.job_id)
                m = item.mutations[0]
                if result is None:
                    mine["not_run"] += 1
                elif result.worker_outcome == WorkerOutcome.SKIPPED:
                    skipped_operator += result.output == "operator not run"
                    skipped_function += result.output != "operator not run"
                elif result.worker_outcome != WorkerOutcome.NORMAL or result.test_outcome == TestOutcome.INCOMPETENT:
                    mine["incompetent"] += 1
                elif result.test_outcome == TestOutcome.SURVIVED:
                    mine["survived"] += 1
                    line = m.start_pos[0]
                    survivors.append({
                        "file": file, "line": line, "function": where(defs, line)[0], "operator": m.operator_name,
                        "diff": [d for d in (result.diff or "").split("\n") if d.startswith(("-", "+"))
                                 and not d.startswith(("---", "+++"))],
                        "verdict": verdict(file, result.diff or ""),
                    })  # fmt: skip
                elif result.output == "timeout":
                    mine["timeouts"] += 1
                else:
                    mine["killed"] += 1
        for key, value in mine.items():
            counts[key] += value
        file_equivalent = sum(1 for v in survivors if v["file"] == file and equivalent_verdict(v))
        per_file[file] = {**mine, **_figures(mine, file_equivalent)}
    equivalent = sum(1 for v in survivors if equivalent_verdict(v))
    survivors.sort(key=lambda v: (v["file"], v["line"], v["operator"]))
    figures = _figures(counts, equivalent)
    return {
        "files": list(files),
        "missing_files": [f for f in module.files if f not in files],
        "runs": json.loads(runs_path.read_text()) if runs_path.exists() else [],
        "mutants": {
            "generated": generated,
            "operator_not_run": skipped_operator,
            "function_not_run": skipped_function,
            "selected": generated - skipped_operator - skipped_function,
            "run": figures["run"],
            **counts,
        },
        "score": figures["score"],
        "score_without_equivalent": figures["score_without_equivalent"],
        "equivalent": equivalent,
        "per_file": per_file,
        "mutant_wall_s": round(sum(t[0] for t in times), 1),
        "recompiled": {k: sum(1 for t in times if t[1] == k) for k in ("none", "kernels", "all")},
        "carried_over": sum(1 for t in times if t[2] == "carried over"),
        "code": code,
        "skipped_functions": dict(module.skip),
        "survivors": survivors,
    }


def write_report(paths: Paths, tree_state: dict[str, Any], note: str = "") -> dict[str, Any]:
    """``mutation.json`` from every session (keeping each module's ``before`` of an earlier write)."""
    old = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    modules = {}
    for module in MODULES:
        summary = summarise(module, paths)
        earlier = old.get("modules", {}).get(module.name)
        if summary is None or (summary["mutants"]["run"] == 0 and earlier and earlier["mutants"]["run"]):
            if earlier is not None:  # its sessions are gone (a new work copy): keep what was measured
                modules[module.name] = earlier
            continue
        before = old.get("modules", {}).get(module.name, {}).get("before")
        if before is not None:
            summary["before"] = before
        modules[module.name] = summary
    report = {
        "what": "cosmic-ray mutation testing of the safety layer, smoother, controller and score (issue 25); "
        "score = killed (timeouts included) / run; see benchmarks/mutation.py",
        "tool": f"cosmic-ray {importlib.metadata.version('cosmic-ray')}",
        "operators": OPERATORS.pattern,
        "machine": machine(cpu_model=True),
        "copy": tree_state,
        "written": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "note": note or old.get("note", ""),
        "modules": modules,
    }  # fmt: skip
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(report, indent=2) + "\n")
    return report


def rerun_survivors(paths: Paths, names: set[str], keep_before: bool) -> None:
    """Mark each module's survivors (and timeouts: the machine's load may have caused them) to run again;
    with ``keep_before``, first keep its figures as ``before`` in mutation.json (the tests to kill them are
    in)."""
    report = json.loads(RESULTS.read_text())
    for module in MODULES:
        if module.name not in names or module.name not in report["modules"]:
            continue
        entry = report["modules"][module.name]
        if keep_before:
            entry.setdefault("before", {k: entry[k] for k in ("mutants", "score", "per_file", "survivors")})
        for file in present(module, paths):
            if not session_path(paths, file).exists():
                continue
            with use_db(str(session_path(paths, file)), WorkDB.Mode.open) as db:
                again = [
                    job_id
                    for job_id, result in db.results
                    if result.worker_outcome == WorkerOutcome.NORMAL
                    and (result.test_outcome == TestOutcome.SURVIVED or result.output == "timeout")
                ]
                # cosmic-ray has no public call that drops one result: its SQLAlchemy session does
                with db._session_maker.begin() as session:
                    session.query(WorkResultStorage).filter(WorkResultStorage.job_id.in_(again)).delete()
    RESULTS.write_text(json.dumps(report, indent=2) + "\n")


def count(paths: Paths, tree_state: dict[str, Any]) -> None:
    """Print the mutants per module, selected and not."""
    for module in MODULES:
        for file in present(module, paths):
            open_session(paths, module, file, tree_state)
        summary = summarise(module, paths)
        print(f"{module.name:20s} {summary and summary.get('mutants', summary)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--modules", nargs="+", choices=[m.name for m in MODULES], help="default: all, in order")
    parser.add_argument("--work", type=Path, default=Path("/tmp/ippo-mutation"))
    parser.add_argument("--fresh", action="store_true", help="remake the copy (sessions of unchanged files stay)")
    parser.add_argument("--fresh-sessions", action="store_true", help="and drop every session")
    parser.add_argument("--budget-min", type=float, default=90.0, help="start no mutant after this many minutes")
    parser.add_argument("--count", action="store_true", help="print the mutant counts, run nothing")
    parser.add_argument("--report", action="store_true", help="only rewrite mutation.json from the sessions")
    parser.add_argument(
        "--rerun-survivors",
        action="store_true",
        help="run the survivors again: after new tests (keeps 'before'), or with --existing-tests-only after "
        "a module's tests changed",
    )
    parser.add_argument(
        "--existing-tests-only", action="store_true", help="leave out tests/test_mutants_*.py (the 'before' run)"
    )
    parser.add_argument("--note", default="", help="a note stored in mutation.json")
    args = parser.parse_args()
    paths = Paths(args.work)
    chosen = [m for m in MODULES if args.modules is None or m.name in args.modules]
    tree_state = prepare(paths, args.fresh or args.fresh_sessions, args.fresh_sessions)
    if args.count:
        count(paths, tree_state)
        return
    if args.rerun_survivors:
        rerun_survivors(paths, {m.name for m in chosen}, keep_before=not args.existing_tests_only)
    if not args.report:
        deadline = time.monotonic() + 60.0 * args.budget_min
        stamps = kernel_stamps(paths)
        loads = [load_average()]
        for module in (m for m in chosen if present(m, paths)):
            finished = run_module(module, paths, deadline, stamps, tree_state, args.existing_tests_only)
            loads.append(load_average())
            write_report(paths, tree_state, args.note)
            if not finished:
                print(f"budget spent in {module.name}; run again to resume", flush=True)
                break
        print(f"load averages (1, 5, 15 min) during the run: {loads}", flush=True)
    report = write_report(paths, tree_state, args.note)
    for name, entry in report["modules"].items():
        print(f"{name:20s} score {entry['score']} {entry['mutants']}")


if __name__ == "__main__":
    main()
