"""The methods built on the DDPG+HER core: TATD-HER, HER, DDPG, reward shaping, demo-overcoming and the
TATD ablations. They differ only in their :class:`HerConfig` (and, for two, a reward term or a demo
buffer), so a fix to the core reaches all of them.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

import envs
from envs import seeds
from envs.levers import AirTarget, GraspedStart, HandoverStart, PlacedStart
from envs.two_cube import AIR_HEIGHT, air_goals, held_for_air, relay_goals
from methods import state
from methods.base import RETIRED_THREADS, Budget, CheckpointFn, Method, Policy, TrainingInterrupted, without_temp_logs
from methods.buffer import CurriculumHerBuffer, PerSliceRelabel, RedrawColumn, ShapingFn, SwapSlots
from methods.callbacks import AirRamp, ExplorationFollowsDelta, SaveEvery, TrainingCallbacks
from methods.core import HerDDPG, native_bf16
from methods.curriculum import Curriculum, run_stages, stage_budgets
from methods.network import FixedMeanStd, policy_kwargs
from methods.policy import SB3Policy
from methods.settings import CoreSettings, CurriculumSettings, DemoSettings, LeverSettings, RunSettings, field_names

CONCERNS = (CoreSettings, CurriculumSettings, DemoSettings, LeverSettings, RunSettings)
"""The settings classes a :class:`HerConfig` is made of, one per concern (``methods.settings``)."""


@dataclass(frozen=True)
class HerConfig(RunSettings, LeverSettings, DemoSettings, CurriculumSettings, CoreSettings):
    """Settings of a method on the DDPG+HER core: every concern's (:data:`CONCERNS`) in one flat record, as a
    protocol's keys name them. Extend it (a subclass with fields of its own) for a method of your own."""

    SET_ONLY: ClassVar[tuple[str, ...]] = (
        *field_names(RunSettings),
        *field_names(LeverSettings),
        "delta_rule",
        "delta_level",
        "delta_rungs",
        "delta_window",
        "delta_back_level",
        "delta_hold_level",
        "delta_hold_steps",
        "delta_final_train",
    )
    """Fields added after committed results (the run and lever settings, and the success rule): part of a
    trial's settings (and id) only when not default (``protocols.trials.resolved_config``)."""
    RETIRED: ClassVar[Mapping[str, tuple[Any, str]]] = RETIRED_THREADS
    """Fields removed after committed results: name -> (the value all of them had, where the setting went).
    A trial's settings (and id) still carry the value, so committed ids stand; setting one is an error."""

    def check(self) -> None:
        """Every concern's checks (a subclass with fields of its own extends this with ``super().check()``)."""
        for concern in CONCERNS:
            concern.check(self)

    def __post_init__(self) -> None:
        self.check()


ENV_LEVERS = ("layout",)
"""Settings that are the training env's own (``TwoCubeEnv`` arguments)."""
TWO_CUBE_LEVERS = (
    *ENV_LEVERS,
    "reward",
    "reward_delta",
    "reward_delta_final",
    "placed_start",
    "placed_cube",
    "grasped_start",
    "handover_start",
    "air_target",
    "hold_air",
    "relay_share",
    "air_ramp",
    "air_relabel",
    "goal_norm",
    "relabel",
    "swap_cubes",
)
"""Settings that only the two-cube tasks can take."""


def start_wrappers(cfg: LeverSettings) -> Callable[[gym.Env], gym.Env] | None:
    """The training envs' reset levers, innermost first: a placed start, an air target, a handover start, then
    a grasped start (none when all are off, so the envs are as the paper's)."""
    if max(cfg.placed_start, cfg.grasped_start, cfg.air_target, cfg.handover_start) <= 0.0:
        return None

    def wrap(env: gym.Env) -> gym.Env:
        if cfg.placed_start > 0.0:
            env = PlacedStart(env, probability=cfg.placed_start, cube=cfg.placed_cube)
        if cfg.air_target > 0.0:
            env = AirTarget(env, probability=cfg.air_target)
        if cfg.handover_start > 0.0:
            env = HandoverStart(env, probability=cfg.handover_start)
        if cfg.grasped_start > 0.0:
            env = GraspedStart(env, probability=cfg.grasped_start)
        return env

    return wrap


def replayable(wrap: Callable[[gym.Env], gym.Env] | None) -> Callable[[gym.Env], gym.Env]:
    """``wrap`` (the reset levers), then :class:`methods.state.ReplayableReset` outermost, whose record of each
    reset covers every draw of it, the levers' too."""
    return lambda env: state.ReplayableReset(wrap(env) if wrap is not None else env)


