"""The runner's progress display: one bar for the protocol and one per running trial on a terminal, plain
lines otherwise."""

from __future__ import annotations

import sys
from typing import IO, Any

from protocols.trials import Trial


class Progress:
    """One bar for the protocol and one per running trial (tqdm on a terminal, plain lines otherwise)."""

    def __init__(self, total: int, initial: int, stream: IO[str] | None = None) -> None:
        self.stream = stream or sys.stderr
        self.bars_enabled = self.stream.isatty()
        self.total = total
        self.count = initial
        self._bars: dict[str, Any] = {}
        self._seen: dict[str, int] = {}
        self._overall: Any = None
        if self.bars_enabled:
            from tqdm import tqdm

            self._overall = tqdm(
                total=total, initial=initial, desc="protocol", unit="trial", position=0, file=self.stream
            )

    def started(self, trial: Trial) -> None:
        """A trial began."""
        if self.bars_enabled:
            from tqdm import tqdm

            taken = {abs(bar.pos) for bar in self._bars.values()}
            position = next(p for p in range(1, len(taken) + 2) if p not in taken)
            self._bars[trial.id] = tqdm(
                total=trial.total_steps,
                desc=f"{trial.method} s{trial.seed}",
                unit="step",
                position=position,
                file=self.stream,
                leave=False,
            )
        else:
            self._line(f"start {trial.method} seed {trial.seed} ({trial.id})")

    def checkpoint(self, trial: Trial, step: int, success: float | None) -> None:
        """A trial wrote an evaluation row."""
        if self._seen.get(trial.id) == step:
            return
        self._seen[trial.id] = step
        text = "" if success is None else f"success {success:.2f}"
        bar = self._bars.get(trial.id)
        if bar is not None:
            bar.update(max(0, min(step, trial.total_steps) - bar.n))
            bar.set_postfix_str(text)
        else:
            self._line(f"  {trial.method} seed {trial.seed}: step {step}/{trial.total_steps} {text}")

    def finished(self, trial: Trial, status: str) -> None:
        """A trial ended."""
        self.count += 1
        bar = self._bars.pop(trial.id, None)
        if bar is not None:
            bar.close()
        if self._overall is not None:
            self._overall.update(1)
        else:
            self._line(f"{status} {trial.method} seed {trial.seed} [{self.count}/{self.total}]")

    def close(self) -> None:
        """Close every bar."""
        for bar in self._bars.values():
            bar.close()
        if self._overall is not None:
            self._overall.close()

    def _line(self, text: str) -> None:
        print(text, file=self.stream, flush=True)
