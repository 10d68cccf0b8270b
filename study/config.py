"""Study configuration: conditions, practice, ordering, NASA-TLX mode, Concentration sizes.

A config is a TOML file (stdlib ``tomllib``) or a JSON file with the same structure.
``study/default_study.toml`` is the paper's design (appendix 7.4). Every problem raises one
:class:`~study.errors.ConfigError` naming the file and the field, e.g.
``my.toml: field conditions[2].algorithm: unknown algorithm 'thrify' (choose from ...)``.

Unknown keys are errors too (a typo must not silently fall back to a default).
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from study.errors import ConfigError
from thrifty_core.fleet.allocation import POLICIES
from thrifty_core.learning.gating import (
    ALGORITHM_NAMES,
    HUMAN_GATED_ALGORITHMS,
    ROBOT_GATED_ALGORITHMS,
    get_algorithm,
)

CONFIG_FORMAT = 1  # the ``format`` key of a config file

# The algorithms and their gating come from the one registry (thrifty_core.learning.gating):
# robot-gated algorithms ask for help (BC is neither: it never asks); HG-DAgger's gate is the human.
ALGORITHMS: tuple[str, ...] = ALGORITHM_NAMES
GATINGS = ("robot", "human")
ORDERINGS = ("latin", "random")
TLX_MODES = ("paper", "per_condition", "full")
TLX_PAIRWISE_WHEN = ("session", "each_part")
# the allocation policies (thrifty_core.fleet.allocation; fifo is the paper's queue)
ALLOCATIONS: tuple[str, ...] = tuple(POLICIES)
MAX_ROBOTS = 12  # the most robots a condition may have: what `serve --robots` can start (1..12)

DEFAULT_CONFIG_PATH = Path(__file__).with_name("default_study.toml")


@dataclass(frozen=True)
class TaskConfig:
    """What the fleet runs (passed on to ``thrifty_core.tasks.make_task``)."""

    name: str = "peg"
    action_scale: float = 2.0
    noise_std: float = 0.1414  # std of the injected noise: covariance 0.02 I (appendix 7.4.1)
    horizon: int | None = None  # None: the task's own horizon


@dataclass(frozen=True)
class ConditionConfig:
    """One experimental condition (one algorithm run for ``fleet_steps`` fleet steps)."""

    name: str
    algorithm: str
    gating: str
    fleet_steps: int = 350
    robots: int = 3
    online_learning: bool = False
    cards: int = 24  # Concentration game size during the condition (robot-gated)
    # M operators (participant seats), each holding at most one robot; who serves which robot
    # is the allocation policy's (thrifty_core.fleet.allocation; fifo: the paper's queue)
    operators: int = 1
    allocation: str = "fifo"
    # t_T: a preemptive policy leaves an operator on a robot at least this many fleet steps;
    # t_R: fleet steps an operator spends on a robot that violated a constraint (hard reset)
    min_intervention_steps: int = 3
    hard_reset_steps: int = 5

    def to_dict(self) -> dict[str, Any]:
        """The condition's fields; the fleet keys only where they differ from their defaults."""
        return {k: v for k, v in asdict(self).items() if FLEET_DEFAULTS.get(k, _NO_DEFAULT) != v}


# the fleet keys of a condition, with their defaults; ``to_dict`` leaves them out at these
# values, so a study written before they existed is stored and exported as it was
FLEET_DEFAULTS: dict[str, Any] = {
    k: getattr(ConditionConfig, k)
    for k in ("operators", "allocation", "min_intervention_steps", "hard_reset_steps")
}


@dataclass(frozen=True)
class PracticeConfig:
    """The practice steps before the conditions, in this order (each may be switched off)."""

    concentration: bool = True  # one Concentration game of ``concentration.practice_cards``
    operator_demo: bool = True  # the experimenter performs one robot-gated episode
    robot_gated_episode: bool = True  # the participant's robot-gated practice (rule below)
    robot_gated_algorithm: str = "thrifty"
    # The robot-gated practice goes on (new episodes) until the participant has served at least
    # one help request and handed it back (a finished intervention) and taken at least this many
    # human steps in all, or the experimenter ends it.
    robot_gated_min_human_actions: int = 1
    human_gated_exploration: bool = True  # free exploration of the human-gated interface
    human_gated_algorithm: str = "hgdagger"
    robots: int = 3


