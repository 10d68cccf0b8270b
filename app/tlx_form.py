"""The NASA-TLX form on the participant page.

viser's sliders always carry a value, so the form is plain HTML (``gui.add_html``) in a
panel docked left: per part, each scale with its question and its two end anchors
(Performance: Perfect – Failure) over a row of radio marks (21 marks 0–100 in steps of 5, or
1–5 in the paper's two-scale form), none pre-set; then, where the step asks them, the 15
pairwise comparisons in this participant's seeded order, with progress ("7 of 15"). Radio
groups are natively keyboard-operable (Tab to a group, arrow keys to mark); viser's camera
ignores keys on form elements.

Each mark is sent as it is made, over the key bridge's UI channel (an inline ``onchange`` calls
``window.__thriftyBridge.ui('tlx', 'r:<part>:<scale>:<value>')`` or ``'p:<pair>:<scale>'``;
``add_html`` runs inline handlers, not ``<script>``), and kept on the server
(``study.tlx.Questionnaire``), so a reload shows the marks made. Submit goes over the same
socket after the marks (``ui('tlx', 'submit')``); the server refuses while anything is
unanswered and the page then names what is missing and outlines it in red. The page never
fills a default. Parts are named by their place in the order with a neutral reminder; the
condition's name is not in the page.
"""

from __future__ import annotations

import html
import logging
from typing import TYPE_CHECKING, Any

from app.session import Activity, SessionController
from study.tlx import SCALES, Questionnaire
from thrifty_core.errors import ThriftyError

if TYPE_CHECKING:
    from app.page import ClientUI
    from app.server import ThriftyApp

log = logging.getLogger(__name__)

PANEL_WIDTH = 700
_BRIDGE = "var b=window.__thriftyBridge;b&&b.ui('tlx','{code}');"
# one handler per fieldset (change events bubble from its radios): send the mark, then show it
# on the page at once (the server's state is drawn again only after a refused Submit)
_ON_MARK = (
    "var t=event.target,f=this,b=window.__thriftyBridge;"
    "b&&b.ui('tlx','r:'+f.dataset.part+':'+f.dataset.scale+':'+t.value);"
    "f.querySelector('[data-mark]').textContent='your mark: '+t.value;"
    "f.style.border='1px solid #dee2e6';var m=f.querySelector('[data-missing-note]');m&&m.remove();"
)
_ON_CHOICE = (
    "var t=event.target,g=this,b=window.__thriftyBridge;"
    "b&&b.ui('tlx','p:'+g.dataset.pair+':'+t.value);"
    "var f=g.closest('[data-tlx-form]'),a=f.querySelectorAll('fieldset[data-pair]');"
    "f.querySelector('[data-testid=tlx-progress]').textContent="
    "f.querySelectorAll('[data-pair] input:checked').length+' of '+a.length;"
    "g.style.border='1px solid #dee2e6';var m=g.querySelector('[data-missing-note]');m&&m.remove();"
)
_STYLE = (
    "<style>[data-tlx-form] .tlx-mark{flex:1;display:flex;flex-direction:column;align-items:center;"
    "cursor:pointer;border-left:1px solid #adb5bd;padding-top:2px;min-width:0}"
    "[data-tlx-form] .tlx-mark input{margin:2px 0;cursor:pointer}"
    "[data-tlx-form] .tlx-mark span{font-size:11px;color:#868e96}</style>"
)
_FONT = "font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif"  # no quotes: it goes in style='...'


def _esc(s: str) -> str:
    return html.escape(s, quote=True)


