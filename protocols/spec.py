"""Protocol files: TOML in, validated frozen dataclasses out (no ``eval``, no free-form strings run as code).

A protocol says which methods (with setting overrides) run on which seeds, with which budget, and how the
runner evaluates them. Schema (every key but ``name``, ``seeds``, ``[budget]`` and ``[methods]`` has a
default)::

    name = "quick"
    description = "every method, one seed"
    task = "T"                                # what every method is trained for
    seeds = [0]
    methods_module = "mypkg.mymethods"        # optional (or a list): methods of your own, beside the suite's

    [budget]
    total_steps = 200_000                     # environment steps per trial, the same for every method
    stage_steps = { A1 = 50_000, A2 = 50_000, T = 100_000 }   # curriculum methods; must sum to total

    [eval]
    interval = 10_000                         # environment steps between two evaluations
    episodes = 20
    task = "T"
    delta = 0.005                             # metres: 0.5 cm, the paper's nominal threshold
    seed = 10_000                             # episodes are seeded seed, seed+1, ... for every method

    [cost]
    steps_per_second = 150.0                  # assumed training throughput of one trial on one core
    steps_per_second_fp32 = 40.0              # optional: the same on a CPU without native bf16

    [methods.tatd_her]                        # one table per method, in the figure's order
    [methods.her]
    her_k = 4                                 # overrides of the method's Config
    [methods.her_per_cube]                    # an arm: a registered method under its own label
    method = "her"
    relabel = "per_cube"
    [methods.my_method]                       # a method of mypkg.mymethods' METHODS

    [shared]                                  # optional: settings every method takes alike (a fair comparison)
    relabel = "per_cube"                      #   a method's own table may not set them again, and one
    [methods.ppo]                             #   that cannot take them says so in its table:
    shared = false

``methods_module`` names modules whose ``METHODS`` are added to the registry (``methods.add_methods``) when
the protocol is validated, so that the file alone says where every one of its methods comes from.

Every problem is reported as one line ``FILE: KEY: PROBLEM`` by :class:`ProtocolError`.
"""

from __future__ import annotations

import importlib
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from envs import NOMINAL_DELTA  # the paper's 0.5 cm, the default of ``eval.delta``: one value, the envs'

SHIPPED_DIR = Path(__file__).resolve().parent
"""Where the shipped protocols (any protocols/NAME.toml) live; ``tatd run quick`` finds ``quick.toml`` here."""


class ProtocolError(ValueError):
    """A protocol problem, rendered as one line naming the file, the key and the problem."""

    def __init__(self, path: str | Path, key: str, problem: str) -> None:
        super().__init__(f"{path}: {key}: {problem}")
        self.path = str(path)
        self.key = key
        self.problem = problem


@dataclass(frozen=True)
class BudgetSpec:
    """How long every trial trains."""

    total_steps: int
    """Environment steps per trial, the same for every method."""
    stage_steps: Mapping[str, int] = field(default_factory=lambda: MappingProxyType({}))
    """Per-stage steps for curriculum methods (``A1``, ``A2``, ``T``); sums to ``total_steps`` when set."""


@dataclass(frozen=True)
class EvalSpec:
    """How the runner evaluates every trial at each checkpoint."""

    interval: int
    """Environment steps between two evaluations (``Budget.eval_interval``)."""
    episodes: int = 20
    """Evaluation episodes per checkpoint."""
    task: str = "T"
    """Task (or env id) the reported success is measured on."""
    delta: float = NOMINAL_DELTA
    """Success threshold in metres for the reported success."""
    seed: int = 10_000
    """Episode ``i`` of every evaluation is reset with seed ``seed + i``: every method sees the same ones."""


@dataclass(frozen=True)
class MethodSpec:
    """One method of a protocol."""

    name: str
    """Name of the row in results and figures: the registry name, or an arm's own label."""
    overrides: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    """Settings that replace the method's ``Config`` defaults."""
    base: str = ""
    """Registry name (``methods.REGISTRY``) of an arm, a table ``[methods.LABEL]`` with ``method = "NAME"``
    (e.g. one method with a lever switched on, beside the method as it is); empty: ``name`` is it."""

    @property
    def registry_name(self) -> str:
        """The registry name of the method the row runs."""
        return self.base or self.name


