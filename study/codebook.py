"""The codebook: every exported column (and the HDF5 file's arrays and attributes) with its
meaning, written as ``codebook.csv`` into every export folder so the definitions travel with the
data. The text is docs/DATA.md's column tables (tests/test_analysis_export.py keeps the two
equal). After changing a column table there, regenerate the literal below with
``python -m study.codebook docs/DATA.md``.
"""

from __future__ import annotations

import csv
import re
import sys
from pathlib import Path

CODEBOOK_FILE = "codebook.csv"
CODEBOOK_COLUMNS = ["file", "column", "meaning"]
FILES = (
    "participants.csv",
    "steps.csv",
    "conditions.csv",
    "events.csv",
    "tlx.csv",
    "interventions.csv",
    "operators.csv",
    "transitions.hdf5",
)
_ROW = re.compile(r"\| (`[^|]+`(?:, `[^|]+`)*) \| (.*) \|$")


def from_docs(text: str) -> list[tuple[str, str, str]]:
    """(file, column, meaning) of the first table under each ``### <file>`` of docs/DATA.md."""
    lines = text.splitlines()
    out = []
    for fn in FILES:
        in_table = False
        for ln in lines[lines.index(f"### {fn}") + 1 :]:
            if ln.startswith("#"):
                break
            m = _ROW.match(ln)
            if m:
                in_table = True
                out.append((fn, m.group(1).replace("`", ""), m.group(2)))
            elif in_table and not ln.strip():
                break
    return out


