"""The configuration of a training run: :class:`TrainConfig` is the only place a default lives.

``cav-train``'s command line is generated from the dataclass's fields: each field is a flag named
after it (``batch_size`` -> ``--batch-size``; a field's ``metadata["flag"]`` renames it), typed by
its annotation, with its docstring as the help text and its default as the default. Whoever
trains (``cav-train``, ``cav-report methods --train``, ``cav-round``) builds a
:class:`TrainConfig` and calls :func:`training.train.train`, never an argument list.
"""

from __future__ import annotations

import argparse
import ast
import inspect
import itertools
import math
import textwrap
import typing
from dataclasses import MISSING, dataclass, field, fields
from typing import Any

from cav_core.layout import DEFAULT_DENSITY_VEH_H_LANE
from sim_bridge.config import EnvConfig, parse_overrides
from training.device import DEVICES
from training.learner import INITS, MIXERS, OPTIMISERS, TARGETS
from training.ppo import CRITICS
from training.registry import POLICY, method

JOBS_AHEAD = 2
"""Train jobs queued per collector, so that none idles while the learner updates."""
LR_DECAYS_OVER_BUDGET = 509
"""0.991 ** 509 = 1 %: the learning rate's decay period is set so the budget spans this many."""
SOURCES = ("sim", "bags")
LR_DECAY_UNITS = ("budget", "episode", "100-episodes", "none")
"""What ``--lr-decay-unit`` counts (:meth:`TrainConfig.learner_overrides`)."""
DEFAULT_LR_DECAY_UNIT = "100-episodes"
"""The value methods' unit when none is given: in the schedules campaign (qmix, the paper's
setting, 2 seeds, held out) it beat the budget's unit (+0.14 +- 0.01 m/s, +2.5 +- 1.8 reward,
collisions not different) and tied with no decay, while keeping the paper's 0.991 a decay
(docs/results.md, "Schedules and selection")."""
PAPER_TRAINER_RECIPE: dict[str, int] = {"batch_size": 64, "episodes_per_update": 2}
"""The paper's replay recipe (batch 64 episodes, one update per 2 episodes: the project's default
before the cheaper one): what the paper's reproduction and the method table train with."""


# ---------------------------------------------------------------------- learner settings' rules
def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


def _count(value: Any) -> bool:
    return _is_int(value) and value >= 1


def _unit(value: Any) -> bool:
    return _is_number(value) and 0.0 <= value <= 1.0


def _positive(value: Any) -> bool:
    return _is_number(value) and value > 0.0


def _non_negative(value: Any) -> bool:
    return _is_number(value) and value >= 0.0


def _flag(value: Any) -> bool:
    return isinstance(value, bool)


def _one_of(allowed: tuple[str, ...]) -> tuple[Any, str]:
    return (lambda value: isinstance(value, str) and value in allowed), f"one of {allowed}"


def _clip_range(value: Any) -> bool:
    return value is None or (isinstance(value, tuple) and len(value) == 2
                             and all(_is_number(v) for v in value) and value[0] < value[1])


_COUNT = (_count, "an int >= 1")
_UNIT = (_unit, "a number in [0, 1]")
_POSITIVE = (_positive, "a finite number > 0")
_NON_NEGATIVE = (_non_negative, "a finite number >= 0")
_FLAG = (_flag, "true or false")
LEARNER_RULES: dict[str, tuple[Any, str]] = {
    # the value methods' LearnerConfig
    "mixer": _one_of(MIXERS),
    "optimiser": _one_of(OPTIMISERS),
    "init": _one_of(INITS),
    "target": _one_of(TARGETS),
    "gamma": _UNIT,
    "td_lambda": _UNIT,
    "reward_clip": (_clip_range, "null or [LOW, HIGH], finite numbers, LOW < HIGH"),
    "lr": _POSITIVE,
    "lr_decay": (lambda v: _is_number(v) and 0.0 < v <= 1.0, "a number in (0, 1]"),
    "lr_decay_period": _COUNT,
    "target_update_period": _COUNT,
    "target_tau": _UNIT,
    "grad_clip": _POSITIVE,
    "mixer_embed_dim": _COUNT,
    # PPO's PPOConfig (gamma, lr and grad_clip above)
    "critic": _one_of(CRITICS),
    "gae_lambda": _UNIT,
    "clip": (lambda v: _is_number(v) and 0.0 < v < 1.0, "a number in (0, 1)"),
    "value_clip": (_non_negative, "a finite number >= 0 (0: no clip)"),
    "epochs": _COUNT,
    "minibatch_episodes": _COUNT,
    "rollout_episodes": _COUNT,
    "anneal_lr": _FLAG,
    "total_rollouts": _COUNT,
    "entropy_coef": _NON_NEGATIVE,
    "value_coef": _NON_NEGATIVE,
    "critic_hidden": _COUNT,
    "critic_layers": _COUNT,
    "normalise_advantages": _FLAG,
    "value_norm": _FLAG,
}
"""What each field of the learners' configs (:class:`~training.learner.LearnerConfig`,
:class:`~training.ppo.PPOConfig`; ``variant`` is the method's, not a setting) takes: a check and
its words. ``--learner-set`` values are checked against it when the :class:`TrainConfig` is
built, so a bad one is refused before anything starts (a test checks every field has a rule)."""