@dataclass(frozen=True)
class ConcentrationConfig:
    """Concentration (Memory) game sizes: even numbers of cards."""

    practice_cards: int = 12
    study_cards: int = 24  # the default ``cards`` of every condition


@dataclass(frozen=True)
class TLXConfig:
    """``paper``: mental demand + frustration, 1-5, for every condition after all conditions.
    ``per_condition``: the same two scales right after each condition.
    ``full``: the six NASA-TLX subscales, 0-100 in steps of 5, right after each condition,
    optionally with the 15 pairwise comparisons (weights): once per session after all parts
    (``pairwise_when = "session"``, the standard's way) or after each part's ratings
    (``"each_part"``). ``ask_incomplete``: also ask about parts that did not complete (aborted,
    ended early); their answers are flagged in tlx.csv. Off by default: they are not asked."""

    mode: str = "paper"
    pairwise_weights: bool = False
    pairwise_when: str = "session"
    ask_incomplete: bool = False


@dataclass(frozen=True)
class StudyConfig:
    name: str
    conditions: tuple[ConditionConfig, ...]
    description: str = ""
    ordering: str = "latin"
    seed: int = 0
    target_participants: int = 10
    # seconds per fleet time step at speed 1 (docs/DATA.md "Pace"); None: real time, the
    # task's env step (0.55 s for peg); the paper's setup ran at about 1.75 s per step
    pace_s: float | None = None
    task: TaskConfig = TaskConfig()
    practice: PracticeConfig = PracticeConfig()
    concentration: ConcentrationConfig = ConcentrationConfig()
    tlx: TLXConfig = TLXConfig()
    source: str = "<dict>"  # where it was read from (for messages); not stored in to_dict

    def condition(self, name: str) -> ConditionConfig:
        for c in self.conditions:
            if c.name == name:
                return c
        raise ConfigError(f"{self.source}: no condition named {name!r}")

    def to_dict(self) -> dict[str, Any]:
        """The normalized config (all defaults filled in); ``config_from_dict`` reads it back."""
        return {
            "format": CONFIG_FORMAT,
            "study": {
                "name": self.name,
                "description": self.description,
                "ordering": self.ordering,
                "seed": self.seed,
                "target_participants": self.target_participants,
                **({"pace_s": self.pace_s} if self.pace_s is not None else {}),
            },
            "task": {k: v for k, v in asdict(self.task).items() if v is not None},
            "concentration": asdict(self.concentration),
            "practice": asdict(self.practice),
            "tlx": asdict(self.tlx),
            "conditions": [c.to_dict() for c in self.conditions],
        }


