"""The methods built on the DDPG+HER core: TATD-HER, HER, DDPG, reward shaping, demo-overcoming and the
TATD ablations. They differ only in their :class:`HerConfig` (and, for two, a reward term or a demo
buffer), so a fix to the core reaches all of them.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

import envs
from envs import seeds
from envs.levers import PLACED_CUBES, PlacedStart
from methods import checks, state
from methods.base import RETIRED_THREADS, Budget, CheckpointFn, Method, Policy, TrainingInterrupted
from methods.buffer import CurriculumHerBuffer, PerSliceRelabel, ShapingFn, SwapSlots
from methods.callbacks import TrainingCallbacks
from methods.core import HerDDPG
from methods.curriculum import Curriculum, Stage, SuccessRule
from methods.network import FixedMeanStd, policy_kwargs
from methods.policy import SB3Policy


@dataclass(frozen=True)
class HerConfig:
    """Settings of the DDPG+HER core (defaults: HER, baselines ``her/experiment/config.py``)."""

    n_envs: int = 8
    """W: vectorised envs = emulated HER workers; each collects ``episodes_per_env`` episodes per cycle.
    8 by measurement: one worker does not learn FetchPush in 300k steps, 8 do (results/README.md, "The core learns")."""
    episodes_per_env: int = 2
    """Episodes per env per training cycle (HER: 2 rollouts per worker)."""
    gradient_steps: int = 40
    """Gradient steps per cycle (HER: 40)."""
    batch_per_env: int = 256
    """Batch size per emulated worker; the batch is ``batch_per_env * n_envs`` (HER: 256 per worker)."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity in transitions (HER: 1e6)."""
    gamma: float = 0.0
    """Discount; 0 means HER's ``1 - 1/H`` from the env's horizon H."""
    tau: float = 0.05
    """Polyak step of the target networks (HER: polyak 0.95)."""
    polyak_per_cycle: bool = True
    """Update the targets once per cycle, after its gradient steps (HER), not after every step (SB3)."""
    actor_lr: float = 1e-3
    """Actor learning rate (HER: 1e-3; the paper: 3e-4)."""
    critic_lr: float = 1e-3
    """Critic learning rate (HER: 1e-3; the paper: 1e-4)."""
    action_l2: float = 1.0
    """L2 penalty on the actor's actions (HER: 1.0)."""
    clip_target: bool = True
    """Clip critic targets to [-1/(1-gamma), 0] (HER)."""
    random_eps: float = 0.3
    """Probability of a uniformly random exploration action (HER: 0.3)."""
    noise_eps: float = 0.2
    """Std of the Gaussian exploration noise on the policy's action (HER: 0.2)."""
    her_k: int = 4
    """'future' relabelling ratio k (HER: 4, i.e. 80% of a batch relabelled); 0 disables HER."""
    norm_eps: float = 0.01
    """Floor of the normaliser's std (HER: 0.01)."""
    norm_clip: float = 5.0
    """Clip of normalised inputs (HER: 5)."""
    bf16: bool = True
    """Hidden layers of the update under bf16 autocast (outputs fp32); ~5x faster on AMX CPUs at batch 2048."""
    shaping_scale: float = 0.0
    """Scale of the potential-based shaping term (0: sparse reward only)."""
    demos: int = 0
    """Demonstration episodes from the scripted demonstrator (0: no demo buffer)."""
    demo_batch: int = 128
    """Demo transitions per batch when demos are used (Nair et al.: 128 of 1024)."""
    bc_lambda1: float = 1e-3
    """Weight of the Q term of the actor loss with demos (Nair et al.: 1e-3)."""
    bc_lambda2: float = 1.0 / 128
    """Weight of the behaviour-cloning loss (Nair et al.: 1/128)."""
    q_filter: bool = True
    """Apply the BC loss only where Q(s, a_demo) > Q(s, pi(s)) (Nair et al.)."""
    stages: tuple[str, ...] = ("T",)
    """Curriculum stages in order; the last one is the task trained until the budget ends."""
    delta_start: float = envs.NOMINAL_DELTA
    """D_k0 of eq. (1): the threshold at the start of each stage (0.005 = no annealing)."""
    delta_end: float = envs.NOMINAL_DELTA
    """D_kn of eq. (1): the nominal threshold each stage anneals to (0.5 cm)."""
    anneal_fraction: float = 0.5
    """I_k as a fraction of each stage's budget, in cycles (the paper does not give I_k)."""
    delta_rule: str = "linear"
    """How delta moves from ``delta_start`` to ``delta_end`` in a stage: "linear", eq. (1) over
    ``anneal_fraction`` of the stage; or "success", a lever (not the paper's): one of ``delta_rungs`` steps
    down whenever the training success at the current delta over ``delta_window`` episodes reaches
    ``delta_level`` (``methods.curriculum.SuccessRule``)."""
    delta_level: float = 0.3
    """Training success that moves delta one step down ("success" rule). Training success includes
    exploration noise: the A2 screen's best arm trained at 0.1-0.2 while its greedy 5 cm success rose to 0.5,
    so a level of 0.5 would hold delta at 5 cm for good."""
    delta_rungs: int = 20
    """Equal steps from delta_start to delta_end ("success" rule)."""
    delta_window: int = 64
    """Training episodes since the last step that the success is measured over ("success" rule)."""
    stage_shares: tuple[float, ...] = ()
    """Share of the total budget per stage when the protocol gives no per-stage budget (empty: equal)."""
    converge_threshold: float = 0.9
    """A stage ends early once the runner's success on it at the nominal delta reaches this (in (0, 1])."""
    SET_ONLY: ClassVar[tuple[str, ...]] = (
        "init_from",
        "placed_start",
        "reward",
        "stage_snapshots",
        "relabel",
        "layout",
        "swap_cubes",
        "delta_rule",
        "delta_level",
        "delta_rungs",
        "delta_window",
        "goal_norm",
        "placed_cube",
    )
    """Fields added after committed results: part of a trial's settings (and id) only when not default."""
    RETIRED: ClassVar[Mapping[str, tuple[Any, str]]] = RETIRED_THREADS
    """Fields removed after committed results: name -> (the value all of them had, where the setting went).
    A trial's settings (and id) still carry the value, so committed ids stand; setting one is an error."""
    init_from: str = ""
    """A saved training state to start from (a stopped run's ``state/`` folder or the folder holding it):
    its networks, optimisers, normaliser and replay buffer, e.g. stage A2 from an A1-trained run. Step
    counts, curriculum, checkpoints and random state start fresh. A relative path is from the working
    directory of the trial (the runner's). Empty: from scratch."""
    placed_start: float = 0.0
    """Probability that a training episode of A2 or T starts with cube 1 already on its target, leaving
    only cube 2 to place (a reset to a demonstration's midway state, after Nair et al.'s resets to demo
    states; the wrapper ``envs.levers.PlacedStart``). Evaluation always uses the standard reset. 0: off."""
    placed_cube: str = "cube1"
    """Which cube a placed start places: "cube1", or "either", a lever after Lanier et al.'s resets with
    blocks placed: on A2 cube 1 or cube 2 at random (on T cube 1: an air target holds no cube)."""
    reward: str = "sparse"
    """Training reward of the two-cube tasks: "sparse", the paper's eq. (5)/(6); or "per_cube", a working
    variant (not the paper's) that pays each required cube's share, so placing cube 1 alone earns -0.5 on
    A2 and T. Evaluation scores success at 0.5 cm either way."""
    relabel: str = "joint"
    """A lever (not the paper's): "joint" is HER's 'future' relabelling, the whole goal from one future
    achieved goal; "per_cube" is multi-criteria HER (Lanier et al. 2019): each cube's goal slice of a
    relabelled sample independently keeps its real target (probability 1/2) or takes that cube's future
    position, so "cube 1 on its real target, cube 2 wherever it went" becomes a rewarded goal. On A2 and T
    only, whose reward counts both cubes; A1 (eq. 5, cube 1 alone) keeps HER's relabelling, so A1 trains as
    without the lever (the first recipe runs, at commit eadf87e, mixed on A1 too)."""
    layout: str = "separated"
    """A lever (not the paper's): how training episodes draw cubes and targets (``envs.LAYOUTS``):
    "separated" keeps all four apart by 8 cm; "fetch" draws targets independently of the cubes, as
    gymnasium-robotics' Fetch tasks do, so a cube may start near its own target. Evaluation always uses
    the standard ("separated") reset."""
    swap_cubes: float = 0.0
    """A lever (not the paper's): probability that a sampled transition of A2 or T has its two cubes
    exchanged, in the observation and in both goals, before its reward is computed (eq. 6 is symmetric in
    the cubes), so what the flat network learns of one cube's slots it learns of the other's (A1's reward
    counts cube 1 only, so A1 batches are left alone). 0: off."""
    goal_norm: str = "running"
    """Goal statistics of the normaliser: "running", HER's running mean and std of achieved and desired
    goals; or "workspace", a lever (not the paper's): fixed statistics of the two-cube workspace
    (``TwoCubeEnv.goal_workspace``), so that T's air targets are not clipped to one height by statistics
    gathered on A1's and A2's table-top goals (std ~ the 1 cm floor in z)."""
    stage_snapshots: bool = False
    """Keep a copy of the training state at the end of each stage (a curriculum switch, or the budget's
    end for the last stage) in ``<workdir>/stages/<task>/``, to start later runs from (``init_from``).
    Needs a workdir (the runner gives every trial one, ``METHOD/seed-S/work``); each copy holds the replay
    buffer (up to ~1 GB)."""

    def __post_init__(self) -> None:
        _check(self)


