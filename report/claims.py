"""The paper's claims, checked against measured results: each is reproduced, not reproduced, or not
checkable (a method it needs has no finished trial)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from report.stats import Aggregate, Estimate

SOLVED = 0.5
"""Mean final success at or above which a method counts as succeeding on T."""
FAILED = 0.1
"""Mean final success at or below which a method counts as failing on T."""


@dataclass(frozen=True)
class Claim:
    """One claim of the paper and what the measurements say."""

    text: str
    """The claim, in the paper's words where possible."""
    status: str
    """``reproduced``, ``not reproduced`` or ``not checkable``."""
    evidence: str
    """The numbers behind the verdict."""


def _pct(x: float) -> str:
    return f"{100 * x:.1f}%"


def check_claims(
    aggregates: Mapping[str, Aggregate],
    improvement: Mapping[str, Estimate],
    configs: Mapping[str, Mapping[str, Any]],
    reference: str = "tatd_her",
    compared: Sequence[str] = (),
) -> list[Claim]:
    """Check the three claims of the paper's Fig. 1(d) paragraph.

    :param aggregates: per method, mean and IQM of final success (finished trials).
    :param improvement: P(reference > method) per other method.
    :param configs: resolved config of each method (to check that the reference uses no demonstrations).
    :param compared: every method of the store, finished or not: "the best among the compared methods" is not
        checkable while one of them has no finished trial (default: the methods of ``aggregates``).
    """
    return [
        _best(aggregates, improvement, reference, compared),
        _ablations(aggregates, reference),
        _no_demos(aggregates, configs, reference),
    ]


def _best(
    aggregates: Mapping[str, Aggregate], improvement: Mapping[str, Estimate], ref: str, compared: Sequence[str]
) -> Claim:
    text = "TATD-HER shows the best performance among the compared methods"
    others = [m for m in aggregates if m != ref]
    if ref not in aggregates or not others:
        return Claim(text, "not checkable", f"needs finished trials of {ref} and at least one other method")
    unfinished = [m for m in compared if m not in aggregates]
    if unfinished:
        return Claim(text, "not checkable", f"no finished trial of {', '.join(unfinished)} yet")
    mine = aggregates[ref].iqm.value
    best_other = max(others, key=lambda m: aggregates[m].iqm.value)
    weakest = min(others, key=lambda m: improvement[m].value if m in improvement else 0.0)
    p = improvement[weakest].value if weakest in improvement else float("nan")
    ok = mine > aggregates[best_other].iqm.value and p > 0.5
    evidence = (
        f"IQM {_pct(mine)} for {ref} vs {_pct(aggregates[best_other].iqm.value)} for the best other method "
        f"({best_other}); lowest P({ref} > X) = {p:.2f} (X = {weakest})"
    )
    return Claim(text, "reproduced" if ok else "not reproduced", evidence)


def _ablations(aggregates: Mapping[str, Aggregate], ref: str) -> Claim:
    text = "TATD and HER are both crucial: both ablations (without TATD, without HER) fail"
    needed = [ref, "tatd_her_no_tatd", "tatd_her_no_her"]
    missing = [m for m in needed if m not in aggregates]
    if missing:
        return Claim(text, "not checkable", f"no finished trial of {', '.join(missing)}")
    full = aggregates[ref].mean.value
    ablated = {m: aggregates[m].mean.value for m in needed[1:]}
    ok = full >= SOLVED and all(v <= FAILED for v in ablated.values())
    evidence = (
        f"mean {_pct(full)} for {ref} (succeeds if >= {_pct(SOLVED)}); "
        + ", ".join(f"{m} {_pct(v)}" for m, v in ablated.items())
        + f" (fail if <= {_pct(FAILED)})"
    )
    return Claim(text, "reproduced" if ok else "not reproduced", evidence)


def _no_demos(aggregates: Mapping[str, Aggregate], configs: Mapping[str, Mapping[str, Any]], ref: str) -> Claim:
    text = "TATD-HER needs no demonstration data (and still matches Overcoming, which uses demonstrations)"
    if ref not in aggregates or "overcoming" not in aggregates:
        return Claim(text, "not checkable", f"needs finished trials of {ref} and overcoming")
    demos = int(configs.get(ref, {}).get("demos", 0) or 0)
    mine, theirs = aggregates[ref].mean.value, aggregates["overcoming"].mean.value
    their_demos = configs.get("overcoming", {}).get("demos", "?")
    ok = demos == 0 and mine >= theirs and mine >= SOLVED
    evidence = (
        f"{ref} ran with {demos} demonstrations: mean {_pct(mine)}; overcoming with {their_demos}: "
        f"{_pct(theirs)} (reproduced if {ref} uses none, succeeds and is at least as good)"
    )
    return Claim(text, "reproduced" if ok else "not reproduced", evidence)
