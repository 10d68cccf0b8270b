"""NASA-TLX validation and weights."""

import pytest

from study.errors import TLXError
from study.tlx import (
    PAIRS,
    raw_tlx,
    validate_ratings,
    validate_weights,
    weighted_workload,
    weights_from_pairwise,
)


def test_paper_scale():
    assert validate_ratings("paper", {"mental_demand": 1, "frustration": 5}) == {
        "mental_demand": 1,
        "frustration": 5,
    }
    for bad in (0, 6, 2.5, "3", True, None):
        with pytest.raises(TLXError):
            validate_ratings("paper", {"mental_demand": bad, "frustration": 3})
    with pytest.raises(TLXError, match="missing TLX scale 'frustration'"):
        validate_ratings("paper", {"mental_demand": 3})
    with pytest.raises(TLXError, match="unknown TLX scale"):
        validate_ratings("per_condition", {"mental_demand": 3, "frustration": 3, "effort": 2})


def test_full_scale_steps_of_five():
    full = {
        "mental_demand": 0,
        "physical_demand": 5,
        "temporal_demand": 50,
        "performance": 100,
        "effort": 35,
        "frustration": 95,
    }
    assert validate_ratings("full", full) == full
    for bad in (-5, 105, 7, 52):
        with pytest.raises(TLXError, match="0-100 in steps of 5"):
            validate_ratings("full", {**full, "effort": bad})
    assert raw_tlx(full) == pytest.approx(285 / 6)


def test_pairwise_weights():
    assert len(PAIRS) == 15
    # always choose the earlier subscale: weights 5,4,3,2,1,0
    choices = {f"{a}|{b}": a for a, b in PAIRS}
    w = weights_from_pairwise(choices)
    assert list(w.values()) == [5, 4, 3, 2, 1, 0] and sum(w.values()) == 15
    rev = {(b, a): a for a, b in PAIRS}  # tuple keys, either order
    assert weights_from_pairwise(rev) == w
    ratings = {
        "mental_demand": 100,
        "physical_demand": 0,
        "temporal_demand": 0,
        "performance": 0,
        "effort": 0,
        "frustration": 0,
    }
    assert weighted_workload(ratings, w) == pytest.approx(500 / 15)
    missing = dict(list(choices.items())[:14])
    with pytest.raises(TLXError, match="need all 15 pairs"):
        weights_from_pairwise(missing)
    bad_choice = dict(choices)
    bad_choice["mental_demand|physical_demand"] = "effort"
    with pytest.raises(TLXError, match="not one of the two"):
        weights_from_pairwise(bad_choice)
    with pytest.raises(TLXError, match="not a pair"):
        weights_from_pairwise({**choices, "effort|effort": "effort"})
    with pytest.raises(TLXError, match="sum to 15"):
        validate_weights({k: 2 for k in w})
    with pytest.raises(TLXError, match="0-5"):
        validate_weights({**w, "mental_demand": 6, "physical_demand": 3})


# ----------------------------------------------------------------------------- administering
import csv  # noqa: E402 - after the sys.path set-up above
import re  # noqa: E402 - after the sys.path set-up above

from fake_session import run_step, small_config  # noqa: E402 - after the sys.path set-up above

from study.protocol import Study  # noqa: E402 - after the sys.path set-up above
from study.tlx import FULL_SCALE_KEYS, Part, Questionnaire, pair_order  # noqa: E402 - after the sys.path set-up above
from thrifty_core.events import FakeClock  # noqa: E402 - after the sys.path set-up above

R6 = {
    "mental_demand": 35,
    "physical_demand": 0,
    "temporal_demand": 100,
    "performance": 10,
    "effort": 55,
    "frustration": 70,
}


def test_pair_order_is_seeded_per_participant_and_covers_every_pair():
    a = pair_order(0, "P1", "session")
    assert a == pair_order(0, "P1", "session")  # deterministic
    assert sorted(tuple(sorted(p)) for p in a) == sorted(tuple(sorted(p)) for p in PAIRS)  # all 15, once
    others = [pair_order(0, "P2", "session"), pair_order(1, "P1", "session"), pair_order(0, "P1", "part1")]
    assert all(o != a for o in others)
    # the order is shuffled and the sides too (not PAIRS' fixed order, not always (a, b))
    assert [frozenset(p) for p in a] != [frozenset(p) for p in PAIRS]
    flipped = sum(p not in PAIRS for p in a)
    assert 0 < flipped < 15


