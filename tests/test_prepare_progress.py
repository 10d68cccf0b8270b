"""The first start's progress bar (app.prepare): one bar over the whole preparation that never
goes back, and a demos stage that moves with every env step rather than every finished demo."""

from __future__ import annotations

from app.prepare import PrepareConfig, ProgressPlan, _DemoProgress, plan_parts, prepare


class Sink:
    def __init__(self) -> None:
        self.calls: list[tuple[str, float, str]] = []

    def __call__(self, stage: str, frac: float, detail: str) -> None:
        self.calls.append((stage, frac, detail))

    @property
    def values(self) -> list[float]:
        return [c[1] for c in self.calls]


def test_the_plan_adds_up_parts_and_never_goes_back():
    sink = Sink()
    plan = ProgressPlan(sink, [("demos", 1.0), ("thrifty:policy", 2.0), ("thrifty:q", 1.0)])
    plan("demos", 0.5, "demos", "")
    plan("demos", 1.0, "demos", "")
    plan("thrifty:policy", 0.5, "policies", "")
    plan("thrifty:policy", 1.0, "policies", "")
    # the old bar's pattern: the Q fit started the algorithm's share over (88 % -> 84 %)
    plan("thrifty:policy", 0.0, "policies", "")  # a part that starts over holds the bar
    plan("thrifty:q", 0.0, "policies", "")
    plan("lazydagger:policy", 0.3, "policies", "")  # cached: not in the plan, text only
    plan("thrifty:q", 0.5, "policies", "")
    plan("thrifty:q", float("nan"), "policies", "")
    assert sink.values == [0.125, 0.25, 0.5, 0.75, 0.75, 0.75, 0.75, 0.875, 0.875]
    assert plan.through("thrifty:", "policies", "") == 1.0
    plan("demos", 0.1, "demos", "")
    assert sink.values[-1] == 1.0


def test_the_parts_follow_what_still_has_to_run():
    cfg = PrepareConfig(demos=30, workers=2, q_rollouts=10)
    names = [n for n, _ in plan_parts(cfg, True, ["lazydagger", "thrifty"])]
    assert names == [
        "demos",
        "lazydagger:policy",
        "lazydagger:classifier",
        "thrifty:policy",
        "thrifty:rollouts",
        "thrifty:q",
    ]
    assert [n for n, _ in plan_parts(cfg, False, ["hgdagger"])] == ["hgdagger:policy"]
    assert all(w > 0 for _, w in plan_parts(cfg, True, ["safedagger", "thrifty"]))


def test_demo_progress_moves_with_env_steps_before_any_demo_is_done():
    tally = _DemoProgress([2, 1])
    seen = [tally.fraction]
    for t in range(1, 40):
        tally.update(0, 0, t, 0)
        seen.append(tally.fraction)
    assert seen[0] == 0.0 and all(b > a for a, b in zip(seen, seen[1:]))
    assert tally.demos == 0 and seen[-1] < 1 / 3  # one attempt never counts as a whole demo
    tally.update(0, 1, 0, 50)  # the first demo: 50 steps, which sets the expected length
    assert tally.demos == 1 and tally.fraction == 1 / 3
    tally.update(0, 1, 25, 50)
    assert abs(tally.fraction - 1.5 / 3) < 1e-9
    tally.finished(0)
    tally.finished(1)
    assert tally.demos == 3 and tally.fraction == 1.0


def test_a_first_preparation_reports_one_rising_bar(tmp_path):
    """A tiny real preparation (2 demos, a policy with a classifier, one with Q-risk)."""
    sink = Sink()
    # horizon 60: the supervisor's demos take ~50 steps; the (failing) Q-risk rollout stops sooner
    cfg = PrepareConfig(
        demos=2,
        q_rollouts=1,
        policy_steps=60,
        q_steps=60,
        workers=1,
        horizon=60,
        algorithms=("lazydagger", "thrifty"),
    )
    prepared = prepare(cfg, tmp_path / "cache", sink)
    assert set(prepared.agents) == {"lazydagger", "thrifty"}
    v = sink.values
    assert all(b >= a for a, b in zip(v, v[1:])), [c for c in sink.calls]
    assert v[-1] == 1.0 and sink.calls[-1][0] == "ready"
    # the demos stage moved before its first demonstration was finished
    before_first = [c for c in sink.calls if c[0] == "demos" and c[2].startswith("0/")]
    assert len(before_first) >= 3 and before_first[-1][1] > before_first[0][1]
    # each stage gets a visible share; the policies stage ends the bar
    demos_end = max(c[1] for c in sink.calls if c[0] == "demos")
    assert 0.1 < demos_end < 0.9
    assert {c[0] for c in sink.calls} == {"demos", "policies", "ready"}
    # the Q-risk rollouts move the bar with their env steps too
    rollouts = [c[1] for c in sink.calls if "Q-risk rollouts," in c[2]]
    assert len(rollouts) >= 2 and rollouts[-1] > rollouts[0]
    # a second call is cached: straight to ready
    again = Sink()
    prepare(cfg, tmp_path / "cache", again)
    assert again.calls == [("ready", 1.0, again.calls[0][2])]