@dataclass(frozen=True)
class Protocol:
    """A validated protocol file."""

    name: str
    """Protocol name; the default results folder is ``results/local/<name>``."""
    path: str
    """The file it was read from."""
    methods: tuple[MethodSpec, ...]
    """Methods in the order the report shows them."""
    seeds: tuple[int, ...]
    """Training seeds; every method runs every seed."""
    budget: BudgetSpec
    """Training budget of every trial."""
    eval: EvalSpec
    """Evaluation settings of every trial."""
    task: str = "T"
    """What every method is trained for."""
    description: str = ""
    """One line for people."""
    steps_per_second: float = 150.0
    """Cost-model assumption: environment steps per second of one trial on one core (with its updates), on a
    CPU that computes bf16 natively (``methods.core.native_bf16``) where the trials' update runs in bf16."""
    steps_per_second_fp32: float | None = None
    """The same on a CPU without native bf16, where the update runs in fp32 (several times slower: 92 against
    440 for ``paper_recipe``); ``None``: not measured, and the estimate says so."""
    methods_modules: tuple[str, ...] = ()
    """Modules of methods of one's own (``methods_module``), added to the registry beside the suite's."""

    def method(self, name: str) -> MethodSpec:
        """The method called ``name``."""
        for spec in self.methods:
            if spec.name == name:
                return spec
        raise KeyError(name)


_TOP_KEYS = {"name", "description", "task", "seeds", "budget", "eval", "cost", "methods", "methods_module", "shared"}
_BUDGET_KEYS = {"total_steps", "stage_steps"}
_EVAL_KEYS = {"interval", "episodes", "task", "delta", "seed"}
_COST_KEYS = {"steps_per_second", "steps_per_second_fp32"}

MethodChecker = Callable[[str, Mapping[str, Any]], None]
"""``check(name, overrides)`` raises ``ValueError`` (or ``KeyError``) for an unknown method or setting."""


def registry_checker(module_name: str = "methods") -> MethodChecker:
    """A checker that builds each method with ``module.make_method(name, overrides)``."""

    def check(name: str, overrides: Mapping[str, Any]) -> None:
        module = importlib.import_module(module_name)
        registry = getattr(module, "REGISTRY", None)
        if registry is None:
            raise ValueError(f"{module_name}.REGISTRY does not exist yet: no method can run")
        if name not in registry:
            raise ValueError(
                f"unknown method {name!r}; known: {', '.join(registry)} (a method of your own: its module as "
                "methods_module in the protocol, or tatd run --methods-module)"
            )
        module.make_method(name, overrides)

    return check


def shipped(name: str) -> list[Path]:
    """The shipped protocol files ``NAME.toml`` in ``protocols/`` or a folder of it (``reference/``), top first."""
    return sorted(SHIPPED_DIR.rglob(f"{name}.toml"), key=lambda p: (len(p.parts), p)) if name else []


def resolve_path(path_or_name: str | Path) -> Path:
    """A protocol file: an existing path, or the name of a shipped protocol (``quick`` -> quick.toml,
    ``her_fetchpush`` -> reference/her_fetchpush.toml; a top-level file wins over a folder's)."""
    path = Path(path_or_name)
    if path.exists():
        return path
    found = shipped(path.name.removesuffix(".toml")) if path.parent == Path(".") else []
    top = [p for p in found if p.parent == SHIPPED_DIR]
    if top or len(found) == 1:
        return (top or found)[0]
    if found:
        names = ", ".join(str(p.relative_to(SHIPPED_DIR)) for p in found)
        raise FileNotFoundError(f"{path}: several shipped protocols have this name ({names}): give the path")
    raise FileNotFoundError(f"{path}: no such protocol file (shipped: see protocols/*.toml, protocols/*/*.toml)")