def test_questionnaire_has_no_default_and_names_what_is_missing():
    parts = [Part("Alpha", "Part 1 of 2", "reminder"), Part("Beta", "Part 2 of 2", "reminder")]
    q = Questionnaire("full", parts, pairs=pair_order(0, "P1"))
    assert q.values == list(range(0, 101, 5)) and len(q.values) == 21
    assert len(q.missing()) == 12 + 15 and q.ratings == {} and q.choices == {}
    with pytest.raises(TLXError, match="not answered yet: Part 1 of 2: Mental demand"):
        q.payload()
    for k in range(2):
        for s, v in R6.items():
            q.answer(f"r:{k}:{s}:{v}")
    for bad in (
        "r:0:effort:52",
        "r:0:effort:-5",
        "r:2:effort:5",
        "r:0:nope:5",
        "p:15:effort",
        "x",
        "r:0:effort",
        5,
        None,
        "r:0:effort:5.0",
        "p:0:" + "a" * 80,
    ):
        with pytest.raises(TLXError):
            q.answer(bad)
    first, second = q.pairs[0]
    with pytest.raises(TLXError, match="not one of its two"):
        q.choose(0, next(s for s in FULL_SCALE_KEYS if s not in (first, second)))
    for i, (a, _b) in enumerate(q.pairs[:14]):
        q.answer(f"p:{i}:{a}")
    assert q.missing() == ["comparison 15 of 15"]
    with pytest.raises(TLXError, match="comparison 15 of 15"):
        q.payload()
    q.answer(f"p:14:{q.pairs[14][1]}")
    ratings, pairwise = q.payload()
    assert ratings == {"Alpha": R6, "Beta": R6}
    assert set(pairwise) == {"Alpha", "Beta"} and len(pairwise["Alpha"]) == 15
    assert weights_from_pairwise(pairwise["Alpha"]) == weights_from_pairwise(
        {p: c for p, c in pairwise["Alpha"].items()}
    )


def test_form_html_starts_unanswered_with_questions_and_anchors():
    from app.tlx_form import form_html

    q = Questionnaire(
        "full", [Part("ThriftyDAgger", "Part 1 of 4", "the robots called you")], pairs=pair_order(0, "P1")
    )
    page = form_html(q)
    assert " checked" not in page  # nothing pre-set
    assert "dagger" not in page.lower()  # never the condition's or the algorithm's name
    assert page.count("type='radio' name='tlx-0-") == 6 * 21
    perf = re.search(r"<fieldset data-part='0' data-scale='performance'.*?</fieldset>", page).group(0)
    assert "How successful were you in accomplishing what you were asked to do?" in perf
    assert "data-anchor='low'>Perfect<" in perf and "data-anchor='high'>Failure<" in perf
    mental = re.search(r"data-scale='mental_demand'.*?</fieldset>", page).group(0)
    assert "data-anchor='low'>Very low<" in mental and "data-anchor='high'>Very high<" in mental
    assert page.count("<fieldset data-pair=") == 15 and "0 of 15" in page
    paper = form_html(Questionnaire("paper", [Part("A", "Part 1 of 4", "r"), Part("B", "Part 2 of 4", "r")]))
    assert " checked" not in paper and paper.count("type='radio'") == 2 * 2 * 5
    assert "data-pair" not in paper
    q.answer("r:0:effort:40")
    assert page != form_html(q) and form_html(q).count(" checked") == 1  # a reload shows the marks made


def _study(tmp_path, **tlx):
    cfg = small_config(
        5,
        tlx_mode="full",
        operator_demo=False,
        concentration=False,
        robot_gated_episode=False,
        human_gated_exploration=False,
        **tlx,
    )
    return Study.create(tmp_path / "s.sqlite", cfg, FakeClock())


def _run_condition(s, pid, rng, abort=False):
    step = s.next(pid)
    assert step.kind == "condition"
    run_step(s, pid, step, s.clock, rng)
    if abort:
        s.abort(pid, "stopped by the test")
    else:
        s.complete(pid)
    return step


def _answer_all(q: Questionnaire, ratings=R6, side=0) -> None:
    for k in range(len(q.parts)):
        for sc, v in ratings.items():
            q.answer(f"r:{k}:{sc}:{v}")
    for i, p in enumerate(q.pairs):
        q.answer(f"p:{i}:{p[side if i % 2 == 0 else 1 - side]}")


