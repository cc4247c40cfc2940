"""Study files: the pydantic model of a study, and reading one from TOML or JSON.

A study is what a lab runs with each participant: consent, instructions, the conditions (a
scenario each, with overrides), the design that orders them (server/design.py), and the
questionnaires (server/questionnaires.py). In: a parsed document (a dict) or TOML text, and
a function that resolves scenario names. Out: a validated, frozen :class:`Study`, or one
:class:`StudyError` (422) listing every problem, each naming its field as scenarios do
(``conditions[1].scenario``, ``conditions[0].overrides.sim.duration``, ``design.practice``,
``questionnaires[0].items[2].name``; indices 0-based). No I/O: scenarios arrive through the
``scenarios`` callable. Validation happens in two passes, reported together: the model's own
field checks (types, ranges, unknown keys), then, when they pass, the cross checks of
server/studychecks.py (names, counts, texts, scenarios, items), whose docstring lists every
error message.

The file (TOML; JSON over REST has the same shape). ``*`` marks a required key.

Top level:
  ``name`` *      the study's name: 1-64 letters, digits, '_', '-' or '.', starting with a
                  letter or digit (the scenario NAME rule; server/library.py).
  ``title`` *     shown to participants; not empty.
  ``description`` for the experimenter; default "".
  ``consent`` *   Markdown, shown before anything else; not empty. Declining ends the session.
  ``instructions`` Markdown pages shown in order, one step; default [] (no step). Each page
                  not empty.
  Every text above (and each label) is at most MAX_STUDY_TEXT characters.
``[[conditions]]`` * (1..MAX_CONDITIONS):
  ``name`` *      the condition's name in the data (trials.csv ``condition``): the NAME
                  rule; unique, compared without case.
  ``scenario`` *  a scenario's name (shipped or user); it must exist and validate.
  ``overrides``   dotted scenario fields to set, as a trial's overrides (``{"sim.duration" =
                  300}``); the result is validated with the scenario's own rules, its
                  problems named ``conditions[i].overrides.FIELD``. Default {}.
  ``operator``    the operator model ``hrn operate`` drives this condition with when given no
                  ``--operator`` (``"proportional:gain=0.5"``, as ``hrn run --operator``);
                  checked against the scenario. Default none.
``[design]`` (every key has a default):
  ``order``       ``"fixed"`` (the file's order; default), ``"latin-square"`` (a Williams
                  design: k rows for even k conditions, 2k for odd k) or ``"random"`` (a
                  permutation per session, seeded by ``[seed, session number]``).
  ``repetitions`` each condition this many times: the order repeated (A B A B); 1 to
                  MAX_REPETITIONS, default 1.
  ``practice``    a condition's name, or an inline condition table (``{name, scenario,
                  overrides, operator}``, its name apart from the conditions'), run first and
                  marked as practice; default none.
  ``seed``        0 to MAX_SEED, default 0 (the ``random`` order's seed).
  ``assignment``  ``"balanced"`` (the only one, default): the next participant gets the order
                  row used least among the sessions that count.
  ``stale_after`` seconds > 0, default 3600: an active session idle this long stops counting.
``[[questionnaires]]`` (0..MAX_QUESTIONNAIRES):
  ``name``        default ``q1``, ``q2`` ... by position (1-based); the NAME rule, unique,
                  not ``tlx-weights`` (the weighted TLX's comparisons step).
  ``after``       ``"trial"`` (after every trial, practice included; default) or ``"study"``
                  (once, after the last trial).
  ``nasa_tlx``    the six NASA-TLX ratings first; default false. At most one questionnaire
                  of a study has it (its items become the tlx_* columns).
  ``weighted``    the weighted TLX: adds the 15 pairwise comparisons once per session
                  (needs ``nasa_tlx``); default false.
  ``[[questionnaires.items]]`` (0..MAX_ITEMS; a questionnaire needs nasa_tlx or items):
    ``kind`` *    ``"likert"`` or ``"text"``.
    ``name`` *    an identifier (a letter, then letters, digits or '_'; at most 64), unique
                  across the study without case, and not a TLX item or a trials.csv column
                  (RESERVED_NAMES, or starting with one of RESERVED_PREFIXES).
    ``label`` *   the question; not empty.
    ``points``    likert only: 2 to MAX_POINTS, default 7 (answers 1..points).
    ``anchors``   likert only: [low end, high end] labels; default none.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from typing import Annotated, Any, Literal

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from server.errors import NotFound
from server.limits import MAX_SEED
from server.overrides import apply_overrides, read_toml
from server.problems import Problem, ScenarioError, problems_from_pydantic
from server.questionnaires import TLX_ITEMS
from server.scenario import Scenario

#: Most conditions a study may have (a Williams square of 16 has 16 rows).
MAX_CONDITIONS = 16
#: Most times a study may repeat each condition.
MAX_REPETITIONS = 20
#: Most questionnaires a study may have, and items one questionnaire may have.
MAX_QUESTIONNAIRES = 20
MAX_ITEMS = 100
#: Most points of a likert item.
MAX_POINTS = 11
#: Most characters of the consent text, an instruction page, a title or a label.
MAX_STUDY_TEXT = 100_000

#: A study, condition or questionnaire name (the scenario NAME rule), and an item name (an
#: identifier: it becomes a column of trials.csv).
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
NAME_RULE = "1-64 letters, digits, '_', '-' or '.', starting with a letter or digit"
ITEM_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,63}")
ITEM_NAME_RULE = "an identifier: a letter, then up to 63 letters, digits or '_'"

#: The columns of trials.csv an item name cannot take (compared without case), and the
#: prefixes of its generated columns (tlx_mental, path_length_1, contacts_total_events).
RESERVED_NAMES = (
    *TLX_ITEMS,
    *("session", "participant", "condition", "position", "repetition", "practice", "trial"),
    *("state", "attempt", "repeat_of", "scripted", "samples", "duration", "arrival_time"),
    *("z_arrival_time", "final_max_error", "final_z_error", "input_integral"),
    *("input_variation", "input_reversals", "path_length", "passivity_excess", "tracking_rms"),
    # The operator analysis' columns (server.identify.STUDY_COLUMNS; a test keeps them equal).
    *("op_gain", "op_delay", "op_lag", "op_vaf", "passive_band_upper", "shortage"),
    *("strict_index", "time_domain_index", "min_supply"),
    *("contacts", "s0"),
    # How the trial kept time (server.dataset.TIMING_COLUMNS; a test keeps them equal).
    *("degraded", "lateness_p99", "overruns", "stale_share"),
)
RESERVED_PREFIXES = ("tlx_", "path_length_", "contacts_")

#: Resolves a scenario name to the scenario; raises KeyError, NotFound or ScenarioError.
Scenarios = Callable[[str], Scenario]


class StudyError(ScenarioError):
    """A study file that cannot be used; ``problems`` lists every reason (HTTP 422, the
    same body as a scenario's: one ``{"field", "value", "message"}`` per problem)."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Condition(_Model):
    name: str
    scenario: str
    overrides: dict[str, Any] = {}
    operator: str | None = None


class Design(_Model):
    order: Literal["fixed", "latin-square", "random"] = "fixed"
    repetitions: Annotated[
        int, Field(ge=1, le=MAX_REPETITIONS, json_schema_extra={"limit": "MAX_REPETITIONS"})
    ] = 1
    practice: str | Condition | None = None
    seed: Annotated[int, Field(ge=0, le=MAX_SEED, json_schema_extra={"limit": "MAX_SEED"})] = 0
    assignment: Literal["balanced"] = "balanced"
    stale_after: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 3600.0


class Item(_Model):
    kind: Literal["likert", "text"]
    name: str
    label: str
    points: Annotated[
        int, Field(ge=2, le=MAX_POINTS, json_schema_extra={"limit": "MAX_POINTS"})
    ] = 7
    anchors: tuple[str, str] | None = None


class Questionnaire(_Model):
    name: str
    after: Literal["trial", "study"] = "trial"
    nasa_tlx: bool = False
    weighted: bool = False
    items: list[Item] = []


class Study(_Model):
    name: str
    title: str
    description: str = ""
    consent: str
    instructions: list[str] = []
    conditions: list[Condition]
    design: Design = Design()
    questionnaires: list[Questionnaire] = []

    def condition(self, name: str) -> Condition:
        """The condition of that name, the inline practice included; NotFound if none."""
        for c in self.conditions:
            if c.name == name:
                return c
        practice = self.design.practice
        if isinstance(practice, Condition) and practice.name == name:
            return practice
        names = ", ".join(c.name for c in self.conditions)
        raise NotFound(f"study {self.name!r} has no condition {name!r}; its conditions: {names}")

    def practice_condition(self) -> Condition | None:
        """The practice trial's condition (a named or an inline one), or None."""
        practice = self.design.practice
        if isinstance(practice, str):
            return self.condition(practice)
        return practice

    def scenario_for(
        self, condition: Condition, scenarios: Scenarios
    ) -> tuple[Scenario, dict[str, Any]]:
        """What a trial of ``condition`` runs: its scenario with the overrides applied,
        and the overrides (for the trial's record)."""
        source = f"study {self.name}: condition {condition.name}"
        scenario = with_overrides(scenarios(condition.scenario), condition.overrides, source)
        return scenario, dict(condition.overrides)

    def to_toml(self) -> str:
        return tomli_w.dumps(self.model_dump(exclude_none=True), multiline_strings=True)


def with_overrides(scenario: Scenario, overrides: Mapping[str, Any], source: str) -> Scenario:
    """The scenario with the overrides set, validated (ScenarioError from ``source``)."""
    return Scenario.parse(apply_overrides(scenario.model_dump(), overrides, source), source)


# -- loading ---------------------------------------------------------------------------------


def load_study(doc: Mapping[str, Any] | str, source: str, scenarios: Scenarios) -> Study:
    """A study from a parsed document or TOML text, validated; StudyError listing every
    problem (see the module's docstring for the rules)."""
    try:
        data = read_toml(doc) if isinstance(doc, str) else doc
    except ScenarioError as exc:
        raise StudyError(source, exc.problems) from None
    if not isinstance(data, Mapping):
        raise StudyError(
            source, [Problem("study", type(data).__name__, "expected a table (a study)")]
        )
    try:
        data, problems = _inline_practice(_named_questionnaires(dict(data)))
        study = Study.model_validate(data)
    except ValidationError as exc:
        raise StudyError(source, problems + problems_from_pydantic(exc, Study)) from None
    if problems:
        raise StudyError(source, problems)
    # Imported here, not at the top: the checks read these models (as scenario.py does).
    from server.studychecks import check_study

    problems = check_study(study, scenarios)
    if problems:
        raise StudyError(source, problems)
    return study


def _named_questionnaires(data: dict[str, Any]) -> dict[str, Any]:
    """The document with every questionnaire table that has no name named q1, q2 ..."""
    qs = data.get("questionnaires")
    if isinstance(qs, list):
        data["questionnaires"] = [
            {"name": f"q{i + 1}", **q} if isinstance(q, dict) else q for i, q in enumerate(qs)
        ]
    return data


def _inline_practice(data: dict[str, Any]) -> tuple[dict[str, Any], list[Problem]]:
    """The document with an inline practice table validated as a Condition on its own, so
    that its problems are named ``design.practice.KEY`` (a union's members would otherwise
    each report), and the problems found; a practice that is neither a name nor a table is
    one problem."""
    design = data.get("design")
    if not isinstance(design, dict) or design.get("practice") is None:
        return data, []
    practice = design["practice"]
    if isinstance(practice, str):
        return data, []
    rest = {k: v for k, v in design.items() if k != "practice"}
    data = {**data, "design": rest}
    if not isinstance(practice, dict):
        msg = "must be a condition's name or an inline condition table"
        return data, [Problem("design.practice", practice, msg)]
    try:
        rest["practice"] = Condition.model_validate(practice)
    except ValidationError as exc:
        return data, [
            Problem(
                f"design.practice.{p.field}",
                p.value,
                p.message.replace("in the top level", "in design.practice"),
            )
            for p in problems_from_pydantic(exc, Condition)
        ]
    return data, []