def load_protocol(path_or_name: str | Path, check_method: MethodChecker | None = None) -> Protocol:
    """Read and validate a protocol file; ``check_method`` validates method names and overrides.

    :raises ProtocolError: for every problem, naming the file and the key.
    """
    path = resolve_path(path_or_name)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ProtocolError(path, "(file)", f"not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ProtocolError(path, "(file)", f"not UTF-8 text: {exc}") from None
    return parse_protocol(raw, path, check_method)


def parse_protocol(raw: Mapping[str, Any], path: str | Path, check_method: MethodChecker | None = None) -> Protocol:
    """Validate a parsed TOML document (see the module docstring for the schema)."""
    _no_unknown(raw, _TOP_KEYS, "", path)
    name = _get(raw, "name", str, path, "")
    if not name or "/" in name or name.startswith("."):
        raise ProtocolError(path, "name", f"must be a plain non-empty name, got {name!r}")
    description = _get(raw, "description", str, path, "", default="")
    task = _get(raw, "task", str, path, "", default="T")

    seeds_raw = raw.get("seeds")
    if seeds_raw is None:
        raise ProtocolError(path, "seeds", "missing (a list of integers)")
    if not isinstance(seeds_raw, list) or not all(_is_int(s) for s in seeds_raw):
        raise ProtocolError(path, "seeds", f"must be a list of integers, got {seeds_raw!r}")
    seeds = tuple(int(s) for s in seeds_raw)
    check_seeds(seeds, path, "seeds")

    budget = _parse_budget(_table(raw, "budget", path, required=True), path)
    evaluation = _parse_eval(_table(raw, "eval", path, required=False), budget.total_steps, path)
    cost_raw = _table(raw, "cost", path, required=False)
    _no_unknown(cost_raw, _COST_KEYS, "cost.", path)
    sps = _get(cost_raw, "steps_per_second", float, path, "cost.", default=150.0)
    if not sps > 0:
        raise ProtocolError(path, "cost.steps_per_second", f"must be positive, got {sps}")
    sps_fp32 = _get(cost_raw, "steps_per_second_fp32", float, path, "cost.", default=None)
    if sps_fp32 is not None and not sps_fp32 > 0:
        raise ProtocolError(path, "cost.steps_per_second_fp32", f"must be positive, got {sps_fp32}")
    modules = _parse_modules(raw.get("methods_module", []), path)
    if check_method is not None:
        load_methods_modules(modules, path, "methods_module")
    shared = _parse_shared(raw, path)
    methods = _parse_methods(_table(raw, "methods", path, required=True), path, check_method, shared)
    if check_method is not None:  # a run: the envs must exist (after the methods, whose modules may add some)
        from envs import gym_id

        for key, value in (("task", task), ("eval.task", evaluation.task)):
            try:
                gym_id(value)
            except ValueError as exc:
                raise ProtocolError(path, key, str(exc)) from None

    return Protocol(
        name=name,
        path=str(path),
        methods=methods,
        seeds=seeds,
        budget=budget,
        eval=evaluation,
        task=task,
        description=description,
        steps_per_second=float(sps),
        steps_per_second_fp32=None if sps_fp32 is None else float(sps_fp32),
        methods_modules=modules,
    )


def _parse_modules(value: Any, path: str | Path) -> tuple[str, ...]:
    names = [value] if isinstance(value, str) else value
    if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names):
        raise ProtocolError(path, "methods_module", f"must be a module name or a list of them, got {value!r}")
    return tuple(dict.fromkeys(names))


def load_methods_modules(modules: Sequence[str], path: str | Path, key: str) -> None:
    """Add each module's methods to the registry (``methods.add_methods``); a problem is a
    :class:`ProtocolError` naming ``key``."""
    if not modules:
        return
    from methods import MethodsModuleError, add_methods

    for module in modules:
        try:
            add_methods(module)
        except MethodsModuleError as exc:
            raise ProtocolError(path, key, str(exc)) from None


def _parse_budget(raw: Mapping[str, Any], path: str | Path) -> BudgetSpec:
    _no_unknown(raw, _BUDGET_KEYS, "budget.", path)
    total = _positive_int(raw, "total_steps", path, "budget.")
    stages_raw = _table(raw, "stage_steps", path, required=False, prefix="budget.")
    stages = {stage: _positive_int(stages_raw, stage, path, "budget.stage_steps.") for stage in stages_raw}
    if stages and sum(stages.values()) != total:
        raise ProtocolError(
            path,
            "budget.stage_steps",
            f"sums to {sum(stages.values())} but budget.total_steps is {total} "
            "(every method must get the same number of environment steps)",
        )
    return BudgetSpec(total, MappingProxyType(stages))


