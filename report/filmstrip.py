"""Frames of a stored policy doing the evaluation task, rendered in a child process.

Rendering runs in its own process (``python -m report.filmstrip``) so that the renderer is chosen before
MuJoCo is imported (``MUJOCO_GL=egl``, ``PYOPENGL_PLATFORM=egl`` unless set) and so that a renderer that
crashes or hangs costs the report a note, not the report.
"""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FRAMES = 6
"""Frames shown in the strip."""
TIMEOUT_S = 180
"""Longest the rendering child may take."""


@dataclass(frozen=True)
class Filmstrip:
    """Frames, or why there are none."""

    frames: list[np.ndarray]
    """RGB frames (``H x W x 3``, uint8), evenly spaced over one episode; empty when skipped."""
    note: str
    """What was rendered (policy, seed), or why nothing was."""
    steps: list[int] = field(default_factory=list)
    """Episode step of each frame."""


def render(policy_class: str, policy_file: Path, env_id: str, seed: int, frames: int = FRAMES) -> Filmstrip:
    """Render ``frames`` frames of the policy in ``policy_file`` on one episode of ``env_id`` (seed ``seed``)."""
    if not policy_file.is_file():
        return Filmstrip([], f"filmstrip skipped: no policy file {policy_file}")
    env = {**os.environ}
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    with tempfile.TemporaryDirectory(prefix="tatd-film-") as scratch:
        out = Path(scratch) / "frames.npz"
        command = [
            sys.executable, "-m", "report.filmstrip", policy_class, str(policy_file), env_id, str(seed),
            str(frames), str(out),
        ]  # fmt: skip
        try:
            done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            return Filmstrip([], f"filmstrip skipped: rendering took over {TIMEOUT_S} s")
        if done.returncode != 0 or not out.exists():
            lines = (done.stderr or done.stdout).strip().splitlines()
            reason = lines[-1] if lines else f"exit code {done.returncode}"
            return Filmstrip([], f"filmstrip skipped: no renderer ({reason})")
        with np.load(out) as data:
            images, steps = list(data["frames"]), [int(s) for s in data["steps"]]
    where = f"{policy_file.parent.parent.name} {policy_file.parent.name} on {env_id}, episode seed {seed}"
    return Filmstrip(images, where, steps)


def _pick(count: int, n: int) -> np.ndarray:
    """``n`` evenly spaced indices of ``count`` frames, first and last included."""
    return np.linspace(0, count - 1, num=min(n, count)).round().astype(int)


def main(argv: list[str] | None = None) -> int:
    """Child: load the policy, run one episode with ``rgb_array`` rendering, save the frames."""
    parser = argparse.ArgumentParser(prog="python -m report.filmstrip")
    for name in ("policy_class", "policy_file", "env_id"):
        parser.add_argument(name)
    parser.add_argument("seed", type=int)
    parser.add_argument("frames", type=int)
    parser.add_argument("out")
    args = parser.parse_args(argv)
    module_name, _, qualname = args.policy_class.partition(":")
    cls = importlib.import_module(module_name)
    for part in qualname.split("."):
        cls = getattr(cls, part)
    policy = cls.load(args.policy_file)
    from envs import render_frames
    from protocols.evaluation import make_env

    try:
        env = make_env(args.env_id, render_mode="rgb_array")
    except TypeError:
        env = make_env(args.env_id)
    frames = render_frames(env, lambda obs: np.asarray(policy.act(obs, deterministic=True)), args.seed, every=1)
    index = _pick(len(frames), args.frames)
    np.savez(args.out, frames=np.stack([frames[i] for i in index]).astype(np.uint8), steps=index)
    return 0


if __name__ == "__main__":
    sys.exit(main())