def keep_snapshots(model: HerDDPG, callback: TrainingCallbacks, work: Path, elapsed: Callable[[], float]) -> None:
    """``stage_snapshots``: keep the state at each stage's end, and at the last stage's first cycle at its final
    delta (``CurriculumCallback.on_final_delta``: once a run; a snapshot another run left there is replaced)."""
    schedule = callback.schedule
    schedule.on_stage_end = lambda stage: state.snapshot(model, callback, work, stage, elapsed())
    schedule.on_final_delta = lambda stage: state.snapshot(
        model, callback, work, stage + state.AT_FINAL_DELTA, elapsed()
    )


AIR_GOAL_COLUMN = 5
"""The goal's column that ``air_relabel`` redraws: the height of cube 2's target, the one T puts in the air."""


def lever_buffer_kwargs(cfg: LeverSettings, reward_env: Any, delta_start: float, delta_end: float) -> dict[str, Any]:
    """The replay buffer's sampler strategies for the reward, relabelling and symmetry levers (none when all
    are off): a training reward other than the env's own, under the env's current task and delta (with
    ``reward_delta``, the per-cube one on T once delta is below ``delta_start``, the stage's first, or with
    ``reward_delta_final`` once it is down to ``delta_end``, its last); per-cube
    relabelling and the swap, each only on the tasks whose reward counts both cubes, and air relabelling, only on
    the task with an air target (read at sample time)."""
    kwargs: dict[str, Any] = {}
    if cfg.reward != "sparse":
        reward = envs.REWARDS[cfg.reward]
        kwargs["compute_reward"] = lambda ag, g: reward(ag, g, reward_env.task, reward_env.delta)
    elif cfg.reward_delta:
        below = delta_start * (1.0 - 1e-9)  # the switch: any delta under this (none where delta never moves)
        if cfg.reward_delta_final:
            below = min(below, delta_end * (1.0 + 1e-9))

        def tightened(ag: np.ndarray, g: np.ndarray) -> np.ndarray:
            task, delta = reward_env.task, reward_env.delta
            tight = task == "T" and delta < below
            return (envs.per_cube_reward if tight else envs.sparse_reward)(ag, g, task, delta)

        kwargs["compute_reward"] = tightened
    symmetric = lambda: reward_env.task in envs.SYMMETRIC_TASKS  # noqa: E731
    transforms: list[Any] = []
    if cfg.air_relabel > 0.0:  # before the swap, which may then move the redrawn target to cube 1's slot
        table = reward_env.height_offset
        heights = lambda: (table + AIR_HEIGHT[0], table + reward_env.air_cap)  # noqa: E731
        transforms.append(RedrawColumn(cfg.air_relabel, AIR_GOAL_COLUMN, heights, lambda: reward_env.target_in_the_air))
    if cfg.swap_cubes > 0.0:
        transforms.append(SwapSlots(cfg.swap_cubes, envs.CUBE_SWAP_OBS, envs.CUBE_SWAP_GOAL, symmetric))
    if transforms:
        kwargs["transforms"] = transforms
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
        return run_stages(self.config.stages, task)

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
            wrapper_class=replayable(start_wrappers(cfg)),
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
        buffer_kwargs.update(lever_buffer_kwargs(cfg, reward_env, cfg.delta_start, cfg.delta_end))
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
            random_keeps_grip=cfg.random_keeps_grip,
            keep_hold=functools.partial(held_for_air, table=reward_env.height_offset) if cfg.hold_air else None,
            hold_share=cfg.hold_air,
            hold_needed=functools.partial(air_goals, table=reward_env.height_offset) if cfg.hold_air else None,
            greedy_share=cfg.greedy_share,
            relay=functools.partial(relay_goals, table=reward_env.height_offset) if cfg.relay_share else None,
            relay_share=cfg.relay_share,
            relay_needed=functools.partial(air_goals, table=reward_env.height_offset) if cfg.relay_share else None,
            polyak_per_cycle=cfg.polyak_per_cycle,
            norm_eps=cfg.norm_eps,
            demo_buffer=demo_buffer,
            demo_batch=cfg.demo_batch if demo_buffer is not None else 0,
            bc_lambda1=cfg.bc_lambda1,
            bc_lambda2=cfg.bc_lambda2,
            q_filter=cfg.q_filter,
            bf16=cfg.bf16 and native_bf16(),  # emulated bf16 is slower than fp32
            twin_critics=cfg.twin_critics,
            twin_target=cfg.twin_target,
            target_noise=cfg.target_noise,
            target_noise_clip=cfg.target_noise_clip,
            tensorboard_log=self.tensorboard_log,
            seed=seed,
            device="cpu",
        )
        without_temp_logs(model)
        if cfg.goal_norm == "workspace":
            model.normalizer.goal = FixedMeanStd(*reward_env.goal_workspace())
            model.normalizer.apply(model.policy)
        curriculum = None
        if two_cube:
            steps = self.stage_budgets(stages, budget)
            curriculum = Curriculum.from_settings(cfg, dict(zip(stages, steps, strict=True)), cycle_steps)
        return model, curriculum

    def exploration(self, curriculum: Curriculum | None) -> ExplorationFollowsDelta | None:
        """The callback of the ``explore_delta``, ``smooth_delta``, ``twin_delta`` and ``action_l2_final`` levers,
        or None when all are off."""
        cfg = self.config
        on = [name for name in ("explore_delta", "smooth_delta", "twin_delta") if getattr(cfg, name)]
        on += ["action_l2_final"] if cfg.action_l2_final is not None else []
        if not on:
            return None
        if curriculum is None:
            raise ValueError(f"{on[0]} follows a curriculum's delta: a two-cube task only")
        explore = cfg.explore_delta
        return ExplorationFollowsDelta(
            curriculum,
            cfg.noise_eps if explore else None,
            cfg.random_eps if explore else None,
            cfg.target_noise if cfg.smooth_delta else None,
            twin=cfg.twin_delta,
            action_l2=None if cfg.action_l2_final is None else (cfg.action_l2, cfg.action_l2_final),
        )

    def stage_budgets(self, stages: tuple[str, ...], budget: Budget) -> list[int]:
        try:
            return stage_budgets(stages, budget.total_steps, budget.stage_steps, self.config.stage_shares)
        except ValueError as error:
            raise ValueError(f"{error} of method {self.name}") from None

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

    def warm_start(self, model: HerDDPG, curriculum: Curriculum | None) -> None:
        """Start ``model`` from the state at ``init_from``; with ``init_keeps_delta``, delta from its rung too."""
        cfg = self.config
        state.warm_start(model, cfg.init_from)
        if cfg.init_keeps_delta:
            if curriculum is None or curriculum.success_rule is None:
                raise ValueError('init_keeps_delta needs a curriculum with delta_rule "success" or "evaluated"')
            state.keep_delta(curriculum, cfg.init_from)  # the curriculum callback sets the envs' delta at its start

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
        cfg = self.config
        ramp = AirRamp(cfg.air_ramp, cfg.air_ramp_start, curriculum, task) if cfg.air_ramp else None
        callback = TrainingCallbacks(
            budget.eval_interval,
            on_checkpoint,
            curriculum,
            task=task,
            exploration=self.exploration(curriculum),
            levers=[ramp] if ramp is not None else [],
        )
        resumed = work is not None and state.saved_progress(work) is not None
        if not resumed and self.config.init_from:
            self.warm_start(model, curriculum)
        before = state.load(model, callback, work) if resumed and work is not None else 0.0
        elapsed = state.clock(before + setup())
        if work is not None and self.config.stage_snapshots:
            keep_snapshots(model, callback, work, elapsed)
        if work is not None:  # last, at each cycle start: a signal's stop, and every save_every steps
            save = lambda: state.save(model, callback, work, elapsed())  # noqa: E731
            callback.callbacks.append(SaveEvery(self.save_every or None, save, callback.stop))
        if ramp is not None:
            ramp.apply(model)  # before SB3's first reset of this run draws its first episodes
        remaining = budget.total_steps - model.num_timesteps
        with state.stop_on_signals() if work is not None else contextlib.nullcontext() as stop:
            callback.stop.request = stop
            if remaining > 0:
                model.learn(total_timesteps=remaining, callback=callback, reset_num_timesteps=not resumed)
        self.model, self.history = model, callback.history
        if work is not None:
            if callback.stopped:  # saved at the cycle start where it stopped (SaveEvery)
                raise TrainingInterrupted(model.num_timesteps, state.state_dir(work))
            if self.config.stage_snapshots:
                state.snapshot(model, callback, work, callback.stage, elapsed())
            state.remove(work)
        return SB3Policy(model.policy)