CODEBOOK: tuple[tuple[str, str, str], ...] = (
    (
        "participants.csv",
        "participant_id",
        "the participant's ID (random from the app, or typed by the experimenter)",
    ),
    (
        "participants.csv",
        "participant_index",
        "0-based order in which participants were added (selects the Latin square row)",
    ),
    ("participants.csv", "id_source", "`random` or `typed`"),
    (
        "participants.csv",
        "condition_order",
        "the participant's condition names in order, `;`-separated (condition names may not contain `;`; a study created before that rule whose names do gets a JSON list here)",
    ),
    ("participants.csv", "state", "`not_started`, `in_progress` or `finished` (no step pending or active)"),
    ("participants.csv", "steps_done", "steps completed, ended early or aborted"),
    ("participants.csv", "steps_total", "steps in the session"),
    ("participants.csv", "aborted_steps", "steps aborted (including not run)"),
    ("participants.csv", "created_wall", "when the participant was added (Unix s)"),
    (
        "participants.csv",
        "created_iso",
        "`created_wall` as ISO 8601 in UTC, with milliseconds (e.g. `2026-12-16T13:07:09.123+00:00`)",
    ),
    (
        "participants.csv",
        "note",
        "free text from the experimenter; a participant `simulate` added has `simulated participant (thrifty-study simulate): person draw K, clock C, speed S[, N fleet steps per condition]`",
    ),
    (
        "participants.csv",
        "withdrawn",
        "1 when the participant withdrew (`thrifty-study study withdraw`), else 0",
    ),
    ("participants.csv", "withdrawn_reason", "the reason given when they withdrew (empty if they did not)"),
    ("steps.csv", "participant_id", "the participant"),
    ("steps.csv", "step_index", "0-based position of the step in the session"),
    ("steps.csv", "attempt", "1, or more after an interrupted condition was restarted"),
    (
        "steps.csv",
        "kind",
        "`practice_concentration`, `practice_operator_demo`, `practice_robot_gated`, `practice_human_gated`, `condition` or `tlx`",
    ),
    ("steps.csv", "condition", "condition name (condition steps and per-condition TLX steps)"),
    ("steps.csv", "position", "1-based position of the condition in the participant's order"),
    ("steps.csv", "algorithm", "algorithm of the step (conditions and practice with robots)"),
    ("steps.csv", "gating", "`robot` or `human`"),
    ("steps.csv", "status", "`pending`, `active`, `completed`, `ended_early`, `aborted` or `interrupted`"),
    ("steps.csv", "flags", "comma-separated flags (see above)"),
    ("steps.csv", "reason", "why it was aborted or interrupted, or a completion note"),
    ("steps.csv", "started_wall", "when the attempt started (Unix s)"),
    (
        "steps.csv",
        "started_iso",
        "`started_wall` as ISO 8601 in UTC, with milliseconds (e.g. `2026-12-16T13:07:09.123+00:00`)",
    ),
    ("steps.csv", "ended_wall", "when it ended (Unix s); for an interrupted attempt, its last event"),
    (
        "steps.csv",
        "ended_iso",
        "`ended_wall` as ISO 8601 in UTC, with milliseconds (e.g. `2026-12-16T13:07:09.123+00:00`)",
    ),
    (
        "steps.csv",
        "duration_s",
        "`ended_mono - started_mono` (empty for interrupted attempts); for an attempt continued by another process after its program stopped (flag `continued`), `ended_wall - started_wall`, the interruption included (two processes' monotonic clocks do not compare)",
    ),
    ("steps.csv", "events", "number of events recorded in the attempt"),
    ("steps.csv", "run_id", "the attempt's `condition_run.id`"),
    ("conditions.csv", "participant_id", "the participant"),
    ("conditions.csv", "participant_index", "the participant's 0-based index"),
    ("conditions.csv", "position", "1-based position of the condition in the participant's order"),
    ("conditions.csv", "condition", "condition name from the config"),
    (
        "conditions.csv",
        "algorithm",
        "`thrifty`, `lazydagger`, `safedagger`, `hgdagger`, `thrifty-no-novelty`, `thrifty-no-risk` or `bc`",
    ),
    ("conditions.csv", "gating", "`robot` or `human`"),
    (
        "conditions.csv",
        "status",
        "status of the latest attempt: `completed`, `ended_early` (stopped before its fleet steps: not in Table 7 or the statistics by default), `aborted`, `interrupted`, `active` or `pending`",
    ),
    (
        "conditions.csv",
        "flags",
        "flags of the latest attempt (`restarted` if an earlier attempt was interrupted)",
    ),
    ("conditions.csv", "attempts", "number of attempts"),
    ("conditions.csv", "run_id", "the latest attempt's `condition_run.id`"),
    ("conditions.csv", "fleet_steps", "fleet steps run (see metric definitions)"),
    ("conditions.csv", "robots", "robots in the fleet"),
    ("conditions.csv", "robot_successes", "`success` events"),
    (
        "conditions.csv",
        "pairs_found",
        "`game_match` events; empty when the run had no Concentration game (human-gated)",
    ),
    ("conditions.csv", "episodes", "`episode_end` events"),
    ("conditions.csv", "help_requests", "`help_request` events"),
    (
        "conditions.csv",
        "interventions",
        "control periods begun: a `help_served` or `takeover` event of a robot not already under human control",
    ),
    ("conditions.csv", "human_actions", "`human_action` events"),
    ("conditions.csv", "robot_actions", "`robot_action` events"),
    ("conditions.csv", "human_teleop_s", 'human teleop time, s (Table 7 "human wall clock")'),
    ("conditions.csv", "total_s", 'condition time, s (Table 7 "total wall clock")'),
    ("conditions.csv", "queue_wait_mean_s", "mean wait from help request to service, s"),
    ("conditions.csv", "queue_wait_max_s", "longest such wait, s"),
    ("conditions.csv", "context_switches", "robot→human plus human→robot mode changes"),
    ("conditions.csv", "started_wall", "when the attempt started (Unix s)"),
    (
        "conditions.csv",
        "started_iso",
        "`started_wall` as ISO 8601 in UTC, with milliseconds (e.g. `2026-12-16T13:07:09.123+00:00`)",
    ),
    ("conditions.csv", "ended_wall", "when it ended (Unix s)"),
    (
        "conditions.csv",
        "ended_iso",
        "`ended_wall` as ISO 8601 in UTC, with milliseconds (e.g. `2026-12-16T13:07:09.123+00:00`)",
    ),
    (
        "conditions.csv",
        "steps_planned",
        "fleet steps the attempt was to run (its `condition_start`; else the config's)",
    ),
    (
        "conditions.csv",
        "steps_run",
        "fleet steps it ran (same as `fleet_steps`); fewer than `steps_planned` for `ended_early`",
    ),
    (
        "conditions.csv",
        "ended_by",
        "who ended it: `experimenter` (the page's Complete / Abort), `app` (it ran out, or an error); empty for older data",
    ),
    (
        "conditions.csv",
        "end_reason",
        "why, for `ended_early` and `aborted` attempts (the experimenter's reason, or the error)",
    ),
    (
        "conditions.csv",
        "speed",
        "the app's speed for the run (1 = real time, 0 = unpaced); empty if not recorded",
    ),
    (
        "conditions.csv",
        "nominal_step_s",
        "the nominal fleet time step, s (the study's pace / speed; pace default: the env step, 0.55 s); empty when unpaced",
    ),
    (
        "conditions.csv",
        "realtime_factor",
        "achieved pace against nominal (see metric definitions); empty when unpaced",
    ),
    (
        "conditions.csv",
        "pace",
        "`realtime` (factor ≥ 0.9), `slow` (below 0.9: times inflated), `unpaced` (speed 0), or empty (not recorded)",
    ),
    (
        "conditions.csv",
        "pace_s",
        "the study's pace, seconds per fleet step at speed 1 (`[study] pace_s`); empty: real time (the env step). See [Pace](#pace-what-a-time-step-is)",
    ),
    (
        "conditions.csv",
        "clock",
        "`real`, or `virtual` (`simulate --clock virtual`: every time of the run is virtual time); empty if not recorded",
    ),
    (
        "conditions.csv",
        "withdrawn",
        "1 when the participant withdrew (their rows stay in the export; the report leaves them out)",
    ),
    (
        "conditions.csv",
        "operators",
        "M: operator seats of the condition (the config's `operators`; 1 for studies written before it)",
    ),
    (
        "conditions.csv",
        "allocation",
        'the allocation policy: `fifo` (the paper\'s queue), `fleet-thrifty`, `cur` or `random` (docs/DATA.md, "The study config")',
    ),
    ("events.csv", "event_id", "the event's id (increasing in recording order)"),
    ("events.csv", "participant_id", "the participant (empty for events outside any session)"),
    ("events.csv", "run_id", "the step attempt it belongs to (empty between steps)"),
    ("events.csv", "step_kind", "kind of that step"),
    ("events.csv", "condition", "condition name of that step (if any)"),
    ("events.csv", "attempt", "attempt number of that step"),
    ("events.csv", "robot", "robot index (0-based), if the event concerns one"),
    ("events.csv", "type", "event type (table above)"),
    ("events.csv", "fleet_step", "fleet step counter of the run, if given"),
    ("events.csv", "t_mono", "monotonic clock, s"),
    ("events.csv", "t_wall", "wall clock, Unix s"),
    (
        "events.csv",
        "t_iso",
        "`t_wall` as ISO 8601 in UTC, with milliseconds (e.g. `2026-12-16T13:07:09.123+00:00`)",
    ),
    ("events.csv", "data", "the event's fields as compact JSON (keys sorted)"),
    ("tlx.csv", "participant_id", "the participant"),
    ("tlx.csv", "condition", 'the rated condition (the participant saw only "Part N of M")'),
    ("tlx.csv", "algorithm", "its algorithm"),
    ("tlx.csv", "position", "its position in the participant's order"),
    (
        "tlx.csv",
        "part_status",
        "the rated condition run's status: `completed`, or `ended_early` / `aborted` / …",
    ),
    (
        "tlx.csv",
        "flagged",
        "1 when `part_status` is not `completed`: an answer about a part that did not complete (asked only with `[tlx] ask_incomplete = true`); 0 otherwise. The report leaves flagged answers out of its statistics",
    ),
    ("tlx.csv", "mode", "`paper` or `per_condition` (1-5) or `full` (0-100 in steps of 5)"),
    (
        "tlx.csv",
        "row_type",
        "`rating` (one scale's answer) or `score` (a score computed from the part's six ratings)",
    ),
    (
        "tlx.csv",
        "scale",
        "`rating` rows: `mental_demand`, `physical_demand`, `temporal_demand`, `performance`, `effort` or `frustration`; `score` rows: `raw_tlx` or `weighted_tlx`",
    ),
    (
        "tlx.csv",
        "value",
        "`rating`: the answer, raw; for `performance` in `full` mode 0 = perfect and 100 = failure (the standard's reversed anchors, shown on the form; not flipped). `score`: `raw_tlx` = the mean of the six ratings; `weighted_tlx` = sum(weight × rating) / 15 (0-100)",
    ),
    (
        "tlx.csv",
        "weight",
        "`rating` rows: the scale's pairwise weight 0-5 (the times it was chosen in the 15 comparisons; the six sum to 15) when the study collects them; else empty. Empty on `score` rows",
    ),
    ("tlx.csv", "run_id", "the rated condition's latest attempt at the time of the answer"),
    ("tlx.csv", "t_wall", "when the answer was stored (Unix s)"),
    (
        "tlx.csv",
        "t_iso",
        "`t_wall` as ISO 8601 in UTC, with milliseconds (e.g. `2026-12-16T13:07:09.123+00:00`)",
    ),
    ("interventions.csv", "participant_id", "the participant"),
    ("interventions.csv", "condition", "the condition"),
    ("interventions.csv", "algorithm", "its algorithm"),
    ("interventions.csv", "gating", "`robot` or `human`"),
    ("interventions.csv", "run_id", "the attempt's `condition_run.id`"),
    ("interventions.csv", "attempt", "the attempt number"),
    ("interventions.csv", "run_status", "the attempt's status (`completed`, `interrupted`, …)"),
    ("interventions.csv", "intervention", "1-based number of the intervention within the attempt"),
    ("interventions.csv", "robot", "the robot taken over (0-based)"),
    (
        "interventions.csv",
        "reason",
        "why: the `help_request`'s reason (`novelty`, `risk`, the classifier's, …) for robot-gated control; `takeover (button)` / `takeover (key)` for human-gated",
    ),
    ("interventions.csv", "novelty", "the request's novelty score (empty if not given)"),
    ("interventions.csv", "risk", "the request's risk score (empty if not given)"),
    ("interventions.csv", "requested_wall", "when the robot asked for help (Unix s; empty for a take-over)"),
    (
        "interventions.csv",
        "requested_iso",
        "`requested_wall` as ISO 8601 in UTC, with milliseconds (e.g. `2026-12-16T13:07:09.123+00:00`)",
    ),
    ("interventions.csv", "queue_wait_s", "from the request to the start of control, s"),
    ("interventions.csv", "start_event_id", "the `help_served` / `takeover` event"),
    ("interventions.csv", "start_fleet_step", "its fleet step"),
    ("interventions.csv", "start_wall", "when human control began (Unix s)"),
    (
        "interventions.csv",
        "start_iso",
        "`start_wall` as ISO 8601 in UTC, with milliseconds (e.g. `2026-12-16T13:07:09.123+00:00`)",
    ),
    (
        "interventions.csv",
        "end_event_id",
        "the `help_ended` / `handback` event that ended it (empty if the attempt stopped first)",
    ),
    ("interventions.csv", "end_fleet_step", "its fleet step"),
    ("interventions.csv", "end_wall", "when control returned to the robot (Unix s)"),
    (
        "interventions.csv",
        "end_iso",
        "`end_wall` as ISO 8601 in UTC, with milliseconds (e.g. `2026-12-16T13:07:09.123+00:00`)",
    ),
    ("interventions.csv", "steps", "fleet steps under human control (`end_fleet_step - start_fleet_step`)"),
    ("interventions.csv", "duration_s", "human control time, s (monotonic clock)"),
    (
        "interventions.csv",
        "how_ended",
        "the end event's `how` (`cede`, `hand_back`, `episode_end`, `condition_end`, …)",
    ),
    ("interventions.csv", "human_actions", "`human_action` events of that robot during the period"),
    (
        "interventions.csv",
        "operator",
        "the operator who began the period (0-based seat; the `help_served` / `takeover` event's `operator`, 0 with one person and in rows written before it)",
    ),
    ("operators.csv", "participant_id", "the participant"),
    ("operators.csv", "participant_index", "the participant's 0-based index"),
    ("operators.csv", "position", "1-based position of the condition in the participant's order"),
    ("operators.csv", "condition", "condition name from the config"),
    ("operators.csv", "algorithm", "its algorithm"),
    ("operators.csv", "gating", "`robot` or `human`"),
    ("operators.csv", "status", "status of the latest attempt (as in `conditions.csv`)"),
    ("operators.csv", "run_id", "the latest attempt's `condition_run.id`"),
    ("operators.csv", "robots", "N: robots in the fleet"),
    ("operators.csv", "operators", "M: operator seats of the condition"),
    ("operators.csv", "allocation", "the allocation policy (`fifo`, `fleet-thrifty`, `cur`, `random`)"),
    ("operators.csv", "operator", "the operator (0-based seat)"),
    (
        "operators.csv",
        "interventions",
        "control periods this operator began (`help_served` / `takeover` with this `operator`)",
    ),
    ("operators.csv", "human_actions", "`human_action` events with this `operator`"),
    (
        "operators.csv",
        "human_seconds",
        "the length of this operator's control periods, s (one still open closes at `condition_end`)",
    ),
    ("operators.csv", "robots_served", "distinct robots this operator held"),
    (
        "operators.csv",
        "pairs_found",
        "Concentration pairs in this operator's game (`game_match`; operator 0: the participant's, seats 2..M: their own games, `operator` set); empty when that operator had no game",
    ),
    ("operators.csv", "withdrawn", "1 when the participant withdrew"),
    (
        "transitions.hdf5",
        "data@env_args",
        'robomimic\'s environment metadata, JSON `{"env_name", "type", "env_kwargs"}`: `env_name` the robosuite environment (`NutAssemblyRound`, `Stack`), `type` 1 (robomimic\'s robosuite type), `env_kwargs` the `robosuite.make` arguments we used (`robots`, `control_freq`, `lite_physics`, …; our controller is not in it)',
    ),
    (
        "transitions.hdf5",
        "data@thrifty_env_args",
        "the task's settings as a flat JSON object (from the first `condition_start` that gives `env_kwargs`, else built from the config's `[task]`): `env_name`, `task`, `action_scale`, `noise_std`, `horizon`, `settle_steps`, `lite_physics` (robosuite's physics stepping: `true` in the default `lite` mode, `false` in `classic`), …",
    ),
    (
        "transitions.hdf5",
        "data@env_args_source",
        "where `thrifty_env_args` came from (`condition_start event N` or `study config`)",
    ),
    (
        "transitions.hdf5",
        "data@obs_layout",
        "JSON `[[key, width], ...]`: the observation keys in order (from `condition_start`, else the task's)",
    ),
    ("transitions.hdf5", "data@total", "transitions in the file"),
    ("transitions.hdf5", "data@num_demos", "demos in the file"),
    (
        "transitions.hdf5",
        "data@format",
        "`thrifty-study/2` (robomimic layout; `thrifty-study/1` was the older flat layout)",
    ),
    (
        "transitions.hdf5",
        "data@source, data@study, data@action_mode_meaning",
        "what wrote the file, the study's name, `-1 offline, 0 robot, 1 human`",
    ),
    (
        "transitions.hdf5",
        "data/demo_<i>",
        "one robot episode (i = 0, 1, … in participant, step, attempt, robot-episode order): a robot's transitions from one `reset` (or the start of the attempt) up to its `episode_end`, its next `reset`, or the end of the attempt",
    ),
    (
        "transitions.hdf5",
        "data/demo_<i>/obs/<key>",
        "T × width, one dataset per `obs_layout` key (e.g. `RoundNut_pos` 3, `robot0_eef_pos` 3, …; 51 values in all): the event's `obs` array (the observation before the step); `flat` when the file has no layout",
    ),
    (
        "transitions.hdf5",
        "data/demo_<i>/next_obs/<key>",
        "the next transition's `obs`; for the last row the `obs` array of the robot's `episode_end` event if it has one, else the row's own `obs` repeated",
    ),
    (
        "transitions.hdf5",
        "data/demo_<i>/actions",
        "T × 5: the event's `action` array (the label: the policy's or the human's command, in [-1, 1])",
    ),
    (
        "transitions.hdf5",
        "data/demo_<i>/executed_actions",
        "T × 5: the `executed` array (after noise), when every transition has one",
    ),
    (
        "transitions.hdf5",
        "data/demo_<i>/states",
        "T × S: the flat simulator states before each step (`state` arrays; S = 0 if a transition lacks one): the first 1 + nq + nv numbers are robomimic's (MuJoCo time, qpos, qvel), then the gripper's ramped command (2) and MuJoCo's `qacc_warmstart` (nv), which make a restored state replay exactly; robomimic's `set_state_from_flattened` reads only the first part",
    ),
    (
        "transitions.hdf5",
        "data/demo_<i>/rewards",
        "T: 1.0 on the last row of a successful episode (a `success` event, or `episode_end.success`), else 0",
    ),
    (
        "transitions.hdf5",
        "data/demo_<i>/dones",
        "T: 1 on the last row of every demo (see `ended` for why it ended)",
    ),
    (
        "transitions.hdf5",
        "data/demo_<i>/action_mode",
        "T, int8: -1 offline, 0 robot, 1 human (the event's `mode`, else its type)",
    ),
    (
        "transitions.hdf5",
        "data/demo_<i>/event_ids, data/demo_<i>/fleet_steps",
        "T: the source event ids and fleet steps",
    ),
    ("transitions.hdf5", "data/demo_<i>@num_samples", "T"),
    (
        "transitions.hdf5",
        "data/demo_<i>@…",
        "also `success`, `seed` (from the `reset` event, else -1), `robot`, `participant_id`, `condition`, `algorithm`, `gating`, `run_id`, `attempt`, `run_status`, `episode` (per robot within the attempt), `ended` (`episode_end`, `reset` or `condition_end`)",
    ),
    (
        "transitions.hdf5",
        "mask/condition_<C>",
        'robomimic filter key: names of condition C\'s demos (`config.train.hdf5_filter_key = "condition_ThriftyDAgger"`)',
    ),
    ("transitions.hdf5", "mask/participant_<P>", "names of participant P's demos"),
    ("transitions.hdf5", "mask/human", "demos with at least one human step"),
    ("transitions.hdf5", "mask/human_only", "demos whose every step is human"),
)


def write_codebook(path: Path) -> int:
    """Write ``codebook.csv``; return its rows."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(CODEBOOK_COLUMNS)
        w.writerows(CODEBOOK)
    return len(CODEBOOK)


def _regenerate(docs: Path) -> None:
    """Rewrite this module's CODEBOOK literal from docs/DATA.md."""
    me = Path(__file__)
    text = me.read_text(encoding="utf-8")
    a = text.index("CODEBOOK: tuple")
    b = text.index("\n)\n", a) + 3
    rows = "".join(f"    {row!r},\n" for row in from_docs(docs.read_text(encoding="utf-8")))
    me.write_text(
        text[:a] + "CODEBOOK: tuple[tuple[str, str, str], ...] = (\n" + rows + ")\n" + text[b:],
        encoding="utf-8",
    )


if __name__ == "__main__":  # pragma: no cover - a maintenance helper
    _regenerate(Path(sys.argv[1] if len(sys.argv) > 1 else "docs/DATA.md"))