def _check(config: HerConfig) -> None:
    """Raise ``ValueError`` (one line naming the setting) for any field out of its range: every field."""
    checks.integers(config, 1, "n_envs", "episodes_per_env", "gradient_steps", "batch_per_env", "buffer_size")
    checks.integers(config, 1, "demo_batch")
    checks.integers(config, 0, "her_k", "demos")
    checks.within(config, "gamma", 0.0, 1.0, open_high=True)
    checks.within(config, "tau", 0.0, 1.0, open_low=True)
    checks.positive(config, "actor_lr", "critic_lr", "norm_eps", "norm_clip")
    checks.non_negative(config, "action_l2", "noise_eps", "shaping_scale", "bc_lambda1", "bc_lambda2")
    checks.within(config, "random_eps", 0.0, 1.0)
    checks.within(config, "placed_start", 0.0, 1.0)
    checks.within(config, "anneal_fraction", 0.0, 1.0)
    checks.within(config, "converge_threshold", 0.0, 1.0, open_low=True)
    checks.flags(config, "polyak_per_cycle", "clip_target", "bf16", "q_filter", "stage_snapshots")
    _check_curriculum(config)
    _check_levers(config)
    checks.one_of(config, "relabel", ("joint", "per_cube"))
    checks.one_of(config, "layout", envs.LAYOUTS)
    checks.one_of(config, "reward", tuple(envs.REWARDS))
    if not isinstance(config.init_from, str) or config.init_from != config.init_from.strip():
        raise ValueError(f"init_from must be a path without surrounding blanks (empty: none), got {config.init_from!r}")