def test_session_weights_step_stores_the_weights_for_every_part(tmp_path):
    import random

    from study.errors import ProtocolError
    from study.export import tlx_rows

    rng = random.Random(0)
    with _study(tmp_path, pairwise=True) as s:
        pid = s.add_participant("W1")
        steps = s.steps(pid)
        assert [x.kind for x in steps] == ["condition", "tlx"] * 4 + ["tlx"]
        last = steps[-1]
        assert last.params["weights_for"] == [x.condition for x in steps if x.kind == "condition"]
        assert [tuple(p) for p in last.params["pairs"]] == pair_order(s.config.seed, "W1", "session")
        assert not any(x.params.get("pairwise") for x in steps[:-1])
        for n in range(4):
            cond = _run_condition(s, pid, rng)
            s.next(pid)
            q = s.tlx_questionnaire(pid)
            assert [p.label for p in q.parts] == [f"Part {n + 1} of 4"] and q.pairs == []
            assert cond.condition not in q.parts[0].reminder and cond.algorithm not in q.parts[0].reminder
            _answer_all(q, {k: (v + 5 * n) % 105 for k, v in R6.items()})
            s.submit_tlx(pid, *q.payload())
        step = s.next(pid)
        assert "weights_for" in step.params
        with pytest.raises(ProtocolError, match="use submit_tlx"):
            s.complete(pid)  # the comparisons are required
        q = s.tlx_questionnaire(pid)
        assert q.weights_step and q.parts == [] and q.pairs == pair_order(s.config.seed, "W1", "session")
        with pytest.raises(TLXError, match="not answered yet: comparison 1 of 15"):
            q.payload()
        with pytest.raises(TLXError, match="need all 15"):
            s.submit_tlx(pid, {}, {f"{a}|{b}": a for a, b in PAIRS[:14]})
        _answer_all(q)
        ratings, choices = q.payload()
        assert ratings == {} and len(choices) == 15
        s.submit_tlx(pid, ratings, choices)
        w = weights_from_pairwise(choices)
        assert s.progress(pid).state == "finished"
        assert s.tlx_weights(pid) == {c: w for c in last.params["weights_for"]}
        assert s.store.query("SELECT COUNT(*) AS n FROM tlx_pairwise WHERE condition = ''")[0]["n"] == 15
        rows = tlx_rows(s)
    scores = [r for r in rows if r["row_type"] == "score"]
    assert len([r for r in rows if r["row_type"] == "rating"]) == 24 and len(scores) == 8
    first = [r for r in rows if r["row_type"] == "rating"][:6]
    vals = {r["scale"]: r["value"] for r in first}
    assert {r["scale"]: r["value"] for r in scores[:2]} == {
        "raw_tlx": pytest.approx(sum(vals.values()) / 6),
        "weighted_tlx": pytest.approx(sum(w[k] * vals[k] for k in vals) / 15),
    }
    assert all(r["flagged"] == 0 and r["part_status"] == "completed" for r in rows)


def test_incomplete_parts_are_not_asked_by_default(tmp_path):
    import random

    rng = random.Random(1)
    with _study(tmp_path, pairwise=True) as s:
        pid = s.add_participant("N1")
        _run_condition(s, pid, rng, abort=True)
        s.next(pid)
        assert s.tlx_questionnaire(pid) is None  # nothing to ask: the driver completes it
        with pytest.raises(TLXError, match="did not complete"):
            s.submit_tlx(pid, {s.steps(pid)[0].condition: R6})
        s.complete(pid, note="not asked")
        for _ in range(3):  # the other parts complete and are rated
            _run_condition(s, pid, rng)
            s.next(pid)
            q = s.tlx_questionnaire(pid)
            _answer_all(q)
            s.submit_tlx(pid, *q.payload())
        s.next(pid)
        q = s.tlx_questionnaire(pid)
        _answer_all(q)
        s.submit_tlx(pid, *q.payload())
        assert len(s.tlx_answers(pid)) == 3 and len(s.tlx_weights(pid)) == 3


def test_paper_form_leaves_out_incomplete_parts(tmp_path):
    import random

    rng = random.Random(2)
    cfg = small_config(
        5, operator_demo=False, concentration=False, robot_gated_episode=False, human_gated_exploration=False
    )
    with Study.create(tmp_path / "p.sqlite", cfg, FakeClock()) as s:
        pid = s.add_participant("Q1")
        names = [_run_condition(s, pid, rng, abort=(i == 1)).condition for i in range(4)]
        s.next(pid)
        q = s.tlx_questionnaire(pid)
        assert [p.condition for p in q.parts] == [names[0], names[2], names[3]]
        assert [p.label for p in q.parts] == ["Part 1 of 4", "Part 3 of 4", "Part 4 of 4"]
        assert q.values == [1, 2, 3, 4, 5] and q.pairs == []
        for k in range(3):
            q.answer(f"r:{k}:mental_demand:{k + 1}")
        with pytest.raises(TLXError, match="Part 4 of 4: Frustration"):
            q.payload()


