"""The DDPG+HER core: SB3's ``DDPG`` with the details where HER (Andrychowicz et al. 2017; baselines' her,
Plappert et al. 2018) differs, each switchable for measurement.

Kept from SB3: the algorithm class, its ``learn`` loop (collect ``train_freq`` steps, then ``train``), the
policy classes and the HER buffer. Overridden hooks only: ``_sample_action`` (HER's exploration) and
``train`` (normaliser update, target clipping, action L2, per-cycle polyak, optional demo BC loss with
the Q-filter of Nair et al. 2018, separate actor and critic learning rates). Two levers of issue #18, off by
default, take TD3's critic target (Fujimoto et al. 2018) into it: clipped double Q and target smoothing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3 import DDPG
from stable_baselines3.common.utils import polyak_update

from methods.buffer import CurriculumHerBuffer
from methods.network import GoalNormalizer

BF16_FLAGS = ("amx_bf16", "avx512_bf16")
"""CPU flags (Linux's /proc/cpuinfo) of native bf16 arithmetic."""


def native_bf16(cpuinfo: str | None = None) -> bool:
    """Whether this CPU computes bf16 natively (AMX or AVX512-BF16), read from ``cpuinfo`` (the text of
    /proc/cpuinfo; read here when None; False where there is none). Without it PyTorch emulates bf16 and an
    update at batch 2048 under autocast runs ~3.6x slower than fp32 (a Xeon with AVX-512 but neither flag,
    2026-12-17), where with AMX it runs ~5x faster."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo") as f:
                cpuinfo = f.read()
        except OSError:
            return False
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            return bool(set(line.split(":", 1)[-1].split()) & set(BF16_FLAGS))
    return False


@dataclass
class Batch:
    """A training batch on normalised features (``obs``/``next_obs`` are the networks' inputs)."""

    obs: th.Tensor
    next_obs: th.Tensor
    actions: th.Tensor
    rewards: th.Tensor
    dones: th.Tensor


def _split_head(net: th.nn.Module) -> tuple[th.nn.Module, th.nn.Module]:
    """Split an MLP before its last Linear layer: (hidden layers, output layer and its activation)."""
    assert isinstance(net, th.nn.Sequential)
    last = max(i for i, m in enumerate(net) if isinstance(m, th.nn.Linear))
    return net[:last], net[last:]


GRIP = 3
"""The gripper's dimension of a Fetch action (the first three move the arm)."""


def draw_episodes(before: np.ndarray | None, starting: np.ndarray, share: float) -> np.ndarray:
    """Per sub-env flags for a per-episode lever (``hold_share``, ``greedy_share``, ``relay_share``): drawn afresh
    with probability ``share`` for the sub-envs ``starting`` an episode (one uniform draw per sub-env, taken only
    if any starts), kept from ``before`` (False where None) for the others."""
    if not starting.any():
        return before if before is not None else np.zeros(len(starting), dtype=bool)
    draw = np.random.uniform(size=len(starting)) < share
    return np.where(starting, draw, before if before is not None else np.zeros_like(draw))


def random_actions(
    actions: np.ndarray, random_eps: float, keeps_grip: bool = False, rng: Any = np.random
) -> np.ndarray:
    """HER's random exploration: each row of ``actions`` (``(n_envs, dim)``, in [-1, 1]) replaced with
    probability ``random_eps`` by a uniform draw, whose gripper part stays the row's own with ``keeps_grip``
    (``random_keeps_grip``). ``rng``: NumPy's global state (training) or a ``Generator`` (probes)."""
    rand = rng.uniform(-1.0, 1.0, size=actions.shape).astype(actions.dtype)
    if keeps_grip:
        rand[:, GRIP] = actions[:, GRIP]
    pick = rng.uniform(size=(actions.shape[0], 1)) < random_eps
    return np.where(pick, rand, actions)


class HerDDPG(DDPG):
    """DDPG with HER's training details.

    :param actor_lr: actor learning rate (SB3's single ``learning_rate`` is ignored).
    :param critic_lr: critic learning rate.
    :param action_l2: L2 penalty on the actor's (tanh-bounded) action, added to the actor loss.
    :param clip_target: clip critic targets to ``[-1/(1-gamma), 0]`` (sparse rewards in {-1, 0}).
    :param random_eps: probability of a uniformly random action per step and sub-env.
    :param random_keeps_grip: a random action replaces the arm's part only (the first three dimensions);
        the gripper's stays the policy's, noise included.
    :param keep_hold: a function of a batch of observations picking the rows whose exploration action closes
        the fingers (the gripper's dimension -1), e.g. ``envs.two_cube.held_for_air``; None: off.
    :param hold_share: with ``keep_hold``, the probability that a sub-env's episode is one where it acts
        (drawn at each episode start): the others show the critic what the policy's own grip does there.
    :param hold_needed: with ``keep_hold``, a function of a batch of observations picking the episodes
        where it can act (e.g. those with a target in the air); only those draw ``hold_share`` at their
        start, so a stage where it never acts takes the same random numbers as without it. None: every
        episode draws.
    :param greedy_share: the probability that a sub-env's episode is a greedy one (drawn at each episode start,
        like ``hold_share``): its actions are the policy's own, without the Gaussian noise, the random actions
        and ``keep_hold``, so the buffer holds the states the deterministic policy reaches (Ape-X's actors
        explore at several levels, some near-greedy). 0: off, and no random numbers drawn for it.
    :param relay: a function of a batch of observations returning the rows where a relay acts and their
        goals for it (e.g. ``envs.two_cube.relay_goals``: at T's handover, cube 2's target brought down to the
        table); None: off.
    :param relay_share: with ``relay``, the probability that a sub-env's episode is a relayed one (drawn at
        each episode start that ``relay_needed`` picks, like ``hold_share``): in the rows ``relay`` picks, the
        exploration action (noise and random actions as usual) is the policy's for the relay's goal instead of
        the episode's, after RHER's self-guided exploration (Luo et al. 2022: a learnt simpler subtask's
        policy leads the agent to the states the harder one needs); the transition keeps the episode's goal.
    :param relay_needed: with ``relay``, a function of a batch of observations picking the episodes where it
        can act; only those draw ``relay_share``.
    :param polyak_per_cycle: update the targets once after all gradient steps of a cycle (HER) instead of
        after every gradient step (SB3).
    :param norm_eps: floor of the normaliser's std; ``norm_clip``: clip of normalised inputs.
    :param demo_buffer: optional buffer of demonstrations; ``demo_batch`` of each batch come from it.
    :param bc_lambda1: weight of the Q term of the actor loss when demos are used (Nair et al.: 1e-3).
    :param bc_lambda2: weight of the behaviour-cloning term (Nair et al.: 1/128).
    :param q_filter: apply the BC loss only where ``Q(s, a_demo) > Q(s, pi(s))``.
    :param bf16: run hidden layers under bf16 autocast (AMX on recent Xeons); outputs stay fp32.
    :param twin_critics: TD3's clipped double Q: two critics (SB3's ``n_critics = 2``), each regressed on the
        target made from the smaller of the two target critics' values; the actor follows the first.
    :param twin_target: how the target critics' values combine: ``"min"`` (TD3's) or ``"mean"``.
    :param target_noise: std of TD3's target smoothing, Gaussian noise on the target action (in the
        policy's [-1, 1] action range), clipped to ``+-target_noise_clip``; 0: none (DDPG's target).

    The optimisers are SB3's Adam, fused (one kernel per step instead of a loop over the parameters: the
    same algorithm) unless ``policy_kwargs`` name another optimiser or its ``optimizer_kwargs``.
    """

    replay_buffer: CurriculumHerBuffer

    def __init__(
        self,
        *args: Any,
        actor_lr: float = 1e-3,
        critic_lr: float = 1e-3,
        action_l2: float = 1.0,
        clip_target: bool = True,
        random_eps: float = 0.3,
        random_keeps_grip: bool = False,
        keep_hold: Callable[[Any], np.ndarray] | None = None,
        hold_share: float = 1.0,
        hold_needed: Callable[[Any], np.ndarray] | None = None,
        greedy_share: float = 0.0,
        relay: Callable[[Any], tuple[np.ndarray, np.ndarray]] | None = None,
        relay_share: float = 0.0,
        relay_needed: Callable[[Any], np.ndarray] | None = None,
        polyak_per_cycle: bool = True,
        norm_eps: float = 0.01,
        demo_buffer: CurriculumHerBuffer | None = None,
        demo_batch: int = 0,
        bc_lambda1: float = 1e-3,
        bc_lambda2: float = 1.0 / 128,
        q_filter: bool = True,
        bf16: bool = False,
        twin_critics: bool = False,
        twin_target: str = "min",
        target_noise: float = 0.0,
        target_noise_clip: float = 0.5,
        **kwargs: Any,
    ) -> None:
        self.actor_lr = actor_lr
        self.critic_lr = critic_lr
        self.action_l2 = action_l2
        self.clip_target = clip_target
        self.random_eps = random_eps
        self.random_keeps_grip = random_keeps_grip
        self.keep_hold = keep_hold
        self.hold_share = hold_share
        self.hold_needed = hold_needed
        self._hold_episodes: np.ndarray | None = None  # per sub-env: does keep_hold act in its episode
        self.greedy_share = greedy_share
        self._greedy_episodes: np.ndarray | None = None  # per sub-env: is its episode a greedy one
        self.relay = relay if relay_share > 0 else None
        self.relay_share = relay_share
        self.relay_needed = relay_needed
        self._relay_episodes: np.ndarray | None = None  # per sub-env: is its episode a relayed one
        self.polyak_per_cycle = polyak_per_cycle
        self.norm_eps = norm_eps
        self.demo_buffer = demo_buffer
        self.demo_batch = demo_batch
        self.bc_lambda1 = bc_lambda1
        self.bc_lambda2 = bc_lambda2
        self.q_filter = q_filter
        self.bf16 = bf16
        self.twin_target = twin_target
        policy_kwargs = dict(kwargs.get("policy_kwargs") or {})
        if twin_critics:
            policy_kwargs["n_critics"] = 2
        if policy_kwargs.get("optimizer_class", th.optim.Adam) is th.optim.Adam:  # fused: one kernel per step
            policy_kwargs["optimizer_kwargs"] = {"fused": True, **policy_kwargs.get("optimizer_kwargs", {})}
        kwargs["policy_kwargs"] = policy_kwargs
        super().__init__(*args, **kwargs)
        self.target_policy_noise = target_noise  # SB3's TD3 attributes, which its DDPG sets itself
        self.target_noise_clip = target_noise_clip

    def _setup_model(self) -> None:
        super()._setup_model()
        for group in self.actor.optimizer.param_groups:
            group["lr"] = self.actor_lr
        for group in self.critic.optimizer.param_groups:
            group["lr"] = self.critic_lr
        self.normalizer = GoalNormalizer(self.observation_space, self.norm_eps)  # type: ignore[arg-type]
        self._norm_pos = 0
        self._ext = self.actor.features_extractor  # shared by actor and critic; targets hold the same stats
        nets = [self.actor.mu, self.actor_target.mu, *self.critic.q_networks, *self.critic_target.q_networks]
        self._split = {id(net): _split_head(net) for net in nets}
        self.last_train_stats: dict[str, float] = {}
        self.lineage: list[dict[str, Any]] = []  # the saved states a warm start came from (methods.state)

    # -- exploration ----------------------------------------------------------------------------------
    def _sample_action(self, learning_starts: int, action_noise: Any = None, n_envs: int = 1) -> Any:
        """SB3's action (policy + Gaussian noise), replaced by a uniform random action w.p. ``random_eps``;
        then, with ``keep_hold``, the fingers closed in every row whose observation it picks; then, with
        ``greedy_share``, the policy's own action in the sub-envs whose episode is a greedy one. With ``relay``,
        SB3's action is the policy's for the relay's goals in the rows of relayed episodes it picks."""
        real = self._last_obs
        self._last_obs = self._relayed(real, n_envs)
        try:
            action, buffer_action = super()._sample_action(learning_starts, action_noise, n_envs)
        finally:
            self._last_obs = real  # what the transition stores, and what the levers below read
        if self.random_eps > 0:
            buffer_action = random_actions(buffer_action, self.random_eps, self.random_keeps_grip)
        if self.keep_hold is not None:
            if self._hold_episodes is None:
                self._hold_episodes = np.zeros(n_envs, dtype=bool)
                self._draw_holds(self._last_obs, np.ones(n_envs, dtype=bool))
            buffer_action = buffer_action.copy()
            buffer_action[self.keep_hold(self._last_obs) & self._hold_episodes, GRIP] = -1.0
        if self.greedy_share > 0:
            if self._greedy_episodes is None:
                self._greedy_episodes = draw_episodes(None, np.ones(n_envs, dtype=bool), self.greedy_share)
            if self._greedy_episodes.any():
                assert self._last_obs is not None  # SB3 sets it before the first action
                own = self.policy.scale_action(self.predict(self._last_obs, deterministic=True)[0])
                buffer_action = np.where(self._greedy_episodes[:, None], own, buffer_action)
        if self.random_eps > 0 or self.keep_hold is not None or self.greedy_share > 0:
            action = self.policy.unscale_action(buffer_action)
        return action, buffer_action

    def _relayed(self, obs: Any, n_envs: int) -> Any:
        """``obs`` with the relay's goals in the rows of relayed episodes that ``relay`` picks (``obs`` itself
        where none, or without ``relay``)."""
        if self.relay is None:
            return obs
        if self._relay_episodes is None:
            self._relay_episodes = np.zeros(n_envs, dtype=bool)
            self._draw_relays(obs, np.ones(n_envs, dtype=bool))
        rows, goals = self.relay(obs)
        rows = rows & self._relay_episodes
        if not rows.any():
            return obs
        return {**obs, "desired_goal": np.where(rows[:, None], goals, obs["desired_goal"])}

    def _store_transition(
        self,
        replay_buffer: Any,
        buffer_action: np.ndarray,
        new_obs: Any,
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """SB3's, then fresh draws of ``hold_share``, ``greedy_share`` and ``relay_share`` for each sub-env whose
        episode ended."""
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        ended = np.asarray(dones, dtype=bool)
        if self._hold_episodes is not None:
            self._draw_holds(new_obs, ended)  # new_obs: the new episodes' first
        if self._greedy_episodes is not None:
            self._greedy_episodes = draw_episodes(self._greedy_episodes, ended, self.greedy_share)
        if self._relay_episodes is not None:
            self._draw_relays(new_obs, ended)

    def episodes_restarted(self) -> None:
        """The envs were reset outside SB3's loop (a curriculum's switch): every sub-env begins an episode,
        and the next action draws ``hold_share``, ``greedy_share`` and ``relay_share`` for them."""
        self._hold_episodes = None
        self._greedy_episodes = None
        self._relay_episodes = None

    def _draw_relays(self, obs: Any, starting: np.ndarray) -> None:
        self._relay_episodes = self._draw(self._relay_episodes, self.relay_needed, self.relay_share, obs, starting)

    def _draw_holds(self, obs: Any, starting: np.ndarray) -> None:
        self._hold_episodes = self._draw(self._hold_episodes, self.hold_needed, self.hold_share, obs, starting)

    @staticmethod
    def _draw(
        flags: np.ndarray | None,
        needed: Callable[[Any], np.ndarray] | None,
        share: float,
        obs: Any,
        starting: np.ndarray,
    ) -> np.ndarray:
        """``flags`` with ``share`` drawn afresh (:func:`draw_episodes`) for the sub-envs ``starting`` an episode at
        ``obs`` that ``needed`` picks (all of them without it), and False for the others starting one."""
        picked = starting & needed(obs) if needed is not None else starting
        return draw_episodes(flags, picked, share) & ~(starting & ~picked)

    # -- normaliser -----------------------------------------------------------------------------------
    def update_normalizer(self) -> None:
        """Add the transitions stored since the last call to the running statistics, then write the
        statistics into every normaliser of the policy (online and target networks)."""
        buf = self.replay_buffer
        end = buf.pos if not buf.full or self._norm_pos < buf.pos else buf.pos + buf.buffer_size
        idx = np.arange(self._norm_pos, end) % buf.buffer_size
        self._norm_pos = buf.pos
        if len(idx) == 0:
            return
        self.normalizer.update({key: buf.observations[key][idx] for key in buf.observations})
        self.normalizer.apply(self.policy)

    # -- one cycle of gradient steps ------------------------------------------------------------------
    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        self.update_normalizer()
        self.policy.set_training_mode(True)
        logs: dict[str, list[float]] = {}
        for _ in range(gradient_steps):
            self._n_updates += 1
            for key, value in self.update(self.sample_batch(batch_size)).items():
                logs.setdefault(key, []).append(value)
            if not self.polyak_per_cycle:
                self._polyak()
        if self.polyak_per_cycle:
            self._polyak()
        self.last_train_stats = {key: float(np.mean(values)) for key, values in logs.items()}
        for key, value in self.last_train_stats.items():
            self.logger.record(f"train/{key}", value)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def sample_batch(self, batch_size: int) -> Batch:
        """A training batch: ``batch_size - demo_batch`` replay samples, then the demo samples."""
        data = self.replay_buffer.sample(batch_size - self.demo_batch)
        parts = [data]
        if self.demo_buffer is not None and self.demo_batch > 0:
            parts.append(self.demo_buffer.sample(self.demo_batch))
        ext = self._ext
        with th.no_grad():  # the normaliser is applied once per batch, not once per network
            if len(parts) == 1:  # no copies by th.cat
                d = data
                return Batch(ext(d.observations), ext(d.next_observations), d.actions, d.rewards, d.dones)
            return Batch(
                obs=th.cat([ext(p.observations) for p in parts]),
                next_obs=th.cat([ext(p.next_observations) for p in parts]),
                actions=th.cat([p.actions for p in parts]),
                rewards=th.cat([p.rewards for p in parts]),
                dones=th.cat([p.dones for p in parts]),
            )

    def _run(self, net: th.nn.Module, x: th.Tensor) -> th.Tensor:
        """``net(x)``, its hidden layers under bf16 autocast when ``bf16`` is on; the output layer (Q-values,
        actions) always in fp32, so Q-values near -1/(1-gamma) keep their resolution."""
        body, head = self._split[id(net)]
        with th.autocast("cpu", dtype=th.bfloat16, enabled=self.bf16):
            h = body(x)
        return head(h.float())

    def target_action(self, next_obs: th.Tensor) -> th.Tensor:
        """The target actor's action on ``next_obs``, with TD3's clipped noise when ``target_policy_noise`` is set."""
        action = self._run(self.actor_target.mu, next_obs)
        if self.target_policy_noise > 0:
            noise = th.randn_like(action) * self.target_policy_noise
            noise = noise.clamp(-self.target_noise_clip, self.target_noise_clip)
            action = (action + noise).clamp(-1.0, 1.0)
        return action

    def critic_target_value(self, batch: Batch) -> th.Tensor:
        """The critic's regression target ``r + (1 - done) * gamma * Q'(s', a')``, ``Q'`` the smallest of the
        target critics (their mean with ``twin_target = "mean"``; one: DDPG's), clipped to ``[-1/(1-gamma), 0]``
        when ``clip_target`` is on."""
        with th.no_grad():
            next_in = th.cat([batch.next_obs, self.target_action(batch.next_obs)], 1)
            values = [self._run(q, next_in) for q in self.critic_target.q_networks]
            if len(values) == 1:
                next_q = values[0]
            elif self.twin_target == "mean":
                next_q = th.stack(values).mean(0)
            else:
                next_q = th.min(th.stack(values), 0).values
            target = batch.rewards + (1 - batch.dones) * self.gamma * next_q
            if self.clip_target:
                target = target.clamp(-1.0 / (1.0 - self.gamma), 0.0)
        return target

    def update(self, batch: Batch) -> dict[str, float]:
        """One DDPG update on normalised features: critic step, then actor step (HER's losses). With twin
        critics the critic loss is the mean of theirs, so it reads as one critic's."""
        q_net = self.critic.q_networks[0]
        target = self.critic_target_value(batch)
        obs_action = th.cat([batch.obs, batch.actions], 1)
        q = self._run(q_net, obs_action)
        critic_loss = F.mse_loss(q, target)
        if len(self.critic.q_networks) > 1:
            others = [F.mse_loss(self._run(net, obs_action), target) for net in self.critic.q_networks[1:]]
            critic_loss = (critic_loss + sum(others)) / len(self.critic.q_networks)
        self.critic.optimizer.zero_grad()
        critic_loss.backward()
        self.critic.optimizer.step()

        q_net.requires_grad_(False)  # the actor loss needs no critic gradients
        pi = self._run(self.actor.mu, batch.obs)
        q_pi = self._run(q_net, th.cat([batch.obs, pi], 1))
        actor_loss = -q_pi.mean() + self.action_l2 * pi.pow(2).mean()
        stats = {"critic_loss": critic_loss.item(), "q_mean": q.mean().item()}
        if self.demo_buffer is not None and self.demo_batch > 0:
            n = self.demo_batch
            bc, mask = self.bc_loss(pi[-n:], batch.actions[-n:], q[-n:].detach(), q_pi[-n:].detach())
            actor_loss = self.bc_lambda1 * actor_loss + self.bc_lambda2 * bc
            stats["q_filter_pass"] = mask.mean().item()
        self.actor.optimizer.zero_grad()
        actor_loss.backward()
        self.actor.optimizer.step()
        q_net.requires_grad_(True)
        stats["actor_loss"] = actor_loss.item()
        return stats

    def bc_loss(
        self, pi_demo: th.Tensor, a_demo: th.Tensor, q_demo: th.Tensor, q_pi_demo: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """Nair et al.'s behaviour cloning ``sum ||pi(s) - a_demo||^2`` over the demo samples the Q-filter
        keeps, those with ``Q(s, a_demo) > Q(s, pi(s))`` (all of them when ``q_filter`` is off).
        Returns the loss and the 0/1 mask of kept samples."""
        mask = (q_demo > q_pi_demo).float().detach() if self.q_filter else th.ones_like(q_demo)
        return (mask * (pi_demo - a_demo).pow(2)).sum(), mask

    def _polyak(self) -> None:
        polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
        polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "demo_buffer"]