def _check_curriculum(config: HerConfig) -> None:
    """``stages``, ``stage_shares``, ``delta_start`` and ``delta_end``."""
    if not isinstance(config.stages, (tuple, list)) or not config.stages:
        raise ValueError(f"stages must be a non-empty list of tasks {envs.TASKS}, got {config.stages!r}")
    for task in config.stages:
        if task not in envs.TASKS:
            raise ValueError(f"stages: unknown curriculum stage {task!r}; expected one of {envs.TASKS}")
    if len(set(config.stages)) != len(config.stages):
        raise ValueError(f"stages must not repeat a task, got {list(config.stages)}")
    shares = config.stage_shares
    if not isinstance(shares, (tuple, list)) or not all(
        not isinstance(s, bool) and isinstance(s, (int, float)) and 0 < s < float("inf") for s in shares
    ):
        raise ValueError(f"stage_shares must be a list of positive numbers, got {shares!r}")
    if shares and len(shares) != len(config.stages):
        raise ValueError("stage_shares must have one entry per stage")
    checks.positive(config, "delta_start", "delta_end")
    if not config.delta_end <= config.delta_start:
        raise ValueError(f"need delta_end <= delta_start, got {config.delta_end} > {config.delta_start}")


def _check_levers(config: HerConfig) -> None:
    """The research levers' settings (issue #18)."""
    checks.one_of(config, "delta_rule", ("linear", "success"))
    checks.within(config, "delta_level", 0.0, 1.0, open_low=True)
    checks.integers(config, 1, "delta_rungs", "delta_window")
    checks.within(config, "swap_cubes", 0.0, 1.0)
    checks.one_of(config, "goal_norm", ("running", "workspace"))
    checks.one_of(config, "placed_cube", PLACED_CUBES)