# --------------------------------------------------------------------------- parsing helpers
class _Reader:
    """Reads typed fields out of nested dicts, naming ``file: field a.b[2].c`` on errors."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.stored = False

    def fail(self, field: str, problem: str) -> ConfigError:
        return ConfigError(f"{self.source}: field {field}: {problem}")

    def table(self, d: dict[str, Any], key: str, prefix: str) -> dict[str, Any]:
        v = d.get(key, {})
        if not isinstance(v, dict):
            raise self.fail(prefix + key, f"must be a table, got {type(v).__name__}")
        return v

    def check_keys(self, d: dict[str, Any], allowed: set[str], prefix: str) -> None:
        for k in d:
            if k not in allowed:
                raise self.fail(prefix + k, f"unknown key (allowed: {', '.join(sorted(allowed))})")

    def get(self, d: dict[str, Any], key: str, kind: type, default: Any, prefix: str) -> Any:
        field = prefix + key
        if key not in d:
            if default is _REQUIRED:
                raise self.fail(field, "missing (required)")
            return default
        v = d[key]
        if kind is bool:
            if not isinstance(v, bool):
                raise self.fail(field, f"must be true or false, got {v!r}")
        elif kind is int:
            if isinstance(v, bool) or not isinstance(v, int):
                raise self.fail(field, f"must be an integer, got {v!r}")
        elif kind is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise self.fail(field, f"must be a number, got {v!r}")
            v = float(v)
        elif kind is str:
            if not isinstance(v, str):
                raise self.fail(field, f"must be a string, got {v!r}")
        return v

    def choice(self, d, key, choices, default, prefix) -> str:
        v = self.get(d, key, str, default, prefix)
        if v not in choices:
            raise self.fail(prefix + key, f"{v!r} is not one of {', '.join(choices)}")
        return v

    def positive(self, d, key, default, prefix, *, even: bool = False, minimum: int = 1) -> int:
        v = self.get(d, key, int, default, prefix)
        if v < minimum:
            raise self.fail(prefix + key, f"must be >= {minimum}, got {v}")
        if even and v % 2:
            raise self.fail(prefix + key, f"must be even (cards come in pairs), got {v}")
        return v


_REQUIRED = object()
_NO_DEFAULT = object()


def default_gating(algorithm: str) -> str:
    return get_algorithm(algorithm).gating


def _robots(r: _Reader, d: dict[str, Any], default: int, prefix: str) -> int:
    """``robots``: 1 up to :data:`MAX_ROBOTS`."""
    n = r.positive(d, "robots", default, prefix)
    if n > MAX_ROBOTS:
        raise r.fail(prefix + "robots", f"robots = {n} is above the server's maximum of {MAX_ROBOTS}")
    return n


def _fleet_keys(r: _Reader, d: dict[str, Any], defaults: dict[str, Any], prefix: str) -> dict[str, Any]:
    """``operators`` (>= 1), ``allocation`` (ALLOCATIONS), ``min_intervention_steps`` and
    ``hard_reset_steps`` (>= 0) of a condition or of ``[defaults]``."""
    return {
        "operators": r.positive(d, "operators", defaults["operators"], prefix),
        "allocation": r.choice(d, "allocation", ALLOCATIONS, defaults["allocation"], prefix),
        "min_intervention_steps": r.positive(
            d, "min_intervention_steps", defaults["min_intervention_steps"], prefix, minimum=0
        ),
        "hard_reset_steps": r.positive(
            d, "hard_reset_steps", defaults["hard_reset_steps"], prefix, minimum=0
        ),
    }


def config_from_dict(raw: dict[str, Any], source: str = "<dict>", *, stored: bool = False) -> StudyConfig:
    """Validate a parsed config (TOML/JSON structure) and fill in defaults. ``stored``: a study
    file's own config, read back (rules added since it was created are not applied to it)."""
    r = _Reader(source)
    r.stored = stored
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: the top level must be a table/object")
    r.check_keys(
        raw, {"format", "study", "task", "defaults", "practice", "concentration", "tlx", "conditions"}, ""
    )
    fmt = r.get(raw, "format", int, CONFIG_FORMAT, "")
    if fmt != CONFIG_FORMAT:
        raise r.fail("format", f"this version reads config format {CONFIG_FORMAT}, got {fmt}")

    st = r.table(raw, "study", "")
    r.check_keys(st, {"name", "description", "ordering", "seed", "target_participants", "pace_s"}, "study.")
    name = r.get(st, "name", str, _REQUIRED, "study.")
    if not name.strip():
        raise r.fail("study.name", "must not be empty")
    description = r.get(st, "description", str, StudyConfig.description, "study.")
    ordering = r.choice(st, "ordering", ORDERINGS, StudyConfig.ordering, "study.")
    seed = r.get(st, "seed", int, StudyConfig.seed, "study.")
    target = r.positive(st, "target_participants", StudyConfig.target_participants, "study.")
    pace_s = r.get(st, "pace_s", float, StudyConfig.pace_s, "study.")
    if pace_s is not None and not (math.isfinite(pace_s) and 0 < pace_s <= 60):
        raise r.fail("study.pace_s", f"must be a number of seconds in (0, 60], got {pace_s!r}")

    tk = r.table(raw, "task", "")
    r.check_keys(tk, {"name", "action_scale", "noise_std", "horizon"}, "task.")
    task_name = r.choice(tk, "name", ("peg", "stack"), TaskConfig.name, "task.")
    action_scale = r.get(tk, "action_scale", float, TaskConfig.action_scale, "task.")
    if not action_scale > 0:
        raise r.fail("task.action_scale", f"must be > 0, got {action_scale}")
    noise_std = r.get(tk, "noise_std", float, TaskConfig.noise_std, "task.")
    if not noise_std >= 0:
        raise r.fail("task.noise_std", f"must be >= 0, got {noise_std}")
    horizon = r.positive(tk, "horizon", None, "task.") if "horizon" in tk else None
    task = TaskConfig(task_name, action_scale, noise_std, horizon)

    cc = r.table(raw, "concentration", "")
    r.check_keys(cc, {"practice_cards", "study_cards"}, "concentration.")
    practice_cards = r.positive(
        cc, "practice_cards", ConcentrationConfig.practice_cards, "concentration.", even=True, minimum=2
    )
    study_cards = r.positive(
        cc, "study_cards", ConcentrationConfig.study_cards, "concentration.", even=True, minimum=2
    )

    df = r.table(raw, "defaults", "")
    r.check_keys(df, {"fleet_steps", "robots", "online_learning", *FLEET_DEFAULTS}, "defaults.")
    d_steps = r.positive(df, "fleet_steps", ConditionConfig.fleet_steps, "defaults.")
    d_robots = _robots(r, df, ConditionConfig.robots, "defaults.")
    d_online = r.get(df, "online_learning", bool, ConditionConfig.online_learning, "defaults.")
    d_fleet = _fleet_keys(r, df, dict(FLEET_DEFAULTS), "defaults.")

    pr = r.table(raw, "practice", "")
    r.check_keys(
        pr,
        {
            "concentration",
            "operator_demo",
            "robot_gated_episode",
            "robot_gated_algorithm",
            "human_gated_exploration",
            "human_gated_algorithm",
            "robots",
            "robot_gated_min_human_actions",
        },
        "practice.",
    )
    p_rg_alg = r.choice(
        pr, "robot_gated_algorithm", ALGORITHMS, PracticeConfig.robot_gated_algorithm, "practice."
    )
    if p_rg_alg not in ROBOT_GATED_ALGORITHMS:
        raise r.fail("practice.robot_gated_algorithm", f"{p_rg_alg!r} is not robot-gated")
    p_hg_alg = r.choice(
        pr, "human_gated_algorithm", ALGORITHMS, PracticeConfig.human_gated_algorithm, "practice."
    )
    if p_hg_alg in ROBOT_GATED_ALGORITHMS:
        raise r.fail("practice.human_gated_algorithm", f"{p_hg_alg!r} is robot-gated")
    practice = PracticeConfig(
        concentration=r.get(pr, "concentration", bool, PracticeConfig.concentration, "practice."),
        operator_demo=r.get(pr, "operator_demo", bool, PracticeConfig.operator_demo, "practice."),
        robot_gated_episode=r.get(
            pr, "robot_gated_episode", bool, PracticeConfig.robot_gated_episode, "practice."
        ),
        robot_gated_algorithm=p_rg_alg,
        human_gated_exploration=r.get(
            pr, "human_gated_exploration", bool, PracticeConfig.human_gated_exploration, "practice."
        ),
        human_gated_algorithm=p_hg_alg,
        robots=_robots(r, pr, d_robots, "practice."),
        robot_gated_min_human_actions=r.positive(
            pr,
            "robot_gated_min_human_actions",
            PracticeConfig.robot_gated_min_human_actions,
            "practice.",
            minimum=0,
        ),
    )

    tl = r.table(raw, "tlx", "")
    r.check_keys(tl, {"mode", "pairwise_weights", "pairwise_when", "ask_incomplete"}, "tlx.")
    tlx_mode = r.choice(tl, "mode", TLX_MODES, TLXConfig.mode, "tlx.")
    weights = r.get(tl, "pairwise_weights", bool, TLXConfig.pairwise_weights, "tlx.")
    if weights and tlx_mode != "full":
        raise r.fail("tlx.pairwise_weights", 'pairwise weights need tlx.mode = "full"')
    when = r.choice(tl, "pairwise_when", TLX_PAIRWISE_WHEN, TLXConfig.pairwise_when, "tlx.")
    tlx = TLXConfig(
        tlx_mode, weights, when, r.get(tl, "ask_incomplete", bool, TLXConfig.ask_incomplete, "tlx.")
    )

    conds_raw = raw.get("conditions")
    if conds_raw is None:
        raise r.fail("conditions", "missing (required: a list of [[conditions]] tables)")
    if not isinstance(conds_raw, list) or not conds_raw:
        raise r.fail("conditions", "must be a non-empty list of tables")
    conditions: list[ConditionConfig] = []
    seen: set[str] = set()
    for i, c in enumerate(conds_raw):
        pre = f"conditions[{i}]."
        if not isinstance(c, dict):
            raise r.fail(f"conditions[{i}]", "must be a table")
        r.check_keys(
            c,
            {
                "name",
                "algorithm",
                "gating",
                "fleet_steps",
                "robots",
                "online_learning",
                "cards",
                *FLEET_DEFAULTS,
            },
            pre,
        )
        alg = r.choice(c, "algorithm", ALGORITHMS, _REQUIRED, pre)
        cname = r.get(c, "name", str, alg, pre)
        if not cname.strip() or len(cname) > 64:
            raise r.fail(pre + "name", "must be 1-64 characters")
        if ";" in cname and not r.stored:  # participants.csv's condition_order is ;-separated
            raise r.fail(pre + "name", f"must not contain ';' (got {cname!r})")
        if cname in seen:
            raise r.fail(pre + "name", f"duplicate condition name {cname!r}")
        seen.add(cname)
        gating = r.choice(c, "gating", GATINGS, default_gating(alg), pre)
        if gating == "human" and alg in ROBOT_GATED_ALGORITHMS:
            raise r.fail(pre + "gating", f"{alg} is a robot-gated algorithm")
        if gating == "robot" and alg in HUMAN_GATED_ALGORITHMS:
            raise r.fail(pre + "gating", f"{alg} is a human-gated algorithm")
        robots = _robots(r, c, d_robots, pre)
        fleet = _fleet_keys(r, c, d_fleet, pre)
        where = {k: (pre if k in c else "defaults.") + k for k in fleet}  # where the value was set
        if fleet["operators"] > robots:
            raise r.fail(
                where["operators"],
                f"operators = {fleet['operators']} is more than robots = {robots} "
                "(each operator holds at most one robot)",
            )
        if gating == "human" and POLICIES[fleet["allocation"]].preemptive:
            raise r.fail(
                where["allocation"],
                f"allocation {fleet['allocation']!r} needs a robot-gated condition "
                "(a human-gated condition allocates fifo: each operator takes over the robot they choose)",
            )
        conditions.append(
            ConditionConfig(
                name=cname,
                algorithm=alg,
                gating=gating,
                fleet_steps=r.positive(c, "fleet_steps", d_steps, pre),
                robots=robots,
                online_learning=r.get(c, "online_learning", bool, d_online, pre),
                cards=r.positive(c, "cards", study_cards, pre, even=True, minimum=2),
                **fleet,
            )
        )
    return StudyConfig(
        name=name,
        description=description,
        ordering=ordering,
        seed=seed,
        target_participants=target,
        pace_s=pace_s,
        task=task,
        practice=practice,
        concentration=ConcentrationConfig(practice_cards, study_cards),
        tlx=tlx,
        conditions=tuple(conditions),
        source=source,
    )


def load_config(path: str | Path | None = None) -> StudyConfig:
    """Read and validate a study config (``.toml`` or ``.json``); ``None``: the paper's design."""
    p = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    try:
        text = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{p}: study config file not found") from None
    except OSError as e:
        raise ConfigError(f"{p}: cannot read study config: {e.strerror or e}") from None
    if p.suffix.lower() == ".json":
        try:
            raw = json.loads(text.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ConfigError(f"{p}: not valid JSON: {e}") from None
    else:
        try:
            raw = tomllib.loads(text.decode("utf-8"))
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            raise ConfigError(f"{p}: not valid TOML: {e}") from None
    return config_from_dict(raw, source=str(p))
