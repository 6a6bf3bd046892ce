"""Every reset seed of the suite, allocated here in disjoint ranges, so that no training, demonstration or
evaluation episode can share a layout with another kind by construction (a layout is fixed by its reset
seed). Plain integers and ranges, no imports: the runner and the protocol parser read them too.

- training: a trial with seed ``s`` and ``W`` vectorised envs resets env ``i`` first with ``s + i``
  (SB3's ``make_vec_env``); later episodes continue each env's random stream;
- demonstrations: trial seed ``s`` collects its demonstrations with :func:`demo_seeds`;
- evaluation: episode ``i`` of a protocol's evaluation (``tatd train``'s too) is reset with
  ``eval.seed + i``; the committed reference runs, made with the ``tatd train`` of before it became a
  one-trial protocol run, were scored with ``REFERENCE_EVAL + i``; both inside :data:`EVAL`.
"""

from __future__ import annotations

TRAIN = range(0, 10_000)
"""Trial seeds and the first reset seeds of their envs (``seed + i`` for env ``i``)."""
EVAL = range(10_000, 2_000_000)
"""Reset seeds of evaluation episodes."""
DEMO = range(2_000_000, 2_000_000 + len(TRAIN) * 1_000)
"""Reset seeds of demonstration episodes: 1000 per trial seed."""
DEMOS_PER_SEED = 1_000
"""Most demonstrations a trial can collect with seeds of its own."""
PROTOCOL_EVAL = 10_000
"""Default first evaluation seed of a protocol (``eval.seed``)."""
REFERENCE_EVAL = 1_000_000
"""First evaluation seed of the committed reference runs (``results/reference``), which the old ``tatd
train`` scored; their probes (``tatd probe``, for a folder without a ``trial.json``) replay those episodes."""


def _inside(first: int, count: int, allowed: range) -> bool:
    return allowed.start <= first and first + count <= allowed.stop


def check_train(seed: int, n_envs: int = 1) -> int:
    """Return ``seed`` if it and its envs' seeds lie in :data:`TRAIN`, else raise ``ValueError``."""
    if not _inside(seed, n_envs, TRAIN):
        raise ValueError(
            f"training seed {seed} with {n_envs} envs must lie in [{TRAIN.start}, {TRAIN.stop - n_envs}] "
            f"(seeds from {TRAIN.stop} on are kept for evaluation and demonstrations)"
        )
    return seed


def check_eval(first: int, episodes: int) -> int:
    """Return ``first`` if evaluation episodes ``first .. first + episodes - 1`` lie in :data:`EVAL`."""
    if not _inside(first, episodes, EVAL):
        raise ValueError(
            f"evaluation seeds {first}..{first + episodes - 1} must lie in [{EVAL.start}, {EVAL.stop - 1}] "
            "(disjoint from training and demonstration seeds)"
        )
    return first


def demo_seeds(seed: int, episodes: int) -> range:
    """Reset seeds of the ``episodes`` demonstrations of trial seed ``seed``: in :data:`DEMO`, one block
    of :data:`DEMOS_PER_SEED` per trial seed, so two trials' demonstrations never coincide either."""
    check_train(seed)
    if not 0 < episodes <= DEMOS_PER_SEED:
        raise ValueError(f"demonstrations must number 1 to {DEMOS_PER_SEED}, got {episodes}")
    start = DEMO.start + seed * DEMOS_PER_SEED
    return range(start, start + episodes)