ENV_LEVERS = ("reward", "layout")
"""Settings that are the training env's own (``TwoCubeEnv`` arguments)."""
TWO_CUBE_LEVERS = (*ENV_LEVERS, "placed_start", "placed_cube", "goal_norm", "relabel", "swap_cubes")
"""Settings that only the two-cube tasks can take."""


def lever_buffer_kwargs(cfg: HerConfig, reward_env: Any) -> dict[str, Any]:
    """The replay buffer's sampler strategies for the relabelling and symmetry levers (none when both are
    off), each active only on the tasks whose reward counts both cubes (read from the env at sample time)."""
    kwargs: dict[str, Any] = {}
    symmetric = lambda: reward_env.task in envs.SYMMETRIC_TASKS  # noqa: E731
    if cfg.swap_cubes > 0.0:
        kwargs["transforms"] = [SwapSlots(cfg.swap_cubes, envs.CUBE_SWAP_OBS, envs.CUBE_SWAP_GOAL, symmetric)]
    if cfg.relabel == "per_cube":
        kwargs["relabel"] = PerSliceRelabel(2, when=symmetric)
    return kwargs


def staged_potential(gamma: float, scale: float) -> ShapingFn:
    """Potential-based shaping F = gamma * Phi(s') - Phi(s) (Ng et al. 1999) for task T, with
    Phi = -scale * (|c1 - g1| + |c2 - g2| + |gripper - next cube|), the next cube being cube 1 until it
    is within 5 cm of its target. Policy-invariant for any Phi."""

    def phi(o: np.ndarray, g: np.ndarray) -> np.ndarray:
        grip, c1, c2 = o[:, envs.OBS_GRIP_POS], o[:, envs.OBS_CUBE1_POS], o[:, envs.OBS_CUBE2_POS]
        d1 = np.linalg.norm(c1 - g[:, 0:3], axis=-1)
        d2 = np.linalg.norm(c2 - g[:, 3:6], axis=-1)
        reach = np.where(d1 > 0.05, np.linalg.norm(grip - c1, axis=-1), np.linalg.norm(grip - c2, axis=-1))
        return -scale * (d1 + d2 + reach)

    def shaping(o: np.ndarray, o2: np.ndarray, g: np.ndarray) -> np.ndarray:
        return (gamma * phi(o2, g) - phi(o, g)).astype(np.float32)

    return shaping


def horizon(vec_env: VecEnv) -> int:
    spec = vec_env.get_attr("spec", indices=[0])[0]
    return int(spec.max_episode_steps) if spec and spec.max_episode_steps else envs.MAX_EPISODE_STEPS


