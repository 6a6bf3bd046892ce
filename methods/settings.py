"""The settings of the DDPG+HER methods, one frozen dataclass per concern, each checking its own fields:

- :class:`CoreSettings`: the DDPG+HER core every method of the family shares;
- :class:`CurriculumSettings`: TATD's stages and delta schedule;
- :class:`DemoSettings`: the demonstrations of ``overcoming`` (Nair et al. 2018);
- :class:`LeverSettings`: issue #18's research levers, off by default;
- :class:`RunSettings`: warm starts and stage snapshots.

``methods.her_family.HerConfig`` is all of them in one flat record: the keys a protocol or ``--set`` names (a
field's name says its concern), and what a trial's id is made from. A component takes the concern it uses.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import envs
from envs.levers import PLACED_CUBES
from envs.two_cube import AIR_HEIGHT
from methods import checks


def field_names(concern: type) -> tuple[str, ...]:
    """The fields a settings class declares itself (not those of the classes it extends)."""
    return tuple(f.name for f in dataclasses.fields(concern) if f.name in concern.__annotations__)


@dataclass(frozen=True)
class CoreSettings:
    """The DDPG+HER core (defaults: HER, baselines ``her/experiment/config.py``), shared by every method of the
    family; ``shaping_scale`` is the reward term of ``reward_shaping``."""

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
    """Hidden layers of the update under bf16 autocast (outputs fp32) where the CPU computes bf16 natively
    (``methods.core.native_bf16``: AMX or AVX512-BF16; ~5x faster at batch 2048 with AMX), fp32 elsewhere,
    where emulated bf16 is slower. The trial records which (``bf16_native`` in trial.json): results are
    deterministic on one machine, not across the two precisions."""
    shaping_scale: float = 0.0
    """Scale of the potential-based shaping term (0: sparse reward only)."""

    def check(self) -> None:
        """Raise ``ValueError`` (one line naming the setting) for any of these fields out of its range."""
        checks.integers(self, 1, "n_envs", "episodes_per_env", "gradient_steps", "batch_per_env", "buffer_size")
        checks.integers(self, 0, "her_k")
        checks.within(self, "gamma", 0.0, 1.0, open_high=True)
        checks.within(self, "tau", 0.0, 1.0, open_low=True)
        checks.positive(self, "actor_lr", "critic_lr", "norm_eps", "norm_clip")
        checks.non_negative(self, "action_l2", "noise_eps", "shaping_scale")
        checks.within(self, "random_eps", 0.0, 1.0)
        checks.flags(self, "polyak_per_cycle", "clip_target", "bf16")

    def __post_init__(self) -> None:
        self.check()


@dataclass(frozen=True)
class CurriculumSettings:
    """TATD's curriculum: the stages and the schedule of delta inside each (eq. 1, or the success rule)."""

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
    ``anneal_fraction`` of the stage; or one of two levers (not the paper's, ``methods.curriculum.SuccessRule``):
    "success", one of ``delta_rungs`` steps down whenever the training success at the current delta over
    the last ``delta_window`` episodes reaches ``delta_level`` (a sliding window checked every cycle; with
    exploration noise a solved A1 trains at 0.28 success at 0.5 cm, so at level 0.3 it can stall short); or
    "evaluated", one step down at each checkpoint where the runner's greedy success on the stage at the
    current delta reaches ``delta_level``."""
    delta_level: float = 0.3
    """Success that moves delta one step down: training success ("success" rule) or the runner's greedy
    success ("evaluated"). Training success includes exploration noise: the A2 screen's best arm trained at
    0.1-0.2 while its greedy 5 cm success rose to 0.5, so under "success" a level of 0.5 would hold delta at
    5 cm for good."""
    delta_rungs: int = 20
    """Equal steps from delta_start to delta_end ("success" and "evaluated" rules)."""
    delta_window: int = 64
    """Training episodes since the last step that the success is measured over ("success" rule)."""
    delta_back_level: float | None = None
    """A lever ("evaluated" rule only): at a checkpoint whose greedy success on the stage at 5 cm falls below
    this, delta steps one rung back up instead of down (None: never). On T every arm that tightened delta
    came apart at its tightest delta (t_precision), losing what it had held at 5 cm."""
    delta_hold_level: float | None = None
    """A lever ("evaluated" rule only): on the curriculum's last stage (T), the greedy success at
    ``delta_start`` that moves delta off its first rung, in place of ``delta_level`` (None: ``delta_level``);
    the later rungs, and the earlier stages, keep ``delta_level``. Recipe v3's seed 0 left 5 cm at T's 5 cm
    success of 0.5 (6.35M) and never passed 0.84 there, while seed 1 reached 0.96: a higher level holds T at
    the coarse reward until its gross skill is there. A step back (``delta_back_level``) to the first rung
    needs this level again to leave it."""
    delta_hold_steps: int = 0
    """With ``delta_hold_level``: the hold applies for the first this many env steps of the last stage only; after
    them ``delta_level`` moves delta off its first rung (0: no limit). A T whose 5 cm success never reaches the
    hold level would otherwise never train at a tighter delta: recipe v3's seed 0 never passed 0.84 at 5 cm,
    and from a T held at 0.92-0.98 at 5 cm, ``t_precision``'s best arm took ~1.3M steps to 0.84-0.92 at 0.5 cm,
    so within issue #18's 10M the hold must end by ~8.5M. The steps count from the stage's start in this run: a
    warm start (``init_from``, even with ``init_keeps_delta``) begins its stage's count afresh."""
    delta_final_train: float | None = None
    """A lever (not the paper's): on the curriculum's last stage (T), once delta stands at ``delta_end`` (its
    last rung, or the end of eq. (1)'s anneal), the training envs, reward and exploration use this tighter
    threshold instead, while the runner still scores at its own (0.5 cm): a margin for a policy that ends a
    few millimetres out. Recipe v5's final T policy: of its 55 evaluation episodes that moved cube 2 and
    failed, 24 ended with cube 2 5-7.5 mm from its air target (results/README.md, "T's handover"). The
    checkpoints' ``delta`` shows it. None: off."""
    stage_shares: tuple[float, ...] = ()
    """Share of the total budget per stage when the protocol gives no per-stage budget (empty: equal)."""
    converge_threshold: float = 0.9
    """A stage ends early once the runner's success on it at the nominal delta reaches this (in (0, 1])."""

    def check(self) -> None:
        """Raise ``ValueError`` (one line naming the setting) for any of these fields out of its range."""
        self.check_stages()
        checks.positive(self, "delta_start", "delta_end")
        if not self.delta_end <= self.delta_start:
            raise ValueError(f"need delta_end <= delta_start, got {self.delta_end} > {self.delta_start}")
        checks.within(self, "anneal_fraction", 0.0, 1.0)
        checks.within(self, "converge_threshold", 0.0, 1.0, open_low=True)
        checks.one_of(self, "delta_rule", ("linear", "success", "evaluated"))
        checks.within(self, "delta_level", 0.0, 1.0, open_low=True)
        checks.integers(self, 1, "delta_rungs", "delta_window")
        if self.delta_final_train is not None:
            checks.positive(self, "delta_final_train")
            if not self.delta_final_train < self.delta_end:
                raise ValueError(
                    f"delta_final_train must lie below delta_end ({self.delta_end}), got {self.delta_final_train}"
                )
        checks.integers(self, 0, "delta_hold_steps")
        if self.delta_hold_steps and self.delta_hold_level is None:
            raise ValueError("delta_hold_steps limits delta_hold_level's hold: set delta_hold_level")
        for name in ("delta_back_level", "delta_hold_level"):  # the "evaluated" rule's optional levels
            if getattr(self, name) is not None:
                checks.within(self, name, 0.0, 1.0, open_low=True)
                if self.delta_rule != "evaluated":
                    raise ValueError(f'{name} needs delta_rule = "evaluated", got {self.delta_rule!r}')

    def check_stages(self) -> None:
        """Raise ``ValueError`` (one line) for stages that are not distinct tasks, or shares that do not fit them."""
        if not isinstance(self.stages, (tuple, list)) or not self.stages:
            raise ValueError(f"stages must be a non-empty list of tasks {envs.TASKS}, got {self.stages!r}")
        for task in self.stages:
            if task not in envs.TASKS:
                raise ValueError(f"stages: unknown curriculum stage {task!r}; expected one of {envs.TASKS}")
        if len(set(self.stages)) != len(self.stages):
            raise ValueError(f"stages must not repeat a task, got {list(self.stages)}")
        shares = self.stage_shares
        if not isinstance(shares, (tuple, list)) or not all(
            not isinstance(s, bool) and isinstance(s, (int, float)) and 0 < s < float("inf") for s in shares
        ):
            raise ValueError(f"stage_shares must be a list of positive numbers, got {shares!r}")
        if shares and len(shares) != len(self.stages):
            raise ValueError("stage_shares must have one entry per stage")

    def __post_init__(self) -> None:
        self.check()


@dataclass(frozen=True)
class DemoSettings:
    """Demonstrations (Nair et al. 2018, ``overcoming``): a buffer of scripted episodes and the BC loss."""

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

    def check(self) -> None:
        """Raise ``ValueError`` (one line naming the setting) for any of these fields out of its range."""
        checks.integers(self, 1, "demo_batch")
        checks.integers(self, 0, "demos")
        checks.non_negative(self, "bc_lambda1", "bc_lambda2")
        checks.flags(self, "q_filter")

    def __post_init__(self) -> None:
        self.check()


@dataclass(frozen=True)
class LeverSettings:
    """The research levers of issue #18 (not the paper's; each off by default): what training episodes start
    from and are rewarded with, how the replay sampler relabels and permutes, the normaliser's goal statistics,
    the critic's target."""

    placed_start: float = 0.0
    """Probability that a training episode of A2 or T starts with cube 1 already on its target, leaving
    only cube 2 to place (a reset to a demonstration's midway state, after Nair et al.'s resets to demo
    states; the wrapper ``envs.levers.PlacedStart``). Evaluation always uses the standard reset. 0: off."""
    grasped_start: float = 0.0
    """A lever (not the paper's): probability that a training episode of T starts with cube 2 held in the
    closed gripper (after HER's pick-and-place, whose training episodes started half from a grasped state;
    the wrapper ``envs.levers.GraspedStart``), so lifting to the air target is seen from the first step.
    Evaluation always uses the standard reset. 0: off."""
    handover_start: float = 0.0
    """A lever (not the paper's): probability that a training episode of T starts at the handover, cube 1 on
    its target and the open gripper at rest 1-4 cm above it (the wrapper ``envs.levers.HandoverStart``): where
    the recipe's greedy T policies stop in 15-40% of their evaluation episodes, their critics valuing every
    action there alike and below any return (``tatd probe handover``; results/README.md, "T's handover").
    Evaluation always uses the standard reset. Not with ``grasped_start`` (both move the gripper). 0: off."""
    air_target: float = 0.0
    """A lever (not the paper's): probability that a training episode of A2 has cube 2's target lifted into
    the air as T draws one, over the same layout (the wrapper ``envs.levers.AirTarget``; FetchPickAndPlace
    lifts half its targets). The recipe's A2 policies place cube 1 in 92% / 90% of A2 episodes and in 8% / 24%
    of the same episodes with cube 2's target lifted (seeds 1 / 0, ``tatd probe cubes``), so T begins by
    relearning cube 1. The
    stage's evaluation and converge rule keep A2's standard reset. 0: off."""
    placed_cube: str = "cube1"
    """Which cube a placed start places: "cube1", or "either", a lever after Lanier et al.'s resets with
    blocks placed: on A2 cube 1 or cube 2 at random (on T cube 1: an air target holds no cube)."""
    reward: str = "sparse"
    """Training reward of the two-cube tasks: "sparse", the paper's eq. (5)/(6); or "per_cube", a working
    variant (not the paper's) that pays each required cube's share, so placing cube 1 alone earns -0.5 on
    A2 and T. It is the reward of the replay sampler (``envs.REWARDS``), which recomputes every sampled
    reward; the env's own reward (logged returns) stays the paper's, and evaluation scores success at 0.5 cm."""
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
    gymnasium-robotics' Fetch tasks do, so a cube may start near its own target; "fetch_a2" draws so on A2
    and T and as "separated" on A1. Evaluation always uses the standard ("separated") reset."""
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
    twin_critics: bool = False
    """A lever (not the paper's): TD3's clipped double Q (Fujimoto et al. 2018): two critics, both regressed on
    a target made from the smaller of the two target critics' values, against the overestimation a single
    critic's target feeds back on itself; the actor follows the first critic. A warm start from a one-critic
    state loads it into the first critic and leaves the second one as initialised (``methods.state``)."""
    twin_target: str = "min"
    """With ``twin_critics``, how the two target critics' values make the target: "min", TD3's clipped double Q;
    or "mean", a lever (not the paper's): their mean, an ensemble without the minimum's pessimism. HER with
    the minimum on FetchPickAndPlace failed every goal above 0.28 m at 1.4M steps, without it only those above
    0.40 m (``pnp_grip``: rare successes for high goals are worth less under the smaller critic)."""
    target_noise: float = 0.0
    """A lever (not the paper's): std of TD3's target smoothing, Gaussian noise on the target action (in the
    actor's [-1, 1] range; TD3: 0.2), so the target cannot exploit a narrow peak of the critic. 0: off."""
    target_noise_clip: float = 0.5
    """Bound of the target smoothing noise, +- (TD3: 0.5); used only with ``target_noise``."""
    explore_delta: bool = False
    """A lever (not the paper's): exploration at the scale of the threshold. At each cycle start the Gaussian
    noise's std (``noise_eps``) and the random-action probability (``random_eps``) are the configured ones
    times delta / delta_start, so a stage explores as HER does at 5 cm and ten times less at 0.5 cm
    (``methods.callbacks.ExplorationFollowsDelta``). On T the gripper's action is a step of the finger
    position, so HER's random actions open the fingers about every 7th step and drop a cube held in the air
    (``random_keeps_grip``), and its noise moves the gripper ~1 cm per step.
    Needs a curriculum (a two-cube task)."""
    random_keeps_grip: bool = False
    """A lever (not the paper's): a uniformly random exploration action moves the arm only; its gripper
    command stays the policy's (with the Gaussian noise), so random actions explore motion without opening
    the fingers on a held cube. ``tatd probe hold`` (results/t_precision/hold.csv): under HER's exploration
    a cube lifted in the closed gripper leaves it within 50 steps in 20 of 20 episodes (median 6 steps);
    with random actions that keep the grip, and the same noise, it stays in all 20."""
    hold_air: float = 0.0
    """A lever (not the paper's): in a share P of the training episodes (drawn per sub-env at each episode
    start), exploration never opens the fingers on a cube bound for the air. While the gripper holds a cube
    whose target is above the table (``envs.two_cube.held_for_air``), every action's gripper command is
    "closed", so a held cube is carried wherever the arm's exploration takes it and its air positions become
    relabelled goals; in the other episodes the policy's own grip acts (and drops it), so the critic sees what
    the grip does. The policy's command, and evaluation, are left alone. On A1 and A2 (table targets) it does
    nothing. 0: off. After ``tatd probe cubes`` and the critic's values
    (results/t_switch): started with cube 1 placed and cube 2 in the closed gripper, a scripted carry ends
    within 5 cm in 12 of 12 episodes (return -1.1), but the policy's gripper command is -0.1 to -0.15, so its
    exploration noise opens the fingers and the cube drops (return -35.6), and the critic rates the carry's
    first action no higher than the policy's (Q -23.2 against -23.2) after 1.36M T steps of grasped starts."""
    greedy_share: float = 0.0
    """A lever (not the paper's): in a share P of the training episodes (drawn per sub-env at each episode
    start), every action is the policy's own, without exploration noise or random actions, so the replay
    buffer holds the states the deterministic policy reaches, as the runner's evaluation acts (Ape-X and
    R2D2 give each actor its own exploration level, some near-greedy). After ``tatd probe handover`` on recipe
    v5's final T policy (results/README.md, "T's handover"): in 30 of 200 episodes it never moved cube 2, in 29
    of them having brought cube 1 within 1 cm (five traced: then at rest ~2 cm above it); its critics rated
    staying, lifting and its own action there alike (mean differences -0.1 and -0.5, at most 3.1; Q of its
    action -28.5 to -74.5), and a 4-step lift handed back to it placed cube 2 in 14 of the 30.
    Its noisy training episodes moved cube 2 in 95% (88-100% a checkpoint), its evaluations in 79%: exploration
    leaves that fixed point before the critic learns it. The training success the curriculum reads ("success"
    rule) counts these episodes too. 0: off."""
    relay_share: float = 0.0
    """A lever (not the paper's), after RHER's self-guided exploration (Luo et al. 2022, "Relay Hindsight
    Experience Replay": a learnt simpler subtask's policy leads exploration to the states the harder subtask
    needs): in a share P of the training episodes whose cube 2 target is in the air (drawn per sub-env at each
    such episode start), while cube 1 lies within 2 cm of its target and cube 2 rests on the table, not held
    and not yet under its target (``envs.two_cube.relay_goals``), the exploration action (its noise and random
    actions as usual) is the policy's for cube 2's target brought down to the table under it, the kind of goal A2
    trained, instead of the episode's; the transitions keep the episode's goal, and the policy's own action on it
    takes over once cube 2 is held, lifted or under its target, or cube 1 leaves its own (in a placed start, the
    relay acts from the first step). A greedy episode (``greedy_share``) acts on its own goal. For T's handover:
    the recipe's final T policies stop over the cube 1 they placed in 15-40% of their evaluation episodes
    (``tatd probe handover``; ``greedy_share``'s docstring), while their A2 skill carries cube 2 across the
    table. Evaluation is left alone. 0: off."""
    action_l2_final: float | None = None
    """A lever (not the paper's): on the curriculum's last stage (T), once delta stands at ``delta_end`` (its last
    rung, or the end of eq. (1)'s anneal), the actor's action penalty is this instead of ``action_l2`` (set at
    each cycle start by ``methods.callbacks.ExplorationFollowsDelta``; the earlier stages and T's coarser deltas
    keep ``action_l2``, and a step back up from the last rung restores it). After ``tatd probe handover`` on the
    recipe's final T policies (results/README.md, "T's handover"): in the 29-79 of 200 episodes that never move
    cube 2, the gripper rests above the placed cube 1 with its action near zero, and the critics value staying,
    lifting and the policy's own action within 0.7 of each other on average; HER's penalty (``action_l2`` = 1 on
    the mean squared action, up to 1) is of the size of those differences, so where the critic is flat it
    likely holds the actor at rest. Where the last stage's delta never moves (a method without a curriculum, or
    ``tatd_her_no_td``'s fixed 0.5 cm), it acts from that stage's start. None: off."""
    air_ramp: int = 0
    """A lever (not the paper's): a schedule of T's air targets, as eq. (1) is one of its threshold. Over the
    first ``air_ramp`` steps of T, cube 2's training targets are drawn at most a cap above the table that rises
    linearly from ``air_ramp_start`` to T's highest (30 cm), then over T's whole 5-30 cm (``TwoCubeEnv.
    set_air_cap``, set at each cycle start by ``methods.callbacks.AirRamp``). After ``tatd probe cubes`` on
    t_switch's ends (results/t_switch): policies from an A2 state picked cube 2 for air targets below 17.5 cm
    (0.44-0.69 within 5 cm) and for none above, while they carried a cube handed to them that high. Evaluation
    keeps T's reset. 0: off."""
    air_ramp_start: float = 0.10
    """The air targets' cap at T's start under ``air_ramp``, metres above the table (5-30 cm)."""
    air_relabel: float = 0.0
    """A lever (not the paper's): goals from T's own distribution in the sampler, as RIG relabels with goals
    drawn from its prior (Nair, Pong et al. 2018). On T, a share P of the sampled transitions (relabelled or
    not) has cube 2's target height redrawn as T's reset draws one (5 cm above the table to the current cap,
    30 cm but under ``air_ramp``), its x and y kept, before the reward is computed
    (``methods.buffer.RedrawColumn``). Policies from an A2 state picked cube 2 for air targets below 17.5 cm
    and for none above (``tatd probe cubes``, results/t_switch): a real target above that is met almost never,
    and a relabelled one is as high as the cube went, so no sample shows a pick from the table under a high
    target; redrawn, the picks and lifts made for low targets are valued under high ones too, through the
    carries the critic knows (``grasped_start``). A1 and A2 draw nothing. 0: off."""
    twin_delta: bool = False
    """A lever (not the paper's): on T, the target critics' combination follows delta: their mean while delta
    is T's first value, their minimum while it is below (set at each cycle start by
    ``methods.callbacks.ExplorationFollowsDelta``; a warm start that keeps a tightened delta starts on the
    minimum, and ``delta_back_level``'s step back to the first rung returns to the mean); A1 and A2 keep
    ``twin_target``, and without a T stage it does nothing. From recipe v2: with the
    mean in every stage, A1 and A2 were solved and T lifted cube 2 at 5 cm on both seeds, then seed 0 came
    apart at delta = 1 cm (5 cm 0.60 -> 0.08); switched to the minimum from its 6.5M state (delta 3.5 cm), it
    held and reached 0.52 at 0.5 cm (``t_v2``'s ``min``). T only, so a trial with it trains A1 and A2 as one
    without it does and can go on from that one's A2 snapshot (``tatd run --reuse``). Needs
    ``twin_critics``, ``twin_target = "mean"`` and a curriculum."""
    reward_delta: bool = False
    """A lever (not the paper's): on T, the sampler's reward follows delta: the paper's sparse reward while
    delta is T's first value, the per-cube one (``reward = "per_cube"``) while it is below; A1 and A2 keep the
    sparse reward. After recipe v2 and ``t_v2``: from T's start the per-cube reward kept cube 2 from being
    lifted (``t_switch``: 0.00-0.02 at 5 cm against the sparse reward's 0.20-0.24), while on ``t_precision``'s
    T at 0.5 cm it took cube 1's median final distance from 0.58 to 0.25 cm and T from 0.38 to 0.92; with the
    critics' minimum at 0.5 cm (``t_v2``'s ``min``) cube 1 is the main failure (25% of 200 episodes). T only,
    like ``twin_delta``. Needs ``reward = "sparse"``; on a stage whose delta never moves it does nothing."""
    reward_delta_final: bool = False
    """With ``reward_delta``: the per-cube reward starts on T only once delta reaches its final value
    (``delta_end``), not at its first step below ``delta_start``. After recipe v4's seed 0: switched at the first
    step (4.5 cm, from v3's own state), delta stalled at 3.5-4 cm and cube 2 fell back (5 cm 0.42-0.50 to 7.15M,
    against v3's 0.64-0.74 at 1 cm), while ``t_precision``'s per-cube arm gained at 0.5 cm from a T held at 5 cm
    at 0.92-0.98. The switch follows the current delta, so ``delta_back_level``'s step back up from the last rung
    returns to the sparse reward. Needs ``reward_delta``."""
    smooth_delta: bool = False
    """A lever (not the paper's): TD3's target smoothing at the scale of the threshold: at each cycle start
    its std is ``target_noise`` times delta / delta_start (``methods.callbacks.ExplorationFollowsDelta``).
    On T the smoothing held the policy at 5 cm (t_from_t's fixed5_td3) and took it apart at 0.5 cm, where
    it blurs the target over 1-2.5 cm of motion (t_precision). Needs ``target_noise`` > 0 and a curriculum."""

    def check(self) -> None:
        """Raise ``ValueError`` (one line naming the setting) for any of these fields out of its range."""
        checks.within(self, "placed_start", 0.0, 1.0)
        checks.within(self, "grasped_start", 0.0, 1.0)
        checks.within(self, "handover_start", 0.0, 1.0)
        if self.handover_start > 0.0 and self.grasped_start > 0.0:
            raise ValueError("handover_start and grasped_start both move T's gripper at a reset: set one of them")
        checks.within(self, "air_target", 0.0, 1.0)
        checks.within(self, "hold_air", 0.0, 1.0)
        checks.within(self, "greedy_share", 0.0, 1.0)
        checks.within(self, "relay_share", 0.0, 1.0)
        if self.action_l2_final is not None:
            checks.non_negative(self, "action_l2_final")
        checks.integers(self, 0, "air_ramp")
        checks.within(self, "air_relabel", 0.0, 1.0)
        checks.within(self, "air_ramp_start", *AIR_HEIGHT)
        checks.one_of(self, "placed_cube", PLACED_CUBES)
        checks.one_of(self, "reward", tuple(envs.REWARDS))
        checks.one_of(self, "relabel", ("joint", "per_cube"))
        checks.one_of(self, "layout", envs.LAYOUTS)
        checks.within(self, "swap_cubes", 0.0, 1.0)
        checks.one_of(self, "goal_norm", ("running", "workspace"))
        checks.flags(self, "twin_critics", "explore_delta", "random_keeps_grip", "smooth_delta", "twin_delta")
        checks.flags(self, "reward_delta", "reward_delta_final")
        if self.reward_delta_final and not self.reward_delta:
            raise ValueError("reward_delta_final moves reward_delta's switch: it needs reward_delta = true")
        if self.reward_delta and self.reward != "sparse":
            raise ValueError(f"reward_delta switches T from the sparse reward to the per-cube one: not {self.reward!r}")
        checks.one_of(self, "twin_target", ("min", "mean"))
        if self.twin_target != "min" and not self.twin_critics:
            raise ValueError(f"twin_target {self.twin_target!r} combines two critics: set twin_critics = true")
        if self.twin_delta and self.twin_target != "mean":
            raise ValueError('twin_delta switches T from the critics\' mean: set twin_target = "mean"')
        checks.non_negative(self, "target_noise")
        checks.positive(self, "target_noise_clip")
        if self.smooth_delta and not self.target_noise:
            raise ValueError("smooth_delta scales target_noise: set target_noise > 0")

    def __post_init__(self) -> None:
        self.check()


@dataclass(frozen=True)
class RunSettings:
    """Where a run starts from and what it keeps: a warm start from a saved state, snapshots at stage ends."""

    init_from: str = ""
    """A saved training state to start from (a stopped run's ``state/`` folder or the folder holding it):
    its networks, optimisers, normaliser and replay buffer, e.g. stage A2 from an A1-trained run. Step
    counts, curriculum, checkpoints and random state start fresh, and goal statistics this run fixes itself
    (``goal_norm = "workspace"``) replace the loaded running ones. A relative path is from the working
    directory of the trial (the runner's); ``{seed}`` in it stands for the trial's seed (e.g.
    ``runs/a2_s{seed}``: each seed from its own state). Empty: from scratch."""
    init_keeps_delta: bool = False
    """With ``init_from`` and a success rule (``delta_rule`` "success" or "evaluated"): delta goes on from the
    rung the source state stood at in its current stage, which must be this run's first stage, instead of
    restarting at ``delta_start`` (a warm start's curriculum is otherwise the new run's), so a run continued
    past its budget under a new one does not re-climb the rungs it had taken. False: off."""
    stage_snapshots: bool = False
    """Keep a copy of the training state at the end of each stage (a curriculum switch, or the budget's
    end for the last stage) in ``<workdir>/stages/<task>/``, and on the last stage at the cycle where its delta
    first comes down to ``delta_end`` in ``<workdir>/stages/<task>-final_delta/`` (where the last-rung levers,
    ``delta_final_train`` and ``action_l2_final``, start to act), to start later runs from (``init_from``, with
    ``init_keeps_delta`` for the second). Needs a workdir (the runner gives every trial one,
    ``METHOD/seed-S/work``); each copy holds the replay buffer (up to ~1 GB)."""

    def check(self) -> None:
        """Raise ``ValueError`` (one line naming the setting) for any of these fields out of its range."""
        if not isinstance(self.init_from, str) or self.init_from != self.init_from.strip():
            raise ValueError(
                f"init_from must be a path without surrounding blanks (empty: none), got {self.init_from!r}"
            )
        checks.flags(self, "stage_snapshots", "init_keeps_delta")
        if self.init_keeps_delta and not self.init_from:
            raise ValueError("init_keeps_delta takes delta from a warm start's state: set init_from")

    def __post_init__(self) -> None:
        self.check()
