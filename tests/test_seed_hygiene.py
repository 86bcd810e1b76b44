"""No test tunes on the evaluation protocol's seeds: the benchmarks' and model cards' figures are measured there.

Seed ranges (``ippo_ctrl.training.rl.evaluate``): training below ``TRAINING_SEEDS_END`` (2**31); the protocol's
evaluation seeds ``EVAL_SEED_BASE`` .. ``EVAL_SEED_BASE + PROTOCOL_EPISODES - 1`` (the closed-loop benchmark
scores the first 200 of them); validation from ``VALIDATION_SEED_BASE``. A regression scene in a test belongs
to the validation (or training) range. The scan reads every ``tests/*.py`` and reports:

* a use of the name ``EVAL_SEED_BASE``;
* a number in the evaluation range: a literal, a constant expression (``2**31 + 12_345``), or digits inside a
  string or a comment (a CLI argument, a docstring that names the scene);
* an ``EvalConfig`` without ``seed=`` (its default is the protocol's first seed) handed to ``evaluate``,
  ``run_episodes`` or ``rank_snapshots``, directly or through a name, and ``evaluate(policy)`` without a config.

:data:`ALLOWED` names the few protocol tests that check the evaluation seeds themselves, each with the reason.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path
from typing import NamedTuple

from ippo_ctrl.training.rl.evaluate import (
    EVAL_SEED_BASE,
    PROTOCOL_EPISODES,
    TRAINING_SEEDS_END,
    VALIDATION_SEED_BASE,
    EvalConfig,
)

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
EVALUATION = range(EVAL_SEED_BASE, EVAL_SEED_BASE + PROTOCOL_EPISODES)
#: Names whose value a constant expression may use.
KNOWN = {"TRAINING_SEEDS_END": TRAINING_SEEDS_END, "VALIDATION_SEED_BASE": VALIDATION_SEED_BASE}
#: The calls that run episodes on an EvalConfig's seeds.
RUNNERS = ("evaluate", "run_episodes", "rank_snapshots")

#: (file, test function, rule) -> why this test may use the protocol's seeds.
ALLOWED = {
    ("tests/test_shipped_policies.py", "test_model_card_figures_reproduce", "EvalConfig without seed="): (
        "reproduces the model cards' figures, which the protocol measures on its own seeds"
    ),
    ("tests/test_cli.py", "test_select_ranks_a_runs_snapshots_on_validation_seeds", "EVAL_SEED_BASE"): (
        "checks that `ippo-ctrl select` refuses to choose among snapshots on the protocol's seeds"
    ),
}


class Finding(NamedTuple):
    path: str
    line: int
    function: str
    rule: str
    text: str


def _constant(node: ast.AST) -> int | None:
    """The integer value of a constant expression of ints and :data:`KNOWN` names, else None."""
    if isinstance(node, ast.Constant) and isinstance(node.value, int) and not isinstance(node.value, bool):
        return node.value
    if isinstance(node, ast.Name):
        return KNOWN.get(node.id)
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        value = _constant(node.operand)
        return None if value is None else -value
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add | ast.Sub | ast.Mult | ast.Pow):
        left, right = _constant(node.left), _constant(node.right)
        if left is None or right is None or (isinstance(node.op, ast.Pow) and not 0 <= right <= 64):
            return None
        ops = {ast.Add: int.__add__, ast.Sub: int.__sub__, ast.Mult: int.__mul__, ast.Pow: int.__pow__}
        return ops[type(node.op)](left, right)
    return None


def _call_name(node: ast.Call) -> str:
    func = node.func
    return func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else ""


def _unseeded_config(node: ast.AST) -> bool:
    return (
        isinstance(node, ast.Call)
        and _call_name(node) == "EvalConfig"
        and not any(k.arg == "seed" or k.arg is None for k in node.keywords)
    )


def scan(source: str, path: str) -> list[Finding]:
    """Every use of an evaluation seed in one test file's ``source`` (see the module docs)."""
    tree = ast.parse(source)
    lines = source.splitlines()
    owner: dict[int, str] = {}  # line -> enclosing top-level function or class
    for top in tree.body:
        if isinstance(top, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            for line in range(top.lineno, (top.end_lineno or top.lineno) + 1):
                owner[line] = top.name
    found: set[Finding] = set()

    def report(line: int, rule: str) -> None:
        found.add(Finding(path, line, owner.get(line, "<module>"), rule, lines[line - 1].strip()))

    unseeded: set[str] = set()  # names bound to an EvalConfig without seed=
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and _unseeded_config(node.value):
            unseeded.update(t.id for t in node.targets if isinstance(t, ast.Name))
    for node in ast.walk(tree):
        name = node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else ""
        if name == "EVAL_SEED_BASE":  # a use (its import alone runs nothing)
            report(node.lineno, "EVAL_SEED_BASE")
        if isinstance(node, ast.expr) and not isinstance(node, ast.Constant | ast.Name):
            value = _constant(node)
            if value is not None and value in EVALUATION:
                report(node.lineno, "an evaluation seed")
        if isinstance(node, ast.Call) and _call_name(node) in RUNNERS:
            args = [*node.args, *(k.value for k in node.keywords)]
            if any(_unseeded_config(a) or (isinstance(a, ast.Name) and a.id in unseeded) for a in args):
                report(node.lineno, "EvalConfig without seed=")
            elif (
                _call_name(node) == "evaluate" and len(node.args) < 2 and "config" not in {k.arg for k in node.keywords}
            ):
                report(node.lineno, "evaluate without a config")
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type in (tokenize.NUMBER, tokenize.STRING, tokenize.COMMENT):
            for digits in re.findall(r"(?<![\w.])\d[\d_]*(?![\w.])", tok.string):
                if int(digits.replace("_", "")) in EVALUATION:
                    report(tok.start[0], "an evaluation seed")
    return sorted(found)


def all_findings() -> list[Finding]:
    out = []
    for file in sorted(TESTS.glob("*.py")):
        if file.name == Path(__file__).name:  # this file names the range it polices
            continue
        out += scan(file.read_text(), str(file.relative_to(ROOT)))
    return out


def test_the_seed_ranges_do_not_overlap() -> None:
    validation = range(VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + PROTOCOL_EPISODES)
    assert EVALUATION.start >= TRAINING_SEEDS_END and validation.start >= TRAINING_SEEDS_END
    assert validation.start >= EVALUATION.stop or validation.stop <= EVALUATION.start
    assert EvalConfig().seed == EVAL_SEED_BASE  # what an EvalConfig without seed= runs on


def test_no_test_uses_an_evaluation_seed() -> None:
    findings = all_findings()
    offending = [f for f in findings if (f.path, f.function, f.rule) not in ALLOWED]
    assert not offending, "tests on the evaluation protocol's seeds (use VALIDATION_SEED_BASE + k):\n" + "\n".join(
        f"{f.path}:{f.line} ({f.function}): {f.rule}: {f.text}" for f in offending
    )
    used = {(f.path, f.function, f.rule) for f in findings}
    stale = [key for key in ALLOWED if key not in used]
    assert not stale, f"ALLOWED entries that match nothing any more (remove them): {stale}"


def test_the_scan_finds_each_kind_of_use() -> None:
    source = '''
from ippo_ctrl.training.rl.evaluate import EVAL_SEED_BASE, TRAINING_SEEDS_END


def test_a():
    scene = scene_for_seed(EVAL_SEED_BASE + 170)
    scene = scene_for_seed(2147496163)
    other = scene_for_seed(2**31 + 12_345)
    third = scene_for_seed(TRAINING_SEEDS_END + 12_400)


def test_b():
    """Seed 2147496405 of the protocol."""
    main(["eval", "--seed", "2147496000"])  # 2147496001 too
    evaluate(policy, EvalConfig(episodes=4))
    config = EvalConfig(episodes=2)
    run_episodes(policy, config)
    evaluate(policy)


def test_clean():
    evaluate(policy, EvalConfig(episodes=4, seed=VALIDATION_SEED_BASE))
    scene_for_seed(VALIDATION_SEED_BASE + 3)
    scene_for_seed(1008)
    eval_env_kwargs(policy, EvalConfig())
'''
    found = scan(source, "x.py")
    assert {(f.function, f.rule) for f in found} == {
        ("test_a", "EVAL_SEED_BASE"),
        ("test_a", "an evaluation seed"),
        ("test_b", "an evaluation seed"),
        ("test_b", "EvalConfig without seed="),
        ("test_b", "evaluate without a config"),
    }
    assert sorted(f.line for f in found if f.rule == "an evaluation seed") == [7, 8, 9, 13, 14]
    assert sorted(f.line for f in found if f.rule == "EvalConfig without seed=") == [15, 17]