class HerFamilyMethod(Method):
    """A method on the DDPG+HER core; subclasses set ``name``, ``description`` and ``defaults``."""

    Config: ClassVar[type] = HerConfig
    resumable: ClassVar[bool] = True
    defaults: ClassVar[Mapping[str, Any]] = {}
    config: HerConfig

    def stages(self, task: str) -> tuple[str, ...]:
        """Curriculum stages for a run on ``task`` (the method's contract: it trains for the task it is
        given): the configured stages up to and including ``task``; a two-cube task the curriculum does not
        hold is trained alone (HER on A1 trains A1), and any other env id is trained alone."""
        name = envs.task_of(task)
        if name is None:
            return (task,)
        configured = self.config.stages
        return configured[: configured.index(name) + 1] if name in configured else (name,)

    def env_id(self, task: str) -> str:
        """The env the run's training envs are made as: its first stage's, or ``task`` itself off the family."""
        stages = self.stages(task)
        return envs.env_id(stages[0]) if stages[-1] in envs.TASKS else stages[0]

    def cycle_steps(self, task: str) -> int:
        """One cycle: ``episodes_per_env`` episodes of H steps on each of the ``n_envs`` envs."""
        return self.config.episodes_per_env * envs.episode_steps(self.env_id(task)) * self.config.n_envs

    def build(self, task: str, budget: Budget, seed: int, workdir: Path | None) -> tuple[HerDDPG, Curriculum | None]:
        cfg = self.config
        seeds.check_train(seed, cfg.n_envs)
        stages = self.stages(task)
        two_cube = stages[-1] in envs.TASKS
        env_id = self.env_id(task)
        env_kwargs: dict[str, Any] = {"task_or_env_id": env_id}
        for field in TWO_CUBE_LEVERS:
            if getattr(cfg, field) != getattr(HerConfig, field):
                if not two_cube:
                    raise ValueError(f"{field} applies to the two-cube tasks only, not {env_id}")
                if field in ENV_LEVERS:
                    env_kwargs[field] = getattr(cfg, field)
        vec_env = make_vec_env(
            envs.make_env,
            n_envs=cfg.n_envs,
            seed=seed,
            vec_env_cls=DummyVecEnv,
            env_kwargs=env_kwargs,
            wrapper_class=partial(PlacedStart, probability=cfg.placed_start, cube=cfg.placed_cube)
            if cfg.placed_start > 0.0
            else None,
        )
        H = horizon(vec_env)
        gamma = cfg.gamma or 1.0 - 1.0 / H
        cycle_steps = cfg.episodes_per_env * H * cfg.n_envs
        reward_env = vec_env.envs[0].unwrapped  # type: ignore[attr-defined]
        buffer_kwargs: dict[str, Any] = {
            "n_sampled_goal": cfg.her_k,
            "goal_selection_strategy": "future",
            "compute_reward": lambda ag, g: reward_env.compute_reward(ag, g, None),
            "shaping": staged_potential(gamma, cfg.shaping_scale) if cfg.shaping_scale > 0 else None,
        }
        buffer_kwargs.update(lever_buffer_kwargs(cfg, reward_env))
        demo_buffer = self.demo_buffer(vec_env, stages[-1], seed, buffer_kwargs) if cfg.demos > 0 else None
        model = HerDDPG(
            "MultiInputPolicy",
            vec_env,
            buffer_size=cfg.buffer_size,
            learning_starts=0,
            batch_size=cfg.batch_per_env * cfg.n_envs,
            tau=cfg.tau,
            gamma=gamma,
            train_freq=(cfg.episodes_per_env * H, "step"),
            gradient_steps=cfg.gradient_steps,
            action_noise=NormalActionNoise(np.zeros(4), cfg.noise_eps * np.ones(4)),
            replay_buffer_class=CurriculumHerBuffer,
            replay_buffer_kwargs=buffer_kwargs,
            policy_kwargs={**policy_kwargs(), "features_extractor_kwargs": {"clip": cfg.norm_clip}},
            actor_lr=cfg.actor_lr,
            critic_lr=cfg.critic_lr,
            action_l2=cfg.action_l2,
            clip_target=cfg.clip_target,
            random_eps=cfg.random_eps,
            polyak_per_cycle=cfg.polyak_per_cycle,
            norm_eps=cfg.norm_eps,
            demo_buffer=demo_buffer,
            demo_batch=cfg.demo_batch if demo_buffer is not None else 0,
            bc_lambda1=cfg.bc_lambda1,
            bc_lambda2=cfg.bc_lambda2,
            q_filter=cfg.q_filter,
            bf16=cfg.bf16,
            tensorboard_log=self.tensorboard_log,
            seed=seed,
            device="cpu",
        )
        if cfg.goal_norm == "workspace":
            model.normalizer.goal = FixedMeanStd(*reward_env.goal_workspace())
            model.normalizer.apply(model.policy)
        curriculum = None
        if two_cube:
            steps = self.stage_budgets(stages, budget)
            curriculum = Curriculum(
                [Stage(t, s, int(cfg.anneal_fraction * s / cycle_steps)) for t, s in zip(stages, steps, strict=True)],
                cfg.delta_start,
                cfg.delta_end,
                cfg.converge_threshold,
                SuccessRule(cfg.delta_level, cfg.delta_rungs, cfg.delta_window)
                if cfg.delta_rule == "success"
                else None,
            )
        return model, curriculum

    def stage_budgets(self, stages: tuple[str, ...], budget: Budget) -> list[int]:
        if budget.stage_steps:
            missing = [s for s in stages if s not in budget.stage_steps]
            if missing:
                raise ValueError(f"budget has no steps for stage(s) {missing} of method {self.name}")
            return [budget.stage_steps[s] for s in stages]
        shares = np.asarray(self.config.stage_shares or [1.0] * len(stages), dtype=float)
        return [int(budget.total_steps * s / shares.sum()) for s in shares]

    def demo_buffer(self, vec_env: VecEnv, task: str, seed: int, kwargs: dict[str, Any]) -> CurriculumHerBuffer:
        from envs.demo import collect_demos

        first = seeds.demo_seeds(seed, self.config.demos).start
        demos = collect_demos(task, self.config.demos, seed=first)
        buffer = CurriculumHerBuffer(
            buffer_size=demos["actions"].shape[0] * demos["actions"].shape[1] + 1,
            observation_space=vec_env.observation_space,
            action_space=vec_env.action_space,
            env=vec_env,
            device="cpu",
            n_envs=1,
            **kwargs,
        )
        for e in range(demos["actions"].shape[0]):
            buffer.add_episode({k: demos[k][e] for k in ("obs", "achieved_goal", "desired_goal", "actions", "rewards")})
        return buffer

    def train(
        self,
        task: str,
        budget: Budget,
        seed: int,
        *,
        on_checkpoint: CheckpointFn | None = None,
        workdir: str | Path | None = None,
    ) -> Policy:
        """Train (see :meth:`Method.train`). With a ``workdir``, the run resumes from the state saved there,
        and SIGTERM or SIGINT makes it stop at the next cycle, save its state there and raise
        :class:`TrainingInterrupted`; a run that ends its budget deletes the state."""
        work = Path(workdir) if workdir is not None else None
        if work is None and self.config.stage_snapshots:
            raise ValueError(
                "stage_snapshots needs a workdir (a trial's, as the runner gives) to keep the snapshots in"
            )
        setup = state.clock()  # the run's clock counts its setup too, as the caller's (`tatd train`'s) does
        model, curriculum = self.build(task, budget, seed, work)
        callback = TrainingCallbacks(budget.eval_interval, on_checkpoint, curriculum, task=task)
        resumed = work is not None and state.saved_progress(work) is not None
        if not resumed and self.config.init_from:
            state.warm_start(model, self.config.init_from)
        before = state.load(model, callback, work) if resumed and work is not None else 0.0
        elapsed = state.clock(before + setup())
        if work is not None and self.config.stage_snapshots:
            callback.schedule.on_stage_end = lambda stage: state.snapshot(model, callback, work, stage, elapsed())
        remaining = budget.total_steps - model.num_timesteps
        with state.stop_on_signals() if work is not None else contextlib.nullcontext() as stop:
            callback.stop.request = stop
            if remaining > 0:
                model.learn(total_timesteps=remaining, callback=callback, reset_num_timesteps=not resumed)
        self.model, self.history = model, callback.history
        if work is not None:
            if callback.stopped:
                path = state.save(model, callback, work, elapsed())
                raise TrainingInterrupted(model.num_timesteps, path)
            if self.config.stage_snapshots:
                state.snapshot(model, callback, work, callback.stage, elapsed())
            state.remove(work)
        return SB3Policy(model.policy)