def _parse_eval(raw: Mapping[str, Any], total: int, path: str | Path) -> EvalSpec:
    _no_unknown(raw, _EVAL_KEYS, "eval.", path)
    interval = _positive_int(raw, "interval", path, "eval.", default=max(1, total // 10))
    if interval > total:
        raise ProtocolError(path, "eval.interval", f"{interval} exceeds budget.total_steps {total}")
    episodes = _positive_int(raw, "episodes", path, "eval.", default=20)
    task = _get(raw, "task", str, path, "eval.", default="T")
    delta = _get(raw, "delta", float, path, "eval.", default=NOMINAL_DELTA)
    if not delta > 0:
        raise ProtocolError(path, "eval.delta", f"must be positive (metres), got {delta}")
    from envs import seeds as seed_ranges

    seed = _get(raw, "seed", int, path, "eval.", default=seed_ranges.PROTOCOL_EVAL)
    try:
        seed_ranges.check_eval(seed, episodes)
    except ValueError as exc:
        raise ProtocolError(path, "eval.seed", str(exc)) from None
    return EvalSpec(interval, episodes, task, float(delta), seed)


def _parse_methods(
    raw: Mapping[str, Any],
    path: str | Path,
    check_method: MethodChecker | None,
    shared: Mapping[str, Any] | None = None,
) -> tuple[MethodSpec, ...]:
    """The ``[methods.NAME]`` tables, each with the ``[shared]`` settings first unless it says ``shared =
    false``; a table that sets a shared setting again is refused (shared means the same for every method)."""
    if not raw:
        raise ProtocolError(path, "methods", "no method: add at least one [methods.NAME] table")
    methods: list[MethodSpec] = []
    for name, table in raw.items():
        key = f"methods.{name}"
        if not isinstance(table, dict):
            raise ProtocolError(path, key, f"must be a table of setting overrides, got {table!r}")
        overrides = dict(table)
        base = overrides.pop("method", "")
        if not isinstance(base, str) or (("method" in table) and not base):
            raise ProtocolError(path, f"{key}.method", f"must name a registered method, got {base!r}")
        overrides = _with_shared(overrides, shared or {}, path, key)
        if check_method is not None:
            try:
                check_method(base or name, overrides)
            except (ValueError, KeyError, TypeError) as exc:
                raise ProtocolError(path, key, _one_line(exc)) from None
        methods.append(MethodSpec(name, MappingProxyType(overrides), base if base != name else ""))
    return tuple(methods)


def _parse_shared(raw: Mapping[str, Any], path: str | Path) -> dict[str, Any]:
    shared = _table(raw, "shared", path, required=False)
    for reserved in ("method", "shared"):
        if reserved in shared:
            raise ProtocolError(path, f"shared.{reserved}", "is a method table's own key, not a setting to share")
    return shared


def _with_shared(overrides: dict[str, Any], shared: Mapping[str, Any], path: str | Path, key: str) -> dict[str, Any]:
    """A method table's overrides after the ``[shared]`` settings, unless the table says ``shared = false``."""
    takes = overrides.pop("shared", True)
    if not isinstance(takes, bool):
        raise ProtocolError(path, f"{key}.shared", f"must be true or false, got {takes!r}")
    if not shared:
        if not takes:
            raise ProtocolError(path, f"{key}.shared", "there is no [shared] setting to leave")
        return overrides
    if not takes:
        return overrides
    again = sorted(set(shared) & set(overrides))
    if again:
        problem = "also set in [shared]: a shared setting is the same for every method"
        raise ProtocolError(path, f"{key}.{again[0]}", problem)
    return {**shared, **overrides}


def check_seeds(seeds: tuple[int, ...], path: str | Path, key: str) -> None:
    """Raise :class:`ProtocolError` for an empty, negative or duplicate seed list."""
    if not seeds:
        raise ProtocolError(path, key, "empty seed list")
    duplicates = sorted({s for s in seeds if seeds.count(s) > 1})
    if duplicates:
        raise ProtocolError(path, key, f"duplicate seeds {duplicates}")
    from envs import seeds as seed_ranges

    outside = [s for s in seeds if s not in seed_ranges.TRAIN]
    if outside:
        raise ProtocolError(
            path,
            key,
            f"training seeds must lie in [{seed_ranges.TRAIN.start}, {seed_ranges.TRAIN.stop}), got {outside} "
            "(the others are evaluation and demonstration seeds)",
        )


def _one_line(exc: BaseException) -> str:
    text = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
    return " ".join(str(text).split())


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _no_unknown(table: Mapping[str, Any], known: set[str], prefix: str, path: str | Path) -> None:
    for key in table:
        if key not in known:
            raise ProtocolError(path, f"{prefix}{key}", f"unknown key (known: {', '.join(sorted(known))})")


def _table(raw: Mapping[str, Any], key: str, path: str | Path, *, required: bool, prefix: str = "") -> dict[str, Any]:
    value = raw.get(key)
    if value is None:
        if required:
            raise ProtocolError(path, f"{prefix}{key}", "missing table")
        return {}
    if not isinstance(value, dict):
        raise ProtocolError(path, f"{prefix}{key}", f"must be a table, got {value!r}")
    return value


def _get(
    raw: Mapping[str, Any],
    key: str,
    kind: type,
    path: str | Path,
    prefix: str,
    default: Any = ...,
) -> Any:
    if key not in raw:
        if default is ...:
            raise ProtocolError(path, f"{prefix}{key}", "missing")
        return default
    value = raw[key]
    if kind is float and _is_int(value):
        value = float(value)
    ok = _is_int(value) if kind is int else isinstance(value, kind)
    if not ok:
        raise ProtocolError(path, f"{prefix}{key}", f"must be {kind.__name__}, got {value!r}")
    return value


def _positive_int(raw: Mapping[str, Any], key: str, path: str | Path, prefix: str, default: int | None = None) -> int:
    if key not in raw and default is not None:
        return default
    value = _get(raw, key, int, path, prefix)
    if value <= 0:
        raise ProtocolError(path, f"{prefix}{key}", f"must be a positive integer, got {value}")
    return int(value)