def check_learner_settings(variant: str, settings: dict[str, Any]) -> None:
    """``ValueError`` naming ``--learner-set NAME=VALUE`` for the first setting of ``settings``
    that breaks its :data:`LEARNER_RULES` rule; names the method's config does not have are left
    to :meth:`~training.registry.Method.config`, which refuses them listing the known ones."""
    known = {f.name for f in fields(method(variant).family.config_class)} - {"variant"}
    for name, value in settings.items():
        if name not in known:
            continue
        check, words = LEARNER_RULES[name]
        if not check(value):
            shown = list(value) if isinstance(value, tuple) else value
            raise ValueError(f"--learner-set {name}={shown!r} is invalid: must be {words}")


@dataclass
class TrainConfig:
    """Everything a run depends on (written to the run's ``config.json``)."""

    variant: str = "qmix"
    """The method: one of the registry's (training.registry): qmix (the paper's), qmix-original,
    vdn, iql, mappo or ippo."""
    source: str = "sim"
    """sim (in-process scenario collectors) or bags (episodes recorded by the stack)."""
    bags: str = ""
    """The folder of bags to learn from (--source bags)."""
    steps: int = 1_500_000
    """Environment-step budget (sim; the paper's: 1.5 M) or data budget (bags: steps / episode
    length updates)."""
    seed: int = 0
    """The run's seed: network initialisation, replay sampling, and the training episodes' seeds
    (hashed with the episode index into the training stream, cav_core.seeds)."""
    out: str = "runs/qmix"
    """The run folder."""
    density: float = DEFAULT_DENSITY_VEH_H_LANE
    """Arrivals, veh/h/lane."""
    workers: int = 2
    """Collectors (sim): local processes, or Ray actors with --ray. Given --collect-ahead, the
    episodes a run collects do not depend on it."""
    ray: str | None = field(default=None, metadata={"nargs": "?", "const": "",
                                                    "metavar": "ADDRESS"})
    """Run the collectors as Ray actors: on a local Ray instance (the flag alone), or on the
    cluster at ADDRESS (HEAD:6379 or auto)."""
    weights_every: int = field(default=1, metadata={"metavar": "K"})
    """Updates between two publications of the learner's weights to the collectors."""
    collect_ahead: int | None = field(default=None, metadata={"metavar": "EPISODES"})
    """Episodes the collectors may run beyond what the updates have consumed (value methods):
    the policy lag, and what keeps collectors busy while the learner updates (default: 2 per
    collector, so a new run's default follows --workers, and at least --episodes-per-update).
    Recorded with the run: a resumed run keeps it whatever --workers it is given."""
    batch_size: int = 16
    """Episodes per update (value methods). The paper's recipe has 64 (PAPER_TRAINER_RECIPE):
    16 costs a quarter of its learner time per update, with the same updates and schedules, and
    learns as well (docs/training.md, "The recipe")."""
    buffer_episodes: int = 5000
    """Replay capacity in episodes (value methods)."""
    epsilon_start: float = 1.0
    """Exploration at the first step (value methods)."""
    epsilon_end: float = 0.05
    """Exploration after the annealing (value methods)."""
    epsilon_anneal_steps: int = field(default=100_000, metadata={"metavar": "STEPS"})
    """Steps over which epsilon falls from --epsilon-start to --epsilon-end (the paper's
    100,000)."""
    episodes_per_update: int = 2
    """Episodes collected between two updates (pymarl's parallel runner: one update per batch of
    episodes from its workers)."""
    lr_decay_unit: str = ""
    """What the value methods' learning-rate decay (x lr_decay, the paper's 0.991) counts:
    100-episodes (one decay per 100 episodes collected: the default, from the schedules
    campaign), budget (the period in updates set so that 509 decays, 0.991^509 = 0.01, span the
    budget), episode (a decay per episode) or none (a constant rate). The factor is the
    recipe's (qmix-original's is 1: no decay) or --learner-set lr_decay; an explicit
    --learner-set lr_decay_period goes with budget only. Not given: 100-episodes for the value
    methods; PPO decays its rate linearly over the budget (anneal_lr) and records budget."""
    eval_every_episodes: int = field(default=200, metadata={"flag": "--eval-every"})
    """Episodes between two greedy evaluations on the selection seeds (0: only at the end)."""
    eval_episodes: int = 30
    """Episodes of each greedy evaluation, on the selection seeds (the same ones every time, so
    that evaluations compare pairwise): enough for ``best``'s lead to be larger than the noise
    (training.selection)."""
    confirm_episodes: int = 100
    """Episodes, on a block of the selection stream no evaluation runs, on which a ``best`` other
    than the last networks is confirmed at the end of the run (training.confirm; 0: not
    confirmed)."""
    strict: bool = False
    """Stop at an unreadable bag instead of skipping it."""
    resume: str = ""
    """Continue an interrupted run exactly: its run folder (or one of its checkpoints). The run's
    own configuration is used; a flag that contradicts it is refused (--workers and --ray may
    change: they do not change the run)."""
    warm_start: str = ""
    """Start a new run from the weights of this checkpoint folder (agent, and mixer or critic
    when the method has one): a new run, with fresh counters and schedules."""
    init_from: str = field(default="", metadata={"metavar": "RULE"})
    """Start a new run from a rule (accelerate, glide, yield or keep; value methods): fit the
    agent network and the mixer to the rule's episodes before RL, so the run begins where the
    rule is (:mod:`training.imitate`; the run folder's init.json records it)."""
    init_bags: str = field(default="", metadata={"metavar": "DIR"})
    """Start a new run from the episodes recorded in the bags under DIR (value methods): fit
    the agent network and the mixer to what the vehicles did there (the actions after the road
    side's decisions) before RL, as --init-from does with a rule's episodes. The bags' spec must
    observe the run's layout (the road side may differ); init.json records them."""
    dagger: str = field(default="", metadata={"metavar": "RULE"})
    """After --init-from or --init-bags, rounds of DAgger with this rule as the teacher (e.g.
    v2v-fcfs): the network drives, the rule labels the states it reaches, the network is fitted
    to everything so far (:mod:`training.dagger`; init.json records each round)."""
    dagger_rounds: int = field(default=4, metadata={"metavar": "ROUNDS"})
    """Rounds of --dagger (each: rollouts, then --init-updates fit steps)."""
    dagger_episodes: int = field(default=32, metadata={"metavar": "EPISODES"})
    """Rollouts per round of --dagger."""
    init_episodes: int = field(default=64, metadata={"metavar": "EPISODES"})
    """Demonstration episodes of --init-from's rule."""
    init_updates: int = field(default=400, metadata={"metavar": "STEPS"})
    """Fit steps of --init-from (16 episodes each)."""
    overwrite: bool = False
    """Replace an existing --out run folder."""
    epsilon: float | None = None
    """Fixed exploration instead of the annealing schedule (e.g. for collect-and-train rounds)."""
    device: str = "auto"
    """Where the learner runs: auto (cuda where PyTorch sees a GPU, else cpu), cpu or cuda. The
    collectors always run on the CPU cores; checkpoints are the same files on every device.
    Recorded in the run's config.json with the device it resolved to; a resumed run may change
    it."""
    learner: dict[str, Any] = field(default_factory=dict, metadata={
        "flag": "--learner-set", "metavar": "NAME=VALUE"})
    """Learner recipe override, repeatable: a field of the method's config (e.g.
    rollout_episodes=32 or td_lambda=0.8); VALUE is read as JSON."""
    env: dict[str, Any] = field(default_factory=dict, metadata={
        "flag": "--set", "metavar": "NAME=VALUE"})
    """Environment override, repeatable (e.g. warmup_steps=300), on every path: the training
    scenario, the configuration bags are checked against, and the evaluations (which run the
    same scenario with terminate_on_collision off)."""

    def __post_init__(self) -> None:
        spec = method(self.variant)
        if self.source not in SOURCES:
            raise ValueError(f"--source {self.source!r} must be one of {SOURCES}")
        if self.source == "bags" and not self.bags:
            raise ValueError("--source bags needs --bags DIR")
        if self.source == "bags" and not spec.family.learns_from_bags:
            raise ValueError(f"--variant {self.variant} learns on policy, from its own rollouts: "
                             "--source bags is for the value-based variants")
        if self.steps < 1 or self.workers < 1 or self.batch_size < 1 or self.weights_every < 1:
            raise ValueError("--steps, --workers, --batch-size and --weights-every must be >= 1")
        if self.buffer_episodes < 1:
            raise ValueError(f"--buffer-episodes {self.buffer_episodes} must be >= 1")
        if self.seed < 0:
            raise ValueError(f"--seed {self.seed} must be >= 0")
        if self.confirm_episodes < 0:
            raise ValueError(f"--confirm-episodes {self.confirm_episodes} must be >= 0")
        if self.episodes_per_update < 1 or self.eval_episodes < 1 or self.eval_every_episodes < 0:
            raise ValueError(
                f"--episodes-per-update {self.episodes_per_update} and --eval-episodes "
                f"{self.eval_episodes} must be >= 1, --eval-every {self.eval_every_episodes} >= 0"
            )
        lr = self.learner.get("lr", 1.0)
        if not (isinstance(lr, (int, float)) and lr > 0.0):
            raise ValueError(f"--lr {lr} must be > 0")
        if self.epsilon is not None and not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"--epsilon {self.epsilon} must be in [0, 1]")
        for name in ("epsilon_start", "epsilon_end"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"--{name.replace('_', '-')} {value} must be in [0, 1]")
        if self.epsilon_anneal_steps < 1:
            raise ValueError(f"--epsilon-anneal-steps {self.epsilon_anneal_steps} must be >= 1")
        if self.collect_ahead is None:
            self.collect_ahead = max(JOBS_AHEAD * self.workers, self.episodes_per_update)
        if self.collect_ahead < self.episodes_per_update:
            raise ValueError(f"--collect-ahead {self.collect_ahead} must be at least "
                             f"--episodes-per-update {self.episodes_per_update}")
        check_learner_settings(self.variant, self.learner)  # each value's type and range
        unit_given = bool(self.lr_decay_unit)
        if not unit_given:
            self.lr_decay_unit = "budget" if spec.family is POLICY else DEFAULT_LR_DECAY_UNIT
        if self.lr_decay_unit not in LR_DECAY_UNITS:
            raise ValueError(f"--lr-decay-unit {self.lr_decay_unit!r} must be one of "
                             f"{LR_DECAY_UNITS}")
        if self.lr_decay_unit != "budget":
            if spec.family is POLICY:
                raise ValueError(f"--lr-decay-unit is the value methods' schedule; --variant "
                                 f"{self.variant} decays its rate linearly (anneal_lr)")
            given = sorted(({"lr_decay", "lr_decay_period"} if self.lr_decay_unit == "none"
                            else {"lr_decay_period"}) & set(self.learner))
            if given:
                default = "" if unit_given else " (the default)"
                raise ValueError(f"--lr-decay-unit {self.lr_decay_unit}{default} sets the decay's "
                                 f"period itself: drop --learner-set {', '.join(given)}, or "
                                 f"give --lr-decay-unit budget")
            if self.lr_decay_unit == "100-episodes" and 100 % self.episodes_per_update:
                raise ValueError(f"--lr-decay-unit 100-episodes needs --episodes-per-update "
                                 f"dividing 100, not {self.episodes_per_update}")
        if self.device not in DEVICES:
            raise ValueError(f"--device {self.device!r} must be one of {DEVICES}")
        if self.init_from:
            # Here, not at the top: training.imitate loads libsumo (sim_bridge.env), which a
            # configuration must not need.
            from training.imitate import INIT_RULES

            if self.init_from not in INIT_RULES:
                raise ValueError(f"--init-from {self.init_from!r} must be one of {INIT_RULES}")
            if spec.family is POLICY:
                raise ValueError(f"--init-from starts a value method from a rule; --variant "
                                 f"{self.variant} learns on policy (not built for it)")
            if self.warm_start or self.source == "bags":
                raise ValueError("--init-from begins a new in-process run: not with "
                                 "--warm-start or --source bags")
        if self.init_bags:
            if spec.family is POLICY:
                raise ValueError(f"--init-bags starts a value method from recorded episodes; "
                                 f"--variant {self.variant} learns on policy (not built for it)")
            if self.init_from or self.warm_start or self.source == "bags":
                raise ValueError("--init-bags begins a new in-process run: not with --init-from, "
                                 "--warm-start or --source bags")
        if self.dagger:
            from training.dagger import DAGGER_TEACHERS  # here: it loads libsumo (see above)

            if self.dagger not in DAGGER_TEACHERS:
                raise ValueError(f"--dagger {self.dagger!r} must be one of {DAGGER_TEACHERS}")
            if not (self.init_from or self.init_bags):
                raise ValueError("--dagger continues a start: give --init-from or --init-bags")
            if self.dagger_rounds < 1 or self.dagger_episodes < 1:
                raise ValueError(f"--dagger-rounds {self.dagger_rounds} and --dagger-episodes "
                                 f"{self.dagger_episodes} must be >= 1")
        if self.init_episodes < 1 or self.init_updates < 0:
            raise ValueError(f"--init-episodes {self.init_episodes} must be >= 1 and "
                             f"--init-updates {self.init_updates} >= 0")
        if self.resume and self.warm_start:
            raise ValueError("--resume continues a run, --warm-start begins a new one: give one")
        EnvConfig.from_kwargs(density=self.density, **self.env)  # unknown or bad --set values
        spec.config(**self.learner)  # unknown or bad learner settings, named

    @property
    def env_config(self) -> EnvConfig:
        """The scenario of the run (``--density`` and ``--set``)."""
        return EnvConfig.from_kwargs(density=self.density, **self.env)

    @property
    def eval_config(self) -> EnvConfig:
        """The evaluations' scenario: the run's, episodes never cut short at a collision (so the
        figures compare across runs)."""
        return EnvConfig.for_evaluation(self.density, self.env)

    def learner_overrides(self, episode_steps: int) -> dict[str, Any]:
        """The learner config's overrides for this run: ``learner`` plus the schedules the
        budget sets (the value methods' learning-rate decay period, so that
        :data:`LR_DECAYS_OVER_BUDGET` decays span it; PPO's rollout count, for its linear
        decay), unless given."""
        overrides = dict(self.learner)
        spec = method(self.variant)
        if spec.family is POLICY:
            rollout = int(overrides.get("rollout_episodes",
                                        spec.config().rollout_episodes))  # type: ignore[union-attr]
            overrides.setdefault(
                "total_rollouts", max(1, math.ceil(self.steps / episode_steps / rollout)))
        elif self.lr_decay_unit == "budget":
            updates_budget = max(1, self.steps // episode_steps // self.episodes_per_update)
            overrides.setdefault("lr_decay_period",
                                 max(1, updates_budget // LR_DECAYS_OVER_BUDGET))
        else:
            # the factor per unit: the recipe's (qmix: 0.991; qmix-original: 1, no decay),
            # or --learner-set lr_decay
            decay = float(overrides.get("lr_decay",
                                        spec.config().lr_decay))  # type: ignore[union-attr]
            epu = self.episodes_per_update
            overrides.update({
                # one update per epu episodes: a decay per episode is decay**epu per update
                "episode": {"lr_decay": decay**epu, "lr_decay_period": 1},
                "100-episodes": {"lr_decay": decay, "lr_decay_period": 100 // epu},
                "none": {"lr_decay": 1.0, "lr_decay_period": 1},
            }[self.lr_decay_unit])
        return overrides

    def updates_budget(self, episode_steps: int) -> int:
        """The updates a full run of a value method makes: :func:`updates_made` over the
        budget's episodes (sim), or ``steps / episode_steps`` (bags)."""
        episodes = max(0, self.steps // episode_steps)
        return max(1, episodes) if self.source == "bags" else updates_made(self, episodes)


def updates_made(config: TrainConfig, episodes: int) -> int:
    """Updates the recipe makes after ``episodes`` episodes: one per ``episodes_per_update``
    episodes once the replay holds ``min(batch_size, 8)``."""
    warm = min(config.batch_size, 8)
    epu = config.episodes_per_update
    return max(0, episodes // epu - (warm - 1) // epu)


def epsilon_at(config: TrainConfig, steps: int) -> float:
    """The exploration of an episode issued after ``steps`` environment steps."""
    if config.epsilon is not None:
        return config.epsilon
    frac = min(1.0, steps / max(1, config.epsilon_anneal_steps))
    return config.epsilon_start + frac * (config.epsilon_end - config.epsilon_start)


# ---------------------------------------------------------------------- the command line
RESUMABLE_CHANGES = frozenset({"resume", "workers", "ray", "device"})
"""Fields a resumed run may take from the command line (they do not change what it computes;
the device changes only rounding)."""


def field_docs(cls: type) -> dict[str, str]:
    """Each dataclass field's docstring (the string literal under it), read from the source."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, after in itertools.pairwise(body):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def flag_of(name: str) -> str:
    """The command-line flag of :class:`TrainConfig` field ``name``."""
    meta = {f.name: f.metadata for f in fields(TrainConfig)}[name]
    return str(meta.get("flag", "--" + name.replace("_", "-")))


def build_parser() -> argparse.ArgumentParser:
    """``cav-train``'s parser, generated from :class:`TrainConfig`. Every default is
    ``SUPPRESS``ed, so the namespace holds only what was given (the dataclass fills the rest)."""
    parser = argparse.ArgumentParser(
        prog="cav-train", argument_default=argparse.SUPPRESS,
        description="Learn the agent network and the mixer (or critic), from the in-process "
                    "scenario or from recorded bags.")
    docs = field_docs(TrainConfig)
    hints = typing.get_type_hints(TrainConfig)
    for f in fields(TrainConfig):
        default = f.default if f.default is not MISSING else f.default_factory()  # type: ignore[operator]
        kind = hints[f.name]
        help_text = docs.get(f.name, "")
        options: dict[str, Any] = {"dest": f.name, "help": help_text}
        if kind is bool:
            options.update(action="store_true", help=f"{help_text} (default: {default!r})")
        elif typing.get_origin(kind) is dict:
            options.update(action="append", metavar=f.metadata.get("metavar", "NAME=VALUE"))
        else:
            base = [a for a in typing.get_args(kind) if a is not type(None)] or [kind]
            options["type"] = base[0]
            options["help"] = f"{help_text} (default: {default!r})" if default not in (
                "", None) else help_text
            for key in ("nargs", "const", "metavar"):
                if key in f.metadata:
                    options[key] = f.metadata[key]
        parser.add_argument(flag_of(f.name), **options)
    parser.add_argument("--lr", type=float, dest="lr",
                        help="initial learning rate (default: the method's); the same as "
                             "--learner-set lr=VALUE")
    return parser


def tuples_for_lists(values: dict[str, Any]) -> dict[str, Any]:
    """``values`` with every list made a tuple: a configuration read back from JSON, in the form
    the config dataclasses take."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}


def parse_learner_overrides(items: list[str]) -> dict[str, Any]:
    """``NAME=VALUE`` pairs of ``--learner-set``, read as ``--set`` reads them, a list becoming a
    tuple. Names are checked against the method's config when the config is built."""
    return tuples_for_lists(parse_overrides(items, "--learner-set"))


def given_fields(argv: list[str] | None) -> dict[str, Any]:
    """The :class:`TrainConfig` fields the command line sets, converted (``--set`` and
    ``--learner-set`` to dicts, ``--lr`` into ``learner``). Parsing errors exit as argparse
    does."""
    given = vars(build_parser().parse_args(argv))
    if "env" in given:
        given["env"] = parse_overrides(given["env"])
    learner = parse_learner_overrides(given.pop("learner", []))
    lr = given.pop("lr", None)
    if lr is not None:
        learner["lr"] = lr
    if learner:
        given["learner"] = learner
    return given


def parse_args(argv: list[str] | None) -> TrainConfig:
    """The :class:`TrainConfig` of a ``cav-train`` command line (``ValueError`` naming the flag
    on a bad value)."""
    return TrainConfig(**given_fields(argv))