def test_answers_about_incomplete_parts_are_flagged_when_asked(tmp_path):
    import random

    from study.export import export_study
    from study.report import write_report

    rng = random.Random(3)
    with _study(tmp_path, pairwise=True, ask_incomplete=True) as s:
        pid = s.add_participant("F1")
        for i in range(4):
            _run_condition(s, pid, rng, abort=(i == 0))
            s.next(pid)
            q = s.tlx_questionnaire(pid)
            assert q.parts[0].complete == (i != 0)
            if i == 0:
                assert "stopped before its end" in q.parts[0].reminder
            _answer_all(q)
            s.submit_tlx(pid, *q.payload())
        s.next(pid)
        q = s.tlx_questionnaire(pid)
        _answer_all(q, side=1)
        s.submit_tlx(pid, *q.payload())
        aborted = s.steps(pid)[0].condition
    out = export_study(tmp_path / "s.sqlite", tmp_path / "export")
    with open(out / "tlx.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    flagged = {r["condition"] for r in rows if r["flagged"] == "1"}
    assert flagged == {aborted}
    assert {r["part_status"] for r in rows if r["condition"] == aborted} == {"aborted"}
    assert len(rows) == 4 * (6 + 2) and all(r["weight"] != "" for r in rows if r["row_type"] == "rating")
    rep = write_report(tmp_path / "s.sqlite", tmp_path / "report")
    text = (rep / "report.md").read_text()
    assert "Raw TLX" in text and "Weighted TLX" in text and "Mental demand" in text
    assert "1 questionnaire(s) about parts that did not complete" in text
    # no statistics from the flagged answers; the others' raw and weighted scores are there
    assert f"| {aborted} | n/a | n/a | n/a | n/a |" in text.splitlines()
    assert re.search(r"\| \S+ \| 35\.0 ± n/a \| 70\.0 ± n/a \| 45\.0 ± n/a \| \d+\.\d ± n/a \|", text)


@pytest.mark.parametrize(
    "mode,tlx",
    [
        ("paper", {}),
        ("per_condition", {}),
        ("full", {"pairwise": True, "pairwise_when": "each_part"}),
        ("full", {"pairwise": True}),
    ],
)
def test_session_controller_and_simulated_person_complete_every_mode(tmp_path, mode, tlx):
    """The app's controller (no robots needed for questionnaires) and the simulated person
    answer every questionnaire through the same marks the page sends; an aborted part is
    not asked."""
    import random

    from app.session import SessionController
    from study.person import PersonParams, SimulatedPerson

    rng = random.Random(4)
    cfg = small_config(
        5,
        tlx_mode=mode,
        operator_demo=False,
        concentration=False,
        robot_gated_episode=False,
        human_gated_exploration=False,
        **tlx,
    )
    with Study.create(tmp_path / "c.sqlite", cfg, FakeClock()) as s:
        pid = s.add_participant("S1")
        ctrl = None
        person = SimulatedPerson(lambda: ctrl, params=PersonParams(seed=1))
        aborted = None
        asked = 0
        while (step := s.upcoming_step(pid)) is not None:
            if step.kind == "condition":
                _run_condition(s, pid, rng, abort=step.position == 2)
                aborted = step.condition if step.position == 2 else aborted
                continue
            if ctrl is None:
                ctrl = SessionController(s, pid, None, [], resume=True)
            assert ctrl.activity.kind == "waiting"
            ctrl.next()
            if ctrl.activity.kind != "tlx":  # not asked: completed at once
                assert s.steps(pid)[step.index].reason.startswith("not asked")
                continue
            asked += 1
            q = ctrl.activity.questionnaire
            assert all(p.condition != aborted for p in q.parts)
            with pytest.raises(TLXError, match="not answered yet"):
                ctrl.submit_tlx()  # an untouched form
            person._tlx(ctrl, ctrl.activity)
            assert ctrl.activity.kind in ("waiting", "done")
        assert s.progress(pid).state == "finished"
        answers = s.tlx_answers(pid)
        assert set(answers) == {c for c in s.participant(pid).order if c != aborted}
        if tlx:
            assert set(s.tlx_weights(pid)) == set(answers)
        assert asked == {"paper": 1, "per_condition": 3}.get(
            mode, 3 + (tlx.get("pairwise_when") != "each_part")
        )


def test_config_pairwise_when_and_ask_incomplete():
    from study.config import config_from_dict
    from study.errors import ConfigError

    base = {"study": {"name": "c"}, "conditions": [{"algorithm": "thrifty"}]}
    c = config_from_dict({**base, "tlx": {"mode": "full", "pairwise_weights": True}})
    assert (c.tlx.pairwise_when, c.tlx.ask_incomplete) == ("session", False)
    c = config_from_dict(
        {
            **base,
            "tlx": {
                "mode": "full",
                "pairwise_weights": True,
                "pairwise_when": "each_part",
                "ask_incomplete": True,
            },
        }
    )
    assert (c.tlx.pairwise_when, c.tlx.ask_incomplete) == ("each_part", True)
    assert config_from_dict(c.to_dict()).tlx == c.tlx  # stored and read back
    with pytest.raises(ConfigError, match="tlx.pairwise_when"):
        config_from_dict({**base, "tlx": {"mode": "full", "pairwise_when": "sometimes"}})
    with pytest.raises(ConfigError, match="tlx.ask_incomplete"):
        config_from_dict({**base, "tlx": {"ask_incomplete": "yes"}})