def _scale_html(q: Questionnaire, k: int, scale: str) -> str:
    sc = SCALES[scale]
    got = q.ratings.get(k, {}).get(scale)
    missing = q.show_missing and got is None
    border = "2px solid #e03131" if missing else "1px solid #dee2e6"
    marks = []
    values = q.values
    for v in values:
        tick = ""
        if len(values) <= 5 or v in (values[0], values[len(values) // 2], values[-1]):
            tick = f"<span>{v}</span>"
        marks.append(
            f"<label class='tlx-mark'><input type='radio' name='tlx-{k}-{scale}' value='{v}' "
            f"aria-label='{_esc(sc.label)} {v}'{' checked' if got == v else ''}>{tick}</label>"
        )
    note = (
        "<div data-missing-note style='color:#e03131;font-size:12px;font-weight:600'>Not answered yet</div>"
        if missing
        else ""
    )
    mark = f"your mark: {got}" if got is not None else ""
    return (
        f"<fieldset data-part='{k}' data-scale='{scale}' data-answered='{int(got is not None)}' "
        f'onchange="{_ON_MARK}" '
        f"style='border:{border};border-radius:8px;margin:0 0 8px;padding:4px 10px 6px;min-width:0'>"
        f"<legend style='font-weight:600;font-size:14px;padding:0 4px'>{_esc(sc.label)} "
        f"<span data-mark style='font-weight:400;font-size:12px;color:#1c7ed6'>{mark}</span></legend>"
        f"<div style='font-size:13px;color:#343a40;margin-bottom:3px'>{_esc(sc.question)}</div>"
        f"<div role='radiogroup' aria-label='{_esc(sc.label)}: {_esc(sc.low)} to {_esc(sc.high)}' "
        f"style='display:flex;border-right:1px solid #adb5bd'>{''.join(marks)}</div>"
        f"<div style='display:flex;justify-content:space-between;font-size:12px;font-weight:600;color:#495057'>"
        f"<span data-anchor='low'>{_esc(sc.low)}</span><span data-anchor='high'>{_esc(sc.high)}</span></div>"
        f"{note}</fieldset>"
    )


def _pair_html(q: Questionnaire, i: int) -> str:
    a, b = q.pairs[i]
    n = len(q.pairs)
    got = q.choices.get(i)
    missing = q.show_missing and got is None
    border = "2px solid #e03131" if missing else "1px solid #dee2e6"
    opts = []
    for s in (a, b):
        sc = SCALES[s]
        opts.append(
            f"<label style='flex:1;display:flex;gap:6px;align-items:flex-start;cursor:pointer;padding:2px 4px'>"
            f"<input type='radio' name='tlx-pair-{i}' value='{s}' aria-label='{_esc(sc.label)}'"
            f"{' checked' if got == s else ''} style='margin-top:3px'>"
            f"<span><b>{_esc(sc.label)}</b><br><span style='font-size:12px;color:#495057'>{_esc(sc.question)}"
            f"</span></span></label>"
        )
    note = (
        "<div data-missing-note style='color:#e03131;font-size:12px;font-weight:600'>Not answered yet</div>"
        if missing
        else ""
    )
    return (
        f"<fieldset data-pair='{i}' data-answered='{int(got is not None)}' onchange=\"{_ON_CHOICE}\" "
        f"style='border:{border};border-radius:8px;margin:0 0 6px;padding:2px 8px 4px;min-width:0'>"
        f"<legend style='font-size:12px;color:#495057;padding:0 4px'>Comparison {i + 1} of {n}</legend>"
        f"<div role='radiogroup' aria-label='Comparison {i + 1} of {n}' style='display:flex;gap:8px'>"
        f"{''.join(opts)}</div>{note}</fieldset>"
    )


def form_html(q: Questionnaire) -> str:
    """The whole form (a pure function of the questionnaire's state)."""
    out = [
        f"<div data-tlx-form data-testid='tlx-form' style='{_FONT};color:#212529;"
        "padding:2px 14px 2px 4px;box-sizing:border-box'>",
        _STYLE,
    ]
    if q.parts:
        if q.range.high == 100:
            out.append(
                "<p style='font-size:13px;margin:0 0 8px'>For each scale, click the mark that best shows "
                "your experience of the part named below. Marks go from one end of the scale to the other "
                "in 21 steps; read the two ends of each scale (they differ for <b>Performance</b>).</p>"
            )
        else:
            out.append(
                f"<p style='font-size:13px;margin:0 0 8px'>For each part, mark each scale from "
                f"{q.range.low} to {q.range.high}; read its two ends.</p>"
            )
    for k, part in enumerate(q.parts):
        out.append(
            f"<section data-part-section='{k}' style='margin-bottom:10px'>"
            f"<h3 style='font-size:16px;margin:4px 0 0'>{_esc(part.label)}</h3>"
            f"<div style='font-size:12px;color:#495057;margin-bottom:6px'>{_esc(part.reminder)}</div>"
        )
        out += [_scale_html(q, k, s) for s in q.scales]
        out.append("</section>")
    if q.pairs:
        n = len(q.pairs)
        done = len(q.choices)
        scope = "the parts you did today" if q.weights_step else "this part"
        out.append(
            f"<section data-pairs style='margin-bottom:8px'>"
            f"<h3 style='font-size:16px;margin:4px 0 2px'>Which of the two contributed more to your "
            f"workload?</h3><div style='font-size:13px;color:#343a40;margin-bottom:6px'>For each pair, "
            f"choose the one that was the more important source of workload in {scope}. "
            f"Answered: <b data-testid='tlx-progress'>{done} of {n}</b></div>"
        )
        out += [_pair_html(q, i) for i in range(n)]
        out.append("</section>")
    out.append(
        "<button type='button' data-testid='tlx-submit' "
        f'onclick="{_BRIDGE.format(code="submit")}" style=\'{_FONT};font-size:15px;font-weight:600;'
        "color:#fff;background:#1c7ed6;border:none;border-radius:6px;padding:8px 22px;cursor:pointer;"
        "margin:4px 0 8px'>Submit answers</button></div>"
    )
    return "".join(out)


def status_html(q: Questionnaire) -> str:
    n_scales = len(q.parts) * len(q.scales)
    got = sum(len(v) for v in q.ratings.values())
    bits = []
    if n_scales:
        bits.append(f"scales {got} of {n_scales}")
    if q.pairs:
        bits.append(f"comparisons {len(q.choices)} of {len(q.pairs)}")
    text = f"<div style='font-size:13px;color:#495057'>Answered: {', '.join(bits)}</div>"
    missing = q.missing()
    alert = ""
    if q.show_missing and missing:
        alert = (
            "Please answer every question before you submit. Not answered yet: "
            + ", ".join(missing[:10])
            + (f" and {len(missing) - 10} more" if len(missing) > 10 else "")
            + "."
        )
    elif q.refused and not missing:
        alert = q.refused
    if alert:
        text += (
            f"<div data-testid='tlx-refused' role='alert' style='color:#c92a2a;font-size:13px;"
            f"font-weight:600;margin-top:4px'>⚠️ {_esc(alert)}</div>"
        )
    return f"<div data-testid='tlx-status' style='{_FONT};padding:0 4px'>{text}</div>"


class TLXForm:
    """The form's viser handles on one participant page."""

    def __init__(self, ui: ClientUI, activity: Activity) -> None:
        self.ui = ui
        self.version = activity.version
        self.q: Questionnaire = activity.questionnaire
        gui = ui.client.gui
        panel = ui._add(gui.add_panel())
        with panel.add_tab("Questionnaire"):
            self.form = ui._add(gui.add_html(form_html(self.q)))
            self.status = ui._add(gui.add_html(status_html(self.q)))
        panel.dock_left()
        panel.set_width(PANEL_WIDTH)
        self.panel = panel

    def refresh(self, rerender: bool = False) -> None:
        if rerender:  # after a refused Submit: show the server's marks and outline what is missing
            self.form.content = form_html(self.q)
        self.status.content = status_html(self.q)


def build(ui: ClientUI, activity: Activity) -> TLXForm | None:
    """ClientUI hook: the form for a ``tlx`` activity (participant page only)."""
    return TLXForm(ui, activity) if activity.questionnaire is not None else None


def on_ui(app: ThriftyApp, client_id: int, value: Any) -> None:
    """A ``tlx`` UI action from a page (the bridge's thread): a mark, or ``submit``."""
    ctrl = app.controller
    if not app.is_participant(client_id) or not isinstance(ctrl, SessionController):
        return
    a = ctrl.activity
    if a.kind != "tlx" or a.questionnaire is None:
        return
    ui = app.clients.get(client_id)
    form = ui.tlx_form if ui is not None else None
    if form is not None and form.version != a.version:
        form = None
    if value == "submit":
        try:
            ctrl.submit_tlx()
        except ThriftyError as exc:
            log.info("TLX submission refused: %s", exc)
            if form is not None:
                form.refresh(rerender=True)
        return
    try:
        ctrl.tlx_answer(value)
    except ThriftyError as exc:
        log.info("TLX answer ignored: %s", exc)
        return
    if form is not None:
        form.refresh()
